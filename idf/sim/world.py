"""The obstacle world of a scenario, evaluated at a sim time.

Frames: base frame of the robot, metres; velocities m/s. Point clouds are static.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from idf.sim.scenario import PointCloudObstacle, Scenario


@dataclass(frozen=True)
class ObstacleSnapshot:
    """Obstacles at sim time ``t`` (s).

    sphere_centers (S, 3) m, sphere_radii (S,) m, sphere_velocities (S, 3) m/s; clouds: the
    static point clouds (each ``.points`` (P, 3) m). Obstacle index ``i`` in ground-truth results
    means sphere ``i`` for ``i < S`` and cloud ``i − S`` otherwise.
    """

    t: float
    sphere_names: tuple[str, ...]
    sphere_centers: np.ndarray
    sphere_radii: np.ndarray
    sphere_velocities: np.ndarray
    clouds: tuple[PointCloudObstacle, ...]

    @property
    def num_obstacles(self) -> int:
        return len(self.sphere_names) + len(self.clouds)

    def obstacle_names(self) -> tuple[str, ...]:
        return self.sphere_names + tuple(c.name for c in self.clouds)


class World:
    """Moving spheres and static clouds of one (already randomized) :class:`Scenario`."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.spheres = scenario.spheres
        self.clouds = scenario.point_clouds
        self._radii = np.array([s.radius for s in self.spheres], dtype=np.float64)
        self._names = tuple(s.name for s in self.spheres)

    @property
    def has_moving(self) -> bool:
        return any(s.motion != "static" for s in self.spheres)

    def at(self, t: float) -> ObstacleSnapshot:
        """Snapshot of every obstacle at sim time ``t`` s."""
        S = len(self.spheres)
        centers = np.array([s.center_at(t) for s in self.spheres]).reshape(S, 3)
        vel = np.array([s.velocity_at(t) for s in self.spheres]).reshape(S, 3)
        return ObstacleSnapshot(float(t), self._names, centers, self._radii.copy(), vel, self.clouds)
