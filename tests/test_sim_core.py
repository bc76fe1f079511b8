"""The simulator core (idf/sim): integration against analytic trajectories, limits, the command
watchdog, scenarios, exact ground truth against ExactDistance and brute force, the adaptive
check schedule against every-step evaluation, and lockstep determinism. Real pinocchio + coal."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from idf.distances import ExactDistance
from idf.errors import ConfigError, ValidationError
from idf.robot import load_robot
from idf.sim import (
    ClockMode,
    CommandMode,
    GroundTruth,
    IntegratorConfig,
    JointIntegrator,
    JointLimits,
    PointCloudObstacle,
    RealtimePacer,
    Scenario,
    SimConfig,
    Simulator,
    World,
    available_scenarios,
    load_scenario,
)
from idf.sim.schedule import joint_reach

DT = 1e-3
# Mid-range configuration, away from every position limit (rad).
Q_MID = np.array([0.0, -0.3, 0.0, -1.8, 0.0, 1.8, 0.5])


@pytest.fixture(scope="module")
def robot():
    return load_robot("panda")


@pytest.fixture(scope="module")
def exact(robot):
    return ExactDistance(robot)


@pytest.fixture(scope="module")
def limits(robot):
    return JointLimits.of_robot(robot)


def integrator(limits, timeout=10.0) -> JointIntegrator:
    it = JointIntegrator(limits, IntegratorConfig(DT, timeout))
    it.reset(Q_MID)
    return it


# ---------------------------------------------------------------------------------- integration
def test_constant_velocity_is_linear(limits):
    it = integrator(limits)
    v = np.array([0.2, -0.1, 0.3, 0.1, -0.4, 0.2, 0.5])
    it.reset(Q_MID, v)
    for n in range(1, 301):
        it.command("velocity", v)
        it.step()
        assert np.allclose(it.q, Q_MID + v * n * DT, atol=1e-12, rtol=0)
    assert np.allclose(it.qd, v) and np.allclose(it.qdd, 0.0)
    assert it.t == pytest.approx(0.3, abs=1e-12)


def test_velocity_command_is_tracked_through_the_acceleration_limit(limits):
    """From rest, a velocity step ramps at the acceleration limit (no teleport), then cruises:
    q(t) = q0 + ½ a t² until t_r = v/a, then q0 + ½ a t_r² + v (t − t_r)."""
    it = integrator(limits)
    a = limits.acceleration
    t_r = 0.05  # s, a whole number of steps for every joint
    v = a * t_r * np.array([1, -1, 1, 1, -1, 1, -1])
    assert np.all(np.abs(v) < limits.velocity)
    it.command(CommandMode.VELOCITY, v)
    for n in range(1, 201):
        it.step()
        t = n * DT
        s = np.sign(v)
        want = np.where(t <= t_r, 0.5 * a * s * t * t, 0.5 * a * s * t_r**2 + v * (t - t_r))
        assert np.allclose(it.q - Q_MID, want, atol=1e-12, rtol=0), n
        assert np.all(np.abs(it.qdd) <= a * (1 + 1e-12))
    assert np.allclose(it.qd, v)


def test_constant_acceleration_is_quadratic(limits):
    it = integrator(limits)
    acc = np.array([1.0, -0.5, 0.8, 0.6, -1.2, 1.5, -2.0])
    for n in range(1, 401):
        it.command("acceleration", acc)
        it.step()
        t = n * DT
        assert np.allclose(it.q, Q_MID + 0.5 * acc * t * t, atol=1e-12, rtol=0)
        assert np.allclose(it.qd, acc * t, atol=1e-12, rtol=0)


def test_command_limits_are_enforced(limits):
    it = integrator(limits)
    it.command("acceleration", 10.0 * limits.acceleration)  # 10x the limit
    it.step()
    assert np.allclose(it.qdd, limits.acceleration)
    it.command("velocity", -5.0 * limits.velocity)  # 5x the limit
    for _ in range(1000):
        it.step()
        assert np.all(np.abs(it.qd) <= limits.velocity * (1 + 1e-12))
        assert np.all(np.abs(it.qdd) <= limits.acceleration * (1 + 1e-9))
    # After 1 s: a joint beyond its braking distance to the lower limit (v²/2a) runs at -v_max
    # exactly; the others have stopped on the limit (joints 1, 3 and 5 from Q_MID)
    room = it.q - limits.lower
    free = room > limits.velocity**2 / (2 * limits.acceleration)
    assert free.sum() == 4 and not free[[1, 3, 5]].any()
    assert np.allclose(it.qd[free], -limits.velocity[free], atol=1e-12, rtol=0)
    assert np.allclose(it.qd[~free], 0.0, atol=1e-9) and np.allclose(room[~free], 0.0, atol=1e-9)
    for _ in range(2000):  # every joint then ends at rest on its lower limit, never beyond it
        it.step()
        assert np.all(it.q >= limits.lower)
    assert np.allclose(it.q, limits.lower, atol=1e-9, rtol=0) and np.allclose(it.qd, 0.0, atol=1e-9)


@pytest.mark.parametrize("side", ["upper", "lower"])
@pytest.mark.parametrize("mode", ["velocity", "acceleration"])
def test_position_limits_stop_without_overshoot(limits, side, mode):
    """Driven into its limits at full speed, every joint decelerates within its acceleration
    limit, never passes the limit and comes to rest on it."""
    it = integrator(limits)
    sign = 1.0 if side == "upper" else -1.0
    values = sign * (limits.velocity if mode == "velocity" else limits.acceleration)
    bound = limits.upper if side == "upper" else limits.lower
    for _ in range(6000):
        it.command(mode, values)
        it.step()
        assert np.all(it.q <= limits.upper) and np.all(it.q >= limits.lower)
        assert np.all(np.abs(it.qdd) <= limits.acceleration * (1 + 1e-9))
    assert np.allclose(it.q, bound, atol=1e-9)
    assert np.allclose(it.qd, 0.0, atol=1e-9)


def test_reset_refuses_a_velocity_that_cannot_stop_before_a_limit(limits):
    """Reset next to a limit, moving towards it faster than the acceleration limit can stop:
    refused (the first step would otherwise decelerate ~130x beyond the limit); the same speed
    away from the limit, or further from it, is fine."""
    q = Q_MID.copy()
    q[0] = limits.upper[0] - 1e-3
    qd = np.zeros(7)
    qd[0] = 0.9 * limits.velocity[0]
    with pytest.raises(ValidationError, match="qd: joint 0 .* cannot stop"):
        integrator(limits).reset(q, qd)
    it = integrator(limits)
    it.reset(q, -qd)  # away from it
    q[0] = limits.upper[0] - qd[0] ** 2 / (2 * limits.acceleration[0]) - 0.01  # room enough
    it.reset(q, qd)
    for _ in range(400):
        it.step()
        assert np.all(np.abs(it.qdd) <= limits.acceleration * (1 + 1e-9)) and np.all(it.q <= limits.upper)


def test_command_timeout_brakes_to_zero(limits):
    timeout = 0.1
    it = integrator(limits, timeout)
    v = 0.9 * limits.velocity * np.array([1, -1, 1, -1, 1, -1, 1])
    it.reset(Q_MID, v)
    it.command("velocity", v)
    hold = int(round(timeout / DT))
    for _ in range(hold):  # held for the timeout
        assert not it.braking
        it.step()
        assert np.allclose(it.qd, v)
    assert it.braking  # the next step would apply it beyond the timeout
    brake_time = float(np.max(np.abs(v) / limits.acceleration))
    assert it.stopping_time() == pytest.approx(brake_time)
    n = int(np.ceil(brake_time / DT)) + 1
    for k in range(n):
        assert it.braking
        it.step()
        if k < 5:  # decelerating at the acceleration limit
            assert np.allclose(np.abs(it.qdd), limits.acceleration)
    assert np.allclose(it.qd, 0.0, atol=1e-12)
    q_stop = it.q.copy()
    it.step()
    assert np.array_equal(it.q, q_stop)  # stays stopped
    # The braking distance is v²/(2a) per joint (exact integration).
    moved = q_stop - (Q_MID + v * timeout)
    # (the last, partial braking step decelerates less: at most a·dt²/8 shorter)
    assert np.allclose(moved, np.sign(v) * v * v / (2 * limits.acceleration), atol=np.max(limits.acceleration) * DT**2)


def test_no_command_means_standing_still(limits):
    it = integrator(limits)
    it.step()
    assert it.braking and np.array_equal(it.q, Q_MID)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda it: it.command("torque", np.zeros(7)), "mode"),
        (lambda it: it.command("velocity", np.zeros(6)), "command.values"),
        (lambda it: it.command("velocity", [0, 0, np.nan, 0, 0, 0, 0]), "finite"),
        (lambda it: it.reset(np.full(7, 10.0)), "q: joint 0"),
        (lambda it: it.reset(Q_MID, np.full(7, 100.0)), "qd: joint 0"),
    ],
)
def test_bad_input_is_rejected(limits, call, match):
    it = integrator(limits)
    with pytest.raises(ValidationError, match=match):
        call(it)


def test_bad_configs_are_rejected():
    with pytest.raises(ConfigError, match="dt"):
        IntegratorConfig(dt=0.0)
    with pytest.raises(ConfigError, match="control_period"):
        SimConfig(rate_hz=1000.0, control_period=0.0015)
    with pytest.raises(ConfigError, match="check_mode"):
        SimConfig(check_mode="sometimes")
    with pytest.raises(ConfigError, match="clock"):
        ClockMode.parse("sundial")


# ---------------------------------------------------------------------------------- scenarios
def test_shipped_scenarios_load():
    assert {"fig2", "table"} <= set(available_scenarios())
    fig2 = load_scenario("fig2")
    assert len(fig2.spheres) == 2 and all(s.motion == "sinusoid" for s in fig2.spheres)
    table = load_scenario("table")
    assert [c.name for c in table.point_clouds] == ["table", "box"]
    assert np.allclose(table.point_clouds[0].points[:, 2], 0.0)  # the table top
    with pytest.raises(ConfigError, match="unknown; expected one of"):
        load_scenario("no-such-scene")


def _sweep(sphere, duration: float) -> np.ndarray:
    """Every centre a sphere takes (41 samples of its path, base frame, m)."""
    if sphere.motion == "sinusoid":  # centre ± amplitude along the axis, whatever the phase
        return sphere.center + np.linspace(-1, 1, 41)[:, None] * sphere.amplitude * sphere.axis
    return np.array([sphere.center_at(t) for t in np.linspace(0.0, duration, 41)])


@pytest.mark.parametrize("name", [n for n in available_scenarios() if load_scenario(n).spheres])
def test_shipped_scenarios_start_and_goal_are_clear_of_the_spheres(name, exact):
    """Over each sphere's whole sweep (any phase the randomization picks): the start configuration
    keeps ≥ 3 cm of exact (coal) clearance, and every corner of the goal's randomization box keeps
    the tool point ≥ 10 cm from the sphere's surface (room for the hand)."""
    sc = load_scenario(name)
    box = np.asarray(sc.randomize.goal_position) if sc.randomize is not None else np.zeros(3)
    corners = sc.goal.position + np.array(np.meshgrid(*[[-1, 0, 1]] * 3)).reshape(3, -1).T * box
    for sphere in sc.spheres:
        centers = _sweep(sphere, sc.duration)
        start = np.asarray(exact.points(np.asarray(sc.start), centers)) - sphere.radius
        assert start.min() >= 0.03, (sphere.name, start.min())
        goal = np.linalg.norm(corners[:, None] - centers[None], axis=-1) - sphere.radius
        assert goal.min() >= 0.10, (sphere.name, goal.min())


