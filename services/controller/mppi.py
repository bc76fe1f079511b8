"""``idf-controller mppi``: the sampling MPC with the IDF-gradient heuristic as a Zenoh service.

A thin shell over :class:`idf.control.mppi.Mppi`. Each iteration: take the latest joint state,
obstacles and goal; run one MPPI step, whose distance queries go to the IDF server through
:class:`~services.controller.common.ClientProvider` (``min`` mode over the obstacle spheres and
cloud points: N·H rollout configurations without gradients, and — heuristic on — the current
configuration with gradients); publish the first action as a joint **acceleration** command.
Every topic, key and payload comes from :mod:`protocol`.

Clocks: ``realtime`` iterates at ``--rate-hz`` (0: as fast as iterations complete, the paper's
mode) on the wall clock; ``lockstep`` answers every new state with exactly one command. Either
way the policy is shifted by the time between the stamps of successive states (sim time in the
simulator), so the controller follows whatever period the simulator or robot runs at.

Safe stop, resumed on the first good iteration (the policy is then restarted from zero):

* state older than ``--state-timeout`` or invalid → a **velocity** command of zero (the receiver
  brakes within its own limits; our last velocity is unknown);
* distance server not answering within ``--idf-timeout``, obstacles older than
  ``--obstacle-timeout`` (when set), or the newest obstacle message refused (malformed, too large) → the same zero **velocity** command. Not a braking
  acceleration computed here: the receiver holds a command until the next one (up to its
  watchdog), and a failed iteration has already waited up to ``--idf-timeout``, so an
  acceleration from the velocity read before the wait would be applied after the robot
  stopped and drive it backwards; a held zero velocity is safe however long it is held.

Without a goal the controller commands zero velocity too (not a safe stop). At exit (realtime) it
publishes a zero velocity command.

Reports: one JSON line on stderr every ``--report-interval`` s and a final JSON object as the
last stdout line at exit: achieved rate, per-stage times (state wait, each MPPI stage — shift,
sampling, state_query, heuristic, rollout, fk, collision, cost, update —, the overlapped IDF
query itself, publish, tick), safe-stop counts, heuristic activity, goal error.
``--iteration-log FILE`` writes one JSON line per iteration (timing, f_c, costs, error).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import threading
import time
from dataclasses import dataclass, field
from typing import IO

import numpy as np

from idf.control.mppi import CostConfig, Mppi, MppiConfig, MppiStep, resolve_device
from idf.control.provider import DistanceProvider
from idf.control.reprojection import EVALUATIONS as HEURISTIC_EVALUATIONS
from idf.control.reprojection import MODES as HEURISTIC_MODES
from idf.control.reprojection import HeuristicConfig
from idf.control.self_distance import METHODS as SELF_DISTANCE_IMPLS
from idf.control.tasks import PoseGoal
from idf.errors import ConfigError, IdfError, ValidationError
from idf.robot import Robot, load_robot
from services.controller.common import (
    CLOCKS,
    ClientProvider,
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

DEFAULT_POSITION_TOLERANCE_M = 0.02
DEFAULT_ORIENTATION_TOLERANCE_RAD = 0.1
MAX_SHIFT_S = 1.0  # a gap between states longer than this restarts the policy


@dataclass(frozen=True)
class MppiServiceConfig:
    """Settings of the service; ``mppi`` holds the controller core's own."""

    robot: str = "panda"  # robot file (idf/robots/<robot>.toml) and key chunk
    namespace: str = "idf"
    clock: str = "realtime"  # "realtime" | "lockstep"
    rate_hz: float = 0.0  # [Hz] realtime target; 0: as fast as iterations complete
    device: str = "auto"  # torch device of the core ("auto": cuda if available)
    threads: int = 1  # torch CPU threads (1: several services share few cores)
    state_timeout_s: float = 0.1  # [s]
    idf_timeout_s: float = 0.25  # [s] bound on one distance query round trip
    obstacle_timeout_s: float = 0.0  # [s] 0: obstacles never go stale (and are optional)
    report_interval_s: float = 1.0  # [s] 0: no periodic report
    duration_s: float = 0.0  # [s] 0: run until SIGINT/SIGTERM
    warmup_iterations: int = 3  # core iterations run before serving (allocations, CUDA init)
    controller_id: str = field(default_factory=lambda: f"mppi-{os.getpid()}")
    mppi: MppiConfig = MppiConfig()

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ConfigError(f"clock: {self.clock!r} unknown; expected one of {CLOCKS}")
        if not (np.isfinite(self.rate_hz) and self.rate_hz >= 0):
            raise ConfigError(f"rate_hz: expected ≥ 0 Hz (0: free-running), got {self.rate_hz!r}")
        for name in ("state_timeout_s", "idf_timeout_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: expected a positive time in s, got {v!r}")
        for name in ("obstacle_timeout_s", "report_interval_s", "duration_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}: expected a time ≥ 0 s, got {v!r}")
        if self.threads < 1 or self.warmup_iterations < 0:
            raise ConfigError(f"threads/warmup_iterations: {self.threads}/{self.warmup_iterations}, expected ≥ 1/≥ 0")


