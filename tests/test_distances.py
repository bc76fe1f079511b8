"""Exact distances against independent brute force (URDF chain by hand, STL triangles, boxes)."""

from __future__ import annotations

import numpy as np
import pytest

from idf.distances import ExactDistance, exact_distances, winding_numbers
from idf.errors import IdfError, ValidationError
from tests.conftest_ground_truth import (
    READY,
    brute_force_distances,
    chain,
    point_triangle_distance,
    surface_points,
)

TOL = 1e-9  # m (measured against the brute force: < 1e-15; a 50 µm placement bug must fail)
INF_Q = np.tile(READY, (2, 1))
INF_Q[1, 2] = np.inf


@pytest.fixture(scope="module")
def ed() -> ExactDistance:
    return ExactDistance("panda")


def _test_points(ed: ExactDistance, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points of every kind: workspace box, near every link surface (both sides), near fingers."""
    box = rng.uniform([-1.0, -1.0, -0.4], [1.0, 1.0, 1.4], size=(40, 3))
    p, n, _ = surface_points(q, 8, rng)
    near = p + n * rng.uniform(-0.02, 0.05, size=(len(p), 1))
    tcp = ed.robot.ee_pose(q)
    fingers = tcp[:3, 3] + rng.uniform(-0.08, 0.08, size=(30, 3))
    return np.concatenate([box, near, fingers])


@pytest.mark.parametrize("case", ["random0", "random1", "ready"])
def test_matches_brute_force(ed: ExactDistance, case: str) -> None:
    rng = np.random.default_rng({"random0": 0, "random1": 1, "ready": 2}[case])
    q = READY if case == "ready" else ed.robot.random_configurations(1, rng)[0]
    y = _test_points(ed, q, rng)
    got = ed.points(q, y)
    want = brute_force_distances(q, y)
    assert got.shape == (len(y), 9) and got.dtype == np.float64
    outside = want > 0
    assert np.max(np.abs(got - want)[outside]) <= TOL
    # Inside: the sign (and, here too, the magnitude).
    assert np.all(got[~outside] < 0)
    assert np.max(np.abs(got - want)[~outside], initial=0.0) <= TOL
    assert (~outside).sum() > 10  # the sample does reach inside the links


def test_mesh_centroids_are_inside(ed: ExactDistance) -> None:
    q = ed.robot.random_configurations(1, np.random.default_rng(3))[0]
    ch = chain()
    for k, urdf_links in enumerate(ch.config.links.values()):
        col = ch.collisions(urdf_links[0])[0]
        T = ch.link_pose(urdf_links[0], q) @ col.placement
        c_local = col.triangles.reshape(-1, 3).mean(axis=0)
        c = T[:3, :3] @ c_local + T[:3, 3]
        d = ed.points(q, c[None])[0, k]
        depth = point_triangle_distance(c_local[None], col.triangles)[0]
        assert d < 0, f"link {k}: centroid has d = {d}"
        assert d == pytest.approx(-depth, abs=TOL)


def test_points_just_inside_finger_boxes(ed: ExactDistance) -> None:
    q = ed.robot.random_configurations(1, np.random.default_rng(4))[0]
    ch = chain()
    hand = ed.link_names.index("hand")
    for link in ("panda_leftfinger", "panda_rightfinger"):
        T_link = ch.link_pose(link, q)
        for col in ch.collisions(link):
            T = T_link @ col.placement
            axis = int(np.argmax(col.half))  # the long axis: stays far from the other boxes
            for depth in (0.5e-3, 2e-3):
                local = np.zeros(3)
                local[axis] = col.half[axis] - depth
                y = T[:3, :3] @ local + T[:3, 3]
                d = ed.points(q, y[None])[0, hand]
                # This box alone gives -min(depth, smallest half size); an overlapping object
                # (another box, the hand mesh) can only make it deeper; and the value is the
                # independent brute force's
                assert d <= -min(depth, col.half.min()) + 1e-9
                assert d == pytest.approx(brute_force_distances(q, y[None])[0, hand], abs=TOL)


def test_winding_number_of_a_box() -> None:
    from idf.distances import _box_triangles

    tri = _box_triangles(np.array([0.1, 0.2, 0.3]))
    w = winding_numbers(np.array([[0, 0, 0], [0.09, 0.19, 0.29], [0.11, 0, 0], [1, 1, 1]]), tri)
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=1e-12)


def test_pairs_grid_and_points_agree(ed: ExactDistance) -> None:
    rng = np.random.default_rng(5)
    q = ed.robot.random_configurations(3, rng)
    y = rng.uniform(-0.6, 0.6, size=(4, 3)) + [0, 0, 0.5]
    g = ed.grid(q, y)
    assert g.shape == (3, 4, 9)
    for b in range(3):
        np.testing.assert_array_equal(g[b], ed.points(q[b], y))
    qq, yy = np.repeat(q, 4, axis=0), np.tile(y, (3, 1))
    np.testing.assert_allclose(ed.pairs(qq, yy), g.reshape(-1, 9), atol=1e-12)


def test_exact_distances_batched_and_parallel(ed: ExactDistance) -> None:
    rng = np.random.default_rng(6)
    q = ed.robot.random_configurations(60, rng)
    y = rng.uniform(-0.8, 0.8, size=(60, 3)) + [0, 0, 0.5]
    want = ed.pairs(q, y)
    np.testing.assert_array_equal(exact_distances(q, y, workers=1, chunk_size=7), want)
    np.testing.assert_array_equal(exact_distances(q, y, workers=2, chunk_size=16), want)
    assert exact_distances(q[:0], y[:0], workers=1).shape == (0, 9)


def test_limits_policy(ed: ExactDistance) -> None:
    q = np.zeros(7)  # joint 4 (index 3) upper limit is -0.0698 rad: q = 0 is outside
    y = np.array([[0.5, 0.0, 0.5]])
    with pytest.raises(ValidationError, match=r"q: joint 3 value 0 rad .* outside its limits"):
        ed.points(q, y)
    with pytest.raises(ValidationError, match="outside its limits"):
        exact_distances(q[None], y, workers=1)
    free = ExactDistance(ed.robot.copy(), check_limits=False)
    np.testing.assert_allclose(free.points(q, y), brute_force_distances(q, y), atol=TOL)
    np.testing.assert_allclose(exact_distances(q[None], y, workers=1, check_limits=False), free.points(q, y))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda ed: ed.points(np.zeros(6), np.zeros((1, 3))), r"q: expected shape \(7\), got \(6,\)"),
        (lambda ed: ed.points(READY, np.zeros((2, 2))), r"y: expected shape \(N, 3\), got \(2, 2\)"),
        (lambda ed: ed.points(READY, [[0.0, np.nan, 0.0]]), r"y: expected finite values, got nan"),
        (lambda ed: ed.points(READY, [["a", "b", "c"]]), r"y: expected a numeric array"),
        (lambda ed: ed.pairs(READY, np.zeros((1, 3))), r"q: expected shape \(N, 7\)"),
        (lambda ed: ed.pairs(np.tile(READY, (2, 1)), np.zeros((3, 3))), r"q, y: expected the same number"),
        (lambda ed: ed.grid(INF_Q, np.zeros((3, 3))), "q: expected finite values, got inf at index \\[1, 2\\]"),
        (lambda ed: exact_distances(np.tile(READY, (2, 1)), np.zeros((2, 3)), workers=0), "workers: expected a"),
        (lambda ed: exact_distances(np.tile(READY, (2, 1)), np.zeros((1, 3))), "q, y: expected the same number"),
    ],
)
def test_bad_input_is_a_clear_error(ed: ExactDistance, call, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        call(ed)


def test_bad_robot_argument() -> None:
    with pytest.raises(IdfError, match="robot"):
        ExactDistance(42)  # type: ignore[arg-type]
    with pytest.raises(IdfError, match="unknown"):
        ExactDistance("no-such-robot")
