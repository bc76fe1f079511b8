"""``idf-controller qp-ik``: the QP-IK controller (paper eq. (2)) as a Zenoh service.

A thin shell over :func:`idf.control.qp_ik.solve_qp_ik`. Each tick: take the latest joint
state, query the distance server (``min`` mode with gradients: per link the closest obstacle
sphere or cloud point), solve the QP, publish a joint velocity command. Every topic, key and
payload comes from :mod:`protocol`.

Clocks: ``realtime`` ticks at ``--rate-hz`` (default and floor 200 Hz) on the wall clock;
``lockstep`` answers every new state with exactly one command (the simulator advances one
control period per command), so set ``--dt`` to the simulator's control period.

Self-collision: pairs of the robot's own links closer than ``--self-influence`` (0.1 m) get the
same velocity-damper row as an obstacle, on their exact distance and its gradient
(:mod:`idf.self_collision`, computed here, no query); ``--no-self-collision`` leaves them out.

Safe stop: a zero velocity command whenever the state is older than ``--state-timeout``, the
distance server did not answer within ``--idf-timeout``, the obstacles are older than
``--obstacle-timeout`` (when set) or the newest obstacle message was refused, or the QP failed;
control resumes on the first good tick.
Without a goal the controller holds still (zero velocity), which is not a safe stop.

Reports: one JSON line on stderr every ``--report-interval`` s, and a final JSON object as the
last line on stdout at exit (SIGINT, SIGTERM or ``--duration``): achieved rate, per-stage times
(state, idf, qp, publish, tick), safe-stop counts, QP and IDF statistics, goal error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from idf.control.provider import DistanceProvider
from idf.control.qp_ik import COLLISION_MODES, CollisionPairs, QpIkConfig, QpWorkspace, solve_qp_ik
from idf.control.tasks import PoseGoal, pose_error
from idf.errors import ConfigError, IdfError
from idf.robot import Robot, load_robot
from idf.self_collision import SelfCollisionCheck
from services.controller.common import (
    CLOCKS,
    MIN_RATE_HZ,
    ClientProvider,
    PipelinedProvider,
    RateLoop,
    SafeStop,
    StageTimer,
    goal_from_message,
    install_stop_signals,
    log_line,
    obstacle_points,
    open_output,
    run_control_loop,
)

OBSTACLE_PAIRS = ("closest", "per-sphere")
DEFAULT_POSITION_TOLERANCE_M = 0.01
DEFAULT_ORIENTATION_TOLERANCE_RAD = 0.1


@dataclass(frozen=True)
class QpIkServiceConfig:
    """Settings of the service; ``qp`` holds the QP's own (its ``dt`` is set from here)."""

    robot: str = "panda"  # robot file (idf/robots/<robot>.toml) and key chunk
    namespace: str = "idf"
    rate_hz: float = 200.0  # [Hz] realtime tick rate, ≥ 200
    clock: str = "realtime"  # "realtime" | "lockstep"
    dt_s: float | None = None  # [s] QP step; default 1 / rate_hz
    state_timeout_s: float = 0.05  # [s]
    idf_timeout_s: float = 0.05  # [s] bound on one distance query round trip
    obstacle_timeout_s: float = 0.0  # [s] 0: obstacles never go stale (and are optional)
    report_interval_s: float = 1.0  # [s] 0: no periodic report
    duration_s: float = 0.0  # [s] 0: run until SIGINT/SIGTERM
    spin_s: float = 0.0  # [s] busy-wait before each deadline (accuracy vs a core)
    idf_pipeline: bool = False  # overlap each tick's query with its solve (PipelinedProvider)
    idf_max_age_s: float | None = None  # [s] oldest pipelined answer used; default 3 periods
    collision_avoidance: bool = True  # False: the ablation — obstacles ignored, no IDF query, no constraint
    # "closest": per link its closest obstacle point (one MIN query); "per-sphere": per link and
    # per sphere, eq. (2) verbatim (one GRID query), plus per link the closest cloud point
    obstacle_pairs: str = "closest"
    # self-collision rows: per pair of the robot's own links closer than self_influence_m, the
    # obstacles' velocity damper on their exact distance (idf/self_collision.py), margin included
    self_collision: bool = True
    self_influence_m: float = 0.1
    controller_id: str = field(default_factory=lambda: f"qp-ik-{os.getpid()}")
    qp: QpIkConfig = QpIkConfig()

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ConfigError(f"clock: {self.clock!r} unknown; expected one of {CLOCKS}")
        if not (np.isfinite(self.self_influence_m) and self.self_influence_m > self.qp.collision_margin):
            raise ConfigError(f"self_influence_m: expected a distance > the margin ({self.qp.collision_margin} m), "
                              f"got {self.self_influence_m!r}")
        if self.obstacle_pairs not in OBSTACLE_PAIRS:
            raise ConfigError(f"obstacle_pairs: {self.obstacle_pairs!r} unknown; expected one of {OBSTACLE_PAIRS}")
        if not (np.isfinite(self.rate_hz) and self.rate_hz >= MIN_RATE_HZ):
            raise ConfigError(f"rate_hz: expected ≥ {MIN_RATE_HZ:g} Hz (the paper's rate), got {self.rate_hz!r}")
        for name in ("state_timeout_s", "idf_timeout_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: expected a positive time in s, got {v!r}")
        for name in ("obstacle_timeout_s", "report_interval_s", "duration_s", "spin_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}: expected a time ≥ 0 s, got {v!r}")
        dt = 1.0 / self.rate_hz if self.dt_s is None else self.dt_s
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt_s: expected a positive step in s, got {self.dt_s!r}")
        if self.qp.dt != dt:
            object.__setattr__(self, "qp", dataclasses.replace(self.qp, dt=dt))
        if self.idf_max_age_s is None:
            object.__setattr__(self, "idf_max_age_s", 3.0 * dt)
        if not (np.isfinite(self.idf_max_age_s) and self.idf_max_age_s > 0):
            raise ConfigError(f"idf_max_age_s: expected a positive time in s, got {self.idf_max_age_s!r}")