@dataclass(frozen=True)
class Command:
    """What to publish: ``values`` (dof,) in rad/s² (``mode`` "acceleration") or rad/s ("velocity")."""

    values: np.ndarray
    mode: str


class MppiController:
    """One iteration, protocol messages in, command out, without transport (testable in-process).

    ``provider`` answers distance queries (:class:`ClientProvider` over Zenoh in the service, an
    in-process provider in tests). Not thread safe: one loop thread.
    """

    def __init__(self, robot: Robot, config: MppiServiceConfig, provider: DistanceProvider | None,
                 log=None, iteration_log: IO[str] | None = None) -> None:
        self.robot, self.cfg, self.provider = robot, config, provider
        self.log = log or (lambda msg: None)
        self.iteration_log = iteration_log
        self.mppi = Mppi(robot, provider, config.mppi, device=config.device)
        self.a_max = self.mppi.a_max.cpu().numpy().astype(np.float64)
        self.timer = StageTimer()
        self.safe = SafeStop(log=self.log)
        self.zero = np.zeros(robot.dof)
        self.goal: PoseGoal | None = None
        self.tolerances = (DEFAULT_POSITION_TOLERANCE_M, DEFAULT_ORIENTATION_TOLERANCE_RAD)
        self._obstacles_msg = None
        self._points = (np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))  # points, radii, velocities
        self._last_stamp: int | None = None
        self._last_seq = 0
        self._restart = True
        self.counts = {"ticks": 0, "iterations": 0, "idle": 0, "idf_errors": 0, "bad_goals": 0,
                       "bad_states": 0, "bad_inputs": 0, "policy_restarts": 0, "heuristic_active": 0}
        self.last_idf_error = ""
        self.fc_sum = 0.0
        self.min_rollout_distance_m = float("inf")
        self.min_plan_self_m = float("inf")  # the plans' smallest sphere self-distance
        self.last_step: MppiStep | None = None
        self.errors = (float("nan"), float("nan"))

    def warmup(self, iterations: int) -> None:
        """Run the core on a fixed state (no obstacles) so the first served step is not slow."""
        if iterations <= 0:
            return
        q = np.clip(np.zeros(self.robot.dof), self.robot.lower, self.robot.upper)
        goal = self.robot.ee_pose(q)
        for _ in range(iterations):
            self.mppi.step(q, self.zero, goal)
        self.mppi.reset()

    def set_goal(self, msg) -> None:
        try:
            self.goal, *tol = goal_from_message(msg, DEFAULT_POSITION_TOLERANCE_M)
            self.tolerances = tuple(tol)
        except IdfError as exc:
            self.counts["bad_goals"] += 1
            self.log(f"goal rejected: {exc}")

    def stop(self) -> Command:
        """Stand still: a zero velocity, which the receiver tracks within its own limits and
        which stays safe however long it is held (an acceleration would not)."""
        return Command(self.zero, "velocity")

    def _obstacle_arrays(self, obstacles):
        if obstacles is not self._obstacles_msg:  # convert once per message
            self._points = obstacle_points(obstacles)  # (velocities: used with obstacle_prediction)
            self._obstacles_msg = obstacles
        return self._points

    def _elapsed(self, stamp_ns: int, sequence: int = 0) -> float | None:
        """Time since the previous state (s) to shift the policy by; None restarts it (first
        state, time went back: a reset, a new state at the same instant: a reset to where the
        last state was, e.g. t = 0 before an episode's first step — or a gap over MAX_SHIFT_S).
        The same state read again (an iteration faster than the state rate) is 0: no shift."""
        last, self._last_stamp = self._last_stamp, stamp_ns
        last_seq, self._last_seq = self._last_seq, sequence
        if last is None or stamp_ns < last:
            return None
        if stamp_ns == last and sequence and last_seq and sequence != last_seq:
            return None
        dt = (stamp_ns - last) * 1e-9
        return dt if dt <= MAX_SHIFT_S else None

    def tick(self, state, state_fresh: bool, obstacles, obstacles_fresh: bool = True) -> Command:
        """The command for this iteration (see the module docstring for the safe-stop rules)."""
        self.counts["ticks"] += 1
        if state is None or not state_fresh or state.dof != self.robot.dof:
            if state is not None and state.dof != self.robot.dof:
                self.counts["bad_states"] += 1
            self.safe.update({"state_stale" if state is None or state.dof == self.robot.dof else "state_invalid"})
            self._restart = True
            return self.stop()
        q = np.asarray(state.positions, np.float64)
        qd = np.asarray(state.velocities, np.float64)
        elapsed = self._elapsed(int(state.stamp_ns), int(state.sequence))
        if not obstacles_fresh:
            self.safe.update({"obstacles_stale"})
            self._restart = True
            return self.stop()
        if self.goal is None:
            self.counts["idle"] += 1
            self.safe.update(set())
            self._restart = True
            return self.stop()
        if self._restart or elapsed is None:
            self.mppi.reset()
            self.counts["policy_restarts"] += 1
            self._restart = False
        pts, radii, vel = self._obstacle_arrays(obstacles)
        has_obstacles = len(pts) > 0
        try:
            step = self.mppi.step(q, qd, self.goal, pts if has_obstacles else None,
                                  radii if has_obstacles else None, elapsed=elapsed,
                                  velocities=vel if has_obstacles else None)
        except ValidationError as exc:  # a state or obstacle set the core refuses
            self.counts["bad_inputs"] += 1
            self.log(f"iteration refused: {exc}")
            self.safe.update({"input_invalid"})
            self._restart = True
            return self.stop()
        except (IdfError, TimeoutError) as exc:  # the distance service (protocol errors are IdfErrors)
            self.counts["idf_errors"] += 1
            if str(exc) != self.last_idf_error:
                self.log(f"distance query failed: {exc}")
            self.last_idf_error = str(exc)
            self.safe.update({"idf_unavailable"})
            self._restart = True
            return self.stop()
        self.safe.update(set())
        self._record(step, q)
        return Command(step.action, "acceleration")

    def _record(self, step: MppiStep, q: np.ndarray) -> None:
        self.counts["iterations"] += 1
        self.last_step = step
        for name, seconds in step.timing.items():
            self.timer.record(f"mppi.{name}", seconds)
        if np.isfinite(step.query_s):
            self.timer.record("idf_query", step.query_s)
        if np.isfinite(step.query_compute_s):
            self.timer.record("idf_query_server", step.query_compute_s)
        if step.fc > 0:
            self.counts["heuristic_active"] += 1
        self.fc_sum += step.fc
        self.min_rollout_distance_m = min(self.min_rollout_distance_m, step.min_rollout_distance)
        self.min_plan_self_m = min(self.min_plan_self_m, step.plan_self_distance)
        T = self.robot.ee_pose(q)
        pos = float(np.linalg.norm(T[:3, 3] - self.goal.position))
        rot = 0.0
        if self.goal.rotation is not None:
            c = (np.trace(self.goal.rotation.T @ T[:3, :3]) - 1.0) / 2.0
            rot = float(np.arccos(np.clip(c, -1.0, 1.0)))
        self.errors = (pos, rot)
        if self.iteration_log is not None:
            rec = {"iteration": step.iteration, "timing_ms": {k: v * 1e3 for k, v in step.timing.items()},
                   "idf_query_ms": step.query_s * 1e3 if np.isfinite(step.query_s) else None,
                   "fc": step.fc, "closest_link": None if step.closest is None else step.closest.link,
                   "closest_distance_m": None if step.closest is None else step.closest.distance,
                   "cost_min": step.cost_min, "cost_mean": step.cost_mean,
                   "min_rollout_distance_m": step.min_rollout_distance if np.isfinite(step.min_rollout_distance) else None,
                   "plan_self_distance_m": step.plan_self_distance if np.isfinite(step.plan_self_distance) else None,
                   "position_error_m": pos, "orientation_error_rad": rot}
            self.iteration_log.write(json.dumps(rec) + "\n")

    def report(self) -> dict:
        c = self.counts
        its = max(c["iterations"], 1)
        pos, rot = self.errors
        mcfg = self.cfg.mppi
        return {
            "counts": dict(c),
            "stages": self.timer.summary(),
            "safe_stop": self.safe.summary(),
            "mppi": {"particles": mcfg.particles, "horizon": mcfg.horizon, "dt_s": mcfg.dt,
                     "device": str(self.mppi.device), "heuristic": mcfg.heuristic.enabled,
                     "last_cost_min": None if self.last_step is None else self.last_step.cost_min},
            "heuristic": {"active_fraction": c["heuristic_active"] / its, "mean_fc": self.fc_sum / its},
            "self_collision": {"enabled": self.mppi.self_distance is not None,
                               "weight": mcfg.cost.self_collision, "margin_m": mcfg.cost.self_collision_margin,
                               "min_plan_sphere_distance_m": None if not np.isfinite(self.min_plan_self_m)
                               else self.min_plan_self_m},
            "idf": {"last_error": self.last_idf_error,
                    "min_rollout_distance_m": None if not np.isfinite(self.min_rollout_distance_m)
                    else self.min_rollout_distance_m},
            "goal": {"set": self.goal is not None, "position_error_m": pos, "orientation_error_rad": rot,
                     "reached": bool(pos <= self.tolerances[0] and rot <= self.tolerances[1])},
        }

    def close(self) -> None:
        self.mppi.close()


