"""``make demo`` end to end (issue 7) and the orchestration helper it stands on.

* The demo as a real subprocess: idf-server, idf-sim and idf-controller qp-ik as separate
  processes over real Zenoh on an isolated loopback rendezvous, a short lockstep episode of the
  Fig. 2 scene; the last stdout line is the JSON summary, the sim applied the controller's
  commands, the recording exists, and no process is left behind.
* Ctrl-C while the stack starts: every child it had started is gone.
* :mod:`services.orchestrate` with tiny ``python -c`` children: SIGINT → SIGTERM → SIGKILL
  escalation, grandchildren killed with the group, children dying with the orchestrator
  (PR_SET_PDEATHSIG), early exits reported with the log tail, the final JSON report read back.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from idf.errors import IdfError
from services.demo import DemoResult
from services.orchestrate import (
    EpisodeResult,
    ServiceError,
    ServiceExited,
    ServiceProcess,
    Stack,
    StackConfig,
)

ROOT = Path(__file__).resolve().parents[1]
SUMMARY_KEYS = {"reached", "time_to_goal_s", "final_position_error_m", "min_true_clearance_m", "collisions", "self_collisions",
                "control_rate_hz", "idf_query_p50_ms", "idf_query_p99_ms"}
pytestmark = pytest.mark.timeout(180)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie still answers kill(0); it is dead for our purpose
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_dead(pids, timeout: float = 10.0) -> list[int]:
    end = time.monotonic() + timeout
    while time.monotonic() < end and any(_pid_alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if _pid_alive(p)]


def _started_pids(stderr: str) -> dict[str, int]:
    return {m[1]: int(m[2]) for m in re.finditer(r"started (\S+) \(pid (\d+)\)", stderr)}


def _fig2_start_position_error() -> float:
    """The end effector's distance (m) to the goal at the start of the nominal fig2 episode."""
    from idf.robot import load_robot
    from idf.sim import load_scenario

    scenario = load_scenario("fig2")
    return scenario.goal.errors(load_robot(scenario.robot).ee_pose(scenario.start))[0]


# ------------------------------------------------------------------------------- the demo
def test_demo_runs_three_processes_over_zenoh_and_prints_the_summary(tmp_path):
    rrd, logs = tmp_path / "demo.rrd", tmp_path / "logs"
    # a short, bounded episode: 0.6 s of sim time (the full reach takes ~2.3 s; `make demo` runs it)
    out = subprocess.run(
        [sys.executable, "-m", "services.demo", "--device", "cpu", "--rrd", str(rrd), "--log-dir", str(logs),
         "--max-sim-time", "0.6", "--hold", "0", "--timeout", "60"],
        cwd=ROOT, capture_output=True, text=True, timeout=170,
    )
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert lines, f"no stdout; stderr:\n{out.stderr[-3000:]}"
    summary = json.loads(lines[-1])
    assert set(summary) == SUMMARY_KEYS
    # 0.6 s is too short to reach the goal 0.7 m away: exit code 1, "not reached", and no collision
    assert out.returncode == 1, out.stderr[-3000:]
    assert summary["reached"] is False and summary["time_to_goal_s"] is None
    assert summary["collisions"] == 0 and summary["self_collisions"] == 0
    assert 0.0 < summary["min_true_clearance_m"] < 0.5
    # it moved towards the goal: the nominal fig2 start (seed None) is 0.700 m from it; 0.6 s of
    # lockstep control closes ~0.09 m of that (final ≈ 0.61 m), so an arm that stands still fails
    start_error = _fig2_start_position_error()
    assert 0.05 < summary["final_position_error_m"] < start_error - 0.05, (summary, start_error)
    assert summary["control_rate_hz"] > 0
    assert 0 < summary["idf_query_p50_ms"] <= summary["idf_query_p99_ms"]
    # the sim applied the controller's commands: ~120 periods of 5 ms, one command each
    sim_log = (logs / "idf-sim.err").read_text()
    stats = re.search(r"stopped: \{'commands': (\d+), 'stale_commands': (\d+)", sim_log)
    assert stats, sim_log[-2000:]
    assert int(stats[1]) >= 100
    report = [json.loads(ln) for ln in (logs / "qp-ik.out").read_text().splitlines() if ln.startswith("{")][-1]
    assert report["counts"]["qp_solves"] >= 100 and report["counts"]["idf_errors"] == 0
    assert report["idf"]["obstacle_pairs"] == "per-sphere"
    assert rrd.stat().st_size > 10_000
    # every process of the stack is gone
    assert set(_started_pids(out.stderr)) == {"idf-server", "idf-sim", "qp-ik"}
    assert _wait_dead(_started_pids(out.stderr).values()) == []


