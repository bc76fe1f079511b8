"""idf-sim as a real process over real Zenoh on loopback: lockstep round trips, episode
control, the watchdog in real time, clean shutdown, and a rerun recording read back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from idf.robot import load_robot
from idf.sim import load_scenario
from protocol import (
    InvalidArgumentError,
    JointCommand,
    Keys,
    SimClient,
    Topics,
    ZenohOptions,
    live,
    open_session,
)
from services.orchestrate import free_port

REPO = Path(__file__).resolve().parents[1]
DT_PERIOD = 0.005  # s, the default lockstep control period
SEED = 3



class SimProcess:
    """``python -m services.sim`` on an explicit loopback endpoint, no rendezvous."""

    def __init__(self, *args: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.namespace = f"test{os.getpid()}x{free_port()}"
        cmd = [sys.executable, "-m", "services.sim", "--no-rendezvous", "--listen", self.endpoint,
               "--namespace", self.namespace, "--log-level", "WARNING", *args]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.session = open_session(ZenohOptions(connect=(self.endpoint,), rendezvous=""))
        self.keys = Keys("panda", self.namespace)
        self.client = SimClient(self.session, keys=self.keys)
        self.topics = Topics(self.session, keys=self.keys)
        deadline = time.monotonic() + 60.0
        while True:  # ready when episode control answers
            if self.proc.poll() is not None:
                raise RuntimeError(f"idf-sim exited early:\n{self.proc.stdout.read()}")
            try:
                self.first = self.client.metrics(timeout=1.0)
                break
            except Exception:  # noqa: BLE001 - not up yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)

    def stop(self, sig: int = signal.SIGINT) -> int:
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=20.0)
        finally:
            self.session.close()


@pytest.fixture(scope="module")
def rrd(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("rerun") / "sim.rrd"


@pytest.fixture(scope="module")
def lockstep(rrd):
    sim = SimProcess("--scenario", "fig2", "--clock", "lockstep", "--seed", str(SEED), "--rerun-save", str(rrd))
    yield sim
    if sim.proc.poll() is None:
        sim.stop()


def _run_episode(sim: SimProcess, commands: list[np.ndarray]) -> np.ndarray:
    """Answer each state with the next velocity command; returns [t, q, qd] per state."""
    states = sim.topics.state_subscriber(queue_size=256)
    pub = sim.topics.command_publisher()
    try:
        reply = sim.client.set_seed(SEED)  # restart the episode; it publishes the first state
        s = states.recv(timeout=5.0)
        while s.sequence != reply.state.sequence:  # skip states of the previous episode
            s = states.recv(timeout=5.0)
        out = [np.concatenate([[s.stamp_ns * 1e-9], s.positions, s.velocities])]
        for n, v in enumerate(commands):
            pub.put(JointCommand(values=v, mode="velocity", sequence=n, state_sequence=s.sequence))
            nxt = states.recv(timeout=5.0)
            while nxt.sequence <= s.sequence:  # an idle re-publish of the same state
                nxt = states.recv(timeout=5.0)
            assert nxt.sequence == s.sequence + 1
            s = nxt
            out.append(np.concatenate([[s.stamp_ns * 1e-9], s.positions, s.velocities]))
        return np.array(out)
    finally:
        states.close()
        pub.close()


def test_lockstep_round_trip_moves_the_robot(lockstep):
    robot = load_robot("panda")
    sc = load_scenario("fig2").randomized(SEED)
    v = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # rad/s on joint 1
    traj = _run_episode(lockstep, [v] * 40)
    t, q, qd = traj[:, 0], traj[:, 1:8], traj[:, 8:]
    assert np.allclose(t, np.arange(len(t)) * DT_PERIOD, atol=1e-9)  # one period per command
    assert np.allclose(q[0], sc.start)
    # Joint 1 ramps at 15 rad/s² to 0.3 rad/s (20 ms), then cruises: analytic position.
    a, t_r = robot.acceleration_limits[0], 0.3 / robot.acceleration_limits[0]
    want = np.where(t <= t_r, 0.5 * a * t * t, 0.5 * a * t_r**2 + 0.3 * (t - t_r))
    assert np.allclose(q[:, 0] - q[0, 0], want, atol=1e-9)
    assert np.allclose(q[:, 1:], q[0, 1:]) and np.allclose(qd[-1], v)


def test_lockstep_is_deterministic_over_zenoh(lockstep):
    rng = np.random.default_rng(0)
    commands = [rng.uniform(-0.5, 0.5, 7) for _ in range(25)]
    a = _run_episode(lockstep, commands)
    b = _run_episode(lockstep, commands)
    assert np.array_equal(a, b)
    metrics = lockstep.client.metrics().metrics
    assert metrics.seed == SEED and metrics.steps == 25 and metrics.sim_time_s == pytest.approx(0.125)


def test_obstacles_and_goal_are_published(lockstep):
    sc = load_scenario("fig2").randomized(SEED)
    obstacles = lockstep.topics.obstacles_subscriber()
    goals = lockstep.topics.goal_subscriber()
    try:
        lockstep.client.set_seed(SEED)
        o, g = obstacles.recv(timeout=5.0), goals.recv(timeout=5.0)
    finally:
        obstacles.close()
        goals.close()
    t = o.stamp_ns * 1e-9
    assert np.allclose(o.spheres.centers, [s.center_at(t) for s in sc.spheres])
    assert np.allclose(o.spheres.radii, [s.radius for s in sc.spheres])
    assert np.allclose(o.spheres.velocities, [s.velocity_at(t) for s in sc.spheres])
    assert np.allclose(g.position, sc.goal.position) and np.allclose(g.quaternion_xyzw, sc.goal.orientation)
    assert g.position_tolerance_m == sc.goal.position_tolerance and not g.position_only


def test_episode_control(lockstep):
    c = lockstep.client
    q = np.array([0.0, -0.3, 0.0, -1.8, 0.0, 1.8, 0.5])
    r = c.reset(q, np.array([0.5, 0, 0, 0, 0, 0, 0]))
    assert np.allclose(r.state.positions, q) and r.metrics.sim_time_s == 0.0
    # A reset holds no command: the moving joint brakes at once, at 15 rad/s² (0.033 s).
    r = c.step(40)
    assert r.metrics.steps == 40 and r.state.stamp_ns == 200_000_000
    assert np.allclose(r.state.velocities, 0.0)
    moved = r.state.positions[0] - q[0]
    assert moved == pytest.approx(0.5**2 / (2 * 15.0), abs=1e-4)
    with pytest.raises(InvalidArgumentError, match="joint 0"):
        c.reset(np.full(7, 4.0))
    with pytest.raises(InvalidArgumentError, match="unknown; expected one of"):
        c.load_scenario("no-such-scene")
    for path in (str(REPO / "services/sim/scenarios/table.toml"), "../scenarios/table"):  # names only, no paths
        with pytest.raises(InvalidArgumentError, match="load_scenario.name"):
            c.load_scenario(path)
    text = (REPO / "services/sim/scenarios/table.toml").read_text().replace('name = "table"', 'name = "mytable"')
    r = c.load_scenario(text=text)
    assert r.metrics.scenario == "mytable" and r.metrics.min_clearance_m > 0
    r = c.load_scenario("fig2")
    assert r.metrics.scenario == "fig2"


def test_metrics_carry_self_collisions_over_zenoh(lockstep):
    """(1.5) A reset into a configuration with two links in contact is counted as a
    self-collision and its clearance (≤ 0) sent; a reset to the scenario's start clears both."""
    from idf.self_collision import SelfCollisionCheck
    from tests.test_self_collision import _colliding

    robot = load_robot()
    folded = _colliding(robot, SelfCollisionCheck(robot), 1, 8)[0]
    c = lockstep.client
    r = c.reset(folded)
    assert r.metrics.self_collision_count == 1 and r.metrics.min_self_clearance_m <= 0.0
    r = c.step(2)
    assert r.metrics.self_collision_count == 1  # one contact, one event
    r = c.reset()
    assert r.metrics.self_collision_count == 0 and r.metrics.min_self_clearance_m > 0.05


