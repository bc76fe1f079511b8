"""Controller cores (QP inverse kinematics, MPPI): pure maths, no transport.

The torch-based parts (``idf.control.mppi``, ``idf.control.reprojection``, ``idf.control.batched_fk``)
are imported from their modules, so that a QP-IK process does not pay for importing torch.
"""

from idf.control.provider import DistanceProvider, MinDistances, TorchProvider
from idf.control.qp_ik import CollisionPairs, QpIkConfig, QpIkResult, QpProblem, QpWorkspace, build_qp, solve_qp_ik
from idf.control.tasks import PoseGoal, pose_error

__all__ = [
    "CollisionPairs",
    "DistanceProvider",
    "MinDistances",
    "PoseGoal",
    "QpIkConfig",
    "QpIkResult",
    "QpProblem",
    "QpWorkspace",
    "TorchProvider",
    "build_qp",
    "pose_error",
    "solve_qp_ik",
]
