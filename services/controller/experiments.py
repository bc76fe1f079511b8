"""Randomized Fig. 2 reaching trials over the real services: ``make exp-qpik``, ``make exp-mppi``.

    python -m services.controller.experiments qp-ik --trials 100 --out bench/results/exp-qpik.json
    python -m services.controller.experiments mppi  --trials 100 --out bench/results/exp-mppi.json
    python -m services.controller.experiments mppi  --trials 2 --particles 32 --horizon 8 --out /tmp/m.json

One stack per run (:mod:`services.orchestrate`: an isolated loopback Zenoh, ``idf-server``,
``idf-sim --clock lockstep``), and per *arm* one controller process that stays up for all its
trials. Trial ``i`` of every arm uses the same seed ``--seed + i``: the simulator re-randomizes
the scene from it (goal position, sphere phases and frequencies, ``[randomize]`` of the scenario
file) via episode control (set_seed + reset), then the controller drives it in lockstep until
the goal has been held ``--hold`` s of sim time (one continuous stay, from the simulator's
``at_goal_since_s``: exact at its physics steps) or the scenario's duration (15 s for fig2) is up.

Arms:

* ``qp-ik``: ``with_idf`` (the IDF constraints of eq. (2)) and ``without_idf`` (the ablation,
  ``--no-collision-avoidance``: the same QP with its collision rows removed);
* ``mppi``: ``original`` (``--heuristic off``, STORM-style MPPI) and ``modified`` (``--heuristic
  on``, the eq. (4) reprojection).

Per trial, from the simulator's exact (coal) ground truth: reached, time to goal (sim s),
minimum true clearance (m), collision events; a trial succeeds when it reached the goal with
no collision. Written next to ``--out``: the JSON, a PNG and (mppi) a Markdown table.

MPPI columns, as in the paper's Table I: ``iterations`` = controller iterations until the goal
(lockstep: one per control period, time to goal / ``--control-period``), ``freq_hz`` = the
controller's own iteration rate (1 / mean iteration time, without the wait for the simulator's
next state: the rate it sustains free-running), ``time_s`` = iterations / freq_hz, the wall
time the reach takes at that rate. ``loop_hz`` is the measured lockstep cycle rate (controller +
simulator + transport). Averages are over successful trials. ``paired_iterations``: eq. (4)'s
effect seed by seed, original / modified mean iterations over the seeds both arms succeeded on,
with a 95 % bootstrap interval and wins/losses (:func:`idf.stats.paired_ratio`); ``--render``
recomputes it for an existing result and rewrites its Markdown and PNG without running a trial.
The statistics, Markdown and plot live in :mod:`services.controller.experiment_report`.

Long runs (MPPI at N = 500 on a machine that caps a command at 10 minutes): every finished
trial is appended to ``<out>.trials.jsonl``; ``--time-budget S`` stops starting new trials after
S wall seconds (the JSON is then written with ``"complete": false`` and the exit code is 3), and
``--resume`` continues from that file, skipping the trials already done (the settings must
match; a last line cut short by a killed run is dropped, that trial runs again). The file is removed
once a complete run has written its outputs. Its format and what ``--resume`` accepts:
:mod:`services.controller.checkpoint`.

Parallel runs (``--jobs K``): K independent stacks at once, each with its own loopback Zenoh
rendezvous (a free port), ``idf-server``, ``idf-sim --clock lockstep`` and controller, driven by
one thread of this process each. They take trials from one queue (:class:`TrialQueue`: lowest
seed first per arm; stack j starts on arm j mod 2 and keeps it while that arm has trials left,
then helps the other), so the arms run side by side and a time-budgeted run ends with a prefix
of the seeds in both. Stack 0 starts its server first, the others once it is ready (one kernel
compilation). Trials, checkpoint and ``--resume`` work as above (the checkpoint does not depend
on K); the JSON gets ``"jobs": K``. Iterations and success are independent of K (lockstep), but
``freq_hz``/``time_s`` are measured with K controllers and servers sharing the machine; the
Markdown says so. ``wall_s`` of an arm is then its controllers' time summed over stacks.

    python -m services.controller.experiments mppi --trials 100 --jobs 8 --time-budget 540 --device cuda
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from idf import validate
from idf.cpus import available_cpus, format_cpus, online_cpus
from idf.errors import ConfigError, IdfError
from services.controller.checkpoint import Checkpoint
from services.controller.experiment_report import (
    PAPER_TABLE_I,
    add_paired_iterations,
    mppi_markdown,
    plot_results,
    summarize_mppi_arm,
    summarize_qpik_arm,
)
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

KINDS = ("qp-ik", "mppi")
# QP-IK in lockstep, tuned on fig2 with the shipped model (see bench/results/exp-qpik.json).
QP_IK_LOCKSTEP_FLAGS = (
    "--clock", "lockstep",
    "--obstacle-pairs", "per-sphere",  # a constraint per (link, sphere), eq. (2) verbatim
    "--margin", "0.03",              # m kept from every sphere; covers the model's error
    "--influence-distance", "0.20",  # m: pairs closer than this get a constraint
    "--collision-gain", "20",        # 1/s velocity damper
    "--state-timeout", "0.5",        # lockstep: sim time stands still while we wait,
    "--idf-timeout", "1.0",          # so a slow answer on a loaded box is no reason to stop
)
MPPI_LOCKSTEP_FLAGS = ("--clock", "lockstep", "--state-timeout", "0.5", "--idf-timeout", "2.0")


@dataclass(frozen=True)
class ExperimentConfig:
    """One harness run. Times in s (sim time where marked), distances in m."""

    kind: str  # "qp-ik" | "mppi"
    trials: int = 100
    seed: int = 0  # trial i uses seed + i
    out: str = "bench/results/exp.json"
    scenario: str = "fig2"
    device: str = "auto"  # idf-server (and MPPI) device
    model: str = str(DEFAULT_MODEL)
    control_period_s: float | None = None  # sim s per lockstep command; default 0.005 (qp-ik) / 0.01 (mppi)
    hold_s: float = 0.5  # sim s the goal is held before a trial ends
    max_sim_s: float | None = None  # sim s bound per trial (default: the scenario's duration)
    trial_timeout_s: float = 300.0  # wall bound per trial
    server_timeout_s: float = 400.0
    particles: int = 500  # mppi N
    horizon: int = 30  # mppi H
    controller_flags: tuple[str, ...] = ()  # extra flags for every arm's controller
    arms: tuple[str, ...] = ()  # subset of the kind's arms (default both)
    log_dir: str | None = None
    echo: bool = False
    plot: bool = True
    time_budget_s: float = 0.0  # wall s after which no new trial starts (0: none)
    resume: bool = False  # continue from the checkpoint next to ``out``
    jobs: int = 1  # independent stacks running trials concurrently
    # Pin each stack's services (sim, server, controller) to its own CPUs: stack j gets
    # ``cpus_per_stack`` CPUs from 1 + j·cpus_per_stack on (CPU 0 left to the system; idf/cpus.py).
    # 0: no pinning.
    cpus_per_stack: int = 0
    # With cpus_per_stack: each stack's server keeps its CPUs from halting (idle-priority
    # spinners, ``idf-server --keep-warm``), which the stack's sim and controller share.
    keep_warm: bool = False

    def stack_cpus(self, job: int) -> str:
        """The CPU list of stack ``job`` ("" when not pinned)."""
        if not self.cpus_per_stack:
            return ""
        lo = 1 + job * self.cpus_per_stack
        return format_cpus(set(range(lo, lo + self.cpus_per_stack)))

    def server_env(self, environ: dict[str, str] | None = None) -> dict[str, str]:
        """The environment a stack's ``idf-server`` adds: when ``jobs`` stacks share the machine
        unpinned, a CPU server splits its launches over its share of the CPUs (``IDF_ENGINE``
        ``cpu_threads``; pinned stacks get theirs from the affinity, and an explicit
        ``cpu_threads`` in $IDF_ENGINE wins). CUDA servers ignore it."""
        environ = os.environ if environ is None else environ
        base = environ.get("IDF_ENGINE", "")
        if self.jobs == 1 or self.cpus_per_stack or "cpu_threads" in base:
            return {}
        share = max(1, len(available_cpus()) // self.jobs)
        return {"IDF_ENGINE": ",".join(p for p in (base, f"cpu_threads={share}") if p)}

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"kind: {self.kind!r} unknown; expected one of {KINDS}")
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ConfigError(f"trials: expected a positive integer, got {self.trials!r}")
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1:
            raise ConfigError(f"jobs: expected a positive integer (concurrent stacks), got {self.jobs!r}")
        if isinstance(self.cpus_per_stack, bool) or not isinstance(self.cpus_per_stack, int) or self.cpus_per_stack < 0:
            raise ConfigError(f"cpus_per_stack: expected an integer ≥ 0, got {self.cpus_per_stack!r}")
        if self.keep_warm and not self.cpus_per_stack:
            raise ConfigError("keep_warm: needs cpus_per_stack (the CPUs to keep busy)")
        if self.cpus_per_stack:
            need = set(range(1, 1 + self.jobs * self.cpus_per_stack))
            if not need <= online_cpus():
                raise ConfigError(f"cpus_per_stack: {self.jobs} stacks × {self.cpus_per_stack} CPUs from CPU 1 need "
                                  f"CPUs 1-{max(need)}, this machine has {len(online_cpus())}")
        if self.seed < 0:
            raise ConfigError(f"seed: expected a non-negative integer, got {self.seed!r}")
        if self.particles < 2 or self.horizon < 1:
            raise ConfigError(f"particles/horizon: expected ≥ 2 / ≥ 1, got {self.particles}/{self.horizon}")
        for name in ("hold_s", "time_budget_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}: expected a time ≥ 0 s, got {v!r}")
        for name in ("trial_timeout_s", "server_timeout_s"):  # 0 would end every trial / start at once
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: expected a positive, finite time in s, got {v!r}")
        for name in ("control_period_s", "max_sim_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: expected a positive time in s, got {v!r}")
        known = [a.name for a in arms_for(self)]
        bad = [a for a in self.arms if a not in known]
        if bad:
            raise ConfigError(f"arms: unknown {bad} for {self.kind}; expected some of {known}")
        if not Path(self.model).is_file():
            raise ConfigError(f"model: {self.model!r} is not a file")

    @property
    def period_s(self) -> float:
        if self.control_period_s is not None:
            return self.control_period_s
        return 0.005 if self.kind == "qp-ik" else 0.01

    @property
    def checkpoint_path(self) -> Path:
        return Path(self.out).with_suffix(".trials.jsonl")

    def check_paths(self) -> None:
        """Before any trial runs: ``out`` (and the checkpoint, Markdown and PNG beside it) can be
        written, its folder made if missing; ``log_dir`` is not a file. A run that fails here loses
        nothing."""
        out = Path(self.out)
        if not out.name or out.name in (".", ".."):
            raise ConfigError(f"out: {self.out!r} names no file")
        for path in (out, self.checkpoint_path, out.with_suffix(".md"), out.with_suffix(".png")):
            validate.output_path(path, "out", make_folder=True)
        if self.log_dir is not None:
            if Path(self.log_dir).exists() and not Path(self.log_dir).is_dir():
                raise ConfigError(f"log_dir: {self.log_dir!r} exists and is not a directory")
            validate.writable_folder(self.log_dir, "log_dir")

    def identity(self) -> dict:
        """What a checkpoint must have been made with to be resumed by this run."""
        return {"kind": self.kind, "seed": self.seed, "scenario": self.scenario, "model": Path(self.model).name,
                "device": self.device,  # the server's device picks its default precision (fp16x3 on CUDA, fp32 on the CPU)
                "control_period_s": self.period_s, "hold_s": self.hold_s, "max_sim_s": self.max_sim_s,
                "arms": {a.name: list(a.flags) for a in arms_for(self)}}


@dataclass(frozen=True)
class Arm:
    """One variant: its name in the results and the controller command line."""

    name: str
    controller: str  # "qp-ik" | "mppi"
    flags: tuple[str, ...]


def arms_for(cfg: ExperimentConfig) -> list[Arm]:
    """The two variants of ``cfg.kind``, in the order they run."""
    if cfg.kind == "qp-ik":
        base = QP_IK_LOCKSTEP_FLAGS + ("--dt", str(cfg.period_s)) + cfg.controller_flags
        return [Arm("with_idf", "qp-ik", base), Arm("without_idf", "qp-ik", base + ("--no-collision-avoidance",))]
    base = MPPI_LOCKSTEP_FLAGS + ("--particles", str(cfg.particles), "--horizon", str(cfg.horizon),
                                  "--control-dt", str(cfg.period_s), "--device", cfg.device) + cfg.controller_flags
    return [Arm("original", "mppi", base + ("--heuristic", "off")),
            Arm("modified", "mppi", base + ("--heuristic", "on"))]


@dataclass
class ArmResult:
    """The trials of one arm and its controller's final reports (one per run of the harness)."""

    arm: Arm
    trials: list[EpisodeResult] = field(default_factory=list)
    reports: list[dict] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def report(self) -> dict:
        return merge_reports(self.reports)


