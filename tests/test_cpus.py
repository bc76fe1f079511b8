"""CPU pinning (idf/cpus.py): CPU-list parsing, every thread of the process pinned (those running
before and those started after), clear errors for CPUs the machine lacks, the services' ``--cpus``
flag on a real server process, and the experiment harness's per-stack CPU sets."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from idf.cpus import add_cpu_args, apply_cpu_args, available_cpus, online_cpus, parse_cpus, pin_process, pinned
from idf.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="CPU affinity: Linux only")


def test_cpu_lists_parse_like_linux_and_bad_ones_are_named():
    assert parse_cpus("3") == {3}
    assert parse_cpus("2-4") == {2, 3, 4}
    assert parse_cpus("0, 4-5,7") == {0, 4, 5, 7}
    for bad in ("", "a", "3-1", "-1", "1-", "2,,3", "1.5"):
        with pytest.raises(ConfigError, match="--cpus"):
            parse_cpus(bad)
    # refused before the set is built (this one would need terabytes)
    with pytest.raises(ConfigError, match="CPU 100000000000 in '0-100000000000' is beyond any machine"):
        parse_cpus("0-100000000000")
    assert len(parse_cpus("0-8191")) == 8192


def _affinity_of_every_thread() -> set[frozenset[int]]:
    return {frozenset(os.sched_getaffinity(int(t))) for t in os.listdir("/proc/self/task")}


def test_pinning_covers_running_and_later_threads_and_can_be_undone():
    before = available_cpus()
    target = frozenset({max(online_cpus() & before)})
    started, stop = threading.Event(), threading.Event()
    seen: list[frozenset[int]] = []

    def idle():
        started.set()
        stop.wait(30)

    early = threading.Thread(target=idle, daemon=True)
    early.start()
    assert started.wait(10)
    try:
        assert pin_process(target) == target
        assert _affinity_of_every_thread() == {target}  # the thread that was already running too
        later = threading.Thread(target=lambda: seen.append(frozenset(os.sched_getaffinity(0))))
        later.start()
        later.join(10)
        assert seen == [target]  # inherited
    finally:
        stop.set()
        early.join(10)
        pin_process(before)
    assert available_cpus() == before


def test_cpus_the_machine_lacks_are_refused_clearly():
    missing = max(online_cpus()) + 1
    with pytest.raises(ConfigError, match=rf"CPU\(s\) {missing} not on this machine"):
        pin_process({missing})
    with pytest.raises(ConfigError, match="no CPU"):
        pin_process(set())
    import argparse

    args = add_cpu_args(argparse.ArgumentParser()).parse_args([])
    assert apply_cpu_args(args) is None  # not given: nothing pinned
    before = sys.getswitchinterval()
    try:
        apply_cpu_args(add_cpu_args(argparse.ArgumentParser()).parse_args(["--switch-interval-ms", "0.5"]))
        assert sys.getswitchinterval() == pytest.approx(0.0005)
        with pytest.raises(ConfigError, match="switch-interval-ms"):
            apply_cpu_args(add_cpu_args(argparse.ArgumentParser()).parse_args(["--switch-interval-ms", "0"]))
    finally:
        sys.setswitchinterval(before)


def test_server_process_runs_pinned_and_rejects_a_missing_cpu():
    cpu = max(available_cpus())
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    bad = subprocess.run([sys.executable, "-m", "services.idf_server", "--device", "cpu", "--no-warmup",
                          "--no-rendezvous", "--cpus", str(max(online_cpus()) + 1)],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "not on this machine" in bad.stderr
    proc = subprocess.Popen([sys.executable, "-m", "services.idf_server", "--device", "cpu", "--no-warmup",
                             "--no-rendezvous", "--listen", "tcp/127.0.0.1:0", "--cpus", str(cpu),
                             "--log-level", "WARNING"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.startswith('{"event": "ready"'):
                break
        else:
            pytest.fail(f"the server exited with {proc.wait()} before it was ready")
        tasks = os.listdir(f"/proc/{proc.pid}/task")
        assert len(tasks) > 2  # Zenoh's threads are there
        for t in tasks:
            assert os.sched_getaffinity(int(t)) == {cpu}
    finally:
        proc.terminate()
        proc.wait(30)


def test_experiment_stacks_get_disjoint_cpu_sets(monkeypatch):
    from services.controller import experiments
    from services.controller.experiments import ExperimentConfig

    n = len(online_cpus())
    # on an 8-CPU host (the check reads the module's online_cpus): CPU 0 left to the system,
    # then each stack its own contiguous block
    monkeypatch.setattr(experiments, "online_cpus", lambda: frozenset(range(8)))
    cfg = ExperimentConfig(kind="mppi", jobs=3, cpus_per_stack=2)
    sets = [cfg.stack_cpus(j) for j in range(3)]
    assert sets == ["1-2", "3-4", "5-6"]
    with pytest.raises(ConfigError, match="need CPUs 1-8, this machine has 8"):
        ExperimentConfig(kind="mppi", jobs=4, cpus_per_stack=2)
    monkeypatch.undo()
    if n >= 2:  # the real host (CI: 2 CPUs)
        assert ExperimentConfig(kind="mppi", jobs=1, cpus_per_stack=1).stack_cpus(0) == "1"
    assert ExperimentConfig(kind="mppi").stack_cpus(0) == ""
    with pytest.raises(ConfigError, match="cpus_per_stack"):
        ExperimentConfig(kind="mppi", jobs=n, cpus_per_stack=2)
    with pytest.raises(ConfigError, match="cpus_per_stack"):
        ExperimentConfig(kind="mppi", cpus_per_stack=-1)
    with pytest.raises(ConfigError, match="keep_warm: needs cpus_per_stack"):
        ExperimentConfig(kind="mppi", keep_warm=True)
    assert ExperimentConfig(kind="mppi", cpus_per_stack=1, keep_warm=True).keep_warm


def test_keep_warm_spinners_are_idle_priority_pinned_and_die_with_their_parent():
    import time

    from idf.cpus import KeepWarm

    cpu = max(available_cpus())
    with KeepWarm({cpu}) as warm:  # ready when constructed: idle priority, on its CPU, spinning
        (proc,) = warm.procs
        assert proc.poll() is None
        assert os.sched_getaffinity(proc.pid) == {cpu} and os.sched_getscheduler(proc.pid) == os.SCHED_IDLE
    assert proc.poll() is not None  # closed with the block
    # a parent that dies without cleaning up (no atexit) takes its spinners along
    code = ("import os, sys, time\nfrom idf.cpus import KeepWarm\nk = KeepWarm({%d})\n"
            "print(k.procs[0].pid, flush=True)\ntime.sleep(0.5)\nos._exit(0)\n" % cpu)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 10
    while os.path.exists(f"/proc/{pid}") and _state(pid) != "Z":
        assert time.monotonic() < deadline, "the spinner outlived its parent"
        time.sleep(0.05)
    with pytest.raises(ConfigError, match="--keep-warm needs --cpus"):
        import argparse

        apply_cpu_args(add_cpu_args(argparse.ArgumentParser()).parse_args(["--keep-warm"]))
    with pytest.raises(ConfigError, match="--keep-warm needs --cpus"):
        with pinned("", keep_warm=True):
            pass


def test_pinned_block_restores_the_affinity_and_stops_its_spinners():
    before = available_cpus()
    cpu = max(before)
    with pinned(str(cpu), keep_warm=True) as applied:
        assert applied == {cpu} and _affinity_of_every_thread() == {frozenset({cpu})}
        spinners = [p for p in os.listdir("/proc") if p.isdigit() and _is_spinner(int(p))]
        assert len(spinners) == 1
    assert available_cpus() == before
    assert not [p for p in os.listdir("/proc") if p.isdigit() and _is_spinner(int(p)) and _state(int(p)) != "Z"]


def _is_spinner(pid: int) -> bool:
    """A KeepWarm spinner of this process (argv: python -c CODE CPU PARENT_PID)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().rstrip(b"\0").split(b"\0")
    except OSError:
        return False
    return len(cmd) == 5 and b"SCHED_IDLE" in cmd[2] and cmd[4] == str(os.getpid()).encode()


def _state(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


def test_keep_warm_reports_a_spinner_that_cannot_start():
    from idf.cpus import KeepWarm

    missing = max(online_cpus()) + 1  # the spinner's own sched_setaffinity fails
    with pytest.raises(ConfigError, match=f"spinner for CPU {missing} exited"):
        KeepWarm({missing})
