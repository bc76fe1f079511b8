"""Controller cores (QP inverse kinematics, MPPI): pure maths, no transport.

The names below are loaded on first use (PEP 562), so importing one module of the package —
``idf.control.provider`` in a GPU benchmark without pinocchio, ``idf.control.qp_ik`` in a QP-IK
process that should not pay for torch — imports only what that module needs. The torch-based
parts (``idf.control.mppi``, ``idf.control.reprojection``, ``idf.control.batched_fk``) are
imported from their modules.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "DistanceProvider": "provider",
    "MinDistances": "provider",
    "TorchProvider": "provider",
    "CollisionPairs": "qp_ik",
    "QpIkConfig": "qp_ik",
    "QpIkResult": "qp_ik",
    "QpProblem": "qp_ik",
    "QpWorkspace": "qp_ik",
    "build_qp": "qp_ik",
    "solve_qp_ik": "qp_ik",
    "PoseGoal": "tasks",
    "pose_error": "tasks",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'idf.control' has no attribute {name!r}")
    return getattr(importlib.import_module(f"idf.control.{_EXPORTS[name]}"), name)
