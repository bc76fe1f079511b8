"""QP-IK core (idf/control/qp_ik.py): the QP's structure, constraint satisfaction, agreement
with an independent solver, reaching, avoidance against an analytic distance field, infeasible
cases and bad input. Pure maths: no network."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from scipy.optimize import minimize

from idf.control.provider import MinDistances
from idf.control.qp_ik import CollisionPairs, QpIkConfig, QpWorkspace, build_qp, solve_qp_ik
from idf.control.tasks import PoseGoal, pose_error, rotation_from_quaternion_xyzw
from idf.errors import ConfigError, IdfError, ValidationError
from idf.robot import load_robot

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


@pytest.fixture(scope="module")
def robot():
    return load_robot("panda")


class SphereField:
    """A known distance field: each link is a union of spheres fixed in URDF frames.

    Γ_k(q, y) = min_i ‖c_i(q) − y‖ − ρ_i, with the exact gradient (c − y)ᵀ/‖c − y‖ · J_c(q),
    J_c the base-frame linear Jacobian of the sphere centre. A stand-in for the learned IDF with
    the same interface (idf.control.provider.DistanceProvider).
    """

    LINKS = (
        (("panda_link0", (0, 0, 0.05), 0.08),),
        (("panda_link1", (0, 0, -0.1), 0.07),),
        (("panda_link2", (0, 0, 0), 0.07),),
        (("panda_link3", (0, 0, -0.05), 0.07),),
        (("panda_link4", (0, 0, 0), 0.07),),
        (("panda_link5", (0, 0, -0.15), 0.06),),
        (("panda_link6", (0, 0, 0), 0.06),),
        (("panda_link7", (0, 0, 0.05), 0.05),),
        (("panda_hand", (0, 0, 0.04), 0.05), ("panda_hand_tcp", (0, 0, 0), 0.025)),
    )

    def __init__(self, robot):
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        self.spheres = [[(self.model.getFrameId(f), np.array(o, float), r) for f, o, r in link]
                        for link in self.LINKS]

    def _centres(self, q):
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        out = []
        for link in self.spheres:
            row = []
            for fid, off, rad in link:
                M = self.data.oMf[fid]
                J = pin.getFrameJacobian(self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
                arm = M.rotation @ off
                Jc = J[:3] - pin.skew(arm) @ J[3:]
                row.append((M.translation + arm, Jc, rad))
            out.append(row)
        return out

    def link_distances(self, q, points, radii):
        """(S, K) clearances and (S, K, dof) gradients for every obstacle and link."""
        cs = self._centres(np.asarray(q, float))
        S, K = len(points), len(cs)
        d = np.full((S, K), np.inf)
        g = np.zeros((S, K, self.robot.dof))
        for s, (y, r) in enumerate(zip(points, radii)):
            for k, row in enumerate(cs):
                for c, Jc, rad in row:
                    diff = c - y
                    dist = np.linalg.norm(diff)
                    val = dist - rad - r
                    if val < d[s, k]:
                        d[s, k] = val
                        g[s, k] = diff / dist @ Jc
        return d, g

    def min_distances(self, q, points, radii=None, gradients=True) -> MinDistances:
        q = np.atleast_2d(q)
        radii = np.zeros(len(points)) if radii is None else radii
        dist, arg, grad = [], [], []
        for qb in q:
            d, g = self.link_distances(qb, points, radii)
            a = d.argmin(axis=0)
            dist.append(d[a, np.arange(d.shape[1])])
            arg.append(a)
            grad.append(g[a, np.arange(d.shape[1])])
        return MinDistances(np.array(dist), np.array(arg), np.array(grad) if gradients else None)


def rollout(robot, q0, goal, cfg, field=None, spheres=None, steps=400, speeds=None, motion=None,
            constrain=True):
    """Iterate the QP on the exact kinematics (q ← q + v·dt). Returns (q, min clearance per
    step (m) or None, results). ``constrain=False`` measures clearances but adds no rows."""
    ws = QpWorkspace()
    q, dq = q0.copy(), np.zeros(robot.dof)
    clear, results = [], []
    for i in range(steps):
        pairs = None
        if field is not None:
            centres, radii = spheres if motion is None else motion(i * cfg.dt)
            md = field.min_distances(q, centres, radii)
            clear.append(md.distances.min())
            pairs = CollisionPairs.from_min_distances(md, speeds) if constrain else None
        res = solve_qp_ik(robot, q, goal, cfg, pairs, dq=dq, workspace=ws)
        assert res.ok, res.status
        q, dq = q + res.dq, res.velocity
        results.append(res)
    return q, (np.array(clear) if field is not None else None), results


# ------------------------------------------------------------------------------- reference field
def test_sphere_field_gradient_matches_finite_differences(robot):
    field = SphereField(robot)
    rng = np.random.default_rng(3)
    pts = rng.uniform([-0.6, -0.6, 0.0], [0.6, 0.6, 1.0], (4, 3))
    for q in robot.random_configurations(3, rng):
        d, g = field.link_distances(q, pts, np.zeros(4))
        h = 1e-6
        for j in range(robot.dof):
            e = np.zeros(robot.dof)
            e[j] = h
            fd = (field.link_distances(q + e, pts, np.zeros(4))[0] - field.link_distances(q - e, pts, np.zeros(4))[0]) / (2 * h)
            np.testing.assert_allclose(g[..., j], fd, atol=1e-6)


# ------------------------------------------------------------------------------- tasks
def test_pose_error_decreases_by_jacobian_step(robot):
    """e(q + Δq) ≈ e(q) − J(q) Δq: the error's frame and ordering match ee_jacobian's rows."""
    rng = np.random.default_rng(7)
    for q in READY + rng.uniform(-0.5, 0.5, (3, 7)):
        # a goal near the pose: d log₃ = ω exactly at zero error (the QP's regime near the goal)
        goal = PoseGoal.parse(robot.ee_pose(q + rng.normal(scale=1e-3, size=7)))
        dq = rng.normal(scale=1e-5, size=7)
        e0 = pose_error(robot.ee_pose(q), goal)
        e1 = pose_error(robot.ee_pose(q + dq), goal)
        lin = robot.ee_jacobian(q) @ dq
        np.testing.assert_allclose(e0 - e1, lin, atol=2e-3 * np.abs(lin).max())


def test_quaternion_matches_pinocchio():
    rng = np.random.default_rng(8)
    for _ in range(5):
        xyzw = rng.normal(size=4)
        xyzw /= np.linalg.norm(xyzw)
        ref = pin.Quaternion(xyzw[3], *xyzw[:3]).toRotationMatrix()
        np.testing.assert_allclose(rotation_from_quaternion_xyzw(xyzw), ref, atol=1e-12)
    with pytest.raises(ValidationError, match="quaternion_xyzw"):
        rotation_from_quaternion_xyzw([0, 0, 0, 0])


# ------------------------------------------------------------------------------- structure
def test_build_qp_matrices_follow_equation_2(robot):
    rng = np.random.default_rng(0)
    cfg = QpIkConfig(collision_mode="hard")
    q = READY + rng.uniform(-0.3, 0.3, 7)
    goal = robot.ee_pose(READY)
    d = np.array([0.05, 0.5, 0.1])  # the 0.5 m pair is beyond the influence distance
    g = rng.normal(size=(3, 7))
    prob = build_qp(robot, q, goal, cfg, CollisionPairs(d, g, speeds=[0.0, 0.0, 0.1]))
    n, t = 7, 6
    A, P = prob.A.toarray(), prob.P.toarray()
    assert prob.n_collision == 2 and prob.active_index.tolist() == [0, 2]
    assert A.shape == (t + 2 * n + 2, n + t)
    np.testing.assert_allclose(A[:t, :n], robot.ee_jacobian(q))
    np.testing.assert_allclose(A[:t, n:], -np.eye(t))
    np.testing.assert_allclose(A[t: t + n, :n], np.eye(n))
    np.testing.assert_allclose(A[t + n: t + 2 * n, :n], -np.eye(n))
    np.testing.assert_allclose(A[t + 2 * n:, :n], -g[[0, 2]])
    np.testing.assert_allclose(np.diag(P), 2 * np.r_[np.full(n, cfg.damping), [1.0] * 3, [cfg.orientation_weight] * 3])
    err = pose_error(robot.ee_pose(q), PoseGoal.parse(goal))
    lin, ang = cfg.position_gain * err[:3], cfg.orientation_gain * err[3:]
    lin *= min(1.0, cfg.max_linear_speed / np.linalg.norm(lin))  # speed-clipped P law
    ang *= min(1.0, cfg.max_angular_speed / np.linalg.norm(ang))
    np.testing.assert_allclose(prob.b[:t], np.r_[lin, ang])
    np.testing.assert_allclose(prob.b[prob.collision_rows], cfg.collision_gain * (d[[0, 2]] - cfg.collision_margin) - [0.0, 0.1])
    assert np.all(prob.lower <= 0) and np.all(prob.upper >= 0)
    assert np.all(prob.upper <= cfg.velocity_fraction * robot.velocity_limits + 1e-12)


def test_position_only_goal_has_three_task_rows(robot):
    prob = build_qp(robot, READY, robot.ee_pose(READY)[:3, 3] + 0.05)
    assert prob.n_task == 3 and prob.A.shape[1] == 10
    prob = build_qp(robot, READY, robot.ee_pose(READY), QpIkConfig(orientation_weight=0.0))
    assert prob.n_task == 3


# ------------------------------------------------------------------------------- optimality
def test_unconstrained_step_is_damped_least_squares(robot):
    cfg = QpIkConfig()
    goal = robot.ee_pose(READY)
    goal[:3, 3] += [0.002, -0.001, 0.001]
    res = solve_qp_ik(robot, READY, goal, cfg)
    J = robot.ee_jacobian(READY)
    W = np.diag([1.0] * 3 + [cfg.orientation_weight] * 3)
    xdot = res.problem.task_velocity
    v = np.linalg.solve(J.T @ W @ J + cfg.damping * np.eye(7), J.T @ W @ xdot)
    np.testing.assert_allclose(res.velocity, v, atol=1e-6)
    assert res.active_joint_bounds.size == 0 and res.problem.n_collision == 0


def _scipy_reference(prob, cfg):
    """Eq. (2) with δ eliminated, solved by SLSQP: an independent check of Clarabel's answer."""
    n, t = prob.n_joints, prob.n_task
    J = prob.A.toarray()[:t, :n]
    w = np.r_[[cfg.position_weight] * 3, [cfg.orientation_weight] * (t - 3)]
    G = -prob.A.toarray()[prob.collision_rows, :n]
    h = prob.b[prob.collision_rows]
    f = lambda v: np.sum(w * (J @ v - prob.task_velocity) ** 2) + cfg.damping * v @ v  # noqa: E731
    jac = lambda v: 2 * J.T @ (w * (J @ v - prob.task_velocity)) + 2 * cfg.damping * v  # noqa: E731
    cons = [{"type": "ineq", "fun": lambda v: h + G @ v, "jac": lambda v: G}] if len(h) else []
    out = minimize(f, np.zeros(n), jac=jac, bounds=list(zip(prob.lower, prob.upper)), constraints=cons,
                   method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
    assert out.success, out.message
    return out.x


def test_constraints_hold_and_solution_matches_independent_solver(robot):
    rng = np.random.default_rng(1)
    for trial in range(12):
        mode = ("hard", "soft")[trial % 2]
        cfg = QpIkConfig(collision_mode=mode, acceleration_fraction=None)
        q = np.clip(READY + rng.uniform(-0.8, 0.8, 7), robot.lower + 0.06, robot.upper - 0.06)
        goal = robot.ee_pose(np.clip(q + rng.uniform(-0.5, 0.5, 7), robot.lower, robot.upper))
        m = 6
        d = rng.uniform(cfg.collision_margin, 0.25, m)  # Δq = 0 feasible: the hard QP is too
        g = rng.normal(scale=0.3, size=(m, 7))
        pairs = CollisionPairs(d, g, speeds=rng.uniform(0, 0.05, m) * (d > 0.1))
        res = solve_qp_ik(robot, q, goal, cfg, pairs)
        assert res.ok, res.status
        prob, v = res.problem, res.velocity
        assert np.all(v >= prob.lower - 1e-12) and np.all(v <= prob.upper + 1e-12)
        q1 = q + res.dq
        assert np.all(q1 >= robot.lower + cfg.joint_margin - 1e-9)
        assert np.all(q1 <= robot.upper - cfg.joint_margin + 1e-9)
        rows = prob.collision_rows
        lin = pairs.gradients[prob.active_index] @ v  # ∂Γ/∂q · v, m/s
        assert np.all(-lin <= prob.b[rows] + 1e-7), "linearised collision constraint violated"
        assert res.collision_violation < 1e-7
        np.testing.assert_allclose(v, _scipy_reference(prob, cfg), atol=2e-4)
        active = set(res.active_collisions.tolist())
        for i, k in enumerate(prob.active_index):
            tight = abs(-lin[i] - prob.b[rows][i]) < 1e-5
            assert tight == (k in active)


def test_soft_equals_hard_when_feasible(robot):
    rng = np.random.default_rng(2)
    q = READY + rng.uniform(-0.3, 0.3, 7)
    goal = robot.ee_pose(READY + rng.uniform(-0.5, 0.5, 7))
    pairs = CollisionPairs(rng.uniform(0.02, 0.06, 5), rng.normal(scale=0.3, size=(5, 7)))
    hard = solve_qp_ik(robot, q, goal, QpIkConfig(collision_mode="hard"), pairs)
    soft = solve_qp_ik(robot, q, goal, QpIkConfig(collision_mode="soft"), pairs)
    assert hard.active_collisions.size > 0, "test must exercise an active collision row"
    np.testing.assert_allclose(soft.velocity, hard.velocity, atol=1e-6)


def test_workspace_reuses_solver_and_matches_fresh_solves(robot):
    rng = np.random.default_rng(4)
    ws = QpWorkspace()
    goal = PoseGoal.parse(robot.ee_pose(READY + 0.3))
    for i in range(6):
        m = 3 if i < 4 else 4
        pairs = CollisionPairs(rng.uniform(0.03, 0.1, m), rng.normal(scale=0.3, size=(m, 7)))
        q = READY + rng.uniform(-0.2, 0.2, 7)
        a = solve_qp_ik(robot, q, goal, collisions=pairs, workspace=ws)
        b = solve_qp_ik(robot, q, goal, collisions=pairs)
        np.testing.assert_allclose(a.velocity, b.velocity, atol=1e-5)  # equilibration is kept on update
    assert ws.rebuilds == 2  # once for M = 3, once for M = 4


# ------------------------------------------------------------------------------- behaviour
def test_reaches_unobstructed_goals_within_limits(robot):
    rng = np.random.default_rng(5)
    cfg = QpIkConfig()
    for _ in range(3):
        qg = np.clip(READY + rng.uniform(-0.6, 0.6, 7), robot.lower + 0.1, robot.upper - 0.1)
        goal = robot.ee_pose(qg)
        q, _, results = rollout(robot, READY, goal, cfg, steps=500)
        pose = robot.ee_pose(q)
        assert np.linalg.norm(pose[:3, 3] - goal[:3, 3]) < 1e-3
        assert np.linalg.norm(pin.log3(goal[:3, :3] @ pose[:3, :3].T)) < 1e-2
        vel = np.array([r.velocity for r in results])
        assert np.all(np.abs(vel) <= cfg.velocity_fraction * robot.velocity_limits + 1e-9)
        acc = np.diff(np.vstack([np.zeros(7), vel]), axis=0) / cfg.dt
        assert np.all(np.abs(acc) <= robot.acceleration_limits * cfg.acceleration_fraction + 1e-6)


def test_stops_in_front_of_sphere_instead_of_entering(robot):
    """The goal is the centre of a sphere: with the constraints the hand halts at the margin,
    without them it drives into the obstacle."""
    field = SphereField(robot)
    p0 = robot.ee_pose(READY)[:3, 3]
    centre = p0 + np.array([0.25, 0.0, 0.0])
    spheres = (centre[None], np.array([0.05]))
    cfg = QpIkConfig()
    q, clear, _ = rollout(robot, READY, centre, cfg, field, spheres, steps=300)
    assert clear.min() >= cfg.collision_margin - 2e-3
    assert clear[-1] == pytest.approx(cfg.collision_margin, abs=5e-3)
    gap = np.linalg.norm(robot.ee_pose(q)[:3, 3] - centre)
    assert gap > 0.05 + 0.025  # the tcp stays outside the obstacle
    _, clear_free, _ = rollout(robot, READY, centre, cfg, field, spheres, steps=300, constrain=False)
    assert clear_free.min() < -0.03


def test_keeps_clearance_from_sphere_moving_into_the_arm(robot):
    """An obstacle moving at 0.2 m/s into the hand: with its speed in the constraint the arm
    backs off and keeps the margin; without, the velocity damper lets it dip below."""
    field = SphereField(robot)
    p0 = robot.ee_pose(READY)[:3, 3]
    goal = robot.ee_pose(READY)
    speed = 0.2

    def motion(t):
        return (p0 + np.array([0.25 - speed * t, 0.0, 0.0]))[None], np.array([0.05])

    cfg = QpIkConfig(position_gain=2.0, orientation_gain=2.0)
    _, clear, _ = rollout(robot, READY, goal, cfg, field, steps=250, speeds=np.array([speed]), motion=motion)
    assert clear.min() >= cfg.collision_margin - 2e-3
    _, clear_blind, _ = rollout(robot, READY, goal, cfg, field, steps=250, motion=motion)
    assert clear_blind.min() < cfg.collision_margin - 5e-3


# ------------------------------------------------------------------------------- infeasible
def _conflicting_pairs():
    g = np.zeros((2, 7))
    g[0, 3], g[1, 3] = 0.5, -0.5  # one asks joint 4 up, the other down
    return CollisionPairs(np.array([-0.01, -0.01]), g)


def test_hard_infeasible_reports_failure_and_zero_command(robot):
    res = solve_qp_ik(robot, READY, robot.ee_pose(READY), QpIkConfig(collision_mode="hard"), _conflicting_pairs())
    assert not res.ok and "Infeasible" in res.status
    assert np.all(res.velocity == 0.0) and np.all(res.dq == 0.0)
    assert res.summary()["ok"] is False


def test_soft_infeasible_relaxes_and_reports_violation(robot):
    res = solve_qp_ik(robot, READY, robot.ee_pose(READY), QpIkConfig(), _conflicting_pairs())
    assert res.ok and res.collision_violation > 0.1
    assert set(res.active_collisions.tolist()) == {0, 1}


def test_penetrating_the_margin_soft_escapes_hard_fails_when_too_slow(robot):
    field = SphereField(robot)
    p0 = robot.ee_pose(READY)[:3, 3]
    spheres = ((p0 + [0.06, 0.0, 0.0])[None], np.array([0.05]))  # the tcp sphere is inside
    md = field.min_distances(READY, *spheres)
    assert md.distances.min() < -0.01
    pairs = CollisionPairs.from_min_distances(md)
    slow = QpIkConfig(velocity_fraction=0.02, collision_mode="hard")
    res = solve_qp_ik(robot, READY, p0, slow, pairs)
    assert not res.ok and "Infeasible" in res.status, res.status  # asks for more than v_max allows
    cfg = QpIkConfig(velocity_fraction=0.02)
    res = solve_qp_ik(robot, READY, p0, cfg, pairs)
    assert res.ok and res.collision_violation > 0
    hand = int(np.argmin(md.distances[0]))
    assert md.gradients[0, hand] @ res.velocity > 0  # moving out
    _, clear, _ = rollout(robot, READY, p0, QpIkConfig(), field, spheres, steps=150)
    assert clear[-1] >= QpIkConfig().collision_margin - 2e-3


def test_start_outside_joint_margin_is_pushed_back_not_infeasible(robot):
    q = READY.copy()
    q[3] = robot.upper[3] - 0.01  # inside the 0.05 rad margin
    res = solve_qp_ik(robot, q, robot.ee_pose(q), QpIkConfig())
    assert res.ok and res.velocity[3] < 0


# ------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"q": np.zeros(6)}, "q: expected shape"),
        ({"q": np.r_[np.nan, np.zeros(6)]}, "q: expected finite"),
        ({"goal": np.zeros(5)}, "goal: expected a position"),
        ({"goal": np.diag([1.0, 1.0, 2.0, 1.0])}, "goal.rotation: expected a rotation"),
        ({"dq": np.zeros(3)}, "dq: expected shape"),
        ({"collisions": "pairs"}, "collisions"),
    ],
)
def test_bad_input_raises_named_errors(robot, kwargs, match):
    args = {"q": READY, "goal": robot.ee_pose(READY)} | kwargs
    with pytest.raises(IdfError, match=match):
        solve_qp_ik(robot, args.pop("q"), args.pop("goal"), **args)


