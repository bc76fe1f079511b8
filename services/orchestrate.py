"""Run idf services as subprocesses on an isolated loopback Zenoh: start, wait, watch, stop.

Used by ``make demo`` (:mod:`services.demo`), the experiment harness
(:mod:`services.controller.experiments`) and the end-to-end tests::

    with Stack(StackConfig(log_dir="logs/run1")) as stack:   # own rendezvous port, own session
        stack.start("idf-server", idf_server_argv(device="cpu"))
        stack.start("idf-sim", sim_argv("--clock", "lockstep"))
        stack.wait_server(timeout=300.0)                     # ServerStatus, ready = true
        stack.wait_sim()                                     # SimControlReply
        stack.start("qp-ik", controller_argv("qp-ik", "--clock", "lockstep", "--id", "c1"))
        stack.wait_controller("c1")
        result = EpisodeRunner(stack, duration_s=15.0).run(seed=3)   # EpisodeResult
    # leaving the block (normally, on an exception or Ctrl-C) stops every process

* **Isolation.** Each :class:`Stack` picks a free loopback port as the Zenoh rendezvous
  (SPEC.md §2) and hands it to every child through ``--rendezvous`` and
  ``$IDF_ZENOH_RENDEZVOUS``; its own session listens there first, so the stack never meets
  another one on the same machine (the default ``tcp/127.0.0.1:7447`` is left alone).
* **Readiness.** ``wait_server`` polls the distance server's status until ``ready``,
  ``wait_sim`` until episode control answers, ``wait_controller`` until the controller's
  liveliness token appears. Every wait also watches the processes: one that exits early raises
  :class:`ServiceExited` with the tail of its log.
* **Logs.** Each child's stdout and stderr go to ``<log_dir>/<name>.out`` / ``.err`` (drained
  by threads, so a chatty child never blocks); ``echo=True`` also copies stderr lines to ours,
  prefixed ``[name]``. :meth:`ServiceProcess.last_json` reads the final JSON report a service
  prints as its last stdout line.
* **Shutdown.** :meth:`ServiceProcess.stop`: SIGINT, then SIGTERM after ``grace_s``, then
  SIGKILL of the whole process group. Children run in their own process group (a terminal
  Ctrl-C reaches only the orchestrator, which then stops them in reverse start order, so the
  simulator finishes its recording) and get SIGTERM from the kernel if the orchestrator itself
  dies (``PR_SET_PDEATHSIG``), so no orphan is left behind. :func:`signals_as_interrupt` turns
  SIGTERM into ``KeyboardInterrupt`` so ``finally`` blocks run for it too.

No simulation or control logic lives here; times are wall-clock seconds (``time.monotonic``).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable, Iterator, Sequence

import numpy as np
from idf.errors import ConfigError, IdfError

log = logging.getLogger("idf.orchestrate")

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = REPO / "services" / "idf_server" / "models" / "panda.npz"
# Environment for CPU-bound children on a small shared box: one BLAS/OpenMP/torch thread each.
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}

__all__ = [
    "DEFAULT_MODEL", "SINGLE_THREAD_ENV", "EpisodeResult", "EpisodeRunner", "ServiceError", "ServiceExited", "ServiceProcess", "Stack", "StackConfig", "controller_argv",
    "free_port", "idf_server_argv", "module_argv", "signals_as_interrupt", "sim_argv",
]


class ServiceError(IdfError):
    """A service could not be started, did not become ready in time, or misbehaved."""


class ServiceExited(ServiceError):
    """A service process exited while it was expected to run."""


# ------------------------------------------------------------------------------- helpers
_HANDED_OUT: set[int] = set()
_PORT_LOCK = threading.Lock()


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (the kernel's ephemeral choice), never
    one this process handed out before: the kernel may offer a just-closed port again, and two
    stacks started side by side must not share a rendezvous."""
    with _PORT_LOCK:
        for _ in range(100):
            with socket.socket() as s:
                s.bind((host, 0))
                port = s.getsockname()[1]
            if port not in _HANDED_OUT:
                _HANDED_OUT.add(port)
                return port
    raise OSError("free_port: no new free port after 100 tries")


def module_argv(module: str, *args: str) -> list[str]:
    """``python -m module args…`` with this interpreter (the venv's when run from it)."""
    return [sys.executable, "-m", module, *map(str, args)]


def idf_server_argv(*args: str, model: str | os.PathLike | None = None, device: str = "auto") -> list[str]:
    """The real distance server, ``python -m services.idf_server --model … --device … args…``."""
    return module_argv("services.idf_server", "--model", str(model or DEFAULT_MODEL), "--device", device, *args)