def merge_reports(reports: Sequence[dict]) -> dict:
    """Controller reports of several runs as one: stage counts and means pooled (weighted by
    count), percentiles and everything else from the run with the most ticks."""
    reports = [r for r in reports if r]
    if len(reports) <= 1:
        return dict(reports[0]) if reports else {}
    main = max(reports, key=lambda r: r.get("counts", {}).get("ticks", 0))
    out = dict(main)
    stages: dict[str, dict] = {}
    for name in {n for r in reports for n in r.get("stages", {})}:
        parts = [r["stages"][name] for r in reports if name in r.get("stages", {})]
        count = sum(p["count"] for p in parts)
        merged = dict(main.get("stages", {}).get(name, parts[0]))
        merged["count"] = count
        merged["mean_ms"] = sum(p["mean_ms"] * p["count"] for p in parts) / max(count, 1)
        stages[name] = merged
    out["stages"] = stages
    uptime = sum(r.get("uptime_s", 0.0) for r in reports)
    ticks = sum(r.get("counts", {}).get("ticks", 0) for r in reports)
    if uptime > 0:
        out["control_rate_hz"] = ticks / uptime
    return out


def open_checkpoint(cfg: ExperimentConfig) -> Checkpoint:
    """The trial checkpoint of ``cfg`` (:mod:`services.controller.checkpoint`): resumed from
    ``cfg.checkpoint_path`` with ``cfg.resume``, else started afresh there."""
    return Checkpoint(cfg.checkpoint_path, cfg.identity(), resume=cfg.resume, warn=log)


