"""When the exact ground truth has to be evaluated again (the adaptive check schedule).

An exact evaluation costs ~1 ms for two spheres and ~4–8 ms with point clouds on the 2-core CI
box, so evaluating at every 1 kHz step would not keep real time. The clearance cannot change
faster than the relative speed of robot and obstacles, and that speed is bounded:

* a robot point moves at most ``Σ_j |qd_j| · R_j`` (m/s), where ``R_j`` bounds the distance of
  any collision geometry carried by joint ``j`` from that joint's origin (joint offsets plus the
  object's bounding ball, from the model: configuration independent); over the next ``T``
  seconds ``|qd_j| ≤ min(vmax_j, |qd_j| + amax_j · T)``;
* an obstacle moves at most its scenario speed bound (``A · 2πf`` for a sinusoid).

After an evaluation with clearance ``d`` the next one is due after the largest ``n`` steps
(at least 1, at most ``max_interval``) over which the clearance provably cannot drop below
``floor`` (see :meth:`CheckSchedule.interval`). With
``floor = max(0, min(episode minimum so far, exact_below))``:

* no collision is ever missed and collision steps are counted exactly (``floor ≥ 0``);
* the episode's minimum clearance is exact whenever it is below ``exact_below`` (default
  0.1 m): a new minimum cannot hide between evaluations; above, the true minimum lies in
  ``[exact_below, reported]``.

``mode="fixed"`` evaluates every ``max_interval`` steps instead (``1``: every step), without
guarantees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from idf.errors import ConfigError
from idf.sim.integrator import JointLimits
from idf.sim.scenario import SphereObstacle

SCHEDULE_MODES = ("adaptive", "fixed")


def joint_reach(robot) -> np.ndarray:
    """``R_j`` (dof,) m: a bound on the distance of every collision object moved by joint ``j``
    from the origin of joint ``j`` (serial chain; joint ``i``'s parent is ``i − 1``)."""
    model, geom = robot.model, robot.geom_model
    offsets = np.array([np.linalg.norm(model.jointPlacements[i].translation) for i in range(model.njoints)])
    reach = np.zeros(robot.dof)
    for ids in robot.link_geometry_ids:
        for gid in ids:
            obj = geom.geometryObjects[gid]
            obj.geometry.computeLocalAABB()
            i = int(obj.parentJoint)
            ball = np.linalg.norm(obj.placement.act(np.array(obj.geometry.aabb_center))) + obj.geometry.aabb_radius
            for j in range(1, i + 1):  # joints 1..i move this object
                if model.parents[j] != j - 1:
                    raise ConfigError(f"robot {robot.name!r}: the adaptive schedule needs a serial chain")
                reach[j - 1] = max(reach[j - 1], offsets[j + 1: i + 1].sum() + ball)
    return reach


def obstacle_speed(spheres: tuple[SphereObstacle, ...]) -> float:
    """Upper bound (m/s) on the speed of any sphere center (point clouds are static)."""
    v = 0.0
    for s in spheres:
        if s.motion == "sinusoid":
            v = max(v, abs(s.amplitude) * 2.0 * np.pi * s.frequency)
        elif s.motion == "linear":
            v = max(v, float(np.linalg.norm(s.velocity)))
    return v


@dataclass(frozen=True)
class ScheduleConfig:
    """mode: ``"adaptive"`` or ``"fixed"``; max_interval: physics steps (≥ 1); exact_below: m."""

    mode: str = "adaptive"
    max_interval: int = 20
    exact_below: float = 0.1

    def __post_init__(self) -> None:
        if self.mode not in SCHEDULE_MODES:
            raise ConfigError(f"check_mode: unknown {self.mode!r}; expected one of {list(SCHEDULE_MODES)}")
        if isinstance(self.max_interval, bool) or not isinstance(self.max_interval, int) or self.max_interval < 1:
            raise ConfigError(f"check_every: expected a positive integer number of steps, got {self.max_interval!r}")
        if not (np.isfinite(self.exact_below) and self.exact_below >= 0):
            raise ConfigError(f"exact_below: expected a non-negative distance in m, got {self.exact_below!r}")


class CheckSchedule:
    """Number of physics steps until the next exact evaluation (see the module docstring)."""

    def __init__(self, reach: np.ndarray, limits: JointLimits, dt: float, obstacle_speed: float,
                 config: ScheduleConfig = ScheduleConfig()):
        self.reach, self.limits, self.dt = np.asarray(reach, dtype=np.float64), limits, float(dt)
        self.obstacle_speed, self.config = float(obstacle_speed), config

    def speed_bound(self, qd: np.ndarray, horizon: float) -> float:
        """Relative speed bound (m/s) over the next ``horizon`` s from joint velocities ``qd``."""
        v = np.minimum(self.limits.velocity, np.abs(qd) + self.limits.acceleration * horizon)
        return float(self.reach @ v) + self.obstacle_speed

    def floor(self, episode_min: float) -> float:
        return max(0.0, min(episode_min, self.config.exact_below))

    def interval(self, clearance: float, qd: np.ndarray, episode_min: float) -> int:
        """Steps until the next evaluation, given the clearance just computed (m), the joint
        velocities (rad/s) and the episode's minimum clearance so far (m).

        Over ``T = n·dt`` the clearance drops by at most ``V0·T + ½·A·T²`` with
        ``V0 = Σ R_j |qd_j| + v_obstacles`` and ``A = Σ R_j amax_j`` (the velocity caps only
        help), so the largest safe ``n`` solves ``½ A T² + V0 T = slack``.
        """
        cfg = self.config
        if cfg.mode == "fixed":
            return cfg.max_interval
        if not np.isfinite(clearance):  # no obstacle at all
            return cfg.max_interval
        slack = clearance - self.floor(episode_min)
        if slack <= 0.0:
            return 1
        v0 = float(self.reach @ np.minimum(np.abs(qd), self.limits.velocity)) + self.obstacle_speed
        acc = float(self.reach @ self.limits.acceleration)
        if acc <= 0.0:
            t = slack / v0 if v0 > 0 else np.inf
        else:
            t = (-v0 + np.sqrt(v0 * v0 + 2.0 * acc * slack)) / acc
        return int(max(1, min(cfg.max_interval, np.floor(t / self.dt))))
