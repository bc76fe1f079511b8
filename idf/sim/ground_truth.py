"""Ground-truth clearance between the robot links and the obstacles (exact, with coal).

Distances come from :class:`idf.distances.ExactDistance` — the function that labels the
dataset — so the simulator and the training data agree: the signed distance ``d_k(q, y)`` (m)
from point ``y`` (base frame) to link ``k``, negative inside. For a sphere (center c, radius r)
the clearance of link ``k`` is ``d_k(q, c) − r``; for a point cloud it is ``min_p d_k(q, p)``.

Point clouds: ``K × P`` exact distances per evaluation is expensive (``cloud_method="brute"``:
~0.4 s for 2,600 points on the 2-core CI box), so by default (``"bvh"``) coal finds the
candidates first. All static clouds of the world become one coal BVH of tiny triangles (each
point p as (p, p + ε·x, p + ε·y), ε = 1e-7 m), and one BVH–BVH distance query per collision
object returns the cloud point nearest to that object's surface. A point outside an object has
signed distance = distance to its surface, so that point is the arg-min among the outside
points; points *inside* an object can only lie inside its convex hull, so the cloud points in
the object's bounding ball (KD-tree query) that pass the hull's half-space test are added. Only these candidates (typically
10–40 points) go through ``ExactDistance``, in one call together with the sphere centers. The
result equals the brute force (``tests/test_sim_core.py`` checks it); the only approximation is
ε when two points are within 1e-7 m of being equally close.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np

from idf.errors import ConfigError
from idf.sim.scenario import PointCloudObstacle
from idf.sim.world import ObstacleSnapshot

CLOUD_METHODS = ("bvh", "brute")
EPSILON = 1e-7  # m, edge of the tiny triangle that stands for a cloud point


@dataclass(frozen=True)
class Clearance:
    """Per-link minimum clearance over all obstacles at sim time ``t`` (s).

    links: (K,) m (``inf`` with no obstacle); obstacle: (K,) int, the obstacle index in the
    snapshot (spheres first, then clouds; -1 for none); point: (K,) int, the point index within
    that cloud (-1 for a sphere or none).
    """

    t: float
    links: np.ndarray
    obstacle: np.ndarray
    point: np.ndarray

    @property
    def minimum(self) -> float:
        """Smallest clearance over the links, m."""
        return float(np.min(self.links)) if len(self.links) else float("inf")

    @property
    def closest_link(self) -> int:
        return int(np.argmin(self.links))

    @property
    def collision(self) -> bool:
        """True when some link penetrates some obstacle (clearance < 0)."""
        return self.minimum < 0.0

    @staticmethod
    def empty(t: float, num_links: int) -> "Clearance":
        return Clearance(float(t), np.full(num_links, np.inf), np.full(num_links, -1), np.full(num_links, -1))


def _halfspaces(geometry) -> np.ndarray | None:
    """Convex-hull half-spaces (F, 4), ``n·p + c ≤ 0`` inside, of a mesh or box in its own
    frame; None for other shapes (their bounding ball is used alone)."""
    if isinstance(geometry, coal.Box):
        h = np.array(geometry.halfSide, dtype=np.float64)
        eye = np.eye(3)
        return np.concatenate([np.c_[eye, -h], np.c_[-eye, -h]])
    if isinstance(geometry, coal.BVHModelBase) and geometry.num_vertices >= 4:
        from scipy.spatial import ConvexHull

        return ConvexHull(np.array(geometry.vertices(), dtype=np.float64)).equations
    return None


class _CloudIndex:
    """All clouds of a world stacked: a KD-tree and a coal BVH over their points."""

    def __init__(self, clouds: tuple[PointCloudObstacle, ...]):
        self.clouds = clouds
        self.points = np.concatenate([c.points for c in clouds])
        self.owner = np.concatenate([np.full(len(c.points), i) for i, c in enumerate(clouds)])
        self.offset = np.concatenate([[0], np.cumsum([len(c.points) for c in clouds])[:-1]])
        from scipy.spatial import cKDTree  # lazily: scipy.spatial is slow to import

        self.tree = cKDTree(self.points)
        pts, n = self.points, len(self.points)
        self.bvh = coal.BVHModelOBBRSS()
        self.bvh.beginModel(n, 3 * n)
        self.bvh.addVertices(np.concatenate([pts, pts + [EPSILON, 0, 0], pts + [0, EPSILON, 0]]))
        idx = np.arange(n, dtype=np.int64)
        self.bvh.addTriangles(np.stack([idx, idx + n, idx + 2 * n], axis=1))
        self.bvh.endModel()


class GroundTruth:
    """Exact per-link clearance to spheres and point clouds.

    ``distance`` is an object with ``points(q (dof,), y (P, 3)) -> (P, K)`` signed distances
    (default: ``ExactDistance(robot)``, sharing the robot's pinocchio data: one thread).
    ``cloud_method`` is ``"bvh"`` (default) or ``"brute"``.
    """

    def __init__(self, robot, distance=None, cloud_method: str = "bvh"):
        if cloud_method not in CLOUD_METHODS:
            raise ConfigError(f"cloud_method: unknown {cloud_method!r}; expected one of {list(CLOUD_METHODS)}")
        if distance is None:
            from idf.distances import ExactDistance

            distance = ExactDistance(robot)
        self.robot = robot
        self.distance = distance
        self.cloud_method = cloud_method
        self.num_links = robot.num_links
        self._index: _CloudIndex | None = None
        self._gids = sorted(g for ids in robot.link_geometry_ids for g in ids)
        self._objects = [robot.geom_model.geometryObjects[g].geometry for g in self._gids]
        centers, radii = [], []
        for geometry in self._objects:
            geometry.computeLocalAABB()
            centers.append(np.array(geometry.aabb_center, dtype=np.float64))
            radii.append(float(geometry.aabb_radius))
        self._ball_c, self._ball_r = np.array(centers), np.array(radii)
        self._hulls = [_halfspaces(g) for g in self._objects]
        self._request = coal.DistanceRequest()
        self._result = coal.DistanceResult()
        self._identity = coal.Transform3s()

    def _cloud_index(self, clouds: tuple[PointCloudObstacle, ...]) -> _CloudIndex:
        idx = self._index
        if idx is None or len(idx.clouds) != len(clouds) or any(a is not b for a, b in zip(idx.clouds, clouds)):
            idx = self._index = _CloudIndex(clouds)
        return idx

    def cloud_candidates(self, q: np.ndarray, clouds: tuple[PointCloudObstacle, ...]) -> np.ndarray:
        """Indices into the stacked cloud points that contain every link's arg-min at ``q``."""
        idx = self._cloud_index(clouds)
        if self.cloud_method == "brute":
            return np.arange(len(idx.points))
        placements = self.robot.geometry_placements(q)
        nearest, centers = [], []
        for gid, geometry, c in zip(self._gids, self._objects, self._ball_c):
            pose = placements[gid]
            self._result.clear()
            coal.distance(geometry, coal.Transform3s(pose.rotation, pose.translation), idx.bvh,
                          self._identity, self._request, self._result)
            nearest.append(self._result.getNearestPoint2())
            centers.append(pose.act(c))
        _, near = idx.tree.query(np.array(nearest), k=1)
        cand = [near.astype(np.int64)]
        for gid, hull, hits in zip(self._gids, self._hulls, idx.tree.query_ball_point(np.array(centers), self._ball_r)):
            hits = np.asarray(hits, dtype=np.int64)
            if len(hits) and hull is not None:  # keep the points inside the object's convex hull
                pose = placements[gid]
                local = (idx.points[hits] - pose.translation) @ pose.rotation  # Rᵀ (p − t)
                hits = hits[np.all(local @ hull[:, :3].T + hull[:, 3] <= 1e-9, axis=1)]
            cand.append(hits)
        return np.unique(np.concatenate(cand))

    def evaluate(self, q: np.ndarray, obstacles: ObstacleSnapshot) -> Clearance:
        """Per-link clearance to every obstacle of the snapshot at configuration ``q`` (rad)."""
        K, S = self.num_links, len(obstacles.sphere_names)
        pts, radii = [obstacles.sphere_centers], [obstacles.sphere_radii]
        obstacle, point = [np.arange(S)], [np.full(S, -1)]
        if obstacles.clouds:
            idx = self._cloud_index(obstacles.clouds)
            cand = self.cloud_candidates(q, obstacles.clouds)
            pts.append(idx.points[cand])
            radii.append(np.zeros(len(cand)))
            obstacle.append(S + idx.owner[cand])
            point.append(cand - idx.offset[idx.owner[cand]])
        pts = np.concatenate(pts)
        if len(pts) == 0:
            return Clearance.empty(obstacles.t, K)
        d = np.asarray(self.distance.points(q, pts)) - np.concatenate(radii)[:, None]  # (P, K)
        arg = np.argmin(d, axis=0)
        return Clearance(obstacles.t, d[arg, np.arange(K)], np.concatenate(obstacle)[arg],
                         np.concatenate(point)[arg])
