"""CPU affinity for latency-critical processes (``--cpus`` / ``--keep-warm`` of the server,
controllers and simulator; docs/latency.md).

A query's round trip crosses a handful of threads (the client's, Zenoh's receive and send tasks
on both sides, the server's worker). On a multi-core host, every hand-over to a thread that
sleeps on another, idle core costs a wake-up of that core, and Python then runs on cold caches:
on a 16-vCPU H200 host (bench/results/e2e-trace-gpu-h200-unpinned.json) the server's decode of a
1 × 1k query took 150 µs inside the round trip against 17 µs back to back. Keeping a process's
threads on one or two cores (``--cpus 2-3``) turns those hand-overs into switches on a warm core
(raw Zenoh round trip 0.36 → 0.15 ms there); :class:`KeepWarm` keeps the cores from halting at
all. This is the usual real-time practice (taskset, isolcpus, idle=poll); the CPUs are the
operator's choice.

    pin_process(parse_cpus("2-3"))   # every thread of this process, and those started later
    KeepWarm({2, 3})                 # idle-priority spinners: the cores never halt
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import os
import subprocess
import sys
import time
from typing import Iterator

from idf.errors import ConfigError

# One spinner process per CPU: idle priority (any other thread preempts it at once), pinned, and
# killed by the kernel when its parent dies (PR_SET_PDEATHSIG = 1, SIGKILL = 9).
_SPINNER = """import ctypes, os, sys
libc = ctypes.CDLL(None)
libc.prctl(1, 9)
if os.getppid() != int(sys.argv[2]):
    sys.exit(0)
os.sched_setaffinity(0, {int(sys.argv[1])})
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
while True:
    pass
