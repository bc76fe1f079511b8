"""``make demo``: the paper's Fig. 2 reaching task, end to end over Zenoh, headless.

    python -m services.demo                      # GPU server if present, else CPU; writes demo.rrd
    python -m services.demo --device cpu --rrd /tmp/fig2.rrd --echo
    python -m services.demo --controller mppi    # make demo-mppi: the sampling MPC with eq. (4)
    rerun demo.rrd                               # look at it afterwards

Three processes on an isolated loopback Zenoh (a free rendezvous port per run,
:mod:`services.orchestrate`): ``idf-server`` (the shipped model), ``idf-sim --scenario fig2
--clock lockstep --rerun-save demo.rrd`` and ``idf-controller qp-ik --clock lockstep``. The
lockstep clock makes the run deterministic and independent of how loaded the machine is: sim time
advances one 5 ms control period per controller command, so a slow tick slows the run down but
never lets the spheres move while the controller is thinking.

``--controller mppi`` runs ``idf-controller mppi --heuristic on`` instead (STORM's N = 500,
H = 30, one iteration per 10 ms of sim time, the experiment's lockstep flags; its torch device
follows ``--device``): on a GPU host a reach takes seconds; with the server on a 2-core CPU each
iteration waits ~0.3 s for its 15 000-state rollout query, so the reach takes a few minutes
(``--controller-flag=--particles --controller-flag=100`` is quicker and rougher).

Sequence: server and sim start together; once the server is ready (its Warp kernels compiled;
on a CPU the first run can take a minute, later runs hit Warp's kernel cache) the controller
starts; when its liveliness token is up the episode is reset to t = 0 and runs until the goal
has been held for ``--hold`` s of sim time, the scenario's duration passed, or ``--timeout``
wall seconds. Then the controller, the sim (closing the recording) and the server are stopped
(SIGINT, then SIGTERM/SIGKILL), also on Ctrl-C or an error.

Progress goes to stderr. The last stdout line is one JSON object::

    {"reached", "time_to_goal_s", "final_position_error_m", "min_true_clearance_m", "collisions",
     "self_collisions", "control_rate_hz", "idf_query_p50_ms", "idf_query_p99_ms"}

clearance (m) and collisions (events; with the obstacles, and between the robot's own links)
from the sim's exact coal ground truth, rate (Hz, ticks
per wall second) and the distance-query round trip (ms, client side) from the controller's
final report; ``time_to_goal_s`` (sim time) is null when the goal was not reached. Exit code 0
only if the goal was reached with no collision, 1 otherwise, 2 when the stack failed (then the
line has every key null, ``reached`` false, and an ``error``), 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from idf.errors import ConfigError, IdfError
from services.controller.experiments import MPPI_LOCKSTEP_FLAGS, QP_IK_LOCKSTEP_FLAGS
from services.orchestrate import (
    DEFAULT_MODEL,
    SINGLE_THREAD_ENV,
    EpisodeResult,
    EpisodeRunner,
    Stack,
    StackConfig,
    controller_argv,
    idf_server_argv,
    signals_as_interrupt,
    sim_argv,
)

SUMMARY_KEYS = ("reached", "time_to_goal_s", "final_position_error_m", "min_true_clearance_m", "collisions",
                "self_collisions", "control_rate_hz", "idf_query_p50_ms", "idf_query_p99_ms")
# The sim's lockstep period per controller: the QP step (200 Hz of sim time), MPPI's iteration.
CONTROL_PERIOD_S = {"qp-ik": 0.005, "mppi": 0.01}
# The experiments' lockstep flags (QP-IK: margin 3 cm, …; see services/controller/experiments.py).
QP_IK_FLAGS = QP_IK_LOCKSTEP_FLAGS + ("--dt", str(CONTROL_PERIOD_S["qp-ik"]), "--report-interval", "1.0")
MPPI_FLAGS = MPPI_LOCKSTEP_FLAGS + ("--control-dt", str(CONTROL_PERIOD_S["mppi"]), "--heuristic", "on",
                                    "--report-interval", "1.0")
DEFAULT_TIMEOUT_S = {"qp-ik": 240.0, "mppi": 900.0}  # wall s; MPPI on a CPU server: ~0.3 s an iteration
PROGRESS_EVERY_S = {"qp-ik": 1.0, "mppi": 5.0}  # wall s between progress lines


@dataclass(frozen=True)
class DemoConfig:
    """What ``make demo`` runs; every field has a flag. Times: wall s unless "sim"."""

    scenario: str = "fig2"
    seed: int | None = None  # None: the nominal scene
    controller: str = "qp-ik"  # "qp-ik" | "mppi"
    device: str = "auto"  # idf-server --device (and MPPI's torch device)
    model: str = str(DEFAULT_MODEL)
    rrd: str | None = "demo.rrd"  # None: no recording
    hold_s: float = 1.0  # sim s the goal is held before the episode ends
    max_sim_s: float | None = None  # sim s; default the scenario's duration
    timeout_s: float | None = None  # wall bound on the episode; None: DEFAULT_TIMEOUT_S of the controller
    server_timeout_s: float = 400.0  # wall bound on the server's start (kernel compilation)
    extra_flags: tuple[str, ...] = ()  # after the controller's own (QP_IK_FLAGS / MPPI_FLAGS): they win
    namespace: str = "idf"
    log_dir: str | None = None  # None: a fresh temporary folder (kept, printed)
    echo: bool = False  # copy the services' stderr to ours

    def __post_init__(self) -> None:
        if self.controller not in CONTROL_PERIOD_S:
            raise ConfigError(f"controller: {self.controller!r}, expected one of {sorted(CONTROL_PERIOD_S)}")
        if self.timeout_s is None:
            object.__setattr__(self, "timeout_s", DEFAULT_TIMEOUT_S[self.controller])
        for name in ("hold_s", "timeout_s", "server_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}: expected a time ≥ 0 s, got {v!r}")
        if self.max_sim_s is not None and not (math.isfinite(self.max_sim_s) and self.max_sim_s > 0):
            raise ConfigError(f"max_sim_s: expected a positive sim time in s, got {self.max_sim_s!r}")
        if self.seed is not None and self.seed < 0:
            raise ConfigError(f"seed: expected a non-negative integer, got {self.seed!r}")
        if not Path(self.model).is_file():
            raise ConfigError(f"model: {self.model!r} is not a file")

    @property
    def controller_flags(self) -> tuple[str, ...]:
        """The controller's flags: its lockstep defaults, then ``extra_flags``."""
        own = QP_IK_FLAGS if self.controller == "qp-ik" else MPPI_FLAGS + ("--device", self.device)
        return own + tuple(self.extra_flags)


