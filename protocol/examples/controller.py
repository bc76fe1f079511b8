"""A minimal distance-aware controller: state in, Γ and ∂Γ/∂q from the server, velocities out.

It drives the joints toward ``--q-goal`` and, for every link closer than ``--margin`` m to an
obstacle sphere, adds the gradient of that distance (a push away from the sphere, paper Sec. IV).

    python -m protocol.examples.controller                 # with idf-server and idf-sim running
"""

from __future__ import annotations

import argparse

import numpy as np

from protocol import IdfClient, JointCommand, ProtocolError, Topics, add_zenoh_args, open_session


def main(args: argparse.Namespace) -> None:
    with open_session(args) as session:
        client, topics = IdfClient(session, robot=args.robot), Topics(session, robot=args.robot)
        states, obstacles = topics.state_subscriber(), topics.obstacles_subscriber()
        commands = topics.command_publisher()
        q_goal = np.asarray(args.q_goal)
        while True:
            try:
                s = states.recv(timeout=5.0)                               # JointState, rad, rad/s
            except ProtocolError:                                          # no robot yet: keep waiting
                continue
            qd = args.gain * (q_goal - s.positions)                        # rad/s toward the goal
            obs = obstacles.latest()
            if obs is not None and obs.spheres is not None and len(obs.spheres):
                try:
                    r = client.query(s.positions[None], obs.spheres.centers, mode="min",
                                     gradients=True, radii=obs.spheres.radii, timeout=args.period)
                except ProtocolError:                                      # no distances: stop
                    qd = np.zeros_like(qd)
                else:
                    d, g = r.distances[0], r.gradients[0]                  # (K,) m, (K, 7) m/rad
                    push = np.clip((args.margin - d) / args.margin, 0.0, None)  # 0 far, 1 at contact
                    qd = qd + args.repulsion * (push[:, None] * g).sum(axis=0)  # climb Γ where small
            commands.put(JointCommand(values=np.clip(qd, -args.max_speed, args.max_speed), mode="velocity",
                                      stamp_ns=s.stamp_ns, sequence=s.sequence, state_sequence=s.sequence))


if __name__ == "__main__":
    parser = add_zenoh_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--q-goal", type=float, nargs=7, default=[0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8], help="rad")
    parser.add_argument("--gain", type=float, default=1.0, help="1/s")
    parser.add_argument("--margin", type=float, default=0.10, help="m")
    parser.add_argument("--repulsion", type=float, default=2.0, help="rad/s per unit gradient")
    parser.add_argument("--max-speed", type=float, default=1.0, help="rad/s")
    parser.add_argument("--period", type=float, default=0.1, help="distance query timeout, s")
    try:
        main(parser.parse_args())
    except KeyboardInterrupt:
        pass
