"""The sphere models (idf.spheres) and their batched self-distance (idf.control.self_distance):
coverage of the real geometry, each ball within its bulge of its object, a lower bound of coal's
exact distances within the bulges, torch = numpy reference (both levels, refined where asked),
and the MPPI self-collision term keeping the arm off itself."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull

from idf.control.self_distance import SelfDistance, robot_spheres
from idf.distances import mesh_arrays
from idf.errors import ConfigError
from idf.self_collision import SelfCollisionCheck
from idf.spheres import COARSE_BULGE, FINE_BULGE, fit_sphere_levels, fit_spheres

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


@pytest.fixture(scope="module")
def robot():
    from idf.robot import load_robot

    return load_robot("panda")


@pytest.fixture(scope="module")
def levels(robot):
    return robot_spheres(robot)  # (coarse, fine)


@pytest.fixture(scope="module")
def exact(robot):
    """Coal's per-link-pair minima at 300 uniform configurations (~6 % in self-contact)."""
    check = SelfCollisionCheck(robot.copy())
    qs = robot.random_configurations(300, np.random.default_rng(2))
    minima = [check.link_pair_minima(q) for q in qs]
    assert min(minima[0].values()) == pytest.approx(check.evaluate(qs[0]).minimum, abs=1e-12)
    return qs, minima


def _bulges(geometry, c, r):
    """How far each ball reaches beyond its object: r − depth of its center (convex objects)."""
    import coal

    if isinstance(geometry, coal.Box):
        return r - np.min(geometry.halfSide)
    v, _ = mesh_arrays(geometry)
    eq = ConvexHull(v).equations
    return (c @ eq[:, :3].T + eq[:, 3]).max(1) + r


def test_every_objects_surface_is_covered_and_no_ball_bulges_past_its_level(robot):
    """Random points on every triangle (and in every box) of every object are inside the union of
    the object's balls, at both levels (the cover is complete, not just at the vertices); every
    ball's center is inside its object and reaches at most the level's bulge beyond it; the
    fine level has more, smaller balls."""
    rng = np.random.default_rng(1)
    counts = {COARSE_BULGE: 0, FINE_BULGE: 0}
    for gid in sorted({int(g) for pair in robot.self_collision_pairs for g in pair}):
        geometry = robot.geom_model.geometryObjects[gid].geometry
        mesh = mesh_arrays(geometry)
        if mesh is not None:
            v, tris = mesh
            w = rng.dirichlet(np.ones(3), size=(len(tris), 20))  # (t, 20, 3) barycentric
            pts = np.einsum("tsk,tkd->tsd", w, v[tris]).reshape(-1, 3)
        else:  # a box: uniform in the box
            pts = rng.uniform(-1, 1, (2000, 3)) * geometry.halfSide
        levels = fit_sphere_levels(geometry, (COARSE_BULGE, FINE_BULGE), cache=False)  # the fit itself
        for bulge, (c, r) in zip((COARSE_BULGE, FINE_BULGE), levels):
            inside = (np.linalg.norm(pts[:, None] - c[None], axis=-1) <= r[None] + 1e-12).any(1)
            assert inside.all(), f"object {gid}, bulge {bulge}: {np.count_nonzero(~inside)} surface points outside"
            b = _bulges(geometry, c, r)
            assert np.all(b <= bulge + 1e-6) and np.all(r > b), (gid, bulge, b.max())
            counts[bulge] += len(r)
    assert counts[FINE_BULGE] > 3 * counts[COARSE_BULGE]