def sim_argv(*args: str) -> list[str]:
    """``python -m services.sim args…`` (idf-sim)."""
    return module_argv("services.sim", *args)


def controller_argv(name: str, *args: str) -> list[str]:
    """``python -m services.controller NAME args…`` (idf-controller qp-ik | mppi)."""
    return module_argv("services.controller", name, *args)


try:  # resolved here, in the parent: the child runs only the call between fork and exec
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux: rely on the process group and our shutdown
    _PRCTL = None
_PR_SET_PDEATHSIG = 1


def set_parent_death_signal() -> None:
    """In the child: SIGTERM it when the orchestrator dies (Linux ``PR_SET_PDEATHSIG``), and
    SIGINT/SIGTERM back to their defaults: an orchestrator started in the background by a
    non-interactive shell inherits SIGINT ignored, and its services must still stop politely on
    SIGINT (Python keeps an inherited SIG_IGN instead of raising KeyboardInterrupt)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


@contextlib.contextmanager
def signals_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM (and SIGINT, as usual) raise ``KeyboardInterrupt`` in the main
    thread, so cleanup in ``finally`` / ``with`` runs; the previous handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_interrupt(signum, _frame):
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    old = {s: signal.signal(s, raise_interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """SIGINT/SIGTERM ignored within the block (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


# ------------------------------------------------------------------------------- one process
class ServiceProcess:
    """One child process with captured output (see the module docstring)."""

    def __init__(self, name: str, argv: Sequence[str], log_dir: Path, env: dict[str, str] | None = None,
                 cwd: str | os.PathLike = REPO, echo: bool = False, echo_stream: IO[str] | None = None):
        if not name or any(c in name for c in "/\\ "):
            raise ConfigError(f"name: expected a file-name-safe service name, got {name!r}")
        self.name, self.argv = name, [str(a) for a in argv]
        self.out_path, self.err_path = log_dir / f"{name}.out", log_dir / f"{name}.err"
        self._echo, self._echo_stream = echo, echo_stream or sys.stderr
        self._tail: deque[str] = deque(maxlen=200)
        self.stopping = False  # set once stop() was asked: its exit is expected
        full_env = dict(os.environ) | dict(env or {})
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        self.started = time.monotonic()
        try:
            self.proc = subprocess.Popen(
                self.argv, cwd=cwd, env=full_env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, errors="replace", bufsize=1,
                start_new_session=True, preexec_fn=set_parent_death_signal,
            )
        except OSError as exc:
            raise ServiceError(f"{name}: cannot start {self.argv[:3]}… ({exc})") from None
        self._threads = [
            threading.Thread(target=self._drain, args=(self.proc.stdout, self.out_path, False),
                             name=f"{name}-stdout", daemon=True),
            threading.Thread(target=self._drain, args=(self.proc.stderr, self.err_path, True),
                             name=f"{name}-stderr", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _drain(self, pipe: IO[str], path: Path, is_err: bool) -> None:
        with open(path, "w") as f:
            for line in pipe:
                f.write(line)
                f.flush()
                self._tail.append(line.rstrip("\n"))
                if is_err and self._echo:
                    try:
                        self._echo_stream.write(f"[{self.name}] {line}")
                        self._echo_stream.flush()
                    except (ValueError, OSError):  # our stream closed: keep draining
                        pass

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n: int = 40) -> str:
        """The last ``n`` lines the process wrote (stdout and stderr interleaved)."""
        return "\n".join(list(self._tail)[-n:])

    def check_alive(self) -> None:
        """Raise :class:`ServiceExited` (with the log tail) if the process has exited."""
        rc = self.proc.poll()
        if rc is not None:
            self._join(1.0)
            raise ServiceExited(f"{self.name} exited with code {rc} (log: {self.err_path}):\n{self.tail()}")

    def stop(self, grace_s: float = 10.0, term_s: float = 5.0) -> int:
        """SIGINT; SIGTERM after ``grace_s``; SIGKILL (whole group) ``term_s`` later. Exit code."""
        self.stopping = True
        for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, term_s)):
            if self._exited(0.0):
                break
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            if self._exited(wait_s):
                break
        if not self._exited(0.0):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            if not self._exited(10.0):
                log.warning("%s (pid %d) not reaped 10 s after SIGKILL", self.name, self.proc.pid)
        with contextlib.suppress(ProcessLookupError, PermissionError):  # helpers it left behind
            os.killpg(self.proc.pid, signal.SIGKILL)
        self._join(5.0)
        return self.proc.returncode

    def _exited(self, timeout: float) -> bool:
        """Whether the process has exited (reaped) within ``timeout`` s. Reaps it directly when
        Popen cannot: a KeyboardInterrupt raised by our signal handler inside ``Popen.poll`` can
        leave Popen's internal wait lock held, and every later ``wait``/``poll`` then reports a
        dead process as running."""
        try:
            self.proc.wait(timeout=timeout)
            return True
        except subprocess.TimeoutExpired:
            pass
        if self.proc._waitpid_lock.locked():  # (CPython's Popen) held, by no one any more
            with contextlib.suppress(ChildProcessError):
                pid, status = os.waitpid(self.proc.pid, os.WNOHANG)
                if pid:
                    self.proc.returncode = os.waitstatus_to_exitcode(status)
        return self.proc.returncode is not None

    def _join(self, timeout: float) -> None:
        for t in self._threads:
            t.join(timeout=timeout)

    def stdout_lines(self) -> list[str]:
        try:
            return self.out_path.read_text().splitlines()
        except FileNotFoundError:
            return []

    def last_json(self) -> dict | None:
        """The last stdout line that parses as a JSON object (a service's final report)."""
        for line in reversed(self.stdout_lines()):
            line = line.strip()
            if line.startswith("{"):
                try:
                    obj = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(obj, dict):
                    return obj
        return None


