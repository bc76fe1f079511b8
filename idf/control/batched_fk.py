"""Batched forward kinematics in torch, built from the robot's pinocchio model.

Nothing about the kinematic chain is hard-coded: joint placements (parent joint → joint, at
q = 0), joint axes (the joint's motion subspace) and frame placements are read from
``Robot.model`` once, then every pose is computed for a whole batch of configurations on the
device of ``q`` (CPU or CUDA), in the dtype of ``q``.

Frames: every pose is in the robot's base frame (the URDF root, ``panda_link0`` for the Panda).
Units: q in rad (revolute) or m (prismatic), positions in m.

Supported joints: 1-DoF revolute and prismatic (pinocchio RX/RY/RZ, RevoluteUnaligned, PX/PY/PZ,
PrismaticUnaligned); any other joint type raises :class:`~idf.errors.ConfigError`.

Example::

    fk = BatchedFK(load_robot("panda"))
    p, R = fk.ee_pose(q)              # q (..., 7) → p (..., 3) m, R (..., 3, 3)
    p, R = fk.frame_poses(q, ["panda_link3", "panda_hand"])   # (..., 2, 3), (..., 2, 3, 3)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pinocchio as pin
import torch

from idf.errors import ConfigError, ValidationError
from idf.robot import Robot


@dataclass(frozen=True)
class _Joint:
    """One movable joint: placement in its parent joint's frame and axis in its own frame."""

    name: str
    parent: int  # index into the joint list, -1 for the base
    idx_q: int
    rotation: np.ndarray  # (3, 3) parent-joint frame → this joint's frame at q = 0
    translation: np.ndarray  # (3,) m, in the parent joint frame
    axis: np.ndarray  # (3,) unit, in this joint's frame
    revolute: bool


def _read_joints(model: pin.Model) -> list[_Joint]:
    joints: list[_Joint] = []
    for jid in range(1, model.njoints):
        jm = model.joints[jid]
        if jm.nq != 1 or jm.nv != 1:
            raise ConfigError(
                f"joint {model.names[jid]!r}: type {jm.shortname()} has nq={jm.nq}; BatchedFK "
                f"supports 1-DoF revolute or prismatic joints only"
            )
        jd = jm.createData()
        jm.calc(jd, np.zeros(1))
        s = np.array(jd.S).reshape(6)  # motion subspace [v, ω] in the joint frame
        lin, ang = s[:3], s[3:]
        if np.linalg.norm(ang) > 1e-9 and np.linalg.norm(lin) < 1e-9:
            revolute, axis = True, ang / np.linalg.norm(ang)
        elif np.linalg.norm(lin) > 1e-9 and np.linalg.norm(ang) < 1e-9:
            revolute, axis = False, lin / np.linalg.norm(lin)
        else:
            raise ConfigError(
                f"joint {model.names[jid]!r}: type {jm.shortname()} (motion subspace {s.tolist()}) "
                f"is neither pure revolute nor pure prismatic"
            )
        placement = model.jointPlacements[jid]
        joints.append(
            _Joint(
                name=model.names[jid],
                parent=int(model.parents[jid]) - 1,
                idx_q=int(jm.idx_q),
                rotation=np.array(placement.rotation),
                translation=np.array(placement.translation),
                axis=axis,
                revolute=revolute,
            )
        )
    return joints