def test_bad_collision_pairs(robot):
    with pytest.raises(ValidationError, match=r"gradients: expected shape \(2, N\)"):
        CollisionPairs(np.zeros(2), np.zeros((3, 7)))
    with pytest.raises(ValidationError, match="speeds"):
        CollisionPairs(np.zeros(1), np.zeros((1, 7)), speeds=[-1.0])
    with pytest.raises(ValidationError, match=r"expected \(M, 7\)"):
        build_qp(robot, READY, np.zeros(3), collisions=CollisionPairs(np.zeros(1), np.zeros((1, 6))))
    md = MinDistances(np.zeros((1, 9)), np.zeros((1, 9), np.int32), None)
    with pytest.raises(ValidationError, match="gradients are required"):
        CollisionPairs.from_min_distances(md)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": 0.0}, "dt: expected > 0"),
        ({"velocity_fraction": 1.5}, "velocity_fraction: expected a fraction"),
        ({"collision_mode": "maybe"}, r"collision_mode: 'maybe' unknown; expected one of \('soft', 'hard'\)"),
        ({"influence_distance": 0.01}, "influence_distance"),
        ({"damping": float("nan")}, "damping: expected a finite number"),
        ({"joint_margin": -0.1}, "joint_margin: expected ≥ 0"),
        # finite and positive, yet meaningless: Clarabel would run int(0.5) = 0 iterations, or
        # accept any point as optimal and feasible at a tolerance of 1 (relative gap 100 %)
        ({"max_iterations": 0.5}, r"max_iterations: expected a whole number ≥ 1, got 0.5"),
        ({"tolerance": 1.0}, r"tolerance: expected a tolerance in \(0, 1\), got 1.0"),
        ({"acceleration_fraction": 1.01}, "acceleration_fraction: expected a fraction"),
    ],
)
def test_bad_config(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        QpIkConfig(**kwargs)


def test_joint_margin_must_leave_every_joint_a_range(robot):
    """A joint margin of half the narrowest joint range or more inverts that joint's box
    (lower + m > upper − m): refused where the robot meets the config (build_qp / solve_qp_ik and
    the controller's constructor), naming the value, the joint and the bound; just below the
    bound the QP solves."""
    from services.controller.qp_ik import QpIkController, QpIkServiceConfig

    width = robot.upper - robot.lower
    half = float(width.min()) / 2  # 1.501 rad: joint 3 of the Panda
    goal = robot.ee_pose(READY)
    for margin in (10.0, half):
        cfg = QpIkConfig(joint_margin=margin)  # no robot yet: accepted
        with pytest.raises(ConfigError, match=rf"joint_margin: {margin:g} rad leaves joint 3 of robot 'panda' "
                                              rf"no range .* expected a margin < {half:g} rad"):
            solve_qp_ik(robot, READY, goal, cfg)
        with pytest.raises(ConfigError, match="joint_margin"):
            build_qp(robot, READY, goal, cfg)
        with pytest.raises(ConfigError, match="joint_margin"):
            QpIkController(robot, QpIkServiceConfig(qp=cfg), SphereField(robot))
    res = solve_qp_ik(robot, READY, goal, QpIkConfig(joint_margin=half - 0.01))
    assert res.ok and np.all(res.problem.lower <= res.problem.upper)


def test_cli_refuses_a_joint_margin_that_inverts_a_joint_range(tmp_path):
    """``idf-controller qp-ik --joint-margin 10`` exits 2 at start with the named error, before
    the session opens or the report file is created (it ran with inverted joint boxes)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    report = tmp_path / "r.json"
    out = subprocess.run([sys.executable, "-m", "services.controller", "qp-ik", "--joint-margin", "10",
                          "--namespace", f"jm{os.getpid()}", "--duration", "0.2", "--report-file", str(report)],
                         cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "ConfigError: joint_margin: 10 rad leaves joint 3 of robot 'panda' no range" in out.stderr
    assert "Traceback" not in out.stderr and not report.exists()


@pytest.mark.parametrize("side", ["upper", "lower"])
def test_joint_rate_box_brakes_before_the_margin(side):
    """Driving every joint at its box's bound towards a limit (v for one period, then braking at
    the acceleration limit) never passes the joint margin: the braking bound counts the distance
    this period's v covers, not only the braking after it."""
    from idf.control.qp_ik import _joint_rate_bounds

    robot = load_robot("panda")
    cfg = QpIkConfig()
    sign = 1.0 if side == "upper" else -1.0
    q, dq = (robot.lower + robot.upper) / 2, np.zeros(robot.dof)
    target = robot.upper - cfg.joint_margin if side == "upper" else robot.lower + cfg.joint_margin
    for _ in range(4000):
        lo, hi = _joint_rate_bounds(robot, q, dq, cfg)
        dq = hi if side == "upper" else lo
        q = q + dq * cfg.dt
        assert np.all(sign * (q - target) <= 1e-9), np.max(sign * (q - target))
    assert np.all(np.abs(q - target) < 1e-3)  # and it got there