# ------------------------------------------------------------------------------- the stack
@dataclass(frozen=True)
class StackConfig:
    """Where a stack lives: rendezvous endpoint (None: a free loopback port), key namespace and
    robot, log folder (None: a new temporary folder, kept), and whether to echo child stderr."""

    rendezvous: str | None = None
    namespace: str = "idf"
    robot: str = "panda"
    log_dir: str | os.PathLike | None = None
    echo: bool = False

    def __post_init__(self) -> None:
        if self.rendezvous is not None and "/" not in self.rendezvous:
            raise ConfigError(f"rendezvous: expected an endpoint like tcp/127.0.0.1:17447, got {self.rendezvous!r}")


class Stack:
    """A set of services on one isolated rendezvous, plus the orchestrator's own session.

    Attributes after ``__enter__``: ``session`` (zenoh), ``keys``, ``sim`` (:class:`SimClient`),
    ``idf`` (:class:`IdfClient`), ``endpoint``, ``log_dir``, ``services`` (name → process).
    """

    def __init__(self, config: StackConfig = StackConfig(), progress: Callable[[str], None] | None = None):
        self.config = config
        self.endpoint = config.rendezvous or f"tcp/127.0.0.1:{free_port()}"
        self.log_dir = Path(config.log_dir) if config.log_dir else Path(tempfile.mkdtemp(prefix="idf-stack-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.services: dict[str, ServiceProcess] = {}
        self.progress = progress or (lambda msg: None)
        self.session = None

    # -------------------------------------------------------------- lifecycle
    def __enter__(self) -> "Stack":
        from protocol import IdfClient, Keys, SimClient, ZenohOptions, open_session

        self.keys = Keys(self.config.robot, self.config.namespace)
        self.session = open_session(ZenohOptions(rendezvous=self.endpoint))  # takes the port first
        self.sim = SimClient(self.session, keys=self.keys)
        self.idf = IdfClient(self.session, keys=self.keys)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop every service (reverse start order), then close the session. Idempotent; a
        second Ctrl-C meanwhile is ignored so the shutdown completes."""
        with _signals_ignored():
            for name in reversed(list(self.services)):
                self.stop(name)
            if self.session is not None:
                with contextlib.suppress(Exception):
                    self.session.close()
                self.session = None

    @property
    def zenoh_flags(self) -> list[str]:
        """The shared Zenoh flags every child gets (SPEC.md §2)."""
        return ["--rendezvous", self.endpoint]

    def start(self, name: str, argv: Sequence[str], *, namespace_flag: bool = True, env: dict[str, str] | None = None,
              echo: bool | None = None) -> ServiceProcess:
        """Start ``argv`` + the Zenoh flags (+ ``--namespace``) as service ``name``."""
        if name in self.services and self.services[name].alive:
            raise ServiceError(f"{name}: already running (pid {self.services[name].pid})")
        argv = list(argv) + self.zenoh_flags
        if namespace_flag:
            argv += ["--namespace", self.config.namespace]
        child_env = {"IDF_ZENOH_RENDEZVOUS": self.endpoint} | dict(env or {})
        proc = ServiceProcess(name, argv, self.log_dir, child_env,
                              echo=self.config.echo if echo is None else echo)
        self.services[name] = proc
        self.progress(f"started {name} (pid {proc.pid}), log {proc.err_path}")
        return proc

    def stop(self, name: str, grace_s: float = 10.0) -> int | None:
        """Stop service ``name`` (see :meth:`ServiceProcess.stop`); its exit code."""
        proc = self.services.get(name)
        if proc is None:
            return None
        was_alive = proc.alive
        rc = proc.stop(grace_s)
        if was_alive:
            self.progress(f"stopped {name} (exit code {rc})")
        return rc

    def check_alive(self, *names: str) -> None:
        """Raise :class:`ServiceExited` if any of ``names`` (default: every service not being
        stopped on purpose) has exited."""
        for name in names or [n for n, p in self.services.items() if not p.stopping]:
            self.services[name].check_alive()

    # -------------------------------------------------------------- readiness
    def wait_until(self, predicate: Callable[[], object], timeout: float, what: str,
                   watch: Sequence[str] | None = None, poll_s: float = 0.2) -> object:
        """Call ``predicate`` until it returns a truthy value (returned) or ``timeout`` s pass;
        the idf errors it raises count as "not yet". The ``watch`` services (default: every
        service not being stopped) must stay alive meanwhile."""
        deadline = time.monotonic() + timeout
        last_exc: BaseException | None = None
        while True:
            self.check_alive(*(watch or ()))
            try:
                value = predicate()
                if value:
                    return value
            except IdfError as exc:  # UnavailableError, RequestTimeoutError, …
                last_exc = exc
            if time.monotonic() >= deadline:
                detail = f" (last error: {last_exc})" if last_exc else ""
                raise ServiceError(f"{what}: not ready within {timeout:g} s{detail}")
            time.sleep(poll_s)

    def wait_server(self, timeout: float = 300.0, name: str = "idf-server"):
        """The first ready distance server's :class:`ServerStatus`."""

        def ready():
            status = self.idf.status(timeout=1.0)
            return status if status.ready else None

        status = self.wait_until(ready, timeout, f"{name} (distance server on {self.keys.prefix})")
        self.progress(f"{name} ready: model {status.model_id[:12]} on {status.device}")
        return status

    def wait_sim(self, timeout: float = 60.0, name: str = "idf-sim"):
        """The simulator's :class:`SimControlReply` to a metrics read, once it answers."""
        reply = self.wait_until(lambda: self.sim.metrics(timeout=1.0), timeout, f"{name} (episode control)")
        self.progress(f"{name} ready")
        return reply

    def wait_controller(self, controller_id: str, timeout: float = 60.0) -> None:
        """Until the liveliness token ``alive/controller/<controller_id>`` is up."""
        from protocol import live

        self.wait_until(lambda: controller_id in live(self.session, self.keys, "controller", 0.5),
                        timeout, f"controller {controller_id}")
        self.progress(f"controller {controller_id} ready")


# ------------------------------------------------------------------------------- episodes
@dataclass(frozen=True)
class EpisodeResult:
    """One episode as the simulator's ground truth saw it (sim-time s, m, rad; wall s).

    ``min_clearance_m`` None: no obstacle. ``time_to_goal_s`` None: not reached. ``collisions``:
    collision events (free → penetrating); ``self_collisions`` the same between the robot's own
    links (protocol 1.5; 0 from an older simulator), ``min_self_clearance_m`` their smallest
    distance (None: not watched). ``final_*_error`` from the last state and goal.
    ``end``: why the episode ended — "reached" (goal held for ``hold_s``), "duration" (the
    scenario's time ran out / ``max_sim_s``) or "wall_timeout". ``held_since_s``: with "reached",
    the entry into the goal the hold ran from (``time_to_goal_s`` when the end effector never left
    after its first entry; later when it left and came back).
    """

    seed: int
    reached: bool
    time_to_goal_s: float | None
    min_clearance_m: float | None
    collisions: int
    sim_time_s: float
    periods: int
    wall_s: float
    final_position_error_m: float
    final_orientation_error_rad: float
    end: str
    held_since_s: float | None = None
    self_collisions: int = 0
    min_self_clearance_m: float | None = None

    @property
    def success(self) -> bool:
        """Reached and held the goal (``end == "reached"``) without a single collision, with
        the obstacles or between the robot's own links."""
        return self.reached and self.end == "reached" and self.collisions == 0 and self.self_collisions == 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self) | {"success": self.success}


class GoalHold:
    """Whether the goal has been held ``hold_s`` s of sim time.

    The simulator's ``reached`` is sticky (its ``time_to_goal_s`` is the first entry; a later
    departure does not undo it); its ``at_goal_since_s`` (protocol 1.2) is, while the end
    effector is within the goal's tolerances, the time of its latest entry, checked at every
    physics step. The goal has been held once ``t − at_goal_since ≥ hold_s``: one continuous stay,
    exact however seldom it is read (a departure and return between two polls restarts the hold).
    """

    def __init__(self, hold_s: float):
        if not (math.isfinite(hold_s) and hold_s >= 0):
            raise ConfigError(f"hold_s: expected a duration ≥ 0 s, got {hold_s!r}")
        self.hold_s = float(hold_s)
        self.since: float | None = None  # the entry the goal is held from now (None: outside)

    def update(self, t: float, at_goal_since: float | None) -> bool:
        """One reading at sim time ``t`` (s); ``at_goal_since``: the simulator's latest entry into
        the goal while inside (None: outside). True once the goal has been held ``hold_s``."""
        self.since = None if at_goal_since is None else float(at_goal_since)
        return self.since is not None and t >= self.since + self.hold_s - 1e-12


class EpisodeRunner:
    """Drives lockstep episodes through the simulator's episode control and reads the outcome.

    The controller stays running: every :meth:`run` re-seeds and resets the simulator (the
    controller sees the new state, goal and obstacles and just carries on), then polls the
    metrics until the goal has been held for ``hold_s`` s of sim time, the episode's time is up
    (``max_sim_s`` or the scenario's duration), or ``timeout_s`` wall seconds passed.
    """

    def __init__(self, stack: Stack, duration_s: float, robot: str = "panda", poll_s: float = 0.05):
        """``duration_s``: the scenario's episode length (s of sim time; its metrics stop there)."""
        from idf.robot import load_robot
        from protocol import Topics

        if not (np.isfinite(duration_s) and duration_s > 0):
            raise ConfigError(f"duration_s: expected a positive episode length in s, got {duration_s!r}")
        self.stack, self.duration_s, self.poll_s = stack, float(duration_s), poll_s
        self.robot = load_robot(robot)
        self._goals = Topics(stack.session, keys=stack.keys).goal_subscriber(queue_size=4)

    def close(self) -> None:
        self._goals.close()

    def _errors(self, reply) -> tuple[float, float]:
        """(position m, orientation rad) errors of the reply's state to the latest goal message
        (NaN before either is known)."""
        from idf.sim.scenario import Goal

        goal = self._goals.latest()
        if goal is None or reply.state is None:
            return float("nan"), float("nan")
        g = Goal(np.asarray(goal.position, np.float64),
                 None if goal.position_only else np.asarray(goal.quaternion_xyzw, np.float64))
        return g.errors(self.robot.ee_pose(np.asarray(reply.state.positions, np.float64)))

    def run(self, seed: int | None, hold_s: float = 0.5, max_sim_s: float | None = None, timeout_s: float = 120.0,
            progress: Callable[[object], None] | None = None, progress_every_s: float = 1.0) -> EpisodeResult:
        """One episode with ``seed`` (None: keep the simulator's current randomization)."""
        sim = self.stack.sim
        limit = self.duration_s if max_sim_s is None else min(max_sim_s, self.duration_s)
        if seed is not None:
            sim.set_seed(int(seed))
        t0 = time.monotonic()
        reply = sim.reset()
        next_progress = t0 + progress_every_s
        end = "wall_timeout"
        hold = GoalHold(hold_s)
        while time.monotonic() - t0 < timeout_s:
            time.sleep(self.poll_s)
            self.stack.check_alive()
            reply = sim.metrics(timeout=5.0)
            m = reply.metrics
            if progress is not None and time.monotonic() >= next_progress:
                next_progress += progress_every_s
                progress(m)
            if hold.update(m.sim_time_s, m.at_goal_since_s):
                end = "reached"
                break
            if m.sim_time_s >= limit - 1e-9:
                end = "duration"
                break
        m = reply.metrics
        pos, rot = self._errors(reply)
        return EpisodeResult(
            seed=int(m.seed), reached=bool(m.reached), time_to_goal_s=m.time_to_goal_s,
            min_clearance_m=m.min_clearance_m, collisions=int(m.collision_count), sim_time_s=float(m.sim_time_s),
            periods=int(m.steps), wall_s=time.monotonic() - t0, final_position_error_m=float(pos),
            final_orientation_error_rad=float(rot), end=end, held_since_s=hold.since if end == "reached" else None,
            self_collisions=int(m.self_collision_count), min_self_clearance_m=m.min_self_clearance_m,
        )