def serve(cfg: MppiServiceConfig, zenoh_args=None, stop: threading.Event | None = None,
          iteration_log: IO[str] | None = None) -> dict:
    """Run the service until ``stop`` is set or ``cfg.duration_s`` passed; the final report."""
    import torch

    from protocol import IdfClient, Keys, open_session

    log = log_line(f"idf-controller mppi {cfg.controller_id}")
    if resolve_device(cfg.device).type == "cpu":
        torch.set_num_threads(cfg.threads)
    robot = load_robot(cfg.robot)
    keys = Keys(cfg.robot, cfg.namespace)
    with open_session(zenoh_args) as session:
        provider = ClientProvider(IdfClient(session, keys=keys), cfg.idf_timeout_s)
        ctrl = MppiController(robot, cfg, provider, log, iteration_log)
        ctrl.warmup(cfg.warmup_iterations)
        m = cfg.mppi
        try:
            final = run_control_loop(
                cfg, session, keys, ctrl, provider, name="mppi", log=log, stop=stop or threading.Event(),
                loop=RateLoop(cfg.rate_hz) if cfg.rate_hz > 0 and cfg.clock != "lockstep" else None,
                to_command=lambda cmd, state: (cmd.values, cmd.mode,
                                               state.stamp_ns if state is not None else time.time_ns()),
                report_extra=lambda: {"rate_hz_target": cfg.rate_hz or None},
                running=f"running: clock={cfg.clock} N={m.particles} H={m.horizon} dt={m.dt:g} s "
                        f"heuristic={'on' if m.heuristic.enabled else 'off'} device={ctrl.mppi.device} on {keys.prefix}")
        finally:
            ctrl.close()
    log("stopped")
    return final