def _scenario(**over) -> dict:
    raw = {
        "name": "t",
        "start": Q_MID.tolist(),
        "goal": {"position": [0.4, 0.0, 0.4]},
        "spheres": [{"center": [0.5, 0.0, 0.5], "radius": 0.05}],
    }
    raw.update(over)
    return raw


@pytest.mark.parametrize(
    "over, match",
    [
        ({"colour": 1}, "unknown keys"),
        ({"goal": None}, r"\[goal\]"),
        ({"spheres": [{"center": [0, 0], "radius": 0.1}]}, r"spheres\[0\].center"),
        ({"spheres": [{"center": [0, 0, 0], "radius": -1}]}, r"spheres\[0\].radius"),
        ({"spheres": [{"center": [0, 0, 0], "radius": 1, "motion": "teleport"}]}, "motion"),
        ({"point_clouds": [{"center": [0, 0, 0], "size": [1, 1, 1], "count": 0}]}, "count"),
        ({"point_clouds": [{"center": [0, 0, 0], "size": [1, 1, 1], "count": 5, "faces": ["up"]}]}, "faces"),
        ({"randomize": {"sphere_frequency": 2.0}}, "sphere_frequency"),
        ({"goal": {"position": [0, 0, 0], "orientation": [0, 0, 0, 0]}}, "orientation"),
        ({"spheres": [{"center": [0, 0, 0], "radius": 1, "motion": "linear", "stop_time": "soon"}]}, "stop_time"),
        ({"spheres": [{"center": [0, 0, 0], "radius": 1, "motion": "linear", "stop_time": -1.0}]}, "stop_time"),
        # beyond what one obstacle message carries: refused here, not published and dropped by every peer
        ({"point_clouds": [{"center": [0, 0, 0], "size": [1, 1, 1], "count": 10**8}]}, "count"),
        ({"point_clouds": [{"center": [0, 0, 0], "size": [1, 1, 1], "count": 2**19}] * 3}, "in all"),
        ({"spheres": [{"center": [0, 0, 0], "radius": 1}] * 65_537}, "at most 65536"),
    ],
)
def test_bad_scenarios_are_rejected(over, match):
    raw = _scenario(**over)
    if raw.get("goal") is None:
        raw.pop("goal")
    with pytest.raises(ConfigError, match=match):
        Scenario.from_dict(raw, "test")