"""


MAX_CPUS = 8192  # Linux's largest NR_CPUS


def parse_cpus(text: str) -> frozenset[int]:
    """A Linux CPU list ("3", "2-3", "0,4-5") → the set of CPU indices; ConfigError if malformed."""
    cpus: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        lo, dash, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if dash else int(lo)
        except ValueError:
            raise ConfigError(f"--cpus: cannot read {text!r}, expected a CPU list like 2-3 or 0,4-5") from None
        if a < 0 or b < a:
            raise ConfigError(f"--cpus: bad range {part!r} in {text!r} (expected 0 ≤ first ≤ last)")
        if b >= MAX_CPUS:  # before building the set: "0-100000000000" must not exhaust memory
            raise ConfigError(f"--cpus: CPU {b} in {text!r} is beyond any machine (Linux numbers at most "
                              f"{MAX_CPUS} CPUs)")
        cpus.update(range(a, b + 1))
    return frozenset(cpus)


def available_cpus() -> frozenset[int]:
    """CPUs the calling thread may run on now (its affinity)."""
    if hasattr(os, "sched_getaffinity"):
        return frozenset(os.sched_getaffinity(0))
    return frozenset(range(os.cpu_count() or 1))


def online_cpus() -> frozenset[int]:
    """CPUs of this machine that are online (what a process may be pinned to, cgroups aside)."""
    try:
        with open("/sys/devices/system/cpu/online") as f:
            return parse_cpus(f.read().strip())
    except (OSError, ConfigError):
        return frozenset(range(os.cpu_count() or 1))


def pin_process(cpus: frozenset[int] | set[int]) -> frozenset[int]:
    """Restrict every thread of this process to ``cpus`` (threads started later inherit it from
    their creator); returns the set applied. ConfigError for an empty set, CPUs this process may
    not use (offline, or outside the process's cgroup), or a platform without per-thread affinity."""
    cpus = frozenset(cpus)
    if not cpus:
        raise ConfigError("--cpus: no CPU given")
    if not hasattr(os, "sched_setaffinity") or not os.path.isdir("/proc/self/task"):
        raise ConfigError("--cpus: CPU affinity is only supported on Linux")
    online = online_cpus()
    if not cpus <= online:
        raise ConfigError(f"--cpus: CPU(s) {format_cpus(cpus - online)} not on this machine (online: {format_cpus(online)})")
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except OSError as exc:  # EINVAL: none of them allowed by the cgroup's cpuset
            raise ConfigError(f"--cpus: cannot run on {format_cpus(cpus)} ({exc.strerror})") from None
    return cpus


class KeepWarm:
    """Idle-priority spinners keeping ``cpus`` busy, so they never halt between queries.

    A core that halts (even for 1 ms) runs the next query's Python from cold caches: on the 2-core
    CPU VM a query decode took 117 µs after a 1 ms sleep against 21 µs back to back, 31 µs with a
    spinner on the core; a zero-compute server and its client on two cores answered a 1 × 1k
    query in 0.65 ms p50 back to back, 0.37 ms with spinners on both (5 ms gaps between queries:
    1.02 → 0.80 ms).

    Each spinner is a ``SCHED_IDLE`` process (any normal thread preempts it at once) pinned to one
    CPU; the price is those cores at 100 % (power, heat), as with the kernel's ``idle=poll``. The
    spinners stop with :meth:`close`, at exit, or when the thread that started them dies
    (PR_SET_PDEATHSIG): start them from the main thread."""

    def __init__(self, cpus: frozenset[int] | set[int], start_timeout_s: float = 10.0):
        """Start the spinners and wait until each runs at idle priority on its CPU; ConfigError
        (and none left running) if one cannot."""
        self.cpus = frozenset(cpus)
        self.procs = [subprocess.Popen([sys.executable, "-c", _SPINNER, str(cpu), str(os.getpid())],
                                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.PIPE) for cpu in sorted(self.cpus)]
        atexit.register(self.close)
        try:
            for cpu, proc in zip(sorted(self.cpus), self.procs):
                self._wait_ready(cpu, proc, start_timeout_s)
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _wait_ready(cpu: int, proc: subprocess.Popen, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace").strip().splitlines() if proc.stderr else []
                raise ConfigError(f"--keep-warm: the spinner for CPU {cpu} exited ({err[-1] if err else proc.returncode})")
            try:
                if os.sched_getscheduler(proc.pid) == os.SCHED_IDLE and os.sched_getaffinity(proc.pid) == {cpu}:
                    return
            except OSError:  # exiting meanwhile: the next turn reports it
                pass
            if time.monotonic() > deadline:
                raise ConfigError(f"--keep-warm: the spinner for CPU {cpu} did not start within {timeout_s} s")
            time.sleep(0.005)

    def close(self) -> None:
        atexit.unregister(self.close)
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)
            if p.stderr is not None:
                p.stderr.close()

    def __enter__(self) -> "KeepWarm":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def pinned(cpus: str, keep_warm: bool = False) -> Iterator[frozenset[int] | None]:
    """This process pinned to the CPU list ``cpus`` (and kept warm) inside the block, its
    affinity as before afterwards; "" pins nothing (keep_warm needs CPUs)."""
    if not cpus.strip():
        if keep_warm:
            raise ConfigError("--keep-warm needs --cpus (the CPUs to keep busy)")
        yield None
        return
    before = available_cpus()
    applied = pin_process(parse_cpus(cpus))
    try:
        with KeepWarm(applied) if keep_warm else contextlib.nullcontext():
            yield applied
    finally:
        pin_process(before)


def add_cpu_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The process latency flags: ``--cpus LIST``, ``--keep-warm``, ``--switch-interval-ms``
    (defaults: no pinning, Python's own switch interval)."""
    parser.add_argument("--cpus", default="", metavar="LIST",
                        help="run this process's threads on these CPUs only, e.g. 2-3 (lower, steadier "
                             "latency; see idf/cpus.py); default: any CPU")
    parser.add_argument("--keep-warm", action="store_true",
                        help="with --cpus: keep those CPUs busy with an idle-priority spinner each, so they "
                             "never halt between queries (lower latency; those cores run at 100 %%)")
    parser.add_argument("--switch-interval-ms", type=float, default=None, metavar="MS",
                        help="Python's GIL switch interval (default: Python's 5 ms): how long a thread whose reply "
                             "arrived may wait for the GIL while another thread runs Python; shorter helps a "
                             "query thread beside a busy main thread, costs switches otherwise "
                             "(bench/gil_contention.py)")
    return parser


def apply_cpu_args(args: argparse.Namespace) -> frozenset[int] | None:
    """Pin this process as ``--cpus`` says (None when not given); ``--keep-warm`` starts a
    :class:`KeepWarm` on those CPUs for the life of the process; ``--switch-interval-ms`` sets
    :func:`sys.setswitchinterval`."""
    interval = getattr(args, "switch_interval_ms", None)
    if interval is not None:
        if not (0.001 <= interval <= 1000.0):
            raise ConfigError(f"--switch-interval-ms: expected 0.001 to 1000 ms, got {interval}")
        sys.setswitchinterval(interval / 1e3)
    text = getattr(args, "cpus", "") or ""
    if getattr(args, "keep_warm", False) and not text.strip():
        raise ConfigError("--keep-warm needs --cpus (the CPUs to keep busy)")
    if not text.strip():
        return None
    cpus = pin_process(parse_cpus(text))
    if getattr(args, "keep_warm", False):
        KeepWarm(cpus)  # lives until exit (its atexit hook holds it)
    return cpus


def format_cpus(cpus: frozenset[int] | set[int]) -> str:
    """The CPU-list text of a set ({1, 2, 3, 5} → "1-3,5")."""
    out, run = [], []
    for c in sorted(cpus):
        if run and c == run[-1] + 1:
            run.append(c)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [c]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ",".join(out)