# ------------------------------------------------------------------------------- CLI
def _on_off(value: str) -> bool:
    v = value.lower()
    if v in ("on", "true", "1", "yes"):
        return True
    if v in ("off", "false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected on or off, got {value!r}")


def add_mppi_args(p: argparse.ArgumentParser) -> None:
    """The ``mppi`` flags (the shared Zenoh flags are added by ``idf-controller``)."""
    d, m, h, c = MppiServiceConfig, MppiConfig, HeuristicConfig, CostConfig
    p.add_argument("--robot", default=d.robot, help="robot name (idf/robots) and key chunk")
    p.add_argument("--namespace", default=d.namespace, help="key namespace")
    p.add_argument("--clock", choices=CLOCKS, default=d.clock,
                   help="realtime: wall clock; lockstep: one command per received state")
    p.add_argument("--rate-hz", type=float, default=d.rate_hz, help="realtime iteration rate, Hz (0: free-running)")
    p.add_argument("--device", default=d.device, help="torch device: auto, cpu, cuda, cuda:1 …")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads")
    p.add_argument("--state-timeout", type=float, default=d.state_timeout_s, help="s before the state is stale")
    p.add_argument("--idf-timeout", type=float, default=d.idf_timeout_s, help="s for one distance query")
    p.add_argument("--obstacle-timeout", type=float, default=d.obstacle_timeout_s,
                   help="s before obstacles are stale (0: never, obstacles optional)")
    p.add_argument("--report-interval", type=float, default=d.report_interval_s, help="s between stderr reports (0: none)")
    p.add_argument("--report-file", default=None, help="also write the final JSON report here")
    p.add_argument("--iteration-log", default=None, help="write one JSON line per iteration to this file")
    p.add_argument("--duration", type=float, default=d.duration_s, help="run for this long, s (0: until SIGINT/SIGTERM)")
    p.add_argument("--warmup", type=int, default=d.warmup_iterations, help="core iterations before serving")
    p.add_argument("--id", default=None, help="controller id (liveliness token)")
    g = p.add_argument_group("MPPI (idf.control.mppi.MppiConfig)")
    g.add_argument("--particles", type=int, default=m.particles, help="N sampled sequences")
    g.add_argument("--horizon", type=int, default=m.horizon, help="H steps")
    g.add_argument("--dt", type=float, default=m.dt, help="rollout step, s")
    g.add_argument("--control-dt", type=float, default=m.control_dt, help="nominal period between iterations, s (braking, first shift)")
    g.add_argument("--temperature", type=float, default=m.temperature, help="λ, relative to the costs' median − min")
    g.add_argument("--init-std", type=float, default=m.init_std, help="initial sampling σ, rad/s²")
    g.add_argument("--min-std", type=float, default=m.min_std, help="floor of the adapted sampling σ, rad/s²")
    g.add_argument("--precision-std", type=float, default=m.precision_std,
                   help=f"σ's floor at the goal, rad/s² (rising to --min-std {m.precision_radius * 100:g} cm from it; "
                        "≥ --min-std: off)")
    g.add_argument("--max-acceleration", type=float, default=m.max_acceleration, help="sampling bound, rad/s² (capped by the robot's)")
    g.add_argument("--seed", type=int, default=m.seed)
    g.add_argument("--obstacle-prediction", type=float, default=m.obstacle_prediction, metavar="S",
                   help="predict moving spheres at constant velocity up to S s ahead in the rollouts (0: static)")
    g.add_argument("--no-stage-sync", dest="stage_sync", action="store_false", default=m.stage_sync,
                   help="on CUDA, no device sync between stages (launches run ahead; stage times approximate)")
    g.add_argument("--rollout-impl", choices=("auto", "torch", "warp"), default=m.rollout_impl,
                   help="particles + eq. (4) + rollout: one Warp launch, or torch ops (auto: warp on CUDA)")
    g.add_argument("--self-distance-impl", choices=SELF_DISTANCE_IMPLS, default=m.self_distance_impl,
                   help="the self-collision sphere bound: one Warp launch (warp), a padded torch gather, or "
                        "torch per link pair (groups) (auto: warp on CUDA, groups on the CPU)")
    g.add_argument("--fixed-samples", action="store_true", default=m.fixed_samples,
                   help="reuse one draw of the sampling noise every iteration (STORM's fixed_samples)")
    g.add_argument("--collision-weight", type=float, default=c.collision, help="cost per link and state at Γ − r = 0")
    g.add_argument("--collision-margin", type=float, default=c.collision_margin, help="m, the collision hinge starts here")
    g.add_argument("--orientation-weight", type=float, default=c.orientation, help="0: position only")
    g.add_argument("--self-collision-weight", type=float, default=c.self_collision,
                   help="cost per link pair and state at a sphere self-distance of 0 (idf.spheres; 0: no term)")
    g.add_argument("--self-collision-margin", type=float, default=c.self_collision_margin,
                   help="m, the self-collision hinge starts here (on the spheres' lower bound)")
    g.add_argument("--no-self-collision", dest="self_collision_weight", action="store_const", const=0.0,
                   help="no self-collision term (= --self-collision-weight 0)")
    g = p.add_argument_group("heuristic, eq. (4) (idf.control.reprojection.HeuristicConfig)")
    g.add_argument("--heuristic", type=_on_off, default=h.enabled, metavar="on|off", help="IDF-gradient reprojection of the samples")
    g.add_argument("--heuristic-mode", choices=HEURISTIC_MODES, default=h.mode)
    g.add_argument("--activation-distance", type=float, default=h.activation_distance, help="m, f_c = 0 beyond")
    g.add_argument("--full-distance", type=float, default=h.full_distance, help="m, proximity factor 1 below")
    g.add_argument("--repulsion", type=float, default=h.repulsion, help="β, rad/s²")
    g.add_argument("--heuristic-steps", type=int, default=None, help="horizon steps reprojected (default all)")
    g.add_argument("--heuristic-evaluation", choices=HEURISTIC_EVALUATIONS, default=h.evaluation,
                   help="current: one f_c at the measured state; rollout: per sample and step at predicted states")
    g.add_argument("--heuristic-fraction", type=float, default=h.fraction, help="share of the samples reprojected")
    g.add_argument("--heuristic-lookahead", type=float, default=h.lookahead, metavar="S",
                   help="gate f_c on q̇ + S·μ₀ (the plan's first acceleration) instead of q̇; 0: q̇ (the paper)")


