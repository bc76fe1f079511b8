"""CPU affinity for latency-critical processes (``--cpus`` of the server, controllers, simulator).

A query's round trip crosses a handful of threads (the client's, Zenoh's receive and send tasks
on both sides, the server's worker). On a multi-core host, every hand-over to a thread that
sleeps on another, idle core costs a wake-up of that core, and Python then runs on cold caches:
on a 16-core H200 host (bench/results/e2e-trace-gpu-h200.json) the server's decode of a 1 × 1k
query took 150 µs between queries against 17 µs back to back. Keeping a process's threads on one
or two cores (``--cpus 2-3``) turns those hand-overs into switches on a warm core. This is the
usual real-time practice (taskset, isolcpus); the CPUs are the operator's choice.

    pin_process(parse_cpus("2-3"))   # every thread of this process, and those started later
"""

from __future__ import annotations

import argparse
import os

from idf.errors import ConfigError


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


def add_cpu_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``--cpus LIST`` flag (default: no pinning)."""
    parser.add_argument("--cpus", default="", metavar="LIST",
                        help="run this process's threads on these CPUs only, e.g. 2-3 (lower, steadier "
                             "latency; see idf/cpus.py); default: any CPU")
    return parser


def apply_cpu_args(args: argparse.Namespace) -> frozenset[int] | None:
    """Pin this process as ``--cpus`` says (None when not given)."""
    text = getattr(args, "cpus", "") or ""
    return pin_process(parse_cpus(text)) if text.strip() else None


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