class QpIkController:
    """One control tick, inputs to velocity command, without transport (testable in-process).

    ``provider`` answers distance queries (:class:`ClientProvider` over Zenoh in the service, a
    :class:`~idf.control.provider.TorchProvider` in tests). Not thread safe: one loop thread.
    """

    def __init__(self, robot: Robot, config: QpIkServiceConfig, provider: DistanceProvider,
                 log=None) -> None:
        config.qp.check_robot(robot)  # a joint margin that inverts a joint's range
        self.robot, self.cfg, self.provider = robot, config, provider
        self.log = log or (lambda msg: None)
        self.timer = StageTimer()
        self.safe = SafeStop(log=self.log)
        self.workspace = QpWorkspace()
        self.zero = np.zeros(robot.dof)
        self.goal: PoseGoal | None = None
        self.tolerances = (DEFAULT_POSITION_TOLERANCE_M, DEFAULT_ORIENTATION_TOLERANCE_RAD)
        self._obstacles_msg = None
        self._points = (np.zeros((0, 3)), np.zeros(0), np.zeros(0))
        self.counts = {"ticks": 0, "idle": 0, "idf_queries": 0, "idf_errors": 0, "qp_solves": 0,
                       "qp_failures": 0, "qp_softened": 0, "bad_goals": 0, "bad_states": 0}
        self.last_idf_error = ""
        self.qp_iterations = 0
        self.collision_rows = 0
        self.idf_min_clearance_m = float("inf")  # over the run, as the IDF sees it
        self.self_check = SelfCollisionCheck(robot) if config.self_collision else None
        self.self_min_clearance_m = float("inf")  # over the run, of the pairs within the influence distance
        self.self_rows = 0
        self.errors = (float("nan"), float("nan"))

    def set_goal(self, msg) -> None:
        try:
            self.goal, *tol = goal_from_message(msg, DEFAULT_POSITION_TOLERANCE_M)
            self.tolerances = tuple(tol)
        except IdfError as exc:
            self.counts["bad_goals"] += 1
            self.log(f"goal rejected: {exc}")

    def _obstacle_arrays(self, obstacles):
        if obstacles is not self._obstacles_msg:  # convert once per message
            pts, radii, vel = obstacle_points(obstacles)
            self._points = (pts, radii, np.linalg.norm(vel, axis=1))  # speed bounds, m/s
            self._obstacles_msg = obstacles
        return self._points

    def tick(self, state, state_fresh: bool, obstacles, obstacles_fresh: bool = True) -> np.ndarray:
        """The joint velocity command (rad/s) for this tick; zero while safe-stopped or idle."""
        self.counts["ticks"] += 1
        reasons: set[str] = set()
        if state is None or not state_fresh:
            reasons.add("state_stale")
        elif state.dof != self.robot.dof:
            self.counts["bad_states"] += 1
            reasons.add("state_invalid")
        if not obstacles_fresh:
            reasons.add("obstacles_stale")
        if reasons:
            self.safe.update(reasons)
            return self.zero
        if self.goal is None:
            self.counts["idle"] += 1
            self.safe.update(reasons)
            return self.zero
        q = np.asarray(state.positions, np.float64)
        pts, radii, speeds = self._obstacle_arrays(obstacles)
        pairs = None
        if len(pts) and self.cfg.collision_avoidance:
            self.counts["idf_queries"] += 1
            try:
                if self.cfg.obstacle_pairs == "per-sphere":
                    with self.timer.stage("idf"):
                        pairs = self._per_sphere_pairs(q, obstacles, pts, radii, speeds)
                else:
                    with self.timer.stage("idf"):
                        md = self.provider.min_distances(q[None], pts, radii, True)
                    pairs = self._aged(CollisionPairs.from_min_distances(md, speeds))
                self.idf_min_clearance_m = min(self.idf_min_clearance_m, float(pairs.distances.min()))
            except (IdfError, TimeoutError) as exc:
                self.counts["idf_errors"] += 1
                if str(exc) != self.last_idf_error:
                    self.log(f"distance query failed: {exc}")
                self.last_idf_error = str(exc)
                reasons.add("idf_unavailable")
        if not reasons and self.self_check is not None:
            with self.timer.stage("self"):
                near = self.self_check.within(q, self.cfg.self_influence_m)
            self.self_rows = len(near)
            if len(near):
                self.self_min_clearance_m = min(self.self_min_clearance_m, float(near.distances.min()))
                pairs = CollisionPairs.concat(pairs, CollisionPairs.from_self(near))
        if not reasons:
            self.counts["qp_solves"] += 1
            with self.timer.stage("qp"):
                res = solve_qp_ik(self.robot, q, self.goal, self.cfg.qp, pairs,
                                  dq=np.asarray(state.velocities, np.float64), workspace=self.workspace)
            self.qp_iterations += res.iterations
            self.collision_rows = res.problem.n_collision
            self.counts["qp_softened"] += res.collision_violation > 1e-9
            if not res.ok:
                self.counts["qp_failures"] += 1
                reasons.add("qp_failed")
            err = pose_error(self.robot.ee_pose(q), self.goal)
            self.errors = (float(np.linalg.norm(err[:3])),
                           float(np.linalg.norm(err[3:])) if len(err) > 3 else 0.0)
        self.safe.update(reasons)
        return self.zero if reasons else res.velocity

    def _aged(self, pairs: CollisionPairs) -> CollisionPairs:
        """Pairs of an answer asked ``last_age_s`` ago (the pipelined provider): each obstacle
        may have come closer by its speed × that age since."""
        age = getattr(self.provider, "last_age_s", 0.0)
        if not age > 0:
            return pairs
        return CollisionPairs(pairs.distances - pairs.speeds * age, pairs.gradients, pairs.links,
                              pairs.obstacles, pairs.speeds)

    def _per_sphere_pairs(self, q, obstacles, pts, radii, speeds) -> CollisionPairs:
        """One pair per (sphere, link) from a GRID query (``provider.grid_distances``), and the
        cloud points (after the spheres in ``pts``) as one obstacle: per link its closest point."""
        n_s = len(obstacles.spheres) if obstacles.spheres is not None else 0
        parts = []
        if n_s:
            d, g = self.provider.grid_distances(q[None], pts[:n_s], radii[:n_s], True)
            parts.append(self._aged(CollisionPairs.from_grid(d[0], g[0], speeds[:n_s])))
        if len(pts) > n_s:
            md = self.provider.min_distances(q[None], pts[n_s:], radii[n_s:], True)
            cp = self._aged(CollisionPairs.from_min_distances(md, speeds[n_s:]))
            parts.append(CollisionPairs(cp.distances, cp.gradients, cp.links, cp.obstacles + n_s, cp.speeds))
        return CollisionPairs.concat(*parts)

    def report(self) -> dict:
        c = self.counts
        solves = max(c["qp_solves"], 1)
        pos, rot = self.errors
        return {
            "counts": dict(c),
            "stages": self.timer.summary(),
            "safe_stop": self.safe.summary(),
            "qp": {"mean_iterations": self.qp_iterations / solves, "collision_rows": self.collision_rows,
                   "solver_rebuilds": self.workspace.rebuilds},
            "idf": {"collision_avoidance": self.cfg.collision_avoidance, "obstacle_pairs": self.cfg.obstacle_pairs,
                    "last_error": self.last_idf_error,
                    "min_clearance_m": None if not np.isfinite(self.idf_min_clearance_m) else self.idf_min_clearance_m},
            "self_collision": {"enabled": self.self_check is not None, "influence_m": self.cfg.self_influence_m,
                               "last_rows": self.self_rows,
                               "min_clearance_m": None if not np.isfinite(self.self_min_clearance_m)
                               else self.self_min_clearance_m},
            "goal": {"set": self.goal is not None, "position_error_m": pos, "orientation_error_rad": rot,
                     "reached": bool(pos <= self.tolerances[0] and rot <= self.tolerances[1])},
        }