class BatchedFK:
    """Forward kinematics of a serial or tree robot for batches of configurations.

    Args:
        robot: the loaded robot; only ``robot.model`` (pinocchio, reduced) is read.
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.dof = robot.dof
        self._model = robot.model
        self._joints = _read_joints(robot.model)
        if len(self._joints) != self.dof:
            raise ConfigError(f"robot {robot.name!r}: {len(self._joints)} joints, expected dof={self.dof}")
        self.ee_frame = robot.config.ee_frame
        self._consts: dict[tuple[str, torch.dtype], list[torch.Tensor]] = {}
        self._frame_cache: dict[tuple[str, ...], tuple[list[int], np.ndarray, np.ndarray]] = {}
        self._block_cache: dict[tuple, list[tuple[int, list[int], torch.Tensor]]] = {}

    # ------------------------------------------------------------------------------ constants
    def _const(self, device: torch.device, dtype: torch.dtype) -> list[torch.Tensor]:
        """Per joint, the transposed constant block Cᵀ (10, 3) whose product with the parent
        rotation gives the child pose (see :meth:`joint_poses`)."""
        key = (str(device), dtype)
        if key not in self._consts:
            blocks = []
            for j in self._joints:
                Rp, t, a = j.rotation, j.translation, j.axis
                if j.revolute:
                    aaT = np.outer(a, a)
                    # R_pl R_axis(θ) = R_pl aaᵀ + cos θ R_pl (I - aaᵀ) + sin θ R_pl [a]x  (Rodrigues)
                    blk = np.concatenate([Rp @ aaT, Rp @ (np.eye(3) - aaT), Rp @ _skew(a), t[:, None]], 1)
                else:
                    # R_pl, and the offset t + θ R_pl a
                    blk = np.concatenate([Rp, t[:, None], (Rp @ a)[:, None], np.zeros((3, 5))], 1)
                blocks.append(torch.tensor(blk.T.copy(), dtype=dtype, device=device))
            self._consts[key] = blocks
        return self._consts[key]

    def _frames(self, frames: Sequence[str | int]) -> tuple[list[int], np.ndarray, np.ndarray]:
        """(parent joint index per frame (-1 = base), rotation (F,3,3), translation (F,3))."""
        key = tuple(str(f) for f in frames)
        if key not in self._frame_cache:
            parents, rots, trans = [], [], []
            for f in frames:
                if isinstance(f, (int, np.integer)):
                    if not 0 <= int(f) < len(self._model.frames):
                        raise ValidationError(
                            f"frames: frame id {f} out of range [0, {len(self._model.frames)})"
                        )
                    fid = int(f)
                else:
                    if not self._model.existFrame(f):
                        known = [fr.name for fr in self._model.frames if fr.type == pin.FrameType.BODY]
                        raise ValidationError(f"frames: unknown frame {f!r}; body frames are {known}")
                    fid = self._model.getFrameId(f)
                fr = self._model.frames[fid]
                parents.append(int(fr.parentJoint) - 1)
                rots.append(np.array(fr.placement.rotation))
                trans.append(np.array(fr.placement.translation))
            self._frame_cache[key] = (parents, np.stack(rots), np.stack(trans))
        return self._frame_cache[key]

    def _frame_blocks(self, frames, parents, rots, trans, device, dtype):
        """Per parent joint: (joint, frame indices, stacked [R_f | t_f]ᵀ (4 n, 3)), cached per device."""
        key = (tuple(str(f) for f in frames), str(device), dtype)
        if key not in self._block_cache:
            out = []
            for par in sorted(set(parents)):
                idx = [f for f in range(len(parents)) if parents[f] == par]
                blk = np.concatenate([np.concatenate([rots[f], trans[f][:, None]], 1).T for f in idx], 0)
                out.append((par, idx, torch.as_tensor(blk, dtype=dtype, device=device)))
            self._block_cache[key] = out
        return self._block_cache[key]

    # ------------------------------------------------------------------------------ kinematics
    def _check(self, q: torch.Tensor) -> torch.Tensor:
        if not isinstance(q, torch.Tensor):
            raise ValidationError(f"q: expected a torch.Tensor (..., {self.dof}), got {type(q).__name__}")
        if q.ndim < 1 or q.shape[-1] != self.dof:
            raise ValidationError(f"q: expected shape (..., {self.dof}), got {tuple(q.shape)}")
        if not q.dtype.is_floating_point:
            raise ValidationError(f"q: expected a floating dtype, got {q.dtype}")
        return q

    def joint_poses(
        self, q: torch.Tensor, upto: int | None = None
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """World poses of joint frames 0..upto for flat q (B, dof), in a batch-last layout.

        Returns per joint ``Rt`` (3, 3, B) with ``Rt[c, r, b] = R_b[r, c]`` and ``p`` (3, B) m.
        Each joint costs one (10 × 3) @ (3 × 3B) matrix product with a constant block and a few
        contiguous elementwise operations (no small batched matmuls, which are slow on CPU).
        Joints after ``upto`` are skipped (pinocchio orders parents before children).
        """
        blocks = self._const(q.device, q.dtype)
        n = len(self._joints) if upto is None else upto + 1
        B = q.shape[0]
        qt = q.T  # (dof, B)
        Rs: list[torch.Tensor] = []
        ps: list[torch.Tensor] = []
        for i in range(n):
            j = self._joints[i]
            theta = qt[j.idx_q]
            if j.parent < 0:
                m = blocks[i][:, :, None].expand(10, 3, B)
                p0 = None
            else:
                m = (blocks[i] @ Rs[j.parent].reshape(3, 3 * B)).reshape(10, 3, B)
                p0 = ps[j.parent]
            if j.revolute:
                rot = torch.addcmul(m[0:3], m[3:6], torch.cos(theta))
                rot = torch.addcmul(rot, m[6:9], torch.sin(theta))
                off = m[9]
            else:
                rot = m[0:3].contiguous()
                off = torch.addcmul(m[3], m[4], theta)
            Rs.append(rot)
            ps.append(off.contiguous() if p0 is None else p0 + off)
        return Rs, ps

    def frame_poses(
        self, q: torch.Tensor, frames: Sequence[str | int], poses=None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions (..., F, 3) m and rotations (..., F, 3, 3) of pinocchio frames (names or ids)
        in the base frame, for q (..., dof). ``poses``: :meth:`joint_poses` of q flattened to
        (B, dof), already computed for another use (covering the frames' parent joints)."""
        q = self._check(q)
        batch = q.shape[:-1]
        qf = q.reshape(-1, self.dof)
        parents, rots, trans = self._frames(frames)
        Rs, ps = poses if poses is not None else self.joint_poses(qf, upto=max(parents))
        B, F = qf.shape[0], len(parents)
        out_p: list[torch.Tensor] = [torch.empty(0)] * F
        out_r: list[torch.Tensor] = [torch.empty(0)] * F
        for par, idx, cat in self._frame_blocks(frames, parents, rots, trans, q.device, q.dtype):
            if par < 0:
                m = cat[:, :, None].expand(cat.shape[0], 3, B)
                p0 = torch.zeros(3, B, dtype=q.dtype, device=q.device)
            else:
                m = (cat @ Rs[par].reshape(3, 3 * B)).reshape(-1, 3, B)
                p0 = ps[par]
            for n, f in enumerate(idx):
                out_r[f] = m[4 * n : 4 * n + 3]
                out_p[f] = p0 + m[4 * n + 3]
        # batch-last → batch-first: R[b, f, r, c] = Rt[f][c, r, b]
        R = torch.stack(out_r, 0).permute(3, 0, 2, 1).reshape(*batch, F, 3, 3)
        p = torch.stack(out_p, 0).permute(2, 0, 1).reshape(*batch, F, 3)
        return p, R

    def ee_pose(self, q: torch.Tensor, poses=None) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector (``ee_frame``) position (..., 3) m and rotation (..., 3, 3), base frame
        (``poses``: as in :meth:`frame_poses`)."""
        p, R = self.frame_poses(q, [self.ee_frame], poses)
        return p[..., 0, :], R[..., 0, :, :]


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def rotation_error(R: torch.Tensor, R_goal: torch.Tensor) -> torch.Tensor:
    """sin(θ/2) ∈ [0, 1] of the angle θ between rotations (..., 3, 3) and ``R_goal`` (3, 3).

    Computed from the trace, tr(R_goalᵀ R) = 1 + 2 cos θ, as sqrt((3 - tr) / 4): ≈ θ/2 near 0,
    smooth in R, no arccos.
    """
    tr = (R * R_goal).sum(dim=(-1, -2))
    return torch.sqrt(torch.clamp((3.0 - tr) * 0.25, min=0.0) + 1e-12)
