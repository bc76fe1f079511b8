"""Exact signed distances between points and the links of a robot: the ground truth of the IDF.

``d_k(q, y)`` is the signed Euclidean distance (m) from a point ``y`` (base frame) to the collision
geometry of link ``k`` at configuration ``q`` (rad): positive outside, negative inside. A link
made of several collision objects (the Panda ``hand``: hand mesh + 8 finger boxes) takes the
minimum over its objects, so a point inside any of them is negative.

Method (see docs/exact-distances.md for the measured errors):

* kinematics: pinocchio forward kinematics; each object's placement is its joint placement
  composed with the object's fixed placement in the joint frame;
* magnitude: coal distance from the point (a ``coal.Sphere`` of radius 0) to the object, in the
  object's own frame. For a mesh (coal BVH) this is the exact distance to the nearest triangle;
  coal treats the mesh as a triangle soup, so it is positive on both sides of the surface;
* sign of meshes: an inside test on the closed mesh, the generalized winding number
  (Van Oosterom-Strackee solid angles), run only for points inside the mesh's convex hull
  (outside the hull means outside the mesh). Meshes must be closed (every edge shared by exactly
  two triangles); this is checked when an :class:`ExactDistance` is built;
* primitives (boxes, spheres, capsules, ...): coal's signed shape-to-shape distance (analytic for
  sphere-box: negative penetration depth inside).

Out-of-limit configurations: by default every entry point raises
:class:`~idf.errors.ValidationError` for ``q`` outside the URDF joint limits; with
``check_limits=False`` the distances are computed anyway (the geometry is defined for any ``q``;
the dataset and the learned model only cover the limits).

An :class:`ExactDistance` owns a :class:`~idf.robot.Robot` (pinocchio ``Data``) and coal
request/result buffers: use one per process or thread. :func:`exact_distances` spreads a large
batch of pairs over worker processes, each with its own instance.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import signal
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import coal
import numpy as np
import pinocchio as pin
from tqdm.auto import tqdm

from idf import validate
from idf.errors import ConfigError, ValidationError
from idf.robot import Robot, RobotConfig, load_robot

__all__ = ["ExactDistance", "Solid", "exact_distances", "default_workers", "mesh_arrays", "worker_pool"]

_WINDING_BLOCK = 1024  # points per block of the vectorized winding number (memory ~ block x T)


@dataclass(frozen=True)
class Solid:
    """One collision object, described in its own frame (the coal geometry's frame).

    Attributes:
        name: the pinocchio geometry object name (e.g. ``panda_leftfinger_2``).
        link: index of the distance-function link it belongs to.
        joint: pinocchio joint id that carries it (0 = base).
        joint_placement: (4, 4) pose of the object frame in the joint frame.
        geometry: the coal geometry.
        center, radius: a bounding sphere in the object frame (m); ``radius`` may be ``inf``.
        surface: (T, 3, 3) triangles of its boundary in the object frame (m), outward
            counter-clockwise, or ``None`` for shapes without a triangle surface.
        hull: (F, 4) convex-hull half-spaces ``[n, c]`` with ``n . p + c <= 0`` inside, for
            meshes (sign from an inside test); ``None`` for coal primitives (signed by coal).
        bounds: (2, 3) axis-aligned bounds [lower, upper] of ``surface`` (m), or ``None``.
    """

    name: str
    link: int
    joint: int
    joint_placement: np.ndarray
    geometry: coal.CollisionGeometry
    center: np.ndarray
    radius: float
    surface: np.ndarray | None
    hull: np.ndarray | None
    bounds: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        return self.hull is not None

    def contains(self, p: np.ndarray) -> np.ndarray:
        """For a mesh: whether points ``p`` (M, 3, object frame) are inside it (winding number)."""
        if self.hull is None or self.surface is None:
            raise ValidationError(f"{self.name}: contains() needs a closed mesh")
        inside = np.zeros(len(p), dtype=bool)
        lo, hi = self.bounds if self.bounds is not None else (-np.inf, np.inf)
        idx = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1))
        if idx.size:
            in_hull = np.all(p[idx] @ self.hull[:, :3].T + self.hull[:, 3] <= 1e-12, axis=1)
            idx = idx[in_hull]
        if idx.size:
            inside[idx] = np.abs(winding_numbers(p[idx], self.surface)) > 0.5
        return inside

    def area(self) -> float:
        """Surface area (m^2), 0 when there is no triangle surface."""
        if self.surface is None:
            return 0.0
        return float(_triangle_areas(self.surface).sum())


def winding_numbers(p: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Generalized winding number of the closed triangle surface ``triangles`` (T, 3, 3) around
    points ``p`` (M, 3): ~1 inside an outward-oriented closed mesh, ~0 outside."""
    out = np.empty(len(p))
    for s in range(0, len(p), _WINDING_BLOCK):
        blk = p[s : s + _WINDING_BLOCK]
        a = triangles[None, :, 0, :] - blk[:, None, :]
        b = triangles[None, :, 1, :] - blk[:, None, :]
        c = triangles[None, :, 2, :] - blk[:, None, :]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("mtk,mtk->mt", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("mtk,mtk->mt", a, b) * lc
            + np.einsum("mtk,mtk->mt", b, c) * la
            + np.einsum("mtk,mtk->mt", c, a) * lb
        )
        out[s : s + _WINDING_BLOCK] = np.arctan2(det, den).sum(axis=1) / (2.0 * math.pi)
    return out


def _triangle_areas(tri: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _box_triangles(half: np.ndarray) -> np.ndarray:
    """The 12 outward counter-clockwise triangles of an axis-aligned box of half sizes ``half``."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    faces = [  # quads as corner indices (bit order x, y, z), outward counter-clockwise
        (0, 1, 3, 2), (4, 6, 7, 5),  # -x, +x
        (0, 4, 5, 1), (2, 3, 7, 6),  # -y, +y
        (0, 2, 6, 4), (1, 5, 7, 3),  # -z, +z
    ]
    tris = [(f[0], f[1], f[2]) for f in faces] + [(f[0], f[2], f[3]) for f in faces]
    return corners[np.array(tris)]


def mesh_arrays(geo) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices (V, 3) m (float64) and triangles (T, 3) (int64) of a coal BVH mesh in its own
    frame; None for other geometry or a mesh without triangles."""
    if not isinstance(geo, coal.BVHModelBase) or geo.num_tris == 0:
        return None
    verts = np.array(geo.vertices(), dtype=np.float64).reshape(-1, 3)
    idx = np.array([[geo.tri_indices(i)[j] for j in range(3)] for i in range(geo.num_tris)], np.int64)
    return verts, idx


def _mesh_triangles(geo: coal.BVHModelBase, name: str) -> np.ndarray:
    mesh = mesh_arrays(geo)
    if mesh is None:
        raise ConfigError(f"collision mesh {name!r}: has no triangles")
    verts, idx = mesh
    # Weld duplicated vertices (STL stores each triangle's corners) before the closedness check.
    _, weld = np.unique(np.round(verts, 9), axis=0, return_inverse=True)
    welded = weld.reshape(-1)[idx]
    edges = np.sort(np.concatenate([welded[:, [0, 1]], welded[:, [1, 2]], welded[:, [2, 0]]]), axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    if np.any(count != 2):
        raise ConfigError(
            f"collision mesh {name!r}: not closed ({int(np.sum(count != 2))} of {len(count)} edges "
            f"are not shared by exactly two triangles); the inside test needs a closed mesh"
        )
    tri = verts[idx]
    if np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) < 0:  # inward: flip
        tri = tri[:, ::-1].copy()
    return tri


def _hull_halfspaces(tri: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    return ConvexHull(tri.reshape(-1, 3)).equations


def _make_solid(robot: Robot, gid: int, link: int) -> Solid:
    go = robot.geom_model.geometryObjects[gid]
    geo = go.geometry
    surface = hull = bounds = None
    if isinstance(geo, coal.BVHModelBase):
        surface = _mesh_triangles(geo, go.name)
        hull = _hull_halfspaces(surface)
        verts = surface.reshape(-1, 3)
        bounds = np.stack([verts.min(axis=0), verts.max(axis=0)])
        center = bounds.mean(axis=0)
        radius = float(np.linalg.norm(verts - center, axis=1).max())
    elif isinstance(geo, coal.Box):
        half = np.array(geo.halfSide, dtype=np.float64)
        surface = _box_triangles(half)
        center, radius = np.zeros(3), float(np.linalg.norm(half))
    elif isinstance(geo, coal.ShapeBase):
        geo.computeLocalAABB()
        center, radius = np.array(geo.aabb_center, dtype=np.float64), float(geo.aabb_radius)
    else:
        raise ConfigError(
            f"collision object {go.name!r}: unsupported geometry {type(geo).__name__}; "
            f"expected a closed mesh or a coal primitive shape"
        )
    return Solid(
        name=go.name,
        link=link,
        joint=int(go.parentJoint),
        joint_placement=go.placement.homogeneous.copy(),
        geometry=geo,
        center=center,
        radius=radius,
        surface=surface,
        hull=hull,
        bounds=bounds,
    )


class ExactDistance:
    """Exact signed point-to-link distances of one robot (one instance per process or thread).

    Args:
        robot: a :class:`~idf.robot.Robot` (owned from now on) or a robot name/config path.
        check_limits: raise :class:`~idf.errors.ValidationError` for ``q`` outside the joint
            limits (default); ``False`` computes the distances for any finite ``q``.

    Attributes:
        robot, link_names (K,), num_links, solids (one :class:`Solid` per collision object).
    """

    def __init__(self, robot: Robot | str = "panda", check_limits: bool = True):
        if isinstance(robot, str):
            robot = load_robot(robot)
        elif not isinstance(robot, Robot):
            raise ConfigError(f"robot: expected a Robot or a robot name, got {type(robot).__name__}")
        self.robot = robot
        self.check_limits = bool(check_limits)
        self.link_names = robot.link_names
        self.num_links = robot.num_links
        solids = [None] * len(robot.geom_model.geometryObjects)
        for k, gids in enumerate(robot.link_geometry_ids):
            for gid in gids:
                solids[gid] = _make_solid(robot, gid, k)
        self.solids: tuple[Solid, ...] = tuple(s for s in solids if s is not None)
        index = {s.name: i for i, s in enumerate(self.solids)}
        # Per link: its solids, largest first (their distance bounds prune the small ones).
        self._groups = tuple(
            tuple(
                sorted(
                    (index[robot.geom_model.geometryObjects[g].name] for g in gids),
                    key=lambda i: -self.solids[i].radius,
                )
            )
            for gids in robot.link_geometry_ids
        )
        self._joints = np.array([s.joint for s in self.solids])
        self._jMg = np.stack([s.joint_placement for s in self.solids])
        self._point = coal.Sphere(0.0)
        self._calls = [coal.ComputeDistance(s.geometry, self._point) for s in self.solids]
        self._identity = coal.Transform3s()
        self._tf = coal.Transform3s()
        self._request = coal.DistanceRequest()
        self._result = coal.DistanceResult()

    # ----------------------------------------------------------------------------- validation
    def _q(self, q: object, shape: tuple[int | None, ...], name: str = "q") -> np.ndarray:
        q = validate.array(q, name, shape)
        if self.check_limits:
            validate.within_limits(q, self.robot.lower, self.robot.upper, name)
        return q

    @staticmethod
    def _y(y: object, shape: tuple[int | None, ...], name: str = "y") -> np.ndarray:
        return validate.array(y, name, shape)

    # ----------------------------------------------------------------------------- public API
    def points(self, q: object, y: object) -> np.ndarray:
        """One configuration ``q`` (dof,) rad, many points ``y`` (P, 3) m (base frame) →
        signed distances (P, K) m. Forward kinematics runs once."""
        q = self._q(q, (self.robot.dof,))
        y = self._y(y, (None, 3))
        H = self.placements(q[None])[0]
        return self.at_placements(np.broadcast_to(H, (len(y),) + H.shape), y)

    def pairs(self, q: object, y: object) -> np.ndarray:
        """Pairs ``q`` (N, dof) rad and ``y`` (N, 3) m (base frame) → signed distances (N, K) m."""
        q = self._q(q, (None, self.robot.dof))
        y = self._y(y, (None, 3))
        if len(q) != len(y):
            raise ValidationError(f"q, y: expected the same number of rows, got {len(q)} and {len(y)}")
        return self.at_placements(self.placements(q), y)

    def grid(self, q: object, y: object) -> np.ndarray:
        """Every configuration ``q`` (B, dof) rad with every point ``y`` (P, 3) m →
        signed distances (B, P, K) m."""
        q = self._q(q, (None, self.robot.dof))
        y = self._y(y, (None, 3))
        H = self.placements(q)
        out = np.empty((len(q), len(y), self.num_links))
        for b in range(len(q)):
            out[b] = self.at_placements(np.broadcast_to(H[b], (len(y),) + H.shape[1:]), y)
        return out

    # ----------------------------------------------------------------------------- lower level
    def placements(self, q: np.ndarray) -> np.ndarray:
        """Poses (N, S, 4, 4) of every solid in the base frame for configurations ``q`` (N, dof)
        (not validated: callers validate)."""
        model, data = self.robot.model, self.robot.data
        joints = range(1, model.njoints)
        oMi = np.empty((len(q), model.njoints, 4, 4))
        oMi[:, 0] = np.eye(4)  # the base (universe) joint
        for n in range(len(q)):
            pin.forwardKinematics(model, data, q[n])
            placements = data.oMi
            oMi[n, 1:] = [placements[j].homogeneous for j in joints]
        return oMi[:, self._joints] @ self._jMg

    def at_placements(self, H: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Signed distances (N, K) m of points ``y`` (N, 3) (base frame) given solid poses
        ``H`` (N, S, 4, 4) from :meth:`placements` (not validated)."""
        # Points in every solid's frame: p = R^T (y - t), shape (N, S, 3).
        local = np.einsum("nsji,nsj->nsi", H[..., :3, :3], y[:, None, :] - H[..., :3, 3])
        out = np.empty((len(y), self.num_links))
        for k, group in enumerate(self._groups):
            best = np.full(len(y), np.inf)
            for i in group:
                p = local[:, i]
                if len(group) == 1:
                    best = self._solid_distances(i, p)
                    continue
                s = self.solids[i]
                # Lower bound from the bounding sphere: skip points it cannot improve.
                need = np.flatnonzero(np.linalg.norm(p - s.center, axis=1) - s.radius < best)
                if need.size:
                    best[need] = np.minimum(best[need], self._solid_distances(i, p[need]))
            out[:, k] = best
        return out

    def _solid_distances(self, i: int, p: np.ndarray) -> np.ndarray:
        """Signed distances (M,) of points ``p`` (M, 3) in the frame of solid ``i``."""
        call, tf, req, res, ident = self._calls[i], self._tf, self._request, self._result, self._identity
        d = np.empty(len(p))
        p = np.ascontiguousarray(p)
        for m, row in enumerate(p):
            tf.setTranslation(row)
            res.clear()
            d[m] = call(ident, tf, req, res)
        s = self.solids[i]
        if s.is_mesh:
            inside = s.contains(p)
            d[inside] = -np.abs(d[inside])
        return d


# --------------------------------------------------------------------------------- parallel
def default_workers() -> int:
    """Number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def worker_pool(workers: int, initializer: Callable, initargs: Sequence) -> Iterator[mp.pool.Pool]:
    """A ``spawn`` process pool (safe beside threads in the parent) whose workers run single
    threaded BLAS, so ``workers`` processes use ``workers`` cores, and ignore SIGINT (the parent
    handles Ctrl-C). Terminated on exit."""
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in keys}
    for k in keys:
        os.environ.setdefault(k, "1")
    try:
        pool = mp.get_context("spawn").Pool(
            workers, initializer=_worker_start, initargs=(initializer, tuple(initargs))
        )
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    try:
        yield pool
    finally:
        pool.terminate()
        pool.join()


def _worker_start(initializer: Callable, initargs: tuple) -> None:
    # Ctrl-C reaches the whole process group: the parent handles it (terminating the pool),
    # workers ignore it instead of printing one traceback each.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    initializer(*initargs)


_WORKER: ExactDistance | None = None


def _init_distance_worker(config: RobotConfig) -> None:
    global _WORKER
    _WORKER = ExactDistance(Robot(config), check_limits=False)


def _distance_chunk(args: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    assert _WORKER is not None
    q, y = args
    return _WORKER.at_placements(_WORKER.placements(q), y)


def exact_distances(
    q: object,
    y: object,
    robot: Robot | str = "panda",
    workers: int | None = None,
    progress: bool = False,
    check_limits: bool = True,
    chunk_size: int = 2048,
) -> np.ndarray:
    """Signed distances (N, K) float64 m for pairs ``q`` (N, dof) rad, ``y`` (N, 3) m (base frame).

    Args:
        robot: robot name/config path, or a :class:`~idf.robot.Robot` (its config is reloaded
            in each worker).
        workers: processes (default: every core this process may use); 1 runs in-process.
        progress: show a tqdm bar over chunks.
        check_limits: see :class:`ExactDistance`.
        chunk_size: pairs per task.
    """
    rb = robot if isinstance(robot, Robot) else load_robot(robot, shared=True)
    q = validate.array(q, "q", (None, rb.dof))
    y = validate.array(y, "y", (None, 3))
    if len(q) != len(y):
        raise ValidationError(f"q, y: expected the same number of rows, got {len(q)} and {len(y)}")
    if check_limits:
        validate.within_limits(q, rb.lower, rb.upper, "q")
    if workers is None:
        workers = default_workers()
    if not isinstance(workers, int) or workers < 1:
        raise ValidationError(f"workers: expected a positive integer, got {workers!r}")
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValidationError(f"chunk_size: expected a positive integer, got {chunk_size!r}")
    starts = range(0, len(q), chunk_size)
    tasks = [(q[s : s + chunk_size], y[s : s + chunk_size]) for s in starts]
    out = np.empty((len(q), rb.num_links))
    bar = tqdm(total=len(q), unit="pair", desc="exact distances", disable=not progress)
    workers = min(workers, max(1, len(tasks)))
    with bar:
        if workers == 1:
            ed = ExactDistance(rb.copy(), check_limits=False)
            for s, (qc, yc) in zip(starts, tasks):
                out[s : s + len(qc)] = ed.at_placements(ed.placements(qc), yc)
                bar.update(len(qc))
        else:
            with worker_pool(workers, _init_distance_worker, (rb.config,)) as pool:
                for s, d in zip(starts, pool.imap(_distance_chunk, tasks)):
                    out[s : s + len(d)] = d
                    bar.update(len(d))
    return out
