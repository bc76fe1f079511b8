"""A conservative sphere model of the robot's collision geometry, for batched self-distance bounds.

The exact self-clearance (:mod:`idf.self_collision`, coal) costs ~1 ms a configuration; a
sampling MPC needs it for N·H = 15 000 rollout states every iteration. Spheres give a bound
that batches: each collision object (a mesh or a box) is covered by a few balls fixed in its
joint's frame, and for two covered objects A ⊂ ∪ S_i, B ⊂ ∪ T_j,

    d(A, B) ≥ min_ij (|c_i − c_j| − r_i − r_j),

so the sphere distance never exceeds the true one (``tests/test_spheres.py`` checks it against
coal over hundreds of configurations, contacts among them), and a state the spheres call clear is
clear.

Fitting (deterministic, from the geometry alone; both Panda models in ~3 s, kept in a cache
between processes: :func:`fit_sphere_levels`): a box gets the ball
of its 8 corners (a ball holding a convex set's corners holds the set). A mesh is covered greedily
under a *bulge* b: its surface cut into pieces of at most 1 cm, candidate centers on a grid inside
its convex hull (1 cm, coarser past ~1500 points), a candidate at depth d may take a piece whose
farthest vertex is within d + b, and the candidate taking most untaken pieces becomes a ball until
all are taken (:func:`fit_sphere_levels`). A ball is convex, so it holds the pieces whose vertices it holds:
the balls cover the surface, and two solids' distance (or first contact) is attained on their
surfaces. A ball of radius ≤ d + b centered at depth d lies within b of the hull, so for convex
objects (the Panda's collision meshes are) the bound is at most b_A + b_B below the true distance.

How loose, on the Panda (300–500 uniform configurations, clear link pairs closer than 10 cm;
``tests/test_spheres.py``, ``make bench-self-collision``): the coarse model (b = 4 cm, 38 balls)
is 3.6 cm below coal in the median, the fine one (b = 1.5 cm, 204 balls) 1.7 cm, at most 2.8 cm
(the guarantee: 3 cm). The earlier fit (4 k-means centers a mesh, radius to the farthest vertex)
gave 4.1 cm with 36 balls and did not tighten with more balls; bounding the bulge does.
:mod:`idf.control.self_distance` bounds every state with the coarse model and refines the
close entries with the fine one.

Frames: centers in the parent joint's frame (m), the frames of :class:`~idf.control.batched_fk.BatchedFK`.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np

from idf.distances import mesh_arrays
from idf.errors import ConfigError
from idf.files import save_npz

__all__ = ["COARSE_BULGE", "FINE_BULGE", "RobotSpheres", "cache_root", "fit_sphere_levels", "fit_spheres",
           "robot_spheres"]

COARSE_BULGE = 0.04  # m: the model every state is bounded with (38 balls on the Panda)
FINE_BULGE = 0.015  # m: the model close pairs are refined with (204 balls)

_log = logging.getLogger(__name__)
_CODE = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()  # a fit of other code is another fit


def cache_root() -> Path | None:
    """Where fitted balls are kept between processes: ``$IDF_CACHE_DIR`` (set but empty: nowhere),
    else ``$XDG_CACHE_HOME/idf`` or ``~/.cache/idf`` (no home: nowhere)."""
    root = os.environ.get("IDF_CACHE_DIR")
    if root is not None:
        return Path(root) if root.strip() else None
    if xdg := os.environ.get("XDG_CACHE_HOME"):
        return Path(xdg) / "idf"
    try:
        return Path.home() / ".cache" / "idf"
    except RuntimeError:  # no home directory (a bare container user): no cache
        return None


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


def _interior_grid(v: np.ndarray, spacing: float, most: int) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) of a regular grid strictly inside the convex hull of ``v`` and their depths
    (n,) m, the distance to the hull's boundary (the vertices at depth 0 if the hull is flat or
    thinner than the grid). The spacing grows past ``spacing`` (m) to keep about ``most`` points."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(v)
    except QhullError:  # flat or degenerate: centers among the vertices (still a valid cover)
        return v, np.zeros(len(v))
    eq = hull.equations  # n·x + d ≤ 0 inside, |n| = 1
    spacing = max(spacing, (hull.volume / most) ** (1 / 3))
    lo, hi = v.min(0), v.max(0)
    axes = [np.arange(a + 0.5 * spacing, b, spacing) for a, b in zip(lo, hi)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    depth = -(g @ eq[:, :3].T + eq[:, 3]).max(1)
    inside = depth > 0
    if not inside.any():
        return v, np.zeros(len(v))
    return g[inside], depth[inside]


def _reach(points: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """(t, n) m: the farthest vertex of each piece (t, 3, 3) from each point (n, 3), in float32
    (for choosing balls; their radii are computed exactly). Distances go to the pieces' shared
    vertices once, then the max over each piece's three."""
    import torch

    flat = pieces.reshape(-1, 3)
    uniq, inv = np.unique(np.round(flat, 9), axis=0, return_inverse=True)  # the shared vertices once
    d = torch.cdist(torch.as_tensor(uniq, dtype=torch.float32), torch.as_tensor(points, dtype=torch.float32))
    idx = torch.as_tensor(inv.reshape(-1, 3))
    out = torch.maximum(d[idx[:, 0]], d[idx[:, 1]])
    torch.maximum(out, d[idx[:, 2]], out=out)
    return out.numpy()