@dataclass
class DemoResult:
    """The episode, the controller's final report and the summary line."""

    episode: EpisodeResult
    controller_report: dict = field(default_factory=dict)
    server_device: str = ""

    def summary(self) -> dict:
        """The demo's JSON line (see the module docstring)."""
        stages = self.controller_report.get("stages", {})
        idf = stages.get("idf", stages.get("idf_query", {}))  # QP-IK's / MPPI's round trip
        e = self.episode
        return {
            "reached": e.reached,
            "time_to_goal_s": e.time_to_goal_s,
            "final_position_error_m": _finite_or_none(e.final_position_error_m),
            "min_true_clearance_m": e.min_clearance_m,
            "collisions": e.collisions,
            "self_collisions": e.self_collisions,
            "control_rate_hz": _finite_or_none(self.controller_report.get("control_rate_hz")),
            "idf_query_p50_ms": _finite_or_none(idf.get("p50_ms")),
            "idf_query_p99_ms": _finite_or_none(idf.get("p99_ms")),
        }

    @property
    def success(self) -> bool:
        return self.episode.success


def _finite_or_none(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def log(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def run_demo(cfg: DemoConfig, progress=log) -> DemoResult:
    """Start the stack, run one episode, stop everything; raises on a stack failure."""
    from idf.sim import load_scenario

    duration = load_scenario(cfg.scenario).duration
    name = cfg.controller
    controller_id = f"demo-{name}-{int(time.time() * 1e3) % 10**8}"
    sim_flags = ["--scenario", cfg.scenario, "--clock", "lockstep", "--control-period", str(CONTROL_PERIOD_S[name]),
                 "--log-level", "INFO"]  # its shutdown line counts the commands it applied
    if cfg.seed is not None:
        sim_flags += ["--seed", str(cfg.seed)]
    if cfg.rrd:
        Path(cfg.rrd).resolve().parent.mkdir(parents=True, exist_ok=True)
        sim_flags += ["--rerun-save", str(Path(cfg.rrd).resolve())]
    stack_cfg = StackConfig(namespace=cfg.namespace, log_dir=cfg.log_dir, echo=cfg.echo)
    with Stack(stack_cfg, progress=progress) as stack:
        progress(f"zenoh rendezvous {stack.endpoint}, logs in {stack.log_dir}")
        stack.start("idf-server", idf_server_argv(model=cfg.model, device=cfg.device))
        stack.start("idf-sim", sim_argv(*sim_flags), env=SINGLE_THREAD_ENV)
        stack.wait_sim(timeout=120.0)
        progress("waiting for the distance server (first start on a CPU compiles the Warp kernels)")
        status = stack.wait_server(timeout=cfg.server_timeout_s)
        stack.start(name, controller_argv(name, *cfg.controller_flags, "--id", controller_id),
                    env=SINGLE_THREAD_ENV)
        stack.wait_controller(controller_id, timeout=300.0)
        runner = EpisodeRunner(stack, duration)
        try:
            progress(f"episode: {name}, scenario {cfg.scenario!r} seed {cfg.seed}, hold {cfg.hold_s:g} s at the goal")
            episode = runner.run(cfg.seed, hold_s=cfg.hold_s, max_sim_s=cfg.max_sim_s, timeout_s=cfg.timeout_s,
                                 progress_every_s=PROGRESS_EVERY_S[name],
                                 progress=lambda m: progress(
                                     f"sim t = {m.sim_time_s:5.2f} s  min clearance "
                                     f"{_fmt(m.min_clearance_m)}  collisions {m.collision_count}  "
                                     f"reached {m.reached}"))
        finally:
            runner.close()
        progress(f"episode ended ({episode.end}) after {episode.wall_s:.1f} s wall, {episode.sim_time_s:.2f} s sim")
        stack.stop(name)  # lockstep: sim time stops with it
        report = stack.services[name].last_json() or {}
        stack.stop("idf-sim")  # finishes the recording
        if cfg.rrd:
            progress(f"recording {cfg.rrd} ({Path(cfg.rrd).stat().st_size / 1e6:.1f} MB)"
                     if Path(cfg.rrd).exists() else f"recording {cfg.rrd} missing (see {stack.log_dir}/idf-sim.err)")
    return DemoResult(episode, report, status.device)


def _fmt(v: float | None) -> str:
    return "   n/a" if v is None else f"{v:+.4f} m"


# ------------------------------------------------------------------------------- CLI
def parser() -> argparse.ArgumentParser:
    d = DemoConfig()
    p = argparse.ArgumentParser(prog="python -m services.demo", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default=d.scenario, help="idf-sim scenario name or .toml path")
    p.add_argument("--seed", type=int, default=d.seed, help="randomize the scene with this seed (default: nominal)")
    p.add_argument("--controller", choices=sorted(CONTROL_PERIOD_S), default=d.controller,
                   help="QP inverse kinematics (eq. 2) or the sampling MPC with eq. (4)")
    p.add_argument("--device", default=d.device, help="idf-server device (and MPPI's): auto | cpu | cuda | cuda:N")
    p.add_argument("--model", default=d.model, help="weights file for idf-server")
    p.add_argument("--rrd", default=d.rrd, help="rerun recording to write ('' for none)")
    p.add_argument("--hold", type=float, default=d.hold_s, dest="hold_s", help="sim s to hold the goal before stopping")
    p.add_argument("--max-sim-time", type=float, default=d.max_sim_s, dest="max_sim_s",
                   help="sim s bound on the episode (default: the scenario's duration)")
    p.add_argument("--timeout", type=float, default=None, dest="timeout_s",
                   help=f"wall s bound on the episode (default: {DEFAULT_TIMEOUT_S})")
    p.add_argument("--server-timeout", type=float, default=d.server_timeout_s, dest="server_timeout_s",
                   help="wall s for the server to become ready")
    p.add_argument("--namespace", default=d.namespace, help="key-expression namespace of the stack")
    p.add_argument("--log-dir", default=d.log_dir, help="service logs (default: a new temporary folder)")
    p.add_argument("--echo", action="store_true", help="copy the services' stderr to ours")
    p.add_argument("--controller-flag", action="append", default=None, metavar="FLAG", dest="controller_flags",
                   help="add to the controller's flags (repeat; later flags win, e.g. --controller-flag=--margin "
                        "--controller-flag=0.04)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        cfg = DemoConfig(
            scenario=args.scenario, seed=args.seed, controller=args.controller, device=args.device,
            model=args.model, rrd=args.rrd or None,
            hold_s=args.hold_s, max_sim_s=args.max_sim_s, timeout_s=args.timeout_s,
            server_timeout_s=args.server_timeout_s, namespace=args.namespace, log_dir=args.log_dir,
            echo=args.echo,
            extra_flags=tuple(args.controller_flags or ()),
        )
        t0 = time.monotonic()
        with signals_as_interrupt():
            result = run_demo(cfg)
    except KeyboardInterrupt:
        log("interrupted: every service stopped")
        return 130
    except IdfError as exc:
        log(f"failed: {type(exc).__name__}: {exc}")
        print(json.dumps(dict.fromkeys(SUMMARY_KEYS) | {"reached": False, "error": f"{type(exc).__name__}: {exc}"}),
              flush=True)
        return 2
    summary = result.summary()
    log(f"{'SUCCESS' if result.success else 'FAILURE'} in {time.monotonic() - t0:.1f} s wall "
        f"(server on {result.server_device})")
    print(json.dumps(summary), flush=True)
    return 0 if result.success else 1


if __name__ == "__main__":
    sys.exit(main())
