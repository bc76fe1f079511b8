"""Self-collision: the exact distance between the robot's own links (coal), and its gradient.

The learned distance function sees the robot against its environment only; a controller can
still fold the arm into itself (a sampling MPC explores, and about 6 % of configurations drawn
uniformly within the Panda's joint limits have two links in contact). The simulator therefore
watches the robot's own links too, with the same exactness as the obstacles.

Pairs: :attr:`idf.robot.Robot.self_collision_pairs` — collision objects on links moved by
different joints, minus the pairs the robot's SRDF disables (adjacent links, and pairs never in
contact within the joint limits; for the Panda 44 object pairs across 13 link pairs).

Exactness at a fraction of the cost: every object has a bounding ball (its local AABB's), so
``|c_a − c_b| − r_a − r_b`` bounds a pair's distance from below. The pairs are visited in the
order of that bound and coal's exact mesh–mesh distance is computed until the next bound is no
smaller than the best distance found — the minimum is the brute force's
(``tests/test_self_collision.py`` checks it against pinocchio's own pair evaluation), and a
typical configuration needs ~8 of the 44 distance calls (``make bench-self-collision``: 5.7× less
time than all of them on the 2-core CI box).

Contact: coal reports 0 for meshes in contact (no penetration depth) and a negative distance for
penetrating primitives (the Panda's finger boxes), so a clearance ``≤ 0`` is a self-collision.

Used by the simulator (:mod:`idf.sim`: the ground truth it counts) and by the QP-IK controller
(:meth:`SelfCollisionCheck.within`: the pairs closer than an influence distance with their
distance gradient ∂d/∂q = n·(J(p_b) − J(p_a)) from coal's witness points, as constraint rows).
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

__all__ = ["SelfClearance", "SelfCollisionCheck", "SelfPairs"]


@dataclass(frozen=True)
class SelfClearance:
    """The smallest distance between two links that can touch, at sim time ``t`` (s).

    minimum: m (``inf`` for a robot without pairs; ``≤ 0``: in contact); links: the pair's link
    indices (distance-function order, ``(-1, -1)`` for none); pairs_evaluated: exact distance
    calls the evaluation needed.
    """

    t: float
    minimum: float
    links: tuple[int, int]
    pairs_evaluated: int = 0

    @property
    def collision(self) -> bool:
        return self.minimum <= 0.0

    @staticmethod
    def empty(t: float) -> "SelfClearance":
        return SelfClearance(float(t), float("inf"), (-1, -1))


@dataclass(frozen=True)
class SelfPairs:
    """The link pairs closer than an influence distance at one configuration.

    distances: (M,) m; gradients: (M, dof) ∂d/∂q, m/rad; links: (M, 2) link indices
    (distance-function order).
    """

    distances: np.ndarray
    gradients: np.ndarray
    links: np.ndarray

    def __len__(self) -> int:
        return len(self.distances)


class SelfCollisionCheck:
    """Exact self-clearance of ``robot`` (shares its pinocchio data: one thread)."""

    def __init__(self, robot):
        self.robot = robot
        self.pairs = np.array(robot.self_collision_pairs, dtype=np.int64).reshape(-1, 2)
        objects = robot.geom_model.geometryObjects
        self._gids = np.unique(self.pairs) if len(self.pairs) else np.zeros(0, np.int64)
        self._slots = np.searchsorted(self._gids, self.pairs)  # pair → rows of the involved objects
        self._geometry = [objects[int(g)].geometry for g in self._gids]
        centers, radii = [], []
        for geometry in self._geometry:
            geometry.computeLocalAABB()
            centers.append(np.array(geometry.aabb_center, dtype=np.float64))
            radii.append(float(geometry.aabb_radius))
        self._center = np.array(centers).reshape(-1, 3)
        self._radius_sum = np.array(radii)[self._slots].sum(axis=1) if len(self.pairs) else np.zeros(0)
        self._link_pairs = [(robot.geometry_link[int(a)], robot.geometry_link[int(b)]) for a, b in self.pairs]
        self._request = coal.DistanceRequest()
        self._result = coal.DistanceResult()

    def pair_distance(self, placements, i: int) -> float:
        """coal's distance (m) of pair ``i`` at the given object placements."""
        (a, b), (sa, sb) = self.pairs[i], self._slots[i]
        pa, pb = placements[int(a)], placements[int(b)]
        self._result.clear()
        return float(coal.distance(self._geometry[sa], coal.Transform3s(pa.rotation, pa.translation),
                                   self._geometry[sb], coal.Transform3s(pb.rotation, pb.translation),
                                   self._request, self._result))

    def _bounds(self, q: np.ndarray):
        """Object placements at ``q``, ball centers (world), and every pair's lower bound (m)."""
        placements = self.robot.geometry_placements(q)
        world = np.array([placements[int(g)].act(c) for g, c in zip(self._gids, self._center)])
        bound = np.linalg.norm(world[self._slots[:, 0]] - world[self._slots[:, 1]], axis=1) - self._radius_sum
        return placements, world, bound

    def evaluate(self, q: np.ndarray, t: float = 0.0) -> SelfClearance:
        """The self-clearance at configuration ``q`` (rad)."""
        if not len(self.pairs):
            return SelfClearance.empty(t)
        placements, _, bound = self._bounds(q)
        best, arg, n = np.inf, -1, 0
        for i in np.argsort(bound, kind="stable"):
            if bound[i] >= best:
                break
            d = self.pair_distance(placements, int(i))
            n += 1
            if d < best:
                best, arg = d, int(i)
        return SelfClearance(float(t), float(best), self._link_pairs[arg], n)

    def within(self, q: np.ndarray, influence: float) -> SelfPairs:
        """Every pair closer than ``influence`` (m) at ``q`` (rad): its distance and gradient.

        Per link pair the closest of its object pairs (a link pair is one constraint). The
        gradient moves coal's witness points apart along their separation ``n``; for a pair in
        contact (no separation) ``n`` is the direction between the objects' ball centers.
        """
        n_dof = self.robot.dof
        empty = SelfPairs(np.zeros(0), np.zeros((0, n_dof)), np.zeros((0, 2), np.int64))
        if not len(self.pairs):
            return empty
        placements, world, bound = self._bounds(q)
        best: dict[tuple[int, int], tuple[float, int, np.ndarray, np.ndarray]] = {}
        for i in np.flatnonzero(bound < influence):
            d = self.pair_distance(placements, int(i))
            key = self._link_pairs[i]
            if d < influence and (key not in best or d < best[key][0]):
                best[key] = (d, int(i), np.array(self._result.getNearestPoint1()),
                             np.array(self._result.getNearestPoint2()))
        if not best:
            return empty
        model, data = self.robot.model, self.robot.data
        pin.computeJointJacobians(model, data, np.asarray(q, np.float64))
        objects = self.robot.geom_model.geometryObjects

        def point_jacobian(gid: int, p: np.ndarray) -> np.ndarray:
            jid = int(objects[gid].parentJoint)
            jac = pin.getJointJacobian(model, data, jid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            return jac[:3] - pin.skew(p - data.oMi[jid].translation) @ jac[3:]

        dist, grads, links = [], [], []
        for key, (d, i, pa, pb) in sorted(best.items()):
            sep = pb - pa
            if d <= 0.0 or np.linalg.norm(sep) < 1e-9:  # in contact: no witness direction
                sa, sb = self._slots[i]
                sep = world[sb] - world[sa]
            n = sep / max(np.linalg.norm(sep), 1e-12)
            a, b = (int(g) for g in self.pairs[i])
            grads.append(n @ (point_jacobian(b, pb) - point_jacobian(a, pa)))
            dist.append(d)
            links.append(key)
        return SelfPairs(np.array(dist), np.array(grads), np.array(links, np.int64))

    def link_pair_minima(self, q: np.ndarray) -> dict[tuple[int, int], float]:
        """Per link pair (link indices), the smallest distance (m) of its object pairs at ``q``
        (the brute force, every pair evaluated): the exact counterpart of a per-link-pair bound."""
        out: dict[tuple[int, int], float] = {}
        for key, d in zip(self._link_pairs, self.brute_force(q)):
            out[key] = min(out.get(key, np.inf), float(d))
        return out

    def brute_force(self, q: np.ndarray) -> np.ndarray:
        """Every pair's distance (m), shape (pairs,): the reference :meth:`evaluate` prunes."""
        placements = self.robot.geometry_placements(q)
        return np.array([self.pair_distance(placements, i) for i in range(len(self.pairs))])