def test_demo_runs_mppi_with_the_heuristic_and_extra_flags_win(tmp_path):
    logs = tmp_path / "logs"
    # `make demo-mppi` (N = 500, H = 30) takes minutes with a CPU server; a smaller MPPI, 0.5 s of sim
    extra = ["--controller-flag=--particles", "--controller-flag=64", "--controller-flag=--horizon",
             "--controller-flag=12"]
    out = subprocess.run(
        [sys.executable, "-m", "services.demo", "--controller", "mppi", "--device", "cpu", "--rrd", "",
         "--log-dir", str(logs), "--max-sim-time", "0.5", "--hold", "0", "--timeout", "120", *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=170,
    )
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert lines, f"no stdout; stderr:\n{out.stderr[-3000:]}"
    summary = json.loads(lines[-1])
    assert set(summary) == SUMMARY_KEYS and out.returncode == 1, out.stderr[-3000:]  # 0.5 s: not there yet
    assert summary["reached"] is False and summary["collisions"] == 0 and summary["self_collisions"] == 0
    # it moved towards the goal (from rest MPPI accelerates gently: ~2 cm in 0.4 s at N = 64)
    assert summary["final_position_error_m"] < _fig2_start_position_error() - 0.005, summary
    assert summary["control_rate_hz"] > 0 and 0 < summary["idf_query_p50_ms"] <= summary["idf_query_p99_ms"]
    report = [json.loads(ln) for ln in (logs / "mppi.out").read_text().splitlines() if ln.startswith("{")][-1]
    assert report["mppi"]["heuristic"] is True and report["mppi"]["device"] == "cpu"
    assert (report["mppi"]["particles"], report["mppi"]["horizon"]) == (64, 12)  # the extra flags won
    assert report["counts"]["iterations"] >= 45 and report["counts"]["idf_errors"] == 0
    assert report["self_collision"]["enabled"] is True
    # lockstep at MPPI's 10 ms: one command per iteration
    stats = re.search(r"stopped: \{'commands': (\d+)", (logs / "idf-sim.err").read_text())
    assert stats and int(stats[1]) >= 45
    assert set(_started_pids(out.stderr)) == {"idf-server", "idf-sim", "mppi"}
    assert _wait_dead(_started_pids(out.stderr).values()) == []


def test_demo_interrupted_while_starting_leaves_no_process(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.demo", "--device", "cpu", "--rrd", "", "--log-dir", str(tmp_path)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    err = ""
    end = time.monotonic() + 90
    while time.monotonic() < end and "started idf-sim" not in err:
        line = proc.stderr.readline()
        if not line:
            break
        err += line
    assert "started idf-sim" in err, err
    proc.send_signal(signal.SIGINT)  # as a terminal Ctrl-C would (children have their own group)
    rest_out, rest_err = proc.communicate(timeout=60)
    err += rest_err
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted" in err
    pids = _started_pids(err)
    assert {"idf-server", "idf-sim"} <= set(pids)
    assert _wait_dead(pids.values()) == []


def test_demo_failure_still_ends_with_a_json_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.demo", "--model", str(tmp_path / "missing.npz")],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    line = json.loads(out.stdout.strip().splitlines()[-1])
    assert SUMMARY_KEYS <= set(line) and line["reached"] is False and "is not a file" in line["error"]


def test_summary_line_from_episode_and_controller_report():
    ep = EpisodeResult(seed=0, reached=True, time_to_goal_s=2.3, min_clearance_m=0.012, collisions=0,
                       sim_time_s=3.3, periods=660, wall_s=12.0, final_position_error_m=1e-4,
                       final_orientation_error_rad=1e-3, end="reached")
    report = {"control_rate_hz": 80.0, "stages": {"idf": {"p50_ms": 5.0, "p99_ms": 9.0}}}
    res = DemoResult(ep, report)
    assert res.success and res.summary() == {
        "reached": True, "time_to_goal_s": 2.3, "final_position_error_m": 1e-4, "min_true_clearance_m": 0.012,
        "collisions": 0, "self_collisions": 0, "control_rate_hz": 80.0, "idf_query_p50_ms": 5.0,
        "idf_query_p99_ms": 9.0}
    collided = DemoResult(dataclasses.replace(ep, collisions=1), {})
    assert not collided.success and collided.summary()["idf_query_p50_ms"] is None
    folded = DemoResult(dataclasses.replace(ep, self_collisions=1), {})
    assert not folded.success and folded.summary()["self_collisions"] == 1


# ------------------------------------------------------------------------------- orchestrate
def _py(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


IGNORES_SIGINT = """
    import signal, sys, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    print("up", flush=True)
    time.sleep(60)
"""
IGNORES_ALL = """
    import signal, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print("up", flush=True)
    time.sleep(60)
"""


def _wait_output(p: ServiceProcess, text: str, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while text not in p.tail() and time.monotonic() < end:
        time.sleep(0.02)
    assert text in p.tail(), p.tail()


def test_stop_escalates_sigint_sigterm_sigkill(tmp_path):
    polite = ServiceProcess("polite", _py("import time\nprint('up', flush=True)\ntime.sleep(60)"), tmp_path)
    stubborn = ServiceProcess("stubborn", _py(IGNORES_SIGINT), tmp_path)
    deaf = ServiceProcess("deaf", _py(IGNORES_ALL), tmp_path)
    for p in (polite, stubborn, deaf):
        _wait_output(p, "up")
    assert polite.stop(grace_s=10) != 0 and "KeyboardInterrupt" in polite.err_path.read_text()
    assert stubborn.stop(grace_s=0.3, term_s=10) == -signal.SIGTERM
    assert deaf.stop(grace_s=0.3, term_s=0.3) == -signal.SIGKILL
    assert not any(p.alive for p in (polite, stubborn, deaf))
    assert (tmp_path / "polite.out").read_text() == "up\n"


def test_stop_reaps_a_process_whose_popen_wait_lock_was_left_held(tmp_path):
    """A SIGINT turned KeyboardInterrupt inside Popen.poll can leave Popen's wait lock held (seen
    once in a clean-clone run: the demo then crashed on TimeoutExpired after its sim had died);
    stop() still reaps the process and returns its exit code."""
    p = ServiceProcess("locked", _py("import time\nprint('up', flush=True)\ntime.sleep(60)"), tmp_path)
    _wait_output(p, "up")
    assert p.proc._waitpid_lock.acquire(False)  # as the interrupted poll() left it
    assert p.stop(grace_s=0.3, term_s=0.3) != 0
    assert not p.alive and _wait_dead([p.pid]) == []


def test_stop_kills_the_process_group_and_children_die_with_the_orchestrator(tmp_path):
    # a child that forks a grandchild (same group) and ignores SIGINT/SIGTERM itself
    p = ServiceProcess("parent", _py("""
        import subprocess, sys, time, signal
        signal.signal(signal.SIGINT, signal.SIG_IGN); signal.signal(signal.SIGTERM, signal.SIG_IGN)
        g = subprocess.Popen([sys.executable, "-c", "import time, signal; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)"])
        print("grandchild", g.pid, flush=True)
        time.sleep(60)
    """), tmp_path)
    _wait_output(p, "grandchild")
    grandchild = int(p.tail().split()[-1])
    p.stop(grace_s=0.2, term_s=0.2)
    assert _wait_dead([p.pid, grandchild]) == []

    # an orchestrator killed with SIGKILL: its child gets SIGTERM from the kernel
    orch = subprocess.run(_py(f"""
        import os, sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from pathlib import Path
        from services.orchestrate import ServiceProcess
        c = ServiceProcess("child", [sys.executable, "-c", "import time; time.sleep(60)"], Path({str(tmp_path)!r}))
        print(c.pid, flush=True)
        os.kill(os.getpid(), 9)
    """), capture_output=True, text=True, timeout=30)
    assert orch.returncode == -signal.SIGKILL
    assert _wait_dead([int(orch.stdout.split()[0])]) == []


def test_stack_reports_early_exit_with_log_tail_and_reads_final_json(tmp_path):
    with Stack(StackConfig(log_dir=tmp_path, namespace="t-orch")) as stack:
        assert stack.endpoint.startswith("tcp/127.0.0.1:") and stack.zenoh_flags == ["--rendezvous", stack.endpoint]
        crash = stack.start("crash", _py("import sys\nprint('boom: bad flag', file=sys.stderr)\nsys.exit(3)"),
                            namespace_flag=False)
        with pytest.raises(ServiceExited, match=r"crash exited with code 3(.|\n)*boom: bad flag"):
            stack.wait_until(lambda: False, timeout=20, what="never", watch=["crash"])
        stack.stop("crash")
        reporter = stack.start("reporter", _py("""
            import json, os, sys
            print("not json"); print(json.dumps({"event": "final", "rdv": os.environ["IDF_ZENOH_RENDEZVOUS"],
                                                 "argv": sys.argv[1:]}))
        """), namespace_flag=True)
        reporter.proc.wait(timeout=20)
        reporter.stop()
        final = reporter.last_json()
        assert final["event"] == "final" and final["rdv"] == stack.endpoint
        assert final["argv"] == ["--rendezvous", stack.endpoint, "--namespace", "t-orch"]
        with pytest.raises(ServiceError, match="never: not ready within 0.2 s"):
            stack.wait_until(lambda: False, timeout=0.2, what="never")
        stack.check_alive()  # stopped services are not "exited early"
    assert isinstance(ServiceError("x"), IdfError)


def test_config_errors_name_the_argument(tmp_path):
    from idf.errors import ConfigError
    from services.demo import DemoConfig

    with pytest.raises(ConfigError, match="rendezvous: expected an endpoint"):
        StackConfig(rendezvous="7447")
    with pytest.raises(ConfigError, match="name: expected a file-name-safe"):
        ServiceProcess("a/b", ["true"], tmp_path)
    with pytest.raises(ConfigError, match="hold_s: expected a time ≥ 0 s, got -1"):
        DemoConfig(hold_s=-1.0)
    with pytest.raises(ConfigError, match="model: 'nope.npz' is not a file"):
        DemoConfig(model="nope.npz")
    with pytest.raises(ConfigError, match="controller: 'rrt', expected one of"):
        DemoConfig(controller="rrt")
    cfg = DemoConfig(controller="mppi", device="cpu", extra_flags=("--particles", "64"))
    assert cfg.timeout_s == 900.0 and cfg.controller_flags[-2:] == ("--particles", "64")
    assert ("--device", "cpu") == cfg.controller_flags[cfg.controller_flags.index("--device"):][:2]
    assert DemoConfig().timeout_s == 240.0 and "--heuristic" not in DemoConfig().controller_flags


# ------------------------------------------------------------------------------- the demo's QP-IK flags
def test_per_sphere_pairs_constrain_every_link_and_sphere():
    """``--obstacle-pairs per-sphere`` (what the demo runs): one pair per (sphere, link), as in
    eq. (2), plus per link the closest cloud point; checked against the analytic sphere field."""
    import numpy as np

    from idf.robot import load_robot
    from protocol import Goal, JointState, ObstacleSet, PointCloud, Spheres
    from services.controller.common import obstacle_points
    from services.controller.qp_ik import QpIkController, QpIkServiceConfig
    from tests.test_qp_ik import READY, SphereField

    robot = load_robot("panda")
    field = SphereField(robot)

    class GridField:  # the grid query as one min query per point
        def min_distances(self, q, points, radii=None, gradients=True):
            return field.min_distances(q, points, radii)

        def grid_distances(self, q, points, radii=None, gradients=True):
            mds = [field.min_distances(q, points[i:i + 1], None if radii is None else radii[i:i + 1])
                   for i in range(len(points))]
            return np.stack([m.distances for m in mds], 1), np.stack([m.gradients for m in mds], 1)

    ee = robot.ee_pose(READY)[:3, 3]
    obs = ObstacleSet(spheres=Spheres(centers=np.array([ee + [0, 0.15, 0], ee + [0, -0.15, 0.05]]),
                                      radii=np.array([0.05, 0.04]), velocities=np.array([[0, 0, 0.2], [0, 0, 0]])),
                      clouds=(PointCloud(points=ee + np.array([[0.2, 0, 0], [0.25, 0.05, 0], [0.3, 0, -0.1]])),))
    pts, radii, vel = obstacle_points(obs)
    speeds = np.linalg.norm(vel, axis=1)
    ctrl = QpIkController(robot, QpIkServiceConfig(obstacle_pairs="per-sphere"), GridField())
    pairs = ctrl._per_sphere_pairs(READY, obs, pts, radii, speeds)
    k = len(SphereField.LINKS)
    assert len(pairs) == 3 * k
    for s in range(2):
        alone = field.min_distances(READY[None], pts[s:s + 1], radii[s:s + 1])
        rows = pairs.obstacles == s
        np.testing.assert_array_equal(pairs.links[rows], np.arange(k))
        np.testing.assert_allclose(pairs.distances[rows], alone.distances[0])
        np.testing.assert_allclose(pairs.gradients[rows], alone.gradients[0])
        np.testing.assert_allclose(pairs.speeds[rows], [0.2, 0.0][s])
    cloud = field.min_distances(READY[None], pts[2:], radii[2:])
    rows = pairs.obstacles >= 2
    np.testing.assert_allclose(pairs.distances[rows], cloud.distances[0])
    np.testing.assert_array_equal(pairs.obstacles[rows], cloud.argmin[0] + 2)

    ctrl.set_goal(Goal(position=ee + [0.05, 0, 0], position_only=True))
    v = ctrl.tick(JointState(positions=READY, velocities=np.zeros(7), sequence=1), True, obs)
    assert np.all(np.isfinite(v)) and np.abs(v).max() > 0
    assert ctrl.report()["idf"]["obstacle_pairs"] == "per-sphere" and ctrl.counts["idf_errors"] == 0

    from idf.errors import ConfigError
    with pytest.raises(ConfigError, match="obstacle_pairs: 'all' unknown"):
        QpIkServiceConfig(obstacle_pairs="all")
    # per-sphere pairs through the pipelined provider (grid queries overlapped with the solve)
    from services.controller.common import PipelinedProvider

    # a stopped clock: answers of age 0, so no speed × age discount (tested with the controller
    # service) — what is left is the first-order correction in q
    pipe = PipelinedProvider(GridField(), max_age_s=1.0, timeout_s=1.0, now=lambda: 0.0)
    piped = QpIkController(robot, QpIkServiceConfig(obstacle_pairs="per-sphere", idf_pipeline=True), pipe)
    first = piped._per_sphere_pairs(READY, obs, pts, radii, speeds)  # waits for its own answers
    assert pipe.blocked == 2  # the grid query (spheres) and the min query (cloud) each waited once
    np.testing.assert_allclose(first.distances, pairs.distances)
    moved = READY + 0.002
    second = piped._per_sphere_pairs(moved, obs, pts, radii, speeds)  # previous answers, to first order
    assert pipe.blocked == 2 and pipe.last_age_s == 0.0  # answered from READY's answers, without waiting
    # exactly READY's answers moved along their gradients (gradients kept): a fresh answer for
    # `moved` differs from this by ~1e-5 m (the second-order term)
    np.testing.assert_array_equal(second.gradients, first.gradients)
    np.testing.assert_array_equal(second.obstacles, first.obstacles)
    np.testing.assert_allclose(second.distances, first.distances + first.gradients @ (moved - READY),
                               rtol=0, atol=1e-12)
    exact = ctrl._per_sphere_pairs(moved, obs, pts, radii, speeds)
    err = np.abs(second.distances - exact.distances).max()
    assert err < 1e-4 and err < 0.2 * np.abs(exact.distances - pairs.distances).max()
    pipe.close()


def _lockstep_states(log_dir: Path, periods: int) -> dict[int, tuple]:
    """(positions, velocities, stamp) of every state the simulator published in the first
    ``periods`` lockstep periods of the nominal fig2 scene driven by QP-IK, as real processes."""
    from protocol import Topics
    from services.demo import CONTROL_PERIOD_S, QP_IK_FLAGS
    from services.orchestrate import SINGLE_THREAD_ENV, controller_argv, idf_server_argv, sim_argv

    states: dict[int, tuple] = {}
    with Stack(StackConfig(log_dir=str(log_dir))) as stack:
        stack.start("idf-server", idf_server_argv(device="cpu"))
        stack.start("idf-sim", sim_argv("--scenario", "fig2", "--clock", "lockstep", "--control-period",
                                        str(CONTROL_PERIOD_S["qp-ik"])), env=SINGLE_THREAD_ENV)
        stack.wait_sim(timeout=120.0)
        stack.wait_server(timeout=300.0)
        sub = Topics(stack.session, keys=stack.keys, dof=7).state_subscriber(
            lambda s: states.setdefault(s.sequence, (s.positions.copy(), s.velocities.copy(), s.stamp_ns)),
            queue_size=1024)
        stack.start("qp-ik", controller_argv("qp-ik", *QP_IK_FLAGS, "--id", f"det-{log_dir.name}"), env=SINGLE_THREAD_ENV)
        stack.wait_until(lambda: len(states) > periods, 120.0, f"{periods} lockstep periods", poll_s=0.05)
        stack.stop("qp-ik")  # lockstep: sim time stops with it
        sub.close()
        report = stack.services["qp-ik"].last_json() or {}
    assert report.get("counts", {}).get("unsynced_states") == 0, report.get("counts")
    first = min(states)
    return {k - first: v for k, v in states.items() if k - first <= periods}


def test_a_lockstep_episode_repeats_bit_for_bit(tmp_path):
    """Two runs of the same lockstep episode (fig2's spheres moving, QP-IK against the CPU
    server, real processes) publish the same states, bit for bit, for 1.5 s of sim time — the
    controller plans each period with the obstacles of that period's state (protocol 1.6's
    ``JointState.obstacles_sequence``): before, ~16 % of the periods used the previous period's
    obstacle set, whichever message Zenoh delivered first, and the runs drifted apart."""
    periods = 300
    a = _lockstep_states(tmp_path / "a", periods)
    b = _lockstep_states(tmp_path / "b", periods)
    assert set(a) == set(b) == set(range(periods + 1))
    moved = np.linalg.norm(a[periods][0] - a[0][0])
    assert moved > 0.05, moved  # the arm went somewhere (rad)
    for k in range(periods + 1):
        (qa, va, ta), (qb, vb, tb) = a[k], b[k]
        assert ta == tb == round(k * 5e6) + a[0][2], (k, ta, tb)
        np.testing.assert_array_equal(qa, qb, err_msg=f"period {k}")
        np.testing.assert_array_equal(va, vb, err_msg=f"period {k}")