# ------------------------------------------------------------------------------- running
class TrialQueue:
    """The (arm, seed) trials still to run, handed out to whichever stack asks (thread-safe).

    Seeds go out lowest first per arm, so a run cut short by ``--time-budget`` leaves a prefix of
    the seeds done in each arm (paired across arms). A stack keeps its arm while that arm has
    trials left (one controller process per arm and stack) and then moves to the arm with the most.
    """

    def __init__(self, arms: Sequence[Arm], seeds: Sequence[int], done: dict[str, list[EpisodeResult]]):
        self._lock = threading.Lock()
        self.arms = {a.name: a for a in arms}
        self._todo = {a.name: [s for s in seeds if s not in {t.seed for t in done.get(a.name, [])}] for a in arms}

    def remaining(self, arm: str | None = None) -> int:
        with self._lock:
            return sum(len(v) for k, v in self._todo.items() if arm is None or k == arm)

    def next(self, arm: str | None) -> tuple[Arm, int] | None:
        """The next trial, of ``arm`` if it has one left, else of the arm with the most left."""
        with self._lock:
            name = arm if arm in self._todo and self._todo[arm] else max(self._todo, key=lambda k: len(self._todo[k]))
            if not self._todo[name]:
                return None
            return self.arms[name], self._todo[name].pop(0)


