"""The sphere model (idf.spheres) and its batched self-distance (idf.control.self_distance):
coverage of the real geometry, a lower bound of coal's exact distances, torch = numpy reference,
and the MPPI self-collision term keeping the arm off itself."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idf.control.self_distance import SelfDistance, robot_spheres
from idf.errors import ConfigError
from idf.self_collision import SelfCollisionCheck
from idf.distances import mesh_arrays
from idf.spheres import fit_spheres

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


@pytest.fixture(scope="module")
def robot():
    from idf.robot import load_robot

    return load_robot("panda")


@pytest.fixture(scope="module")
def spheres(robot):
    return robot_spheres(robot)


def test_every_objects_surface_lies_inside_its_balls(robot):
    """Random points on every triangle (and box face) of every object are inside the union of the
    object's balls: the cover is complete, not just at the vertices."""
    rng = np.random.default_rng(1)
    for gid in sorted({int(g) for pair in robot.self_collision_pairs for g in pair}):
        geometry = robot.geom_model.geometryObjects[gid].geometry
        c, r = fit_spheres(geometry)
        mesh = mesh_arrays(geometry)
        if mesh is not None:
            v, tris = mesh
            w = rng.dirichlet(np.ones(3), size=(len(tris), 20))  # (t, 20, 3) barycentric
            pts = np.einsum("tsk,tkd->tsd", w, v[tris]).reshape(-1, 3)
        else:  # a box: uniform in the box
            pts = rng.uniform(-1, 1, (2000, 3)) * geometry.halfSide
        inside = (np.linalg.norm(pts[:, None] - c[None], axis=-1) <= r[None] + 1e-12).any(1)
        assert inside.all(), f"object {gid}: {np.count_nonzero(~inside)} surface points outside its balls"