def test_scenario_bounds_are_the_protocols():
    from idf.sim import scenario
    from protocol.limits import DEFAULT_LIMITS

    assert scenario.MAX_SPHERES == DEFAULT_LIMITS.max_spheres
    assert scenario.MAX_CLOUD_POINTS == DEFAULT_LIMITS.max_cloud_points
    raw = _scenario(spheres=[{"center": [0, 0, 0], "radius": 1, "motion": "linear", "velocity": [0.1, 0, 0],
                              "stop_time": float("inf")}])
    assert Scenario.from_dict(raw, "test").spheres[0].stop_time == float("inf")


def test_sphere_motion_matches_its_formula():
    sc = load_scenario("fig2")
    s = sc.spheres[1]
    for t in (0.0, 0.37, 2.5):
        want = s.center + s.amplitude * np.sin(2 * np.pi * s.frequency * t + s.phase) * s.axis
        assert np.allclose(s.center_at(t), want)
        h = 1e-6
        fd = (s.center_at(t + h) - s.center_at(t - h)) / (2 * h)
        assert np.allclose(s.velocity_at(t), fd, atol=1e-6)
    lin = Scenario.from_dict(_scenario(spheres=[{"center": [0, 0, 0], "radius": 0.1, "motion": "linear",
                                                 "velocity": [0.1, 0, 0], "stop_time": 2.0}])).spheres[0]
    assert np.allclose(lin.center_at(1.0), [0.1, 0, 0]) and np.allclose(lin.center_at(5.0), [0.2, 0, 0])
    assert np.allclose(lin.velocity_at(3.0), 0.0)


