"""A conservative sphere model of the robot's collision geometry, for batched self-distance bounds.

The exact self-clearance (:mod:`idf.self_collision`, coal) costs ~1 ms a configuration; a
sampling MPC needs it for N·H = 15 000 rollout states every iteration. Spheres give a bound
that batches: each collision object (a mesh or a box) is covered by a few balls fixed in its
joint's frame, and for two covered objects A ⊂ ∪ S_i, B ⊂ ∪ T_j,

    d(A, B) ≥ min_ij (|c_i − c_j| − r_i − r_j),

so the sphere distance never exceeds the true one (``tests/test_spheres.py`` checks it against
coal over hundreds of configurations, contacts among them), and a state the spheres call clear is
clear.

Fitting (deterministic, from the geometry alone, ~0.1 s an object): a box gets the ball of its
8 corners (a ball holding a convex set's corners holds the set). A mesh gets ``per_mesh`` centers
inside it (k-means of a grid of interior points: deep centers bulge least beyond a face); its
triangles are cut into pieces of at most 1 cm, each piece goes to the center its farthest vertex
is nearest to, and each ball's radius reaches the farthest vertex of its pieces. A ball is convex,
so it holds the pieces whose vertices it holds: the balls cover the surface, and two solids'
distance (or first contact) is attained on their surfaces.

How loose: on the Panda (4 balls a link mesh, 1 a finger box: 36 balls), for link pairs closer
than 10 cm the spheres' distance is 4.1–4.2 cm below coal's in the median (6.2–6.9 cm at p90;
300–500 uniform configurations, the test and ``make bench-self-collision``); more balls do not tighten it (8 a mesh: 4.5 cm) — the meshes' flat faces and
edges, not the count, set it. A cost on it is conservative by that much.

Frames: centers in the parent joint's frame (m), the frames of :class:`~idf.control.batched_fk.BatchedFK`.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np

from idf.distances import mesh_arrays
from idf.errors import ConfigError

__all__ = ["RobotSpheres", "fit_spheres", "robot_spheres"]


def _pattern(n: int) -> np.ndarray:
    """Barycentric weights (n², 3 corners, 3) of the n² triangles that tile a triangle split n ways."""
    out = []
    for i in range(n):
        for j in range(n - i):
            out.append([(i, j), (i + 1, j), (i, j + 1)])
            if i + j < n - 1:
                out.append([(i + 1, j), (i + 1, j + 1), (i, j + 1)])
    ij = np.array(out, np.float64) / n  # (n², 3, 2): weights of b and c
    return np.concatenate([1 - ij.sum(-1, keepdims=True), ij], -1)


def _subdivide(v: np.ndarray, tris: np.ndarray, edge: float) -> np.ndarray:
    """The surface as small triangles (t', 3, 3) m: each triangle split into n² similar ones,
    n = ⌈longest edge / ``edge``⌉ (they tile it exactly, so covering them covers it)."""
    corners = v[tris]  # (t, 3, 3)
    longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=-1).max(1)
    n = np.maximum(1, np.ceil(longest / edge)).astype(int)
    parts = [np.einsum("mkw,twd->tmkd", _pattern(int(m)), corners[n == m]).reshape(-1, 3, 3) for m in np.unique(n)]
    return np.concatenate(parts)


def _interior_grid(v: np.ndarray, spacing: float) -> np.ndarray:
    """Points (n, 3) of a regular grid inside the convex hull of ``v`` (its vertices if none)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        eq = ConvexHull(v).equations  # n·x + d ≤ 0 inside
    except QhullError:  # flat or degenerate: centers among the vertices (still a valid cover)
        return v
    lo, hi = v.min(0), v.max(0)
    axes = [np.arange(a + 0.5 * spacing, b, spacing) for a, b in zip(lo, hi)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    g = g[(g @ eq[:, :3].T + eq[:, 3] <= 0).all(1)]
    return g if len(g) else v


def _kmeans(x: np.ndarray, k: int, iterations: int = 50) -> np.ndarray:
    """k centers (k', 3), k' ≤ k: Lloyd's iterations from a farthest-point start (deterministic)."""
    seeds = [int(np.argmax(((x - x.mean(0)) ** 2).sum(1)))]
    for _ in range(1, min(k, len(x))):
        seeds.append(int(np.argmax(np.min(((x[:, None] - x[seeds][None]) ** 2).sum(-1), 1))))
    centers = x[seeds]
    for _ in range(iterations):
        label = np.argmin(((x[:, None] - centers[None]) ** 2).sum(-1), 1)
        new = np.array([x[label == i].mean(0) if np.any(label == i) else centers[i] for i in range(len(centers))])
        if np.allclose(new, centers):
            break
        centers = new
    return centers


def fit_spheres(geometry, per_mesh: int = 4, grid: float = 0.01, piece: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Balls covering one collision object's surface: centers (k, 3) m in the object's frame,
    radii (k,) m.

    A box gets the ball of its corners. A mesh: ``per_mesh`` centers from k-means of a ``grid``
    (m) of points inside its hull (deep centers bulge least beyond a face); its surface cut into
    triangles no longer than ``piece`` (m), each given to the center its farthest vertex is
    nearest to; each ball's radius reaches the farthest vertex of its triangles.
    """
    if per_mesh < 1 or not grid > 0 or not piece > 0:
        raise ConfigError(f"fit_spheres: per_mesh {per_mesh} (≥ 1), grid {grid} m and piece {piece} m (> 0)")
    if isinstance(geometry, coal.Sphere):  # itself
        return np.zeros((1, 3)), np.array([float(geometry.radius)])
    if isinstance(geometry, coal.Box):  # the ball through its corners
        return np.zeros((1, 3)), np.array([float(np.linalg.norm(geometry.halfSide))])
    mesh = mesh_arrays(geometry)
    if mesh is None:
        raise ConfigError(f"sphere model: geometry {type(geometry).__name__} is not supported "
                          f"(meshes with triangles, boxes and spheres are)")
    v, tris = mesh
    centers = _kmeans(_interior_grid(v, grid), per_mesh)
    pieces = _subdivide(v, tris, piece)
    # each piece to the center its farthest vertex is nearest to (the ball it grows least)
    reach = np.sqrt(((pieces[:, :, None] - centers[None, None]) ** 2).sum(-1)).max(1)  # (pieces, k)
    label = np.argmin(reach, 1)
    keep = [i for i in range(len(centers)) if np.any(label == i)]
    radii = [float(np.sqrt(((pieces[label == i].reshape(-1, 3) - centers[i]) ** 2).sum(1)).max()) for i in keep]
    return centers[keep], np.array(radii)


@dataclass(frozen=True)
class RobotSpheres:
    """The robot's collision objects as balls, and the self-collision pairs among them.

    Attributes:
        joint: (S,) parent joint of each ball, as an index into q's joints (−1: the base).
        center: (S, 3) m, in that joint's frame.
        radius: (S,) m.
        link: (S,) the distance function's link index of each ball.
        link_pairs: (P, 2) the link pairs that may touch (:attr:`Robot.self_collision_pairs`).
        pair_a, pair_b: (P, M) ball indices: row p lists the ball pairs of link pair p, padded
            by repeating its first pair (a min over the row is unchanged by the padding).
    """

    joint: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    link: np.ndarray
    link_pairs: np.ndarray
    pair_a: np.ndarray
    pair_b: np.ndarray

    @staticmethod
    def fit(robot, per_mesh: int = 4) -> "RobotSpheres":
        """Fit every object of ``robot.self_collision_pairs`` (objects in no pair get no ball)."""
        objects = robot.geom_model.geometryObjects
        used = sorted({int(g) for pair in robot.self_collision_pairs for g in pair})
        joint, center, radius, link, owner = [], [], [], [], []
        for gid in used:
            obj = objects[gid]
            c, r = fit_spheres(obj.geometry, per_mesh)
            R, t = np.asarray(obj.placement.rotation), np.asarray(obj.placement.translation)
            center.append(c @ R.T + t)  # object frame → its joint's frame
            radius.append(r)
            joint += [int(obj.parentJoint) - 1] * len(r)
            link += [robot.geometry_link[gid]] * len(r)
            owner += [gid] * len(r)
        owner_arr = np.array(owner, np.int64)
        by_link: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for a, b in robot.self_collision_pairs:
            key = (robot.geometry_link[int(a)], robot.geometry_link[int(b)])
            balls = [(i, j) for i in np.flatnonzero(owner_arr == a) for j in np.flatnonzero(owner_arr == b)]
            by_link.setdefault(key, []).extend(balls)
        keys = sorted(by_link)
        width = max((len(by_link[k]) for k in keys), default=1)
        pa = np.array([[p[0] for p in by_link[k]] + [by_link[k][0][0]] * (width - len(by_link[k])) for k in keys],
                      np.int64).reshape(-1, width)
        pb = np.array([[p[1] for p in by_link[k]] + [by_link[k][0][1]] * (width - len(by_link[k])) for k in keys],
                      np.int64).reshape(-1, width)
        return RobotSpheres(
            joint=np.array(joint, np.int64),
            center=np.concatenate(center).reshape(-1, 3) if center else np.zeros((0, 3)),
            radius=np.concatenate(radius) if radius else np.zeros(0),
            link=np.array(link, np.int64),
            link_pairs=np.array(keys, np.int64).reshape(-1, 2),
            pair_a=pa,
            pair_b=pb,
        )

    @property
    def count(self) -> int:
        return len(self.radius)

    def world_centers(self, robot, q: np.ndarray) -> np.ndarray:
        """(S, 3) m ball centers in the base frame at one configuration (pinocchio; a reference)."""
        import pinocchio as pin

        pin.forwardKinematics(robot.model, robot.data, np.asarray(q, np.float64))
        out = np.empty_like(self.center)
        for s in range(self.count):
            M = robot.data.oMi[int(self.joint[s]) + 1]
            out[s] = M.act(self.center[s])
        return out

    def link_pair_distances(self, centers: np.ndarray) -> np.ndarray:
        """(..., P) m: per link pair the smallest |c_a − c_b| − r_a − r_b from centers (..., S, 3)."""
        ca, cb = centers[..., self.pair_a, :], centers[..., self.pair_b, :]
        d = np.linalg.norm(ca - cb, axis=-1) - self.radius[self.pair_a] - self.radius[self.pair_b]
        return d.min(-1)


_FITTED: dict[tuple[str, int], RobotSpheres] = {}


def robot_spheres(robot, per_mesh: int = 4) -> RobotSpheres:
    """The sphere model of ``robot`` (fitted once per process and robot file)."""
    key = (f"{robot.config.urdf}|{robot.config.srdf}", per_mesh)
    if key not in _FITTED:
        _FITTED[key] = RobotSpheres.fit(robot, per_mesh)
    return _FITTED[key]