def serve(cfg: QpIkServiceConfig, zenoh_args=None, stop: threading.Event | None = None) -> dict:
    """Run the service until ``stop`` is set or ``cfg.duration_s`` passed; the final report."""
    from protocol import IdfClient, Keys, open_session

    log = log_line(f"idf-controller qp-ik {cfg.controller_id}")
    robot = load_robot(cfg.robot)
    keys = Keys(cfg.robot, cfg.namespace)
    lockstep = cfg.clock == "lockstep"
    with open_session(zenoh_args) as session:
        client = ClientProvider(IdfClient(session, keys=keys), cfg.idf_timeout_s)
        provider = PipelinedProvider(client, cfg.idf_max_age_s, cfg.idf_timeout_s) if cfg.idf_pipeline else client
        ctrl = QpIkController(robot, cfg, provider, log)
        loop = None if lockstep else RateLoop(cfg.rate_hz, cfg.spin_s)
        try:
            final = run_control_loop(
                cfg, session, keys, ctrl, client, name="qp-ik", loop=loop, log=log, stop=stop or threading.Event(),
                to_command=lambda velocity, state: (velocity, "velocity", time.time_ns()),
                report_extra=lambda: {"rate_hz_target": None if lockstep else cfg.rate_hz, "dt_s": cfg.qp.dt,
                                      "skipped_ticks": loop.skipped if loop else 0,
                                      "idf_pipeline": cfg.idf_pipeline},
                running=f"running: clock={cfg.clock} rate={cfg.rate_hz:g} Hz dt={cfg.qp.dt:g} s on {keys.prefix}")
        finally:
            if provider is not client:
                provider.close()
    log("stopped")
    return final