def test_metrics_carry_the_goal_stay_over_zenoh(lockstep):
    """at_goal_since_s over the wire: a scene whose goal is the start pose is at the goal from
    t = 0 and stays there while the robot rests; the experiments' hold completes from it; a start
    away from the goal is not at it."""
    from services.orchestrate import GoalHold

    c = lockstep.client
    start = load_scenario("fig2").start
    x, y, z = load_robot().ee_pose(start)[:3, 3]
    text = (f'name = "athome"\nrobot = "panda"\nduration = 5.0\nstart = {list(map(float, start))}\n'
            f"[goal]\nposition = [{x}, {y}, {z}]\nposition_tolerance = 0.01\n")
    try:
        r = c.load_scenario(text=text)
        assert r.metrics.scenario == "athome"
        r = c.reset()
        assert r.metrics.reached and r.metrics.time_to_goal_s == 0.0 and r.metrics.at_goal_since_s == 0.0
        hold = GoalHold(0.5)
        r = c.step(60)  # 0.3 s at rest
        assert r.metrics.at_goal_since_s == 0.0 and not hold.update(r.metrics.sim_time_s, r.metrics.at_goal_since_s)
        r = c.step(60)
        assert r.metrics.sim_time_s == pytest.approx(0.6) and hold.update(r.metrics.sim_time_s, r.metrics.at_goal_since_s)
        q = np.array(start, float)
        q[0] += 0.3  # 0.3 rad about the base: the hand ~15 cm from the goal
        r = c.reset(q)
        assert not r.metrics.reached and r.metrics.at_goal_since_s is None
    finally:
        c.load_scenario("fig2")