# ------------------------------------------------------------------------------- self-collision
def test_self_pair_gradients_match_finite_differences(robot):
    """∂d/∂q of SelfCollisionCheck.within (coal's witness points, joint Jacobians) against central
    differences of the exact distance of the same link pair."""
    from idf.self_collision import SelfCollisionCheck

    check = SelfCollisionCheck(robot)
    rng = np.random.default_rng(5)
    checked = 0
    for q in robot.random_configurations(300, rng):
        near = check.within(q, 0.08)
        for d, g, pair in zip(near.distances, near.gradients, near.links):
            if d < 0.005:  # separated pairs only: the distance is smooth there
                continue

            def dist(qq, pair=tuple(pair)):
                far = check.within(qq, 0.3)
                return far.distances[[tuple(p) for p in far.links].index(pair)]

            h = 1e-6
            fd = np.array([(dist(q + h * e) - dist(q - h * e)) / (2 * h) for e in np.eye(7)])
            np.testing.assert_allclose(g, fd, atol=1e-7, rtol=1e-6)
            checked += 1
        if checked >= 12:
            break
    assert checked >= 12


def _reach_toward(robot, goal, self_rows: bool, ticks: int = 800):
    from idf.self_collision import SelfCollisionCheck

    check = SelfCollisionCheck(robot)
    cfg = QpIkConfig(dt=0.005, orientation_weight=0.0)
    q, dq, ws, closest = READY.copy(), np.zeros(7), QpWorkspace(), np.inf
    for _ in range(ticks):
        pairs = CollisionPairs.from_self(check.within(q, 0.1)) if self_rows else None
        res = solve_qp_ik(robot, q, goal, cfg, pairs, dq=dq, workspace=ws)
        assert res.ok
        dq, q = res.velocity, q + res.dq
        closest = min(closest, check.evaluate(q).minimum)
    return closest, float(np.linalg.norm(robot.ee_pose(q)[:3, 3] - goal))


def test_self_collision_rows_keep_the_arm_off_itself(robot):
    """A goal beside the base that the plain QP reaches by folding the hand into link 0/1: with the
    self rows the arm keeps the margin (2 cm) from itself and still reaches the goal."""
    goal = np.array([-0.1, 0.1, 0.2])
    closest_off, err_off = _reach_toward(robot, goal, self_rows=False)
    closest_on, err_on = _reach_toward(robot, goal, self_rows=True)
    assert closest_off < 0.0 and err_off < 1e-3  # the plain QP goes through itself
    assert closest_on >= 0.02 - 1e-3 and err_on < 1e-3
    from idf.self_collision import SelfPairs

    empty = CollisionPairs.from_self(SelfPairs(np.zeros(0), np.zeros((0, 7)), np.zeros((0, 2), np.int64)))
    assert len(empty) == 0 and CollisionPairs.concat(None, empty) is empty and CollisionPairs.concat() is None