def test_flat_meshes_spheres_and_unsupported_geometry():
    """A flat mesh (no interior: its hull is degenerate) is still covered; a sphere is itself; a
    geometry type without a cover and a bad bulge are refused by name."""
    import coal

    square = coal.BVHModelOBBRSS()
    square.beginModel(2, 4)
    square.addVertices(np.array([[0, 0, 0], [0.2, 0, 0], [0.2, 0.1, 0], [0, 0.1, 0]], np.float64))
    square.addTriangles(np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    square.endModel()
    c, r = fit_spheres(square, 0.02)
    pts = np.random.default_rng(4).uniform([0, 0, 0], [0.2, 0.1, 0], (2000, 3))
    assert (np.linalg.norm(pts[:, None] - c[None], axis=-1) <= r[None] + 1e-12).any(1).all()
    c, r = fit_spheres(coal.Sphere(0.07))
    np.testing.assert_allclose(c, [[0, 0, 0]])
    np.testing.assert_allclose(r, [0.07])
    with pytest.raises(ConfigError, match="Cylinder is not supported"):
        fit_spheres(coal.Cylinder(0.05, 0.2))
    for bad in (0.0, -0.01, math.nan, math.inf):
        with pytest.raises(ConfigError, match="bulges"):
            fit_spheres(coal.Sphere(0.07), bad)


def _box_mesh(a: float, b: float, c: float):
    """A closed triangle mesh of the box [0, a] × [0, b] × [0, c] m (12 triangles)."""
    import coal

    v = np.array([[x, y, z] for x in (0, a) for y in (0, b) for z in (0, c)], np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = np.array([t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))], np.int32)
    m = coal.BVHModelOBBRSS()
    m.beginModel(len(tris), len(v))
    m.addVertices(v)
    m.addTriangles(tris)
    m.endModel()
    return m


def test_a_fit_is_kept_between_processes_and_a_bad_file_is_refitted(tmp_path, monkeypatch, caplog):
    """A mesh's second fit comes from the cache (the fitting does not run) and equals a fit
    without it, one file a level, so another set of levels reuses the ones it shares; a damaged
    file, and one whose balls no longer cover the mesh, are refitted and rewritten (with a
    warning); other parameters are another entry; IDF_CACHE_DIR="" keeps nothing, and a cache
    that cannot be written is skipped."""
    import idf.spheres as sph

    def same(x, y):
        assert len(x) == len(y)
        for (c, r), (c2, r2) in zip(x, y):
            np.testing.assert_array_equal(c, c2)
            np.testing.assert_array_equal(r, r2)

    def entries():
        return sorted((tmp_path / "spheres").glob("*"))

    monkeypatch.setenv("IDF_CACHE_DIR", str(tmp_path))
    box, bulges = _box_mesh(0.12, 0.06, 0.04), (0.02, 0.008)
    ref = fit_sphere_levels(box, bulges, cache=False)
    assert not (tmp_path / "spheres").exists()
    same(fit_sphere_levels(box, bulges), ref)
    assert len(entries()) == 2 and all(e.suffix == ".npz" for e in entries())  # no temporary left
    reach = sph._reach

    def fitted_again(*args):
        raise AssertionError("fitted again")

    monkeypatch.setattr(sph, "_reach", fitted_again)
    same(fit_sphere_levels(box, bulges), ref)
    same(fit_sphere_levels(box, bulges[1:]), ref[1:])  # a level of another set: the same entry
    monkeypatch.setattr(sph, "_reach", reach)
    (entry,) = [e for e in entries() if np.array_equal(np.load(e)["r"], ref[1][1])]
    entry.write_bytes(b"not an npz file")
    with caplog.at_level("WARNING", logger="idf.spheres"):
        same(fit_sphere_levels(box, bulges), ref)
    assert "unreadable" in caplog.text
    with np.load(entry) as f:  # rewritten
        kept = dict(f)
    np.testing.assert_array_equal(kept["r"], ref[1][1])
    np.savez(entry, **(kept | {"r": kept["r"] * 0.9}))  # readable, but no longer a cover
    caplog.clear()
    with caplog.at_level("WARNING", logger="idf.spheres"):
        same(fit_sphere_levels(box, bulges), ref)
    assert "does not cover" in caplog.text
    with np.load(entry) as f:
        np.testing.assert_array_equal(f["r"], ref[1][1])
    fit_sphere_levels(box, (0.03,))
    assert len(entries()) == 3
    home = tmp_path / "home"
    monkeypatch.setenv("IDF_CACHE_DIR", "")
    monkeypatch.setenv("XDG_CACHE_HOME", str(home))
    assert sph.cache_root() is None
    fit_sphere_levels(box, (0.025,))
    assert not home.exists() and len(entries()) == 3
    monkeypatch.delenv("IDF_CACHE_DIR")
    assert sph.cache_root() == home / "idf"
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    monkeypatch.setenv("IDF_CACHE_DIR", str(blocked))  # not writable as a folder: fitted, not kept
    same(fit_sphere_levels(box, bulges), ref)
    assert blocked.read_text() == ""