@dataclass
class _Shared:
    """What the stacks of one run share: config, work, checkpoint, progress bars, stop flag."""

    cfg: ExperimentConfig
    queue: TrialQueue
    checkpoint: Checkpoint
    progress: Callable[[str], None]
    deadline: float
    bars: dict
    stop: threading.Event = field(default_factory=threading.Event)
    first_server_ready: threading.Event = field(default_factory=threading.Event)
    controller_s: dict[str, float] = field(default_factory=dict)  # arm → controller wall s, summed over stacks
    lock: threading.Lock = field(default_factory=threading.Lock)
    status: object = None  # the first stack's ServerStatus
    stacks: list = field(default_factory=list)
    begun: set = field(default_factory=set)  # arms whose first trial of this run started

    def started(self, arm: str) -> None:
        """An arm's first trial of this run begins: its bar's clock starts now, not when the bars
        were made (arms run one after another on a stack, so a later arm's rate and ETA would
        count the earlier arms' time)."""
        with self.lock:
            if arm not in self.begun:
                self.begun.add(arm)
                self.bars[arm].unpause()

    def finished(self, arm: str, trial: EpisodeResult) -> None:
        self.checkpoint.add_trial(arm, trial)
        with self.lock:
            done = self.checkpoint.trials.get(arm, [])
            minc = min((t.min_clearance_m for t in done if t.min_clearance_m is not None), default=float("nan"))
            bar = self.bars[arm]
            bar.update(1)
            bar.set_postfix(success=f"{sum(t.success for t in done)}/{len(done)}",
                            collided=sum(t.collisions > 0 for t in done),
                            self_collided=sum(t.self_collisions > 0 for t in done), minc=f"{minc:+.3f}")


