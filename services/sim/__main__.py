"""idf-sim: the Panda simulator service (pinocchio + coal ground truth) over Zenoh.

    idf-sim --scenario fig2                       # real time, 1 kHz physics, 500 Hz state
    idf-sim --scenario table --clock lockstep     # deterministic: advances per command
    idf-sim --scenario fig2 --rerun-save sim.rrd  # also record a rerun view
    python -m services.sim --help

See services/sim/service.py for the topics and the two clocks, idf/sim for the core.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from idf.alloc import tune_allocator
from idf.cpus import add_cpu_args, apply_cpu_args
from idf.errors import IdfError
from idf.sim import available_scenarios
from protocol import add_zenoh_args, open_session
from services.sim.service import SimService, SimServiceConfig

log = logging.getLogger("idf.sim")


def main_with(zenoh_args: argparse.Namespace | None, config: SimServiceConfig) -> int:
    """Run the service until SIGINT/SIGTERM; returns the exit status."""
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    with open_session(zenoh_args) as session:
        service = SimService(session, config)
        try:
            service.run(stop)
        finally:
            service.close()
    return 0


def parser() -> argparse.ArgumentParser:
    d = SimServiceConfig()
    p = argparse.ArgumentParser(prog="idf-sim", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default=d.scenario,
                   help=f"scenario name ({', '.join(available_scenarios())}) or path to a .toml file")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default=d.clock,
                   help="realtime: paced to the wall clock; lockstep: one control period per command")
    p.add_argument("--rate-hz", type=float, default=d.rate_hz, help="physics rate (Hz)")
    p.add_argument("--state-rate-hz", type=float, default=d.state_rate_hz, help="joint state rate, realtime (Hz)")
    p.add_argument("--obstacle-rate-hz", type=float, default=d.obstacle_rate_hz,
                   help="moving-obstacle rate, realtime (Hz)")
    p.add_argument("--command-timeout", type=float, default=d.command_timeout,
                   help="hold a command at most this long, then brake (s of sim time)")
    p.add_argument("--control-period", type=float, default=d.control_period,
                   help="sim time one lockstep command advances (s)")
    p.add_argument("--seed", type=int, default=d.seed, help="randomize the scenario with this seed (default: nominal)")
    p.add_argument("--robot", default=d.robot, help="robot name (key expressions and robot file)")
    p.add_argument("--namespace", default=d.namespace, help="key expression namespace")
    p.add_argument("--check-mode", choices=("adaptive", "fixed"), default=d.check_mode,
                   help="ground-truth schedule (see idf/sim/schedule.py)")
    p.add_argument("--check-every", type=int, default=d.check_every,
                   help="longest interval (adaptive) or interval (fixed) between exact evaluations (steps)")
    p.add_argument("--no-self-collision", dest="self_collision", action="store_false",
                   help="do not watch the robot's own links for contact (idf/self_collision.py)")
    p.add_argument("--republish", type=float, default=d.republish_s, dest="republish_s",
                   help="re-publish goal, static obstacles, metrics (and the idle lockstep state) every (s)")
    p.add_argument("--rerun-save", metavar="PATH", default=None, help="write a rerun recording (.rrd)")
    p.add_argument("--rerun-spawn", action="store_true", help="stream to a spawned rerun viewer")
    p.add_argument("--rerun-rate-hz", type=float, default=d.rerun_rate_hz, help="rerun frames per second of sim time")
    p.add_argument("--id", default="", dest="sim_id", help="liveliness id (default: host-pid)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"), type=str.upper, help="python logging level")
    add_cpu_args(p)
    return add_zenoh_args(p)


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    tune_allocator()  # megabyte messages without page-fault storms (idf/alloc.py)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        apply_cpu_args(args)
        config = SimServiceConfig(
            scenario=args.scenario, clock=args.clock, rate_hz=args.rate_hz, state_rate_hz=args.state_rate_hz,
            obstacle_rate_hz=args.obstacle_rate_hz, command_timeout=args.command_timeout,
            control_period=args.control_period, seed=args.seed, robot=args.robot, namespace=args.namespace,
            check_mode=args.check_mode, check_every=args.check_every, self_collision=args.self_collision,
            republish_s=args.republish_s,
            rerun_save=args.rerun_save, rerun_spawn=args.rerun_spawn, rerun_rate_hz=args.rerun_rate_hz,
            sim_id=args.sim_id,
        )
        return main_with(args, config)
    except IdfError as exc:
        print(f"idf-sim: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