def _cover(points: np.ndarray, pieces: np.ndarray, excess: np.ndarray, bulge: float) -> tuple[np.ndarray, np.ndarray]:
    """Greedy set cover of the pieces by candidate balls allowed ``bulge`` beyond their depth."""
    take = excess <= bulge  # (pieces, candidates)
    lone = np.flatnonzero(~take.any(1))  # thin features: the candidate needing least bulge
    take[lone, np.argmin(excess[lone], 1)] = True
    free = np.ones(len(pieces), bool)
    counts = take.sum(0)
    chosen = []
    while free.any():
        c = int(np.argmax(counts))
        new = np.flatnonzero(take[:, c] & free)
        chosen.append(c)
        free[new] = False
        counts -= take[new].sum(0)
    chosen = np.array(chosen)
    label = np.argmin(np.where(take[:, chosen], excess[:, chosen], np.inf), 1)  # one ball a piece
    keep = [i for i in range(len(chosen)) if np.any(label == i)]
    centers = points[chosen[keep]]
    radii = np.array([np.sqrt(((pieces[label == i].reshape(-1, 3) - points[chosen[i]]) ** 2).sum(1)).max() for i in keep])
    return centers, radii


def fit_sphere_levels(geometry, bulges: Sequence[float] = (COARSE_BULGE,), grid: float = 0.01,
                      piece: float = 0.01, most: int = 1500, cache: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
    """Balls covering one collision object's surface, one set per ``bulges`` entry: each a pair of
    centers (k, 3) m in the object's frame and radii (k,) m.

    A box gets the ball of its corners; a sphere is itself. A mesh: the surface is cut into
    triangles no longer than ``piece`` (m); the candidates are a ``grid`` (m, coarser when there
    would be more than ``most``) of points inside its convex hull, each at a depth d (its distance
    to the hull's boundary). A candidate may take a piece whose farthest vertex is within
    d + bulge: its ball then holds the piece and lies within ``bulge`` of the hull (it sits inside
    the ball of radius d the hull holds). Greedily the candidate taking most untaken pieces becomes
    a ball until every piece is taken (a piece no candidate takes within the bulge goes to the one
    needing least); each ball's radius then reaches exactly the farthest vertex of its pieces.
    Smaller bulge: tighter, more balls.

    A mesh's fit (~0.5 s each on the Panda's) is kept under :func:`cache_root` (``cache``), one
    file a level keyed by the mesh, the parameters and this module's code, and taken from there
    only after checking that its balls cover the mesh's pieces; the missing levels are fitted.
    """
    bulges = [float(b) for b in bulges]
    if not bulges or not all(0 < b < np.inf for b in bulges) or not grid > 0 or not piece > 0 or most < 1:
        raise ConfigError(f"fit_spheres: bulges {bulges} m, grid {grid} m and piece {piece} m "
                          f"(> 0, finite), most {most} (≥ 1)")
    if isinstance(geometry, coal.Sphere):  # itself
        return [(np.zeros((1, 3)), np.array([float(geometry.radius)]))] * len(bulges)
    if isinstance(geometry, coal.Box):  # the ball through its corners
        return [(np.zeros((1, 3)), np.array([float(np.linalg.norm(geometry.halfSide))]))] * len(bulges)
    mesh = mesh_arrays(geometry)
    if mesh is None:
        raise ConfigError(f"sphere model: geometry {type(geometry).__name__} is not supported "
                          f"(meshes with triangles, boxes and spheres are)")
    v, tris = mesh
    pieces = _subdivide(v, tris, piece)
    root = cache_root() if cache else None
    paths = [_entry(root, v, tris, (grid, piece, most, b)) if root else None for b in bulges]
    out = [_load_fit(p, pieces) if p else None for p in paths]
    if todo := [i for i, o in enumerate(out) if o is None]:  # the missing levels, in one pass
        points, depth = _interior_grid(v, grid, most)
        excess = _reach(points, pieces)
        excess -= depth[None].astype(np.float32)  # (pieces, candidates): the bulge each needs
        for i in todo:
            out[i] = _cover(points, pieces, excess, bulges[i])
            if paths[i] is not None:
                _store_fit(paths[i], out[i])
    return out


def _entry(root: Path, v: np.ndarray, tris: np.ndarray, params: tuple) -> Path:
    """The cache file of one level's fit: a hash of this module's code, the mesh and ``params``."""
    h = hashlib.sha256(_CODE.encode())
    for part in (v, tris, np.array(params, np.float64)):
        h.update(np.ascontiguousarray(part).tobytes())
    return root / "spheres" / f"{h.hexdigest()[:40]}.npz"


def _covers(centers: np.ndarray, radii: np.ndarray, pieces: np.ndarray, chunk: int = 4096) -> bool:
    """Whether each piece (t, 3, 3) lies in one ball: its three vertices inside that ball."""
    c2, lim = (centers**2).sum(1), (radii + 1e-9) ** 2
    for i in range(0, len(pieces), chunk):
        x = pieces[i : i + chunk].reshape(-1, 3)
        d2 = (x**2).sum(1)[:, None] - 2 * x @ centers.T + c2  # (3t, k) squared distances
        if not (d2 <= lim).reshape(-1, 3, len(radii)).all(1).any(1).all():
            return False
    return True


def _load_fit(path: Path, pieces: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The balls kept at ``path``, if that file holds a set that covers ``pieces`` (checked, so
    that a damaged or foreign file is refitted, never used); else None."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            c, r = np.asarray(f["c"], np.float64), np.asarray(f["r"], np.float64)
    except (OSError, ValueError, KeyError) as exc:
        _log.warning("sphere cache %s unreadable (%s): fitting again", path, exc)
        return None
    if not (c.ndim == 2 and c.shape[1] == 3 and r.shape == (len(c),) and len(r) > 0
            and np.isfinite(c).all() and np.isfinite(r).all() and (r > 0).all() and _covers(c, r, pieces)):
        _log.warning("sphere cache %s does not cover its mesh: fitting again", path)
        return None
    return c, r


def _store_fit(path: Path, fit: tuple[np.ndarray, np.ndarray]) -> None:
    """Keeps one level's balls at ``path``; where the cache cannot be written, the next process
    fits again."""
    try:
        save_npz(path, c=fit[0], r=fit[1])
    except OSError as exc:
        _log.info("sphere cache %s not written (%s)", path, exc)


def fit_spheres(geometry, bulge: float = COARSE_BULGE, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """One set of :func:`fit_sphere_levels`: centers (k, 3) m, radii (k,) m."""
    return fit_sphere_levels(geometry, (bulge,), **kwargs)[0]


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
    def fit(robot, bulges: Sequence[float] = (COARSE_BULGE,)) -> tuple["RobotSpheres", ...]:
        """One model per ``bulges`` entry (m), of every object of ``robot.self_collision_pairs``
        (objects in no pair get no ball); the objects' candidates are computed once for all."""
        objects = robot.geom_model.geometryObjects
        used = sorted({int(g) for pair in robot.self_collision_pairs for g in pair})
        fits = {gid: fit_sphere_levels(objects[gid].geometry, bulges) for gid in used}
        return tuple(RobotSpheres._assemble(robot, used, {g: f[i] for g, f in fits.items()}) for i in range(len(bulges)))

    @staticmethod
    def _assemble(robot, used: list[int], fits: dict) -> "RobotSpheres":
        objects = robot.geom_model.geometryObjects
        joint, center, radius, link, owner = [], [], [], [], []
        for gid in used:
            obj = objects[gid]
            c, r = fits[gid]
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


_FITTED: dict[tuple[str, float], RobotSpheres] = {}  # (robot files, bulge) → model


def robot_spheres(robot, bulges: Sequence[float] = (COARSE_BULGE, FINE_BULGE)) -> tuple[RobotSpheres, ...]:
    """The sphere models of ``robot``, one per ``bulges`` entry (m), each fitted once per process
    and robot file (the missing ones together; the default, coarse and fine: ~3 s on the Panda; from the cache
    of an earlier process 0.3 s on the 2-core VM, mostly cutting the meshes and checking the cover)."""
    name = f"{robot.config.urdf}|{robot.config.srdf}"
    wanted = [float(b) for b in bulges]
    missing = [b for b in dict.fromkeys(wanted) if (name, b) not in _FITTED]
    if missing:
        _FITTED.update({(name, b): m for b, m in zip(missing, RobotSpheres.fit(robot, missing))})
    return tuple(_FITTED[(name, b)] for b in wanted)