def config_from_args(args: argparse.Namespace) -> MppiServiceConfig:
    heuristic = HeuristicConfig(enabled=args.heuristic, mode=args.heuristic_mode,
                                activation_distance=args.activation_distance,
                                full_distance=args.full_distance, repulsion=args.repulsion,
                                steps=args.heuristic_steps, evaluation=args.heuristic_evaluation,
                                fraction=args.heuristic_fraction, lookahead=args.heuristic_lookahead)
    cost = dataclasses.replace(CostConfig(), collision=args.collision_weight,
                               collision_margin=args.collision_margin, orientation=args.orientation_weight,
                               self_collision=args.self_collision_weight,
                               self_collision_margin=args.self_collision_margin)
    mppi = MppiConfig(particles=args.particles, horizon=args.horizon, dt=args.dt, control_dt=args.control_dt,
                      temperature=args.temperature, init_std=args.init_std, min_std=args.min_std,
                      precision_std=args.precision_std,
                      max_acceleration=args.max_acceleration, seed=args.seed, fixed_samples=args.fixed_samples,
                      rollout_impl=args.rollout_impl, self_distance_impl=args.self_distance_impl,
                      stage_sync=args.stage_sync,
                      obstacle_prediction=args.obstacle_prediction,
                      cost=cost, heuristic=heuristic)
    extra = {} if args.id is None else {"controller_id": args.id}
    return MppiServiceConfig(
        robot=args.robot, namespace=args.namespace, clock=args.clock, rate_hz=args.rate_hz,
        device=args.device, threads=args.threads, state_timeout_s=args.state_timeout,
        idf_timeout_s=args.idf_timeout, obstacle_timeout_s=args.obstacle_timeout,
        report_interval_s=args.report_interval, duration_s=args.duration,
        warmup_iterations=args.warmup, mppi=mppi, **extra,
    )


def run_mppi(args: argparse.Namespace) -> int:
    """Entry of ``idf-controller mppi`` (parsed arguments → exit code)."""
    cfg = config_from_args(args)
    report = open_output(args.report_file, "--report-file")
    log_file = open_output(args.iteration_log, "--iteration-log")
    stop = install_stop_signals()
    try:
        final = serve(cfg, args, stop, log_file)
        if report is not None:
            json.dump(final, report, indent=2, default=float)
    finally:
        for f in (log_file, report):
            if f is not None:
                f.close()
    return 0


# the names services/controller/__main__.py looks for
add_arguments = add_mppi_args
run = run_mppi