def test_lockstep_idle_state_republished_while_metrics_are_polled(lockstep):
    """A controller that joins late (or restarts) mid-episode is started by the idle re-publish;
    episode-control polls (EpisodeRunner reads metrics every 50 ms) must not suppress it."""
    import threading

    lockstep.client.set_seed(SEED)
    time.sleep(0.2)
    states = lockstep.topics.state_subscriber(queue_size=64)
    stop = threading.Event()

    def poll() -> None:
        while not stop.is_set():
            lockstep.client.metrics(timeout=2.0)
            time.sleep(0.05)

    poller = threading.Thread(target=poll)
    poller.start()
    try:
        s = states.recv(timeout=3.0)  # RequestTimeoutError before the fix
        assert s.sequence == lockstep.client.metrics().state.sequence  # the same state, re-published
    finally:
        stop.set()
        poller.join()
        states.close()


def test_lockstep_step_is_bounded(lockstep):
    """A Step beyond MAX_STEP_S of sim time is refused at once instead of freezing the sim thread."""
    t0 = time.monotonic()
    with pytest.raises(InvalidArgumentError, match="step.periods"):
        lockstep.client.step(2**32 - 1, timeout=5.0)
    assert time.monotonic() - t0 < 5.0
    assert lockstep.client.metrics(timeout=2.0).metrics is not None  # still answering
    for bad in (float("inf"), 0.0, True):  # typed errors before anything is sent
        with pytest.raises(InvalidArgumentError, match="timeout"):
            lockstep.client.metrics(timeout=bad)