def run_stack(job: int, shared: _Shared) -> None:
    """One stack (its own loopback rendezvous, idf-server, idf-sim lockstep, controller) taking
    trials from the shared queue until it is empty, the time budget is used up or ``stop`` is set.
    Stack 0 starts its server first; the others wait for it (one kernel compilation/cache fill)."""
    from idf.sim import load_scenario

    cfg, say = shared.cfg, shared.progress
    jobs = max(cfg.jobs, 1)
    tag = f"j{job}" if jobs > 1 else ""
    prefix = f"[job {job}] " if jobs > 1 else ""
    progress = (lambda msg: say(prefix + msg))
    log_dir = cfg.log_dir if cfg.log_dir is None or jobs == 1 else str(Path(cfg.log_dir) / f"job{job}")
    sim_flags = ["--scenario", cfg.scenario, "--clock", "lockstep", "--control-period", str(cfg.period_s),
                 "--log-level", "WARNING"]
    cpus = cfg.stack_cpus(job)
    pin = ["--cpus", cpus] if cpus else []
    sim_flags += pin
    with Stack(StackConfig(namespace=f"exp{os.getpid()}{tag}", log_dir=log_dir, echo=cfg.echo),
               progress=progress) as stack:
        with shared.lock:
            shared.stacks.append(stack)
        progress(f"zenoh rendezvous {stack.endpoint}, logs in {stack.log_dir}")
        stack.start("idf-sim", sim_argv(*sim_flags), env=SINGLE_THREAD_ENV)
        while job > 0 and not shared.first_server_ready.wait(0.5):
            if shared.stop.is_set():
                return
        warm = ["--keep-warm"] if cfg.keep_warm else []
        stack.start("idf-server", idf_server_argv(*pin, *warm, model=cfg.model, device=cfg.device),
                    env=cfg.server_env())
        try:
            status = stack.wait_server(timeout=cfg.server_timeout_s)
        finally:
            shared.first_server_ready.set()  # on failure too: the others try on their own
        if shared.status is None:
            shared.status = status
        stack.wait_sim(timeout=120.0)
        runner = EpisodeRunner(stack, load_scenario(cfg.scenario).duration)
        arms = list(shared.queue.arms)
        current: Arm | None = None
        name = cid = ""
        t0 = 0.0

        def stop_controller() -> None:
            stack.stop(name)
            shared.checkpoint.add_report(current.name, stack.services[name].last_json() or {})
            with shared.lock:
                shared.controller_s[current.name] = shared.controller_s.get(current.name, 0.0) + time.monotonic() - t0

        try:
            prefer = arms[job % len(arms)]
            while not shared.stop.is_set():
                if time.monotonic() >= shared.deadline:
                    progress("time budget used up: no new trial")
                    break
                item = shared.queue.next(current.name if current else prefer)
                if item is None:
                    break
                arm, seed = item
                shared.started(arm.name)
                if current is None or arm.name != current.name:
                    if current is not None:
                        stop_controller()
                        current = None
                    cid = f"exp-{arm.name.replace('_', '-')}-{os.getpid()}{tag}"
                    name = f"{arm.controller}-{arm.name}".replace("_", "-")
                    t0 = time.monotonic()
                    stack.start(name, controller_argv(arm.controller, *arm.flags, "--id", cid,
                                                      "--report-interval", "0", *pin), env=SINGLE_THREAD_ENV)
                    current = arm
                    stack.wait_controller(cid, timeout=300.0)
                trial = runner.run(seed, hold_s=cfg.hold_s, max_sim_s=cfg.max_sim_s, timeout_s=cfg.trial_timeout_s)
                shared.finished(arm.name, trial)
        finally:
            try:
                if current is not None:
                    stop_controller()
            finally:
                runner.close()