def test_box_surface_sampling():
    c = PointCloudObstacle.from_dict({"center": [1, 2, 3], "size": [0.2, 0.4, 0.6], "count": 500,
                                      "faces": ["+z", "-x"], "seed": 4}, "cloud", 0)
    p = c.points - [1, 2, 3]
    assert p.shape == (500, 3)
    on_top = np.isclose(p[:, 2], 0.3)
    on_back = np.isclose(p[:, 0], -0.1)
    assert np.all(on_top | on_back)
    assert np.all(np.abs(p) <= np.array([0.1, 0.2, 0.3]) + 1e-12)
    # Uniform by area: +z is 0.08 m², -x 0.24 m² → 25 % on top.
    assert abs(on_top.mean() - 0.25) < 0.06
    again = PointCloudObstacle.from_dict({"center": [1, 2, 3], "size": [0.2, 0.4, 0.6], "count": 500,
                                          "faces": ["+z", "-x"], "seed": 4}, "cloud", 0)
    assert np.array_equal(c.points, again.points)


def test_randomization_is_seeded():
    sc = load_scenario("fig2")
    a, b, c = sc.randomized(7), sc.randomized(7), sc.randomized(8)
    assert np.array_equal(a.goal.position, b.goal.position)
    assert [s.phase for s in a.spheres] == [s.phase for s in b.spheres]
    assert [s.phase for s in a.spheres] != [s.phase for s in c.spheres]
    offset = np.abs(a.goal.position - sc.goal.position)
    assert np.all(offset <= sc.randomize.goal_position + 1e-12)
    assert sc.randomized(None).goal.position is sc.goal.position
    with pytest.raises(ConfigError, match="seed"):
        sc.randomized(-1)


