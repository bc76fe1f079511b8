"""Self-collision ground truth (idf/self_collision.py) against pinocchio's own collision
pairs, the brute force over every pair, and the simulator evaluating it at every step.
Real pinocchio + coal."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from idf.errors import ConfigError
from idf.robot import Robot, RobotConfig, load_robot, share_dir
from idf.sim import SimConfig, Simulator, load_scenario
from idf.self_collision import SelfCollisionCheck

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


@pytest.fixture(scope="module")
def robot():
    return load_robot("panda")


@pytest.fixture(scope="module")
def check(robot):
    return SelfCollisionCheck(robot)


@pytest.fixture(scope="module")
def pinocchio_pairs(robot):
    """pinocchio's own self-collision setup: every pair, minus the SRDF's (removeCollisionPairs)."""
    gm = robot.geom_model.copy()
    gm.addAllCollisionPairs()
    pin.removeCollisionPairs(robot.model, gm, str(share_dir() / robot.config.srdf))
    return gm, pin.GeometryData(gm), robot.model.createData()


def _colliding(robot, check, n: int, seed: int) -> np.ndarray:
    """Configurations within the joint limits with two links in contact (by sampling)."""
    rng = np.random.default_rng(seed)
    out = [q for q in robot.random_configurations(400, rng) if check.evaluate(q).collision]
    assert len(out) >= n, f"only {len(out)} self-colliding samples"
    return np.array(out[:n])


def test_pairs_are_pinocchios_srdf_pairs(robot, check, pinocchio_pairs):
    gm, _, _ = pinocchio_pairs
    assert {tuple(p) for p in check.pairs.tolist()} == {(p.first, p.second) for p in gm.collisionPairs}
    links = {(robot.link_names[a], robot.link_names[b]) for a, b in check._link_pairs}
    assert links == {(f"link{i}", other) for i in (0, 1, 2) for other in ("link5", "link6", "link7", "hand")} | {("link5", "hand")}
    # the SRDF's adjacent links are never a pair, nor two objects of one rigid body
    assert not any(abs(a - b) <= 1 and max(a, b) <= 7 for a, b in check._link_pairs)
    assert len(check.pairs) == 44


def test_self_clearance_equals_pinocchio_and_brute_force(robot, check, pinocchio_pairs):
    """Random configurations (some in contact): the pruned minimum is pinocchio's minimum over its
    pairs (to rounding: its placements are composed apart from ours), equal to our brute force
    over every pair, and contact is pinocchio's collision verdict."""
    gm, gd, data = pinocchio_pairs
    rng = np.random.default_rng(3)
    qs = np.concatenate([robot.random_configurations(150, rng), _colliding(robot, check, 10, 4)])
    contacts = 0
    for q in qs:
        got = check.evaluate(q)
        pin.computeDistances(robot.model, data, gm, gd, q)
        ref = min(r.min_distance for r in gd.distanceResults)
        pin.computeCollisions(robot.model, data, gm, gd, q, False)
        assert got.minimum == check.brute_force(q).min()
        assert got.minimum == pytest.approx(ref, abs=1e-12)
        assert got.collision == any(r.isCollision() for r in gd.collisionResults)
        contacts += got.collision
        assert got.pairs_evaluated <= len(check.pairs)
    assert contacts >= 10


def test_ready_pose_is_clear_and_cheap(check):
    got = check.evaluate(READY)
    assert 0.05 < got.minimum < 0.5 and not got.collision
    assert got.pairs_evaluated < len(check.pairs) // 2  # the bounds prune most pairs


def test_a_robot_without_srdf_checks_more_pairs(robot):
    cfg = RobotConfig.named("panda")
    bare = Robot(RobotConfig(**{**cfg.__dict__, "srdf": None}))
    assert len(bare.self_collision_pairs) > len(robot.self_collision_pairs)
    with pytest.raises(ConfigError, match="cannot read SRDF"):
        Robot(RobotConfig(**{**cfg.__dict__, "srdf": "nope/panda.srdf"}))


def _sweep(sim: Simulator, start: np.ndarray, target: np.ndarray, steps: int) -> list[np.ndarray]:
    """A constant joint velocity from ``start`` to ``target`` (rad) over ``steps`` physics steps
    (contact begins and ends at speed, not while slowing down); the trajectory."""
    v = (target - start) / (steps * sim.config.dt)
    traj = []
    for _ in range(steps):
        sim.command("velocity", v)  # re-sent: the watchdog brakes a command held 0.1 s
        traj.append(sim.step(1).q)
    return traj


@pytest.mark.parametrize("exact_below", [0.0, 0.02])
def test_simulator_counts_self_collisions_like_every_step_evaluation(robot, check, exact_below):
    """The arm swept from the ready pose into contact and back out: the adaptive schedule
    reports the same self-collision events, steps in contact and minimum self-clearance as
    evaluating at every step, with far fewer evaluations; and nothing when switched off.
    ``self_exact_below`` 0 leaves the entry to the speed bound alone (above it, a new minimum
    is evaluated at every step anyway)."""
    target = _colliding(robot, check, 1, 7)[0]
    sc = load_scenario("fig2-free")
    runs = {}
    for mode, every in (("adaptive", 20), ("fixed", 1)):
        sim = Simulator(robot, sc, SimConfig(check_mode=mode, check_every=every, self_exact_below=exact_below))
        sim.reset(READY)
        before = sim.self_evaluations
        traj = _sweep(sim, READY, target, 800) + _sweep(sim, target, READY, 800)
        runs[mode] = (sim.metrics(), sim.self_evaluations - before, traj)
    (ma, na, ta), (mf, nf, tf) = runs["adaptive"], runs["fixed"]
    assert np.array_equal(np.array(ta), np.array(tf))
    assert mf.self_collisions >= 1 and mf.self_collision_steps > 0 and not mf.in_self_collision
    assert (ma.self_collisions, ma.self_collision_steps) == (mf.self_collisions, mf.self_collision_steps)
    assert ma.min_self_clearance == mf.min_self_clearance <= 0.0
    assert ma.min_self_clearance_links == mf.min_self_clearance_links != (-1, -1)
    assert nf == 1600 and na < 0.5 * nf, (na, nf)

    off = Simulator(robot, sc, SimConfig(self_collision=False))
    off.reset(READY)
    _sweep(off, READY, target, 800)
    m = off.metrics()
    assert (m.self_collisions, m.min_self_clearance, off.self_evaluations) == (0, np.inf, 0)


def test_reset_into_contact_counts_at_once(robot, check):
    q = _colliding(robot, check, 1, 8)[0]
    sim = Simulator(robot, load_scenario("fig2-free"), SimConfig())
    sim.reset(q)
    m = sim.metrics()
    assert m.self_collisions == 1 and m.in_self_collision and m.min_self_clearance <= 0.0
    sim.reset(READY)
    m = sim.metrics()
    assert m.self_collisions == 0 and not m.in_self_collision and m.min_self_clearance > 0.05