def run_stacks(shared: _Shared) -> None:
    """``cfg.jobs`` stacks concurrently (one thread each, every service its own process). The
    first failure stops the others from starting new trials and is raised once all have ended;
    an interrupt stops every stack's services at once."""
    jobs = max(shared.cfg.jobs, 1)
    if jobs == 1:
        run_stack(0, shared)
        return
    errors: list[BaseException] = []

    def work(j: int) -> None:
        try:
            run_stack(j, shared)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
            if not shared.stop.is_set():
                errors.append(exc)
            shared.stop.set()
            shared.first_server_ready.set()

    threads = [threading.Thread(target=work, args=(j,), name=f"exp-stack-{j}", daemon=True) for j in range(jobs)]
    for t in threads:
        t.start()
    try:
        while any(t.is_alive() for t in threads):
            for t in threads:
                t.join(timeout=0.2)
    except KeyboardInterrupt:
        shared.stop.set()
        shared.first_server_ready.set()
        with shared.lock:
            stacks = list(shared.stacks)
        for s in stacks:  # the workers see their services exit and end
            s.close()
        for t in threads:
            t.join(timeout=30.0)
        raise
    if errors:
        raise errors[0]


def keep_paired_seeds(results: list[ArmResult]) -> int:
    """Keep in every arm only the trials whose seed every arm ran (an incomplete run stops the
    arms at different seeds); the number of seeds kept."""
    paired = set.intersection(*({t.seed for t in r.trials} for r in results))
    for r in results:
        r.trials = [t for t in r.trials if t.seed in paired]
    return len(paired)


def run_experiment(cfg: ExperimentConfig, progress: Callable[[str], None]) -> dict:
    """Start ``cfg.jobs`` stacks, run every arm's trials across them, build the results document
    (not yet written)."""
    from tqdm import tqdm

    arms = [a for a in arms_for(cfg) if not cfg.arms or a.name in cfg.arms]
    seeds = [cfg.seed + i for i in range(cfg.trials)]
    checkpoint = open_checkpoint(cfg)
    t0 = time.monotonic()
    deadline = t0 + cfg.time_budget_s if cfg.time_budget_s > 0 else float("inf")
    queue = TrialQueue(arms, seeds, checkpoint.trials)
    bars = {a.name: tqdm(total=len(seeds), initial=len(seeds) - queue.remaining(a.name), desc=f"{cfg.kind} {a.name}",
                         unit="trial", file=sys.stderr, dynamic_ncols=True) for a in arms}
    shared = _Shared(cfg, queue, checkpoint, progress, deadline, bars)
    try:
        run_stacks(shared)
    finally:
        for bar in bars.values():
            bar.close()
    results = []
    for arm in arms:
        done = {t.seed: t for t in checkpoint.trials.get(arm.name, [])}
        res = ArmResult(arm, [done[s] for s in seeds if s in done], list(checkpoint.reports.get(arm.name, [])),
                        shared.controller_s.get(arm.name, 0.0))
        progress(f"{arm.name}: {sum(t.success for t in res.trials)}/{len(res.trials)} succeeded, "
                 f"{sum(t.collisions > 0 for t in res.trials)} collided, "
                 f"{sum(t.self_collisions > 0 for t in res.trials)} self-collided "
                 f"({res.wall_s:.0f} s of controller time this run)")
        results.append(res)
    status = shared.status
    doc: dict = {"trials": cfg.trials, "seed": cfg.seed, "jobs": cfg.jobs,
                 "cpus_per_stack": cfg.cpus_per_stack, "keep_warm": cfg.keep_warm}
    complete = all(len(r.trials) == cfg.trials for r in results)  # main removes the checkpoint once written
    completed = {r.arm.name: len(r.trials) for r in results}
    if not complete and len(results) > 1:  # arms stopped at different seeds: compare them on the ones all ran
        doc["paired_seeds"] = keep_paired_seeds(results)
    common = {
        "complete": complete, "completed_trials": completed,
        "scenario": cfg.scenario, "clock": "lockstep", "control_period_s": cfg.period_s, "hold_s": cfg.hold_s,
        "server": ({"device": status.device, "model_id": status.model_id, "server_id": status.server_id}
                   if status is not None else {"device": None, "model_id": None, "server_id": None}),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "wall_s": time.monotonic() - t0,
        "arms": {r.arm.name: list(r.arm.flags) for r in results},
    }
    if cfg.kind == "qp-ik":
        for r in results:
            doc[r.arm.name] = summarize_qpik_arm(r)
    else:
        devices = {r.report.get("mppi", {}).get("device") for r in results} - {None}
        doc |= {"device": ", ".join(sorted(devices)) or cfg.device, "particles": cfg.particles, "horizon": cfg.horizon}
        for r in results:
            doc[r.arm.name] = summarize_mppi_arm(r, cfg.period_s)
        doc["paper_table_i"] = PAPER_TABLE_I
        return add_paired_iterations(doc | common)
    return doc | common