def test_fig2_is_challenging_but_fair(robot, exact):
    """The straight end-effector path crosses both spheres' vertical sweeps, while the start and
    the goal are collision-free at every phase of the oscillation."""
    sc = load_scenario("fig2")
    start_ee = robot.ee_pose(sc.start)[:3, 3]
    for s in sc.spheres:  # distance between the straight path and the sweep segment < radius
        u = np.linspace(0, 1, 201)[:, None]
        path = start_ee + u * (sc.goal.position - start_ee)
        sweep = s.center + np.linspace(-1, 1, 201)[:, None] * s.amplitude * s.axis
        gap = np.min(np.linalg.norm(path[:, None] - sweep[None], axis=-1))
        assert gap < s.radius
    gt = GroundTruth(robot, exact)
    q_goal = np.array([0.110, 0.032, 0.559, -1.848, -0.018, 1.875, 1.459])  # IK of the goal pose
    assert sc.goal.reached(robot.ee_pose(q_goal))
    world = World(sc)
    for t in np.arange(0.0, 1.0 / sc.spheres[0].frequency, 0.2):
        assert gt.evaluate(sc.start, world.at(t)).minimum > 0.03
        assert gt.evaluate(q_goal, world.at(t)).minimum > 0.03


# ---------------------------------------------------------------------------------- ground truth
def test_sphere_clearance_is_exact_distance_minus_radius(robot, exact):
    sc = load_scenario("fig2")
    sim = Simulator(robot, sc, SimConfig(), distance=exact, seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        sim.command("velocity", rng.uniform(-0.5, 0.5, 7))
        sim.step(37)
        obs = sim.obstacles()
        got = sim.ground_truth.evaluate(sim.state().q, obs)
        ref = ExactDistance(robot).points(sim.state().q, obs.sphere_centers) - obs.sphere_radii[:, None]
        assert np.allclose(got.links, ref.min(axis=0), atol=0, rtol=0)
        assert np.array_equal(got.obstacle, ref.argmin(axis=0))
        # The simulator's latest evaluation is at most check_every steps old, and the schedule
        # missed no new minimum below exact_below in between: the exact clearance now is no lower
        # than the floor of the episode's minimum so far
        age = sim.t - sim.clearance.t
        assert 0.0 <= age <= sim.config.check_every * sim.config.dt + 1e-12
        assert ref.min() >= sim.schedule.floor(sim.metrics_tracker.min_clearance) - 1e-12


def test_cloud_clearance_matches_brute_force(robot, exact):
    sc = load_scenario("table")
    world = World(sc)
    fast, brute = GroundTruth(robot, exact, "bvh"), GroundTruth(robot, exact, "brute")
    rng = np.random.default_rng(1)
    # The start, a configuration reaching into the table (tool 15 cm below it), random ones.
    qs = [sc.start, np.array([-0.196, 1.132, -0.193, -1.697, 0.513, 2.779, 0.023])] + list(robot.random_configurations(2, rng))
    for q in qs:
        a, b = fast.evaluate(q, world.at(0.0)), brute.evaluate(q, world.at(0.0))
        assert np.allclose(a.links, b.links, atol=1e-6, rtol=0)
        assert np.array_equal(a.obstacle, b.obstacle)
    assert brute.evaluate(qs[1], world.at(0.0)).collision  # the reaching one does penetrate


# ---------------------------------------------------------------------------------- simulator
def _drive(sim: Simulator, steps: int, gain: float = 2.0) -> list[np.ndarray]:
    """A deterministic state-feedback controller: joint-space P control towards a configuration
    that sweeps the arm through the fig2 spheres. Returns the trajectory."""
    target = sim.scenario.start * np.array([-1, 1, -1, 1, -1, 1, 1]) + np.array([0, 0, 0, 0, 0, 0, 1.3])
    out = []
    for _ in range(steps):
        st = sim.state()
        sim.command("velocity", np.clip(gain * (target - st.q), -1.0, 1.0))
        st = sim.advance_period()
        out.append(np.concatenate([[st.t], st.q, st.qd]))
    return out


def test_adaptive_schedule_matches_every_step(robot, exact):
    """The adaptive schedule reports the same collisions and the same minimum clearance as
    evaluating at every step, while evaluating far less often."""
    sc = load_scenario("fig2")
    runs = {}
    for mode, every in (("adaptive", 20), ("fixed", 1)):
        sim = Simulator(robot, sc, SimConfig(check_mode=mode, check_every=every), distance=exact, seed=5)
        traj = _drive(sim, 300)  # 1.5 s
        runs[mode] = (sim.metrics(), sim.evaluations, traj)
    (ma, na, ta), (mf, nf, tf) = runs["adaptive"], runs["fixed"]
    assert np.array_equal(np.array(ta), np.array(tf))  # ground truth never feeds back
    assert mf.min_clearance < 0.1  # the run came close, so the exactness bound applies
    assert ma.min_clearance == mf.min_clearance
    assert (ma.collisions, ma.collision_steps) == (mf.collisions, mf.collision_steps)
    assert nf == 1501 and na < 0.8 * nf


def test_schedule_speed_bound_covers_fk(robot):
    """R_j bounds how far any collision object is from joint j: the speed of every bounding-ball
    center under random joint velocities stays below Σ |qd_j| R_j (finite differences)."""
    reach = joint_reach(robot)
    gt = GroundTruth(robot, distance=object())
    rng = np.random.default_rng(2)
    for q in robot.random_configurations(5, rng):
        qd = rng.uniform(-1, 1, 7)
        h = 1e-6
        qa, qb = np.clip(q - h * qd, robot.lower, robot.upper), np.clip(q + h * qd, robot.lower, robot.upper)
        ca = np.array([robot.geometry_placements(qa)[g].act(c) for g, c in zip(gt._gids, gt._ball_c)])
        cb = np.array([robot.geometry_placements(qb)[g].act(c) for g, c in zip(gt._gids, gt._ball_c)])
        speed = np.linalg.norm(cb - ca, axis=1) / (2 * h)
        assert np.all(speed + gt._ball_r * np.abs(qd).sum() <= np.abs(qd) @ reach + 1e-6)


def test_lockstep_is_deterministic(robot, exact):
    sc = load_scenario("fig2")

    def run(seed):
        sim = Simulator(robot, sc, SimConfig(), distance=exact, seed=seed)
        traj = np.array(_drive(sim, 120))
        return traj, sim.metrics(), sim.obstacles().sphere_centers

    (t1, m1, o1), (t2, m2, o2) = run(11), run(11)
    assert np.array_equal(t1, t2) and m1 == m2 and np.array_equal(o1, o2)
    _, m3, o3 = run(12)
    assert not np.array_equal(o1, o3)


def test_metrics_count_collision_events_and_goal(robot, exact):
    """A static sphere on the path gives one collision event; a goal on the path is reached at
    the analytic time (constant joint velocity from the start)."""
    v = np.zeros(7)
    v[0] = 1.0  # rad/s, rotate the base joint
    q_at = lambda t: Q_MID + v * t  # noqa: E731
    t_goal = 0.9
    x, y, z = robot.ee_pose(q_at(t_goal))[:3, 3]
    hand_mid = robot.frame_pose(q_at(0.6), "panda_hand")[:3, 3]  # the sphere sits in the hand there
    raw = {
        "name": "events", "start": Q_MID.tolist(), "duration": 1.2,
        "goal": {"position": [x, y, z], "position_tolerance": 1e-3},  # position-only goal
        "spheres": [{"center": hand_mid.tolist(), "radius": 0.03}],
    }
    sim = Simulator(robot, Scenario.from_dict(raw), SimConfig(), distance=exact)
    sim.reset(Q_MID, v)
    for _ in range(240):
        sim.command("velocity", v)
        sim.advance_period()
    m = sim.metrics()
    assert m.collisions == 1 and m.collision_steps > 10 and m.min_clearance < -0.02
    assert m.collision_time == pytest.approx(m.collision_steps * DT)
    assert m.reached
    # Tolerance 1 mm at ~0.5 m/s tool speed: reached a few ms before t_goal.
    assert t_goal - 0.01 < m.time_to_goal <= t_goal + 1e-9
    # ... and left again (the tool passes through at constant speed): reached stays, the hold is off
    assert m.at_goal_since is None and m.position_error > 1e-3
    assert m.done and m.sim_time == pytest.approx(1.2)
    frozen = sim.metrics()
    sim.step(50)
    assert sim.metrics() == frozen  # the episode is over: metrics stop changing


def test_metrics_at_goal_since_is_the_latest_entry_while_inside():
    """at_goal_since: the time of the latest entry while inside the tolerances (None outside);
    reached/time_to_goal keep the first entry."""
    from idf.sim.metrics import MetricsTracker
    from idf.sim.scenario import Goal

    tr = MetricsTracker(Goal(np.zeros(3), None, position_tolerance=0.01), duration=10.0, num_links=9)

    def at(t, x):
        pose = np.eye(4)
        pose[0, 3] = x
        tr.update_goal(t, int(t * 1000), pose)
        m = tr.snapshot()
        return m.reached, m.time_to_goal, m.at_goal_since

    assert at(0.9, 0.05) == (False, None, None)
    assert at(1.0, 0.009) == (True, 1.0, 1.0)
    assert at(1.1, -0.005) == (True, 1.0, 1.0)  # still inside: the stay runs from 1.0 s
    assert at(1.2, 0.011) == (True, 1.0, None)  # left: reached stays, the stay ended
    assert at(1.3, 0.0) == (True, 1.0, 1.3)  # back: a new stay from 1.3 s
    assert at(1.4, 0.0) == (True, 1.0, 1.3)
    tr.reset()
    assert tr.snapshot().at_goal_since is None


def test_simulator_rejects_bad_episodes(robot, exact):
    sim = Simulator(robot, load_scenario("fig2"), SimConfig(), distance=exact)
    with pytest.raises(ValidationError, match="q: joint"):
        sim.reset(np.full(7, 5.0))
    with pytest.raises(ConfigError, match="robot"):
        sim.load(dataclasses.replace(load_scenario("fig2"), robot="ur5"))
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="n: expected a non-negative number of steps"):
            sim.step(bad)


def test_realtime_pacer_with_a_fake_clock():
    now = [0.0]
    slept = []
    pacer = RealtimePacer(0.001, max_lag=0.05, now=lambda: now[0], sleep=slept.append)
    assert pacer.due() == 0
    now[0] = 0.0105
    n = pacer.due()
    assert n == 10
    pacer.done(n)
    pacer.wait()
    assert slept and slept[-1] == pytest.approx(0.0005)
    now[0] = 1.0  # far behind: the backlog is dropped, not replayed
    assert pacer.due() == 1 and pacer.slips == 1