# ------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``qp-ik`` flags (the shared Zenoh flags are added by ``idf-controller``)."""
    d, q = QpIkServiceConfig, QpIkConfig
    p.add_argument("--robot", default=d.robot, help="robot name (idf/robots) and key chunk")
    p.add_argument("--namespace", default=d.namespace, help="key namespace")
    p.add_argument("--rate-hz", type=float, default=d.rate_hz, help=f"tick rate, Hz (≥ {MIN_RATE_HZ:g})")
    p.add_argument("--clock", choices=CLOCKS, default=d.clock,
                   help="realtime: fixed rate; lockstep: one command per received state")
    p.add_argument("--dt", type=float, default=None, help="QP step, s (default 1/rate, in lockstep too: there it should be the sim's "
                        "control period, 5 ms = the default 200 Hz)")
    p.add_argument("--state-timeout", type=float, default=d.state_timeout_s, help="s before the state is stale")
    p.add_argument("--idf-timeout", type=float, default=d.idf_timeout_s, help="s for one distance query")
    p.add_argument("--obstacle-timeout", type=float, default=d.obstacle_timeout_s,
                   help="s before obstacles are stale (0: never, obstacles optional)")
    p.add_argument("--report-interval", type=float, default=d.report_interval_s, help="s between stderr reports (0: none)")
    p.add_argument("--report-file", default=None, help="also write the final JSON report here")
    p.add_argument("--duration", type=float, default=d.duration_s, help="run for this long, s (0: until SIGINT/SIGTERM)")
    p.add_argument("--spin", type=float, default=d.spin_s, help="busy-wait before each deadline, s")
    p.add_argument("--idf-pipeline", action="store_true",
                   help="overlap each distance query with the QP (answers one tick old, corrected to first order)")
    p.add_argument("--idf-max-age", type=float, default=None, help="oldest pipelined answer used, s (default 3 periods)")
    p.add_argument("--id", default=None, help="controller id (liveliness token)")
    p.add_argument("--no-collision-avoidance", dest="collision_avoidance", action="store_false",
                   help="ablation: ignore the obstacles (no distance queries, no IDF constraints)")
    p.add_argument("--obstacle-pairs", choices=OBSTACLE_PAIRS, default=d.obstacle_pairs,
                   help="closest: per link its closest obstacle (one min query); per-sphere: per link and "
                        "sphere, eq. (2) verbatim (one grid query), plus per link the closest cloud point")
    p.add_argument("--no-self-collision", dest="self_collision", action="store_false",
                   help="no constraint rows between the robot's own links")
    p.add_argument("--self-influence", type=float, default=d.self_influence_m,
                   help="pairs of the robot's own links closer than this get a constraint, m")
    g = p.add_argument_group("QP (idf.control.qp_ik.QpIkConfig)")
    g.add_argument("--margin", type=float, default=q.collision_margin, help="clearance kept from obstacles, m")
    g.add_argument("--influence-distance", type=float, default=q.influence_distance, help="pairs closer than this get a constraint, m")
    g.add_argument("--collision-gain", type=float, default=q.collision_gain, help="velocity damper gain, 1/s (≥ 1/dt: eq. (2) verbatim)")
    g.add_argument("--collision-mode", choices=COLLISION_MODES, default=q.collision_mode)
    g.add_argument("--position-gain", type=float, default=q.position_gain, help="1/s")
    g.add_argument("--orientation-gain", type=float, default=q.orientation_gain, help="1/s")
    g.add_argument("--orientation-weight", type=float, default=q.orientation_weight, help="Q of the orientation slack (0: position only)")
    g.add_argument("--damping", type=float, default=q.damping, help="R, damping of Δq")
    g.add_argument("--max-linear-speed", type=float, default=q.max_linear_speed, help="m/s")
    g.add_argument("--max-angular-speed", type=float, default=q.max_angular_speed, help="rad/s")
    g.add_argument("--velocity-fraction", type=float, default=q.velocity_fraction, help="of the joint velocity limits")
    g.add_argument("--joint-margin", type=float, default=q.joint_margin, help="rad kept from joint limits")


