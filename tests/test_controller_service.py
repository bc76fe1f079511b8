"""``idf-controller qp-ik`` as a real process over real Zenoh on loopback.

The test plays the rest of the system: a kinematic "sim" that integrates the commanded
velocities and publishes joint state, a distance queryable (the protocol's server helper over the
analytic sphere field of tests/test_qp_ik.py), obstacles and a goal. Each stack gets its own
rendezvous port and namespace, so tests running side by side do not see each other.
"""

from __future__ import annotations

import json
import signal
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from idf.robot import load_robot
from protocol import (
    DistanceAnswer,
    Goal,
    JointState,
    Keys,
    ObstacleSet,
    ServerInfo,
    Spheres,
    Topics,
    ZenohOptions,
    open_session,
    serve_distance,
)
from services.controller.common import RateLoop, SafeStop, StageTimer, obstacle_points
from tests.test_qp_ik import READY, SphereField
from services.orchestrate import free_port

ROOT = Path(__file__).resolve().parents[1]
DT = 0.005



class Stack:
    """Everything but the controller, in this process."""

    def __init__(self, robot, lockstep: bool = False):
        self.robot, self.lockstep = robot, lockstep
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.namespace = f"test-{uuid.uuid4().hex[:8]}"
        self.keys = Keys("panda", self.namespace)
        self.session = open_session(ZenohOptions(rendezvous=self.endpoint))
        self.topics = Topics(self.session, keys=self.keys)
        self.field = SphereField(robot)
        self.server = None
        self.start_server()
        self.q, self.v, self.seq = READY.copy(), np.zeros(7), 0
        self.lock = threading.Lock()
        self.commands: list[tuple[float, object]] = []
        self.publishing = threading.Event()
        self.publishing.set()
        self.stop = threading.Event()
        self.state_pub = self.topics.state_publisher()
        self.cmd_sub = self.topics.command_subscriber(self._on_command, queue_size=1)
        self.obstacles = self.topics.obstacles_publisher()
        self.goals = self.topics.goal_publisher()
        self.goal, self.obstacle_set = None, None
        self.threads = [threading.Thread(target=self._republish, daemon=True)]
        if not lockstep:
            self.threads.append(threading.Thread(target=self._realtime_sim, daemon=True))
        for t in self.threads:
            t.start()

    # ---------------------------------------------------------------- distance server
    def _handle(self, query):
        md = self.field.min_distances(query.q.astype(np.float64), query.points.astype(np.float64),
                                      None if query.radii is None else query.radii.astype(np.float64))
        return DistanceAnswer(md.distances, md.gradients, md.argmin.astype(np.int64))

    def start_server(self):
        info = ServerInfo(server_id="sphere-field", model_id="analytic", link_names=self.robot.link_names)
        self.server = serve_distance(self.session, self.keys, self._handle, info)

    def stop_server(self):
        self.server.close()
        self.server = None

    # ---------------------------------------------------------------- kinematic sim
    def _publish_state(self):
        self.seq += 1
        self.state_pub.put(JointState(positions=self.q.copy(), velocities=self.v.copy(),
                                      stamp_ns=time.time_ns(), sequence=self.seq))

    def _on_command(self, cmd):
        with self.lock:
            self.commands.append((time.monotonic(), cmd))
            self.v = np.asarray(cmd.values, np.float64)
            if self.lockstep and self.publishing.is_set():  # one period per command
                self.q = self.q + self.v * DT
                self._publish_state()

    def _realtime_sim(self):
        loop = RateLoop(1.0 / DT)
        while not self.stop.is_set():
            with self.lock:
                self.q = self.q + self.v * DT
                if self.publishing.is_set():
                    self._publish_state()
            loop.sleep()

    def _republish(self):
        """Goal and obstacles at 10 Hz, as the simulator does, so a late subscriber gets them."""
        while not self.stop.wait(0.1):
            with self.lock:
                goal, obstacles = self.goal, self.obstacle_set
            if goal is not None:
                self.goals.put(goal)
            if obstacles is not None:
                self.obstacles.put(obstacles)

    def kick(self):
        """Lockstep: the first state (the sim publishes one after a reset)."""
        with self.lock:
            self._publish_state()

    def republish(self):
        """Lockstep: the latest state again, same sequence (what idf-sim does when it heard no
        answer for republish_s)."""
        with self.lock:
            self.state_pub.put(JointState(positions=self.q.copy(), velocities=self.v.copy(),
                                          stamp_ns=time.time_ns(), sequence=self.seq))

    def commands_since(self, t: float) -> list:
        with self.lock:
            return [c for tc, c in self.commands if tc >= t]

    def ee(self) -> np.ndarray:
        with self.lock:
            return self.robot.ee_pose(self.q)[:3, 3]

    def set_goal(self, position):
        with self.lock:
            self.goal = Goal(position=np.asarray(position, float), position_only=True)
        self.goals.put(self.goal)

    def set_spheres(self, centers, radii):
        with self.lock:
            self.obstacle_set = ObstacleSet(spheres=Spheres(centers=np.asarray(centers, float),
                                                            radii=np.asarray(radii, float)))
        self.obstacles.put(self.obstacle_set)

    def controller(self, *extra: str) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "services.controller", "qp-ik", "--namespace", self.namespace,
               "--rendezvous", self.endpoint, "--report-interval", "0.5", *extra]
        return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def close(self):
        self.stop.set()
        for t in self.threads:
            t.join(timeout=2)
        if self.server is not None:
            self.server.close()
        self.session.close()