def _check_bound(bound, minima, link_pairs, slack):
    """bound (configs, P) never above coal's distance, ≤ 0 in contact, and within ``slack`` of it
    for clear pairs closer than 10 cm; returns the close gaps."""
    gaps, contacts = [], 0
    for row, per_link in zip(bound, minima):
        for p, key in enumerate(map(tuple, link_pairs)):
            e = per_link[key]
            if e <= 0:
                contacts += 1
                assert row[p] <= 0.0, (key, e, row[p])
            else:
                assert row[p] <= e + 1e-9, (key, e, row[p])
                if e < 0.1:
                    gaps.append(e - row[p])
                    assert e - row[p] <= slack, (key, e, row[p])
    assert contacts >= 5  # the contact branch was exercised
    return np.array(gaps)


def test_sphere_distance_bounds_coal_from_below_within_the_bulges(robot, levels, exact):
    """Per link pair over 300 uniform configurations: each level's sphere distance never exceeds
    coal's exact one, is ≤ 0 whenever coal reports contact, and for clear pairs is within the two
    objects' bulges of it (8 cm coarse, 3 cm fine: the meshes are convex, so a ball within b of its
    object makes the bound lose at most b a side); the fine level is the tighter (medians measured:
    3.6 and 1.7 cm)."""
    qs, minima = exact
    coarse, fine = levels
    link_of = robot.geometry_link
    assert sorted(map(tuple, coarse.link_pairs)) == sorted({(link_of[int(a)], link_of[int(b)])
                                                             for a, b in robot.self_collision_pairs})
    medians = []
    for model, bulge in ((coarse, COARSE_BULGE), (fine, FINE_BULGE)):
        bound = np.array([model.link_pair_distances(model.world_centers(robot, q)) for q in qs])
        medians.append(np.median(_check_bound(bound, minima, model.link_pairs, 2 * bulge + 1e-6)))
    assert 0.0 <= medians[1] < 0.7 * medians[0], medians