def test_flat_meshes_spheres_and_unsupported_geometry():
    """A flat mesh (no interior: its hull is degenerate) is still covered; a sphere is itself; a
    geometry type without a cover is refused by name."""
    import coal

    square = coal.BVHModelOBBRSS()
    square.beginModel(2, 4)
    square.addVertices(np.array([[0, 0, 0], [0.2, 0, 0], [0.2, 0.1, 0], [0, 0.1, 0]], np.float64))
    square.addTriangles(np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    square.endModel()
    c, r = fit_spheres(square)
    pts = np.random.default_rng(4).uniform([0, 0, 0], [0.2, 0.1, 0], (2000, 3))
    assert (np.linalg.norm(pts[:, None] - c[None], axis=-1) <= r[None] + 1e-12).any(1).all()
    c, r = fit_spheres(coal.Sphere(0.07))
    np.testing.assert_allclose(c, [[0, 0, 0]])
    np.testing.assert_allclose(r, [0.07])
    with pytest.raises(ConfigError, match="Cylinder is not supported"):
        fit_spheres(coal.Cylinder(0.05, 0.2))


def test_sphere_distance_bounds_coal_from_below_and_is_not_vacuous(robot, spheres):
    """Per link pair over 300 uniform configurations (~6 % in self-contact): the spheres' distance
    never exceeds coal's exact one, is ≤ 0 whenever coal reports contact, and stays within a few
    centimetres of it at close range (median gap 4.2 cm measured; a model of huge balls fails)."""
    check = SelfCollisionCheck(robot.copy())
    link_of = robot.geometry_link
    qs = robot.random_configurations(300, np.random.default_rng(2))
    gaps, contacts = [], 0
    for q in qs:
        per_link = check.link_pair_minima(q)
        assert min(per_link.values()) == pytest.approx(check.evaluate(q).minimum, abs=1e-12)
        bound = spheres.link_pair_distances(spheres.world_centers(robot, q))
        for p, key in enumerate(map(tuple, spheres.link_pairs)):
            e = per_link[key]
            if e <= 0:
                contacts += 1
                assert bound[p] <= 0.0, (q, key, e, bound[p])
            else:
                assert bound[p] <= e + 1e-9, (q, key, e, bound[p])
            if e < 0.1:
                gaps.append(e - bound[p])
    assert contacts >= 5  # the contact branch was exercised
    assert sorted(map(tuple, spheres.link_pairs)) == sorted({(link_of[int(a)], link_of[int(b)])
                                                              for a, b in robot.self_collision_pairs})
    assert 0.0 <= np.median(gaps) < 0.06, np.median(gaps)


@pytest.mark.parametrize("method", ["groups", "gather"])
def test_batched_self_distance_matches_the_reference(robot, spheres, method, monkeypatch):
    """Torch (float64, any batch shape, both evaluation paths, in chunks too) = the
    per-configuration pinocchio reference of the same spheres."""
    from idf.control import self_distance

    sd = SelfDistance(robot, method=method)
    qs = robot.random_configurations(40, np.random.default_rng(3))
    ref = np.array([spheres.link_pair_distances(spheres.world_centers(robot, q)) for q in qs])
    out = sd.link_pair_distances(torch.tensor(qs.reshape(4, 10, 7), dtype=torch.float64))
    assert out.shape == (4, 10, len(spheres.link_pairs))
    np.testing.assert_allclose(out.reshape(40, -1).numpy(), ref, atol=1e-12)
    out32 = sd.link_pair_distances(torch.tensor(qs, dtype=torch.float32))
    np.testing.assert_allclose(out32.numpy(), ref, atol=2e-6)
    monkeypatch.setattr(self_distance, "CHUNK", 7)  # 40 states in 6 passes, with the FK poses given too
    q64 = torch.tensor(qs, dtype=torch.float64)
    np.testing.assert_allclose(sd.link_pair_distances(q64).numpy(), ref, atol=1e-12)
    poses = sd.fk.joint_poses(q64)
    np.testing.assert_allclose(sd.link_pair_distances(q64, poses).numpy(), ref, atol=1e-12)
    for a, b in zip(sd.fk.ee_pose(q64, poses), sd.fk.ee_pose(q64)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert sd.link_pair_distances(torch.zeros(0, 7)).shape == (0, len(spheres.link_pairs))
    with pytest.raises(ConfigError, match="method"):
        SelfDistance(robot, method="fast")


@pytest.mark.parametrize("weight", [5000.0, 0.0])
def test_mppi_self_collision_term_keeps_the_arm_off_itself(robot, weight):
    """A position goal beside the base that the unconstrained reach folds the arm into itself for
    (coal: −1.2 cm): with the sphere term the arm reaches it with centimetres of exact clearance."""
    from idf.control.mppi import CostConfig, Mppi, MppiConfig

    goal = np.array([-0.15, -0.1, 0.25])
    mppi = Mppi(robot, None, MppiConfig(particles=200, horizon=20, seed=0, cost=CostConfig(self_collision=weight)))
    assert (mppi.self_distance is not None) == (weight > 0)
    check = SelfCollisionCheck(robot.copy())
    q, qd, closest, plan = READY.copy(), np.zeros(7), np.inf, np.inf
    for _ in range(160):
        step = mppi.step(q, qd, goal)
        q, qd = step.q_next, step.qd_next
        closest = min(closest, check.evaluate(q).minimum)
        plan = min(plan, step.plan_self_distance)
    assert np.linalg.norm(robot.ee_pose(q)[:3, 3] - goal) < 0.01
    if weight:
        assert closest > 0.02 and np.isfinite(plan) and "self_collision" in step.best_terms
    else:
        assert closest < 0.0 and plan == np.inf and "self_collision" not in step.best_terms


def test_cost_config_refuses_bad_self_collision_settings():
    from idf.control.mppi import CostConfig

    for bad in ({"self_collision": -1.0}, {"self_collision": float("nan")}, {"self_collision_margin": 0.0},
                {"self_collision_margin": float("inf")}):
        with pytest.raises(ConfigError, match="self_collision"):
            CostConfig(**bad)