def _wait(pred, timeout: float, poll: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return pred()


def _stop(proc: subprocess.Popen) -> tuple[dict, str]:
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err[-3000:]
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    return json.loads(lines[-1]), err


@pytest.fixture(scope="module")
def robot():
    return load_robot("panda")


def test_realtime_commands_reach_goal_and_safe_stop_on_stale_inputs(robot):
    stack = Stack(robot)
    proc = stack.controller("--rate-hz", "200", "--state-timeout", "0.05", "--idf-timeout", "0.05")
    try:
        p0 = robot.ee_pose(READY)[:3, 3]
        side = p0 + np.array([0.0, 0.3, 0.0])  # an obstacle off the path: queried, not blocking
        stack.set_spheres(side[None], [0.05])
        goal = p0 + np.array([0.10, 0.0, -0.05])
        stack.set_goal(goal)
        assert _wait(lambda: np.linalg.norm(stack.ee() - goal) < 0.01, 30.0), "never reached the goal"
        recent = stack.commands_since(time.monotonic() - 0.2)
        assert len(recent) > 5
        seqs = [c.state_sequence for c in recent]
        assert all(s > 0 for s in seqs) and seqs == sorted(seqs)  # commands answer fresh states

        # the state stops: zero commands after the timeout, still at the control rate
        stack.set_goal(p0)
        assert _wait(lambda: np.abs(stack.commands_since(time.monotonic() - 0.05)[-1].values).max() > 0.01, 5.0)
        stack.publishing.clear()
        t_stop = time.monotonic()
        time.sleep(0.4)
        late = stack.commands_since(t_stop + 0.05 + 0.1)
        assert len(late) > 10, "the controller must keep publishing while safe-stopped"
        assert all(np.all(c.values == 0.0) for c in late)

        # the state comes back: motion resumes
        stack.publishing.set()
        assert _wait(lambda: np.abs(stack.commands_since(time.monotonic() - 0.05)[-1].values).max() > 0.01, 5.0)

        # the distance server goes away: safe stop; it comes back: resume
        stack.set_goal(goal)
        stack.stop_server()
        t_stop = time.monotonic()
        time.sleep(0.4)
        late = stack.commands_since(t_stop + 0.15)
        assert late and all(np.all(c.values == 0.0) for c in late)
        stack.start_server()
        assert _wait(lambda: np.abs(stack.commands_since(time.monotonic() - 0.05)[-1].values).max() > 0.01, 10.0)

        # an obstacle message no one can decode: the scene is unknown, so safe stop (whatever
        # --obstacle-timeout says, here unset) until a valid one arrives, not the old set kept
        with stack.lock:
            stack.obstacle_set = None  # (the 10 Hz re-publish would overwrite it)
        stack.session.put(stack.keys.obstacles, b"not an obstacle set")
        t_stop = time.monotonic()
        time.sleep(0.4)
        late = stack.commands_since(t_stop + 0.1)
        assert late and all(np.all(c.values == 0.0) for c in late)
        stack.set_spheres(side[None], [0.05])
        assert _wait(lambda: np.abs(stack.commands_since(time.monotonic() - 0.05)[-1].values).max() > 0.01, 10.0)
    finally:
        report, err = _stop(proc)
        stack.close()
    assert report["event"] == "final" and report["controller"] == "qp-ik"
    assert report["control_rate_hz"] > 0 and report["commands"] > 100
    for stage in ("state", "idf", "qp", "publish", "tick"):
        st = report["stages"][stage]
        assert st["count"] > 0 and 0 < st["p50_ms"] <= st["p99_ms"], (stage, st)
    reasons = report["safe_stop"]["ticks_by_reason"]
    assert reasons.get("state_stale", 0) > 0 and reasons.get("idf_unavailable", 0) > 0
    assert reasons.get("obstacles_stale", 0) > 0 and report["obstacles_rejected"] == 1
    assert report["safe_stop"]["stops"] >= 3 and not report["safe_stop"]["stopped"]
    assert report["counts"]["qp_failures"] == 0
    assert "safe-stop" in err and "resumed" in err and "obstacles rejected" in err


def _lockstep_until_stopped(stack, robot, commands: int) -> None:
    """A goal 7 cm off, the first state, ``commands`` lockstep answers; then the "sim" stops."""
    stack.set_goal(robot.ee_pose(READY)[:3, 3] + np.array([0.05, 0.05, 0.0]))
    time.sleep(0.5)
    stack.kick()
    assert _wait(lambda: len(stack.commands_since(0)) > commands, 30.0)
    stack.publishing.clear()


def test_lockstep_one_command_per_state(robot):
    stack = Stack(robot, lockstep=True)
    proc = stack.controller("--clock", "lockstep", "--dt", str(DT), "--state-timeout", "0.5")
    try:
        _lockstep_until_stopped(stack, robot, 100)  # then the "sim" stops answering
        time.sleep(0.1)
        with stack.lock:
            cmds = [c for _, c in stack.commands]
            n_states = stack.seq
        answered = [c.state_sequence for c in cmds if c.state_sequence > 0]
        # every state got exactly one answer (the last one may still be in flight)
        assert answered == sorted(set(answered))
        assert n_states - 1 <= len(set(answered)) <= n_states
        t_stop = time.monotonic()
        time.sleep(0.8)
        late = stack.commands_since(t_stop)
        assert late and all(np.all(c.values == 0.0) for c in late)  # stale: zero, unsticking a lost state
    finally:
        report, _ = _stop(proc)
        stack.close()
    assert report["clock"] == "lockstep" and report["rate_hz_target"] is None
    assert report["safe_stop"]["ticks_by_reason"].get("state_stale", 0) > 0


def test_lockstep_a_republished_state_gets_the_same_answer_again(robot):
    """idf-sim re-publishes an unanswered lockstep state with its sequence: the controller
    answers it again with the command it already sent for that state, without a new iteration
    (which would advance its own state and make a run unrepeatable)."""
    stack = Stack(robot, lockstep=True)
    proc = stack.controller("--clock", "lockstep", "--dt", str(DT), "--state-timeout", "2.0")
    try:
        _lockstep_until_stopped(stack, robot, 50)  # then the "sim" stops advancing
        time.sleep(0.3)
        with stack.lock:
            last = stack.seq
        first = [c for c in stack.commands_since(0) if c.state_sequence == last]
        assert len(first) == 1 and np.any(first[0].values != 0.0)
        for _ in range(3):
            stack.republish()
            time.sleep(0.1)
        again = [c for c in stack.commands_since(0) if c.state_sequence == last]
        assert len(again) == 4, len(again)
        for c in again[1:]:
            np.testing.assert_array_equal(c.values, first[0].values)
            assert c.mode == first[0].mode and c.stamp_ns == first[0].stamp_ns and c.sequence > first[0].sequence
    finally:
        report, _ = _stop(proc)
        stack.close()
    assert report["counts"]["repeated_answers"] == 3


def test_cli_rejects_bad_flags():
    out = subprocess.run([sys.executable, "-m", "services.controller", "qp-ik", "--rate-hz", "50"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "rate_hz: expected ≥ 200" in out.stderr
    out = subprocess.run([sys.executable, "-m", "services.controller", "nope"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "unknown controller 'nope'" in out.stderr
    for kind, flag in (("qp-ik", "--report-file"), ("mppi", "--report-file"), ("mppi", "--iteration-log")):
        out = subprocess.run([sys.executable, "-m", "services.controller", kind, "--device", "cpu", flag,
                              "/nonexistent-dir/r.json"] if kind == "mppi" else
                             [sys.executable, "-m", "services.controller", kind, flag, "/nonexistent-dir/r.json"],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        # refused at start (it was a traceback at exit, the report lost)
        assert out.returncode == 2 and f"{flag}: cannot write '/nonexistent-dir/r.json'" in out.stderr, out.stderr
        assert "Traceback" not in out.stderr


def test_report_file_holds_the_final_report(tmp_path):
    """A controller with no peers (isolated rendezvous, its own namespace) runs its --duration in
    safe stop and writes the final report it prints to --report-file."""
    from services.orchestrate import free_port

    path = tmp_path / "r.json"
    out = subprocess.run([sys.executable, "-m", "services.controller", "qp-ik", "--namespace", f"rep{os.getpid()}",
                          "--rendezvous", f"tcp/127.0.0.1:{free_port()}", "--duration", "0.3",
                          "--report-file", str(path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    printed = json.loads([ln for ln in out.stdout.splitlines() if ln.strip()][-1])
    written = json.loads(path.read_text())
    assert written == printed and written["event"] == "final" and written["safe_stop"]["ticks_by_reason"]["state_stale"] > 0


# ------------------------------------------------------------------------------- loop utilities
def test_safe_stop_state_machine_counts_transitions():
    clock = iter(np.arange(0.0, 100.0, 0.5))
    msgs = []
    s = SafeStop(log=msgs.append, now=lambda: next(clock))
    assert not s.update(set())
    assert s.update({"state_stale"}) and s.update({"state_stale", "idf_unavailable"})
    assert not s.update(set())
    assert s.summary()["stops"] == 1 and s.summary()["ticks_by_reason"] == {"state_stale": 2, "idf_unavailable": 1}
    assert s.summary()["stopped_s"] == pytest.approx(1.0)
    assert msgs[0].startswith("safe-stop") and msgs[-1].startswith("resumed")


def test_rate_loop_skips_missed_deadlines_instead_of_bursting():
    t = [0.0]
    loop = RateLoop(100.0, now=lambda: t[0])
    t[0] = 0.035  # 3.5 periods late
    loop.sleep()
    assert loop.overruns == 1 and loop.skipped == 2
    assert loop.next_deadline == pytest.approx(0.04)  # the next grid point after now, not a burst


def test_stage_timer_and_obstacle_points():
    timer = StageTimer(window=4)
    for v in (0.001, 0.002, 0.003, 0.004, 0.005):
        timer.record("qp", v)
    s = timer.summary()["qp"]
    assert s["count"] == 5 and s["mean_ms"] == pytest.approx(3.0) and s["max_ms"] == pytest.approx(5.0)
    from protocol import PointCloud
    obs = ObstacleSet(spheres=Spheres(centers=np.zeros((2, 3)), radii=np.array([0.1, 0.2]),
                                      velocities=np.array([[0.0, 0.3, 0.4], [0.0, 0.0, 0.0]])),
                      clouds=(PointCloud(points=np.ones((3, 3))),))
    pts, radii, vel = obstacle_points(obs)
    assert pts.shape == vel.shape == (5, 3) and radii.tolist() == [0.1, 0.2, 0, 0, 0]
    np.testing.assert_allclose(vel[:2], [[0.0, 0.3, 0.4], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(np.linalg.norm(vel, axis=1), [0.5, 0, 0, 0, 0])  # QP-IK's speed bounds
    assert not vel[2:].any()  # the cloud points: static
    still = ObstacleSet(spheres=Spheres(centers=np.zeros((2, 3)), radii=[0.05, 0.1]))  # no velocities given
    assert obstacle_points(still)[2].shape == (2, 3) and not obstacle_points(still)[2].any()
    assert obstacle_points(None)[2].shape == (0, 3)


class _Slow:
    """A provider with a round trip: the analytic field behind a delay (or an error)."""

    def __init__(self, field, delay_s, fail=False):
        self.field, self.delay_s, self.fail, self.calls = field, delay_s, fail, 0

    def min_distances(self, q, points, radii=None, gradients=True):
        self.calls += 1
        time.sleep(self.delay_s)
        if self.fail:
            from protocol import UnavailableError
            raise UnavailableError("no server")
        return self.field.min_distances(q, points, radii)


def test_pipelined_provider_answers_previous_query_to_first_order(robot):
    from services.controller.common import PipelinedProvider

    field = SphereField(robot)
    pts, radii = np.array([[0.5, 0.2, 0.5], [0.3, -0.3, 0.6]]), np.array([0.05, 0.05])
    pipe = PipelinedProvider(_Slow(field, 0.01), max_age_s=1.0, timeout_s=1.0)
    q0 = READY.copy()
    first = pipe.min_distances(q0[None], pts, radii)  # nothing earlier: waits for its own answer
    np.testing.assert_allclose(first.distances, field.min_distances(q0, pts, radii).distances)
    assert pipe.blocked == 1
    q1 = q0 + 0.002
    second = pipe.min_distances(q1[None], pts, radii)  # answer for q0, moved to q1
    exact0, exact1 = field.min_distances(q0, pts, radii), field.min_distances(q1, pts, radii)
    assert pipe.blocked == 1
    err = np.abs(second.distances - exact1.distances).max()
    assert err < 1e-4 and err < 0.2 * np.abs(exact0.distances - exact1.distances).max()
    pipe.close()

    failing = PipelinedProvider(_Slow(field, 0.0, fail=True), max_age_s=1.0, timeout_s=0.5)
    with pytest.raises(Exception, match="no server"):
        failing.min_distances(q0[None], pts, radii)
    failing.close()


@pytest.mark.parametrize("pairs_mode", ["closest", "per-sphere"])
def test_qp_ik_discounts_pipelined_answer_age_by_obstacle_speed(robot, pairs_mode, monkeypatch):
    """An answer asked ``last_age_s`` ago (PipelinedProvider): every pair's clearance is reduced by
    its obstacle's speed × that age before the QP sees it, with either way of pairing."""
    import services.controller.qp_ik as qp_mod
    from idf.control.provider import MinDistances
    from services.controller.qp_ik import QpIkController, QpIkServiceConfig

    K, dof = robot.num_links, robot.dof

    class Aged:
        last_age_s = 0.015

        def min_distances(self, q, pts, radii=None, gradients=True):
            return MinDistances(np.full((1, K), 0.1), np.zeros((1, K), int), np.full((1, K, dof), 0.01))

        def grid_distances(self, q, pts, radii=None, gradients=True):
            return np.full((1, len(pts), K), 0.1), np.full((1, len(pts), K, dof), 0.01)

    seen = {}
    solve = qp_mod.solve_qp_ik

    def spy(robot_, q, goal, cfg, pairs, **kw):
        seen["d"] = pairs.distances.copy()
        return solve(robot_, q, goal, cfg, pairs, **kw)

    monkeypatch.setattr(qp_mod, "solve_qp_ik", spy)
    ctrl = QpIkController(robot, QpIkServiceConfig(obstacle_pairs=pairs_mode), Aged())
    ctrl.set_goal(Goal(position=robot.ee_pose(READY)[:3, 3] + np.array([0.1, 0.0, 0.0]), position_only=True))
    obstacles = ObstacleSet(spheres=Spheres(centers=[[0.4, 0.0, 0.4]], radii=[0.05], velocities=[[0.0, 0.0, 1.0]]))
    ctrl.tick(JointState(positions=READY, velocities=np.zeros(dof), sequence=1), True, obstacles)
    np.testing.assert_allclose(seen["d"], 0.1 - 1.0 * 0.015)


@pytest.mark.parametrize("self_collision", [True, False])
def test_qp_ik_controller_keeps_the_arm_off_itself(robot, self_collision):
    """The controller's own self-collision rows (no query: computed in the controller) keep the
    arm the margin away from itself on a goal beside the base; --no-self-collision goes through."""
    from idf.self_collision import SelfCollisionCheck
    from services.controller.qp_ik import QpIkController, QpIkServiceConfig

    ctrl = QpIkController(robot, QpIkServiceConfig(self_collision=self_collision, dt_s=0.005), provider=None)
    ctrl.set_goal(Goal(position=np.array([-0.1, 0.1, 0.2]), position_only=True))
    check = SelfCollisionCheck(robot.copy())
    q, v, closest = READY.copy(), np.zeros(7), np.inf
    for _ in range(800):
        v = ctrl.tick(JointState(positions=q, velocities=v), True, ObstacleSet())
        q = q + v * 0.005
        closest = min(closest, check.evaluate(q).minimum)
    report = ctrl.report()
    assert report["goal"]["position_error_m"] < 0.01
    if self_collision:
        assert closest >= 0.02 - 1e-3 and report["self_collision"]["min_clearance_m"] >= 0.02 - 1e-3
        assert "self" in report["stages"]
    else:
        assert closest < 0.0 and report["self_collision"] == {"enabled": False, "influence_m": 0.1,
                                                              "last_rows": 0, "min_clearance_m": None}


def test_qp_ik_cli_self_collision_flags():
    import argparse

    from idf.errors import ConfigError
    from services.controller.qp_ik import add_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = config_from_args(p.parse_args(["--no-self-collision", "--self-influence", "0.05"]))
    assert cfg.self_collision is False and cfg.self_influence_m == 0.05
    assert config_from_args(p.parse_args([])).self_collision is True
    with pytest.raises(ConfigError, match="self_influence_m"):
        config_from_args(p.parse_args(["--self-influence", "0.01"]))  # inside the 2 cm margin