def config_from_args(args: argparse.Namespace) -> QpIkServiceConfig:
    qp = QpIkConfig(
        collision_margin=args.margin, influence_distance=args.influence_distance,
        collision_gain=args.collision_gain, collision_mode=args.collision_mode,
        position_gain=args.position_gain, orientation_gain=args.orientation_gain,
        orientation_weight=args.orientation_weight, damping=args.damping,
        max_linear_speed=args.max_linear_speed, max_angular_speed=args.max_angular_speed,
        velocity_fraction=args.velocity_fraction, joint_margin=args.joint_margin,
    )
    extra = {} if args.id is None else {"controller_id": args.id}
    return QpIkServiceConfig(
        robot=args.robot, namespace=args.namespace, rate_hz=args.rate_hz, clock=args.clock, dt_s=args.dt,
        state_timeout_s=args.state_timeout, idf_timeout_s=args.idf_timeout,
        obstacle_timeout_s=args.obstacle_timeout, report_interval_s=args.report_interval,
        duration_s=args.duration, spin_s=args.spin, idf_pipeline=args.idf_pipeline,
        idf_max_age_s=args.idf_max_age, collision_avoidance=args.collision_avoidance,
        obstacle_pairs=args.obstacle_pairs, self_collision=args.self_collision,
        self_influence_m=args.self_influence, qp=qp, **extra,
    )


def run(args: argparse.Namespace) -> int:
    """Entry of ``idf-controller qp-ik`` (parsed arguments → exit code)."""
    cfg = config_from_args(args)
    cfg.qp.check_robot(load_robot(cfg.robot))  # at start, before the session and the report file
    report = open_output(args.report_file, "--report-file")
    stop = install_stop_signals()
    try:
        final = serve(cfg, args, stop)
        if report is not None:
            json.dump(final, report, indent=2, default=float)
    finally:
        if report is not None:
            report.close()
    return 0
