"""End-effector pose goals and their errors, for Cartesian controllers.

Frames: every pose and error is expressed in the robot's base frame. Errors are ordered
[position (3, m), orientation (3, rad)], matching the rows [v, ω] of
:meth:`idf.robot.Robot.ee_jacobian` (LOCAL_WORLD_ALIGNED: linear velocity of the end-effector
origin and angular velocity, both in base-frame axes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from idf import validate
from idf.errors import ValidationError

ROTATION_TOL = 1e-6


@dataclass(frozen=True)
class PoseGoal:
    """A target for the end-effector frame, in the base frame.

    position: (3,) m. rotation: (3, 3) rotation matrix, or ``None`` for a position-only goal
    (the paper's Fig. 2 task: reach a point, any orientation).
    """

    position: np.ndarray
    rotation: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", validate.array(self.position, "goal.position", (3,)))
        if self.rotation is not None:
            rot = validate.array(self.rotation, "goal.rotation", (3, 3))
            err = float(np.abs(rot @ rot.T - np.eye(3)).max())
            det = float(np.linalg.det(rot))
            if err > ROTATION_TOL or det < 0.0:
                raise ValidationError(
                    f"goal.rotation: expected a rotation matrix (R Rᵀ = I within {ROTATION_TOL}, "
                    f"det +1), got |R Rᵀ - I|max = {err:.3g}, det = {det:.6g}"
                )
            object.__setattr__(self, "rotation", rot)

    @property
    def has_orientation(self) -> bool:
        return self.rotation is not None

    @staticmethod
    def parse(goal: "PoseGoal | np.ndarray | object") -> "PoseGoal":
        """Accept a :class:`PoseGoal`, a position (3,) m, or a homogeneous pose (4, 4)."""
        if isinstance(goal, PoseGoal):
            return goal
        arr = validate.array(goal, "goal")
        if arr.shape == (3,):
            return PoseGoal(arr)
        if arr.shape == (4, 4):
            if np.abs(arr[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9:
                raise ValidationError(f"goal: last row of a (4, 4) pose must be [0 0 0 1], got {arr[3]}")
            return PoseGoal(arr[:3, 3], arr[:3, :3])
        raise ValidationError(f"goal: expected a position (3,) or a pose (4, 4), got shape {arr.shape}")


def pose_error(pose: np.ndarray, goal: PoseGoal, orientation: bool = True) -> np.ndarray:
    """Error from the current end-effector ``pose`` (4, 4) to ``goal``, base frame.

    Returns (6,) [p_goal − p (m), log₃(R_goal Rᵀ) (rad)], or (3,) for a position-only goal or
    ``orientation=False``. The rotation part ω is the base-frame rotation vector with
    exp(ω) R = R_goal, so a small step J_ω Δq = ω closes it to first order.
    """
    pose = validate.array(pose, "pose", (4, 4))
    dp = goal.position - pose[:3, 3]
    if goal.rotation is None or not orientation:
        return dp
    dw = pin.log3(goal.rotation @ pose[:3, :3].T)
    return np.concatenate([dp, dw])


def clip_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    """``v`` scaled down to Euclidean norm ``max_norm`` when longer (direction kept)."""
    n = float(np.linalg.norm(v))
    return v if n <= max_norm or n == 0.0 else v * (max_norm / n)


def task_step(
    error: np.ndarray, dt: float, position_gain: float, orientation_gain: float,
    max_linear_speed: float, max_angular_speed: float,
) -> np.ndarray:
    """Cartesian displacement asked for one control period ``dt`` (s).

    A proportional law v = gain · error (gains in 1/s), each part clipped to its maximum speed
    (m/s, rad/s), integrated over dt: exponential convergence with time constant 1/gain,
    independent of the control rate, and straight-line motion while speed-limited.
    """
    lin = clip_norm(position_gain * error[:3], max_linear_speed) * dt
    if len(error) == 3:
        return lin
    ang = clip_norm(orientation_gain * error[3:], max_angular_speed) * dt
    return np.concatenate([lin, ang])


def rotation_from_quaternion_xyzw(quat: object) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion given as (x, y, z, w) (normalised here)."""
    x, y, z, w = validate.array(quat, "quaternion_xyzw", (4,))
    n = float(np.sqrt(x * x + y * y + z * z + w * w))
    if not n > 1e-9:
        raise ValidationError(f"quaternion_xyzw: expected a unit quaternion, got norm {n:.3g}")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