@pytest.mark.parametrize("method", ["groups", "gather"])
def test_batched_self_distance_matches_the_reference(robot, levels, method, monkeypatch):
    """Torch (float64, any batch shape, both evaluation paths, in chunks too) = the
    per-configuration pinocchio reference: the coarse model unrefined, max(coarse, fine) where
    refined — everywhere (inf) or only where the coarse bound is below the threshold."""
    from idf.control import self_distance

    coarse, fine = levels
    sd = SelfDistance(robot, method=method)
    qs = robot.random_configurations(40, np.random.default_rng(3))
    ref_c = np.array([coarse.link_pair_distances(coarse.world_centers(robot, q)) for q in qs])
    ref_f = np.array([fine.link_pair_distances(fine.world_centers(robot, q)) for q in qs])
    both = np.maximum(ref_c, ref_f)
    q64 = torch.tensor(qs, dtype=torch.float64)
    out = sd.link_pair_distances(q64.reshape(4, 10, 7))
    assert out.shape == (4, 10, len(coarse.link_pairs))
    np.testing.assert_allclose(out.reshape(40, -1).numpy(), both, atol=1e-12)
    np.testing.assert_allclose(sd.link_pair_distances(q64, refine_below=-math.inf).numpy(), ref_c, atol=1e-12)
    below = float(np.quantile(ref_c, 0.3))  # some entries refined, most not
    part = np.where(ref_c < below, both, ref_c)
    assert 0 < np.count_nonzero(part != ref_c) < part.size // 2
    np.testing.assert_allclose(sd.link_pair_distances(q64, refine_below=below).numpy(), part, atol=1e-12)
    out32 = sd.link_pair_distances(torch.tensor(qs, dtype=torch.float32))
    np.testing.assert_allclose(out32.numpy(), both, atol=2e-6)
    monkeypatch.setattr(self_distance, "CHUNK", 7)  # 40 states in 6 passes, refined in small passes,
    monkeypatch.setattr(self_distance, "REFINE_CHUNK", 5000)  # with the FK poses given too
    np.testing.assert_allclose(sd.link_pair_distances(q64).numpy(), both, atol=1e-12)
    poses = sd.fk.joint_poses(q64)
    np.testing.assert_allclose(sd.link_pair_distances(q64, poses).numpy(), both, atol=1e-12)
    for a, b in zip(sd.fk.ee_pose(q64, poses), sd.fk.ee_pose(q64)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert sd.link_pair_distances(torch.zeros(0, 7)).shape == (0, len(coarse.link_pairs))
    for one in ((coarse,), coarse):  # one level: never refined
        np.testing.assert_allclose(SelfDistance(robot, spheres=one, method=method).link_pair_distances(q64).numpy(),
                                   ref_c, atol=1e-12)


def test_warp_self_distance_matches_the_reference(robot, levels):
    """The one-launch Warp kernel (here on the CPU; MPPI's default on CUDA) = the per-configuration
    reference in float32, at every refinement setting, for one and two models, any batch shape,
    with the FK poses given; it refuses float64 and more than two models."""
    coarse, fine = levels
    sd = SelfDistance(robot, method="warp")
    qs = robot.random_configurations(60, np.random.default_rng(8))
    qs[:20] = READY + 0.5 * np.random.default_rng(9).standard_normal((20, 7))  # close pairs: refined
    ref_c = np.array([coarse.link_pair_distances(coarse.world_centers(robot, q)) for q in qs])
    ref_f = np.array([fine.link_pair_distances(fine.world_centers(robot, q)) for q in qs])
    both = np.maximum(ref_c, ref_f)
    q32 = torch.tensor(qs, dtype=torch.float32)
    out = sd.link_pair_distances(q32.reshape(3, 20, 7))
    assert out.shape == (3, 20, len(coarse.link_pairs)) and out.dtype == torch.float32
    np.testing.assert_allclose(out.reshape(60, -1).numpy(), both, atol=2e-6)
    np.testing.assert_allclose(sd.link_pair_distances(q32, refine_below=-math.inf).numpy(), ref_c, atol=2e-6)
    below = float(np.quantile(ref_c, 0.3))
    part = np.where(ref_c < below, both, ref_c)
    assert 0 < np.count_nonzero(part != ref_c) < part.size // 2
    np.testing.assert_allclose(sd.link_pair_distances(q32, refine_below=below).numpy(), part, atol=2e-6)
    poses = sd.fk.joint_poses(q32)  # every joint, as MPPI's FK pass gives them
    np.testing.assert_allclose(sd.link_pair_distances(q32, poses, refine_below=below).numpy(), part, atol=2e-6)
    torch.testing.assert_close(sd.link_pair_distances(q32, refine_below=0.01),
                               SelfDistance(robot, method="groups").link_pair_distances(q32, refine_below=0.01),
                               rtol=0, atol=1e-6)
    np.testing.assert_allclose(SelfDistance(robot, spheres=coarse, method="warp").link_pair_distances(q32).numpy(),
                               ref_c, atol=2e-6)
    assert sd.link_pair_distances(torch.zeros(0, 7)).shape == (0, len(coarse.link_pairs))
    with pytest.raises(ConfigError, match="float32"):
        sd.link_pair_distances(q32.double())
    with pytest.raises(ConfigError, match="at most two"):
        SelfDistance(robot, spheres=(coarse, fine, fine), method="warp")
    cpu, cuda = torch.device("cpu"), torch.device("cuda")  # "auto": warp on CUDA where it applies
    auto = SelfDistance(robot)
    assert [auto.evaluation(d, t) for d, t in ((cpu, torch.float32), (cuda, torch.float32), (cuda, torch.float64))] \
        == ["groups", "warp", "gather"]
    assert SelfDistance(robot, spheres=(coarse, fine, fine)).evaluation(cuda, torch.float32) == "gather"
    assert SelfDistance(robot, method="groups").evaluation(cuda, torch.float32) == "groups"


def test_refining_inside_the_margin_gives_the_full_hinge(robot):
    """MPPI's hinge on the bound refined only below its margin equals the hinge on the bound
    refined everywhere (where the coarse bound is past the margin both leave the hinge at 0)."""
    sd = SelfDistance(robot)
    q = torch.tensor(READY + 0.5 * np.random.default_rng(5).standard_normal((3000, 7)), dtype=torch.float64)
    m = 0.01
    hinge = lambda d: (m - d).clamp_min(0).sum(-1)  # noqa: E731
    part, full = sd.link_pair_distances(q, refine_below=m), sd.link_pair_distances(q)
    assert torch.count_nonzero(hinge(part)) > 10  # the close states are there
    torch.testing.assert_close(hinge(part), hinge(full), rtol=0, atol=1e-12)
    assert torch.count_nonzero(part != full) > 0  # and it did skip work


def test_self_distance_refuses_bad_settings(robot, levels):
    with pytest.raises(ConfigError, match="method"):
        SelfDistance(robot, method="fast")
    with pytest.raises(ConfigError, match="NaN"):
        SelfDistance(robot, refine_below=math.nan)
    with pytest.raises(ConfigError, match="NaN"):
        SelfDistance(robot).link_pair_distances(torch.zeros(1, 7), refine_below=math.nan)
    with pytest.raises(ConfigError, match="sphere models"):
        SelfDistance(robot, spheres=())


@pytest.mark.parametrize("weight, impl", [(5000.0, "auto"), (0.0, "auto"), (5000.0, "warp")])
def test_mppi_self_collision_term_keeps_the_arm_off_itself(robot, weight, impl):
    """A position goal beside the base that the unconstrained reach folds the arm into itself for
    (coal: −1.2 cm): with the sphere term (torch on the CPU, or the Warp kernel CUDA runs) the arm
    reaches it with centimetres of exact clearance."""
    from idf.control.mppi import CostConfig, Mppi, MppiConfig

    goal = np.array([-0.15, -0.1, 0.25])
    mppi = Mppi(robot, None, MppiConfig(particles=200, horizon=20, seed=0, self_distance_impl=impl,
                                        cost=CostConfig(self_collision=weight)))
    assert (mppi.self_distance is not None) == (weight > 0)
    assert weight == 0 or mppi.self_distance.method == impl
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


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")
def test_cuda_self_distance_matches_the_cpu(robot):
    """The CUDA paths (padded gathers in float64; the Warp kernel, the float32 default) = the
    CPU's per-pair path."""
    sd = SelfDistance(robot)
    q = torch.tensor(robot.random_configurations(3000, np.random.default_rng(6)), dtype=torch.float64)
    q[:1000] = torch.tensor(READY) + 0.5 * torch.randn(1000, 7, generator=torch.Generator().manual_seed(0),
                                                      dtype=torch.float64)
    for below in (0.01, math.inf):
        torch.testing.assert_close(sd.link_pair_distances(q.cuda(), refine_below=below).cpu(),
                                   sd.link_pair_distances(q, refine_below=below), rtol=0, atol=1e-9)
        q32 = q.float()
        torch.testing.assert_close(sd.link_pair_distances(q32.cuda(), refine_below=below).cpu(),
                                   sd.link_pair_distances(q32, refine_below=below), rtol=0, atol=2e-6)