# ------------------------------------------------------------------------------- outputs
def write_outputs(doc: dict, cfg: ExperimentConfig) -> list[Path]:
    """The JSON at ``cfg.out``, the PNG (and mppi's Markdown) beside it; the paths written."""
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    paths = [out]
    if cfg.kind == "mppi":
        md = out.with_suffix(".md")
        md.write_text(mppi_markdown(doc))
        paths.append(md)
    if cfg.plot:
        png = out.with_suffix(".png")
        plot_results(doc, cfg.kind, png)
        paths.append(png)
    return paths


def render(cfg: ExperimentConfig) -> list[Path]:
    """Rewrite the Markdown and PNG of the results JSON at ``cfg.out`` (and its derived fields:
    mppi's ``paired_iterations``, from the per-trial records) without running a trial: for a
    result written by an older version, or one annotated by hand (card, date, note)."""
    out = Path(cfg.out)
    try:
        doc = json.loads(out.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--render: cannot read results JSON {out}: {exc}") from exc
    if cfg.kind == "mppi":
        if not all(isinstance(doc.get(n), dict) and "per_trial" in doc[n] for n in ("original", "modified")):
            raise ConfigError(f"--render: {out} is not an mppi result with both arms' per-trial records")
        try:
            add_paired_iterations(doc)
        except (KeyError, TypeError, ZeroDivisionError) as exc:
            raise ConfigError(f"--render: {out}: malformed mppi result ({type(exc).__name__}: {exc})") from exc
    return write_outputs(doc, cfg)


# ------------------------------------------------------------------------------- CLI
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.controller.experiments", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("kind", choices=KINDS, help="which controller's experiment")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="trial i uses seed + i")
    p.add_argument("--out", default=None, help="results JSON (default bench/results/exp-<kind>.json)")
    p.add_argument("--scenario", default="fig2")
    p.add_argument("--device", default="auto", help="idf-server (and MPPI) device: auto | cpu | cuda | cuda:N")
    p.add_argument("--model", default=str(DEFAULT_MODEL))
    p.add_argument("--control-period", type=float, default=None, dest="control_period_s",
                   help="sim s per lockstep iteration (default 0.005 qp-ik, 0.01 mppi)")
    p.add_argument("--hold", type=float, default=0.5, dest="hold_s", help="sim s the goal is held to end a trial")
    p.add_argument("--max-sim-time", type=float, default=None, dest="max_sim_s",
                   help="sim s bound per trial (default: the scenario's duration)")
    p.add_argument("--trial-timeout", type=float, default=300.0, dest="trial_timeout_s", help="wall s per trial")
    p.add_argument("--server-timeout", type=float, default=400.0, dest="server_timeout_s")
    p.add_argument("--particles", type=int, default=500, help="mppi: N")
    p.add_argument("--horizon", type=int, default=30, help="mppi: H")
    p.add_argument("--arm", action="append", default=None, dest="arms",
                   help="run only this arm (repeat): with_idf, without_idf | original, modified")
    p.add_argument("--controller-flag", action="append", default=None, dest="controller_flags", metavar="FLAG",
                   help="extra controller flag for every arm (repeat; e.g. --controller-flag=--margin --controller-flag=0.04)")
    p.add_argument("--log-dir", default=None, help="service logs (default: a new temporary folder)")
    p.add_argument("--echo", action="store_true", help="copy the services' stderr to ours")
    p.add_argument("--no-plot", action="store_false", dest="plot")
    p.add_argument("--time-budget", type=float, default=0.0, dest="time_budget_s",
                   help="wall s after which no new trial starts (0: none); see --resume")
    p.add_argument("--resume", action="store_true", help="continue from <out>.trials.jsonl, skipping finished trials")
    p.add_argument("--jobs", type=int, default=1,
                   help="independent stacks (own rendezvous, idf-server, idf-sim, controller) running trials "
                        "concurrently; iterations are unaffected (lockstep), freq_hz is measured under contention")
    p.add_argument("--cpus-per-stack", type=int, default=0,
                   help="pin each stack's services to this many CPUs of their own, from CPU 1 on (0: no pinning)")
    p.add_argument("--keep-warm", action="store_true",
                   help="with --cpus-per-stack: each stack's server keeps its CPUs from halting (idf/cpus.py)")
    p.add_argument("--render", action="store_true",
                   help="run no trial: recompute the derived statistics of the results JSON at --out and "
                        "rewrite it with its Markdown and PNG")
    return p


def log(msg: str) -> None:
    print(f"[experiments] {msg}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        cfg = ExperimentConfig(
            kind=args.kind, trials=args.trials, seed=args.seed,
            out=args.out or f"bench/results/exp-{args.kind.replace('-', '')}.json", scenario=args.scenario,
            device=args.device, model=args.model, control_period_s=args.control_period_s, hold_s=args.hold_s,
            max_sim_s=args.max_sim_s, trial_timeout_s=args.trial_timeout_s, server_timeout_s=args.server_timeout_s,
            particles=args.particles, horizon=args.horizon, controller_flags=tuple(args.controller_flags or ()),
            arms=tuple(args.arms or ()), log_dir=args.log_dir, echo=args.echo, plot=args.plot,
            time_budget_s=args.time_budget_s, resume=args.resume, jobs=args.jobs,
            cpus_per_stack=args.cpus_per_stack, keep_warm=args.keep_warm,
        )
    except IdfError as exc:
        log(f"bad arguments: {exc}")
        return 2
    if args.render:
        try:
            paths = render(cfg)
        except IdfError as exc:
            log(f"failed: {exc}")
            return 2
        for path in paths:
            log(f"wrote {path}")
        return 0
    try:
        cfg.check_paths()  # before any trial: a results path that cannot be written would lose them
    except IdfError as exc:
        log(f"bad arguments: {exc}")
        return 2
    try:
        with signals_as_interrupt():
            doc = run_experiment(cfg, log)
    except KeyboardInterrupt:
        log(f"interrupted: every service stopped; finished trials are in {cfg.checkpoint_path} (--resume)")
        return 130
    except IdfError as exc:
        log(f"failed: {type(exc).__name__}: {exc}")
        return 2
    try:
        paths = write_outputs(doc, cfg)
    except OSError as exc:
        log(f"failed to write the results: {exc}; the finished trials are kept in {cfg.checkpoint_path} (--resume)")
        return 2
    for path in paths:
        log(f"wrote {path}")
    if doc["complete"]:  # only now: until the outputs exist, the checkpoint is the only copy
        cfg.checkpoint_path.unlink(missing_ok=True)
    if cfg.kind == "mppi":
        print(mppi_markdown(doc), file=sys.stderr)
    summary = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    for arm in (a.name for a in arms_for(cfg)):
        if arm in doc:
            summary[arm] = {k: v for k, v in doc[arm].items() if k not in ("per_trial", "timing_ms")}
    print(json.dumps(summary, default=float), flush=True)
    if not doc["complete"]:
        log(f"incomplete ({doc['completed_trials']} of {cfg.trials}): rerun the same command with --resume")
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