def _last_episode(store, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(sim times s, values) of a scalar entity's rows in the recording's last episode: rows in
    logging order (their RowIds grow), the episode starting after the last jump back of sim time
    (the module's sim served earlier tests' episodes too)."""
    rows = []
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            col = [n for n in batch.schema.names if n.endswith("Scalars:scalars")][0]
            rows += zip(batch.column("rerun.controls.RowId").to_pylist(), batch.column("sim_time").to_pylist(),
                        (v[0] for v in batch.column(col).to_pylist()))
    rows.sort(key=lambda r: r[0])  # a TUID: big-endian time, then counter
    t = np.array([r[1].total_seconds() for r in rows])
    start = int(np.flatnonzero(np.diff(t) <= 0)[-1]) + 1 if np.any(np.diff(t) <= 0) else 0
    return t[start:], np.array([r[2] for r in rows[start:]])


def test_rerun_recording_and_clean_shutdown(lockstep, rrd):
    from rerun.chunk import RrdReader

    from idf.sim.schedule import joint_reach, obstacle_speed

    v = np.array([0.3, 0, 0.2, 0, 0, 0, 0])
    n_cmd = 120  # 0.6 s of sim time: 18 frames at 30 Hz, the clearance falls by ~5 cm
    _run_episode(lockstep, [v] * n_cmd)
    final = lockstep.client.metrics().metrics
    assert final.sim_time_s == pytest.approx(n_cmd * DT_PERIOD)
    token_key = lockstep.keys
    assert len(live(lockstep.session, token_key, "sim")) == 1
    assert lockstep.stop(signal.SIGTERM) == 0
    store = RrdReader(rrd).stream().collect()
    summary = store.summary()
    robot = load_robot("panda")
    for link in robot.link_names:
        assert f"/world/robot/{link}/" in summary
    for entity in ("/world/obstacles/spheres", "/world/goal", "/metrics/min_clearance", "/metrics/in_collision",
                   "/clearance/hand", "/world/robot_spheres"):
        assert entity in summary, entity
    t, values = _last_episode(store, "/metrics/min_clearance")
    # 30 Hz of sim time: a frame after the episode's first physics step (1 ms), then one at the
    # first step at least 1/30 s after the previous frame
    dt = 1e-3
    assert t[0] == pytest.approx(dt) and t[-1] <= final.sim_time_s + 1e-9
    assert np.all(np.diff(t) >= 1 / 30 - 1e-9) and np.all(np.diff(t) <= 1 / 30 + dt + 1e-9), np.diff(t)
    assert abs(len(values) - 30 * final.sim_time_s) <= 1, len(values)
    # Each frame logs an exact evaluation of the episode, so none is below the episode minimum; the
    # minimum's evaluation is at most a frame interval plus an evaluation interval (check_every =
    # 20 steps) from a logged one, over which the clearance changes at most at the schedule's speed
    # bound (|qd| ≤ |v| here, ramping up to it).
    sc = load_scenario("fig2").randomized(SEED)
    speed = float(joint_reach(robot) @ np.abs(v)) + obstacle_speed(sc.spheres)  # m/s
    gap = speed * (1 / 30 + dt + 20 * dt)
    assert final.min_clearance_m - 1e-9 <= values.min() <= final.min_clearance_m + gap, (values, final.min_clearance_m)
    assert np.ptp(values) > gap  # the series moved more than the allowance: a constant one would fail


def test_realtime_watchdog_and_sigint():
    sim = SimProcess("--scenario", "fig2", "--clock", "realtime", "--command-timeout", "0.1")
    try:
        states = sim.topics.state_subscriber(queue_size=512)
        pub = sim.topics.command_publisher()
        v = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.4, 0.0])
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:  # a 50 Hz controller for 0.5 s
            pub.put(JointCommand(values=v, mode="velocity"))
            time.sleep(0.02)
        moving = states.latest()
        assert moving.velocities[5] > 0.3  # ramped up at 20 rad/s² towards 0.4 rad/s
        time.sleep(1.0)  # the controller "died": the sim must brake within 0.1 + 0.4/20 s
        states.drain()
        stopped = [states.recv(timeout=2.0) for _ in range(3)]
        assert all(np.allclose(s.velocities, 0.0) for s in stopped)
        assert stopped[-1].positions[5] > moving.positions[5]
        assert [s.sequence for s in stopped] == sorted({s.sequence for s in stopped})
        assert stopped[-1].stamp_ns > stopped[0].stamp_ns  # sim time keeps running in real time

        # a command planned before a reset is not applied after it; one answering the new episode is
        first = sim.client.reset().state.sequence
        old = JointCommand(values=v, mode="velocity", state_sequence=moving.sequence)
        for _ in range(10):
            pub.put(old)
            time.sleep(0.02)
        states.drain()
        assert np.allclose(states.recv(timeout=2.0).velocities, 0.0)
        for _ in range(10):
            pub.put(JointCommand(values=v, mode="velocity", state_sequence=first))
            time.sleep(0.02)
        assert states.latest().velocities[5] > 0.1
    finally:
        assert sim.stop(signal.SIGINT) == 0


def test_bad_service_settings_are_refused_at_start(tmp_path):
    """Settings the service would trip over later (the recording opens after the Zenoh session)
    are refused when the config is built, naming the flag; the CLI exits 2 without a traceback."""
    from idf.errors import ConfigError
    from services.sim.service import SimServiceConfig

    for bad in (str(tmp_path / "no-dir" / "x.rrd"), str(tmp_path)):
        with pytest.raises(ConfigError, match="rerun-save: cannot write"):
            SimServiceConfig(rerun_save=bad)
    SimServiceConfig(rerun_save=str(tmp_path / "x.rrd"))  # a new file in an existing directory
    out = subprocess.run([sys.executable, "-m", "services.sim", "--rerun-save", str(tmp_path / "no-dir" / "x.rrd")],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "rerun-save: cannot write" in out.stderr and "Traceback" not in out.stderr
