"""Batched lower bounds of the robot's self-distances, per link pair, in torch.

A sampling MPC needs a self-collision term for every rollout state (N·H = 15 000 at STORM's
defaults), far more than the exact coal evaluation (~1 ms a configuration) affords. The sphere
model of :mod:`idf.spheres` covers every collision object by balls fixed in its joint's frame;
one FK pass places them, and per link pair the smallest ``|c_a − c_b| − r_a − r_b`` over the
pair's ball pairs is a lower bound of the exact distance (never above it: a state it calls
clear is clear; it is conservative by ~4 cm at close range on the Panda).

Example::

    sd = SelfDistance(robot)                 # fits (or reuses) the robot's spheres
    d = sd.link_pair_distances(q)            # q (..., dof) → (..., P) m; sd.link_pairs (P, 2)
"""

from __future__ import annotations

import numpy as np
import torch

from idf.control.batched_fk import BatchedFK
from idf.errors import ConfigError
from idf.spheres import RobotSpheres, robot_spheres

__all__ = ["SelfDistance", "robot_spheres"]

CHUNK = 1 << 15  # states per evaluation pass (the gather's temporaries: ~240 MB in float32 on the Panda)

class SelfDistance:
    """Per-link-pair sphere distances for batches of configurations.

    Args:
        robot: the loaded robot (its ``self_collision_pairs``).
        fk: a :class:`BatchedFK` of the same robot to reuse (one is built otherwise).
        spheres: a sphere model (default :func:`robot_spheres`).
        method: "gather" (every ball pair in one gather, padded: few launches, for CUDA),
            "groups" (a loop over link pairs, no padding: less work, for the CPU) or "auto".
    """

    def __init__(self, robot, fk: BatchedFK | None = None, spheres: RobotSpheres | None = None,
                 method: str = "auto"):
        if method not in ("auto", "gather", "groups"):
            raise ConfigError(f"SelfDistance method: {method!r}, expected 'auto', 'gather' or 'groups'")
        self.method = method
        self.fk = fk or BatchedFK(robot)
        self.spheres = spheres or robot_spheres(robot)
        s = self.spheres
        self.link_pairs = s.link_pairs
        self.dof = self.fk.dof
        self._joints = sorted({int(j) for j in s.joint})
        # per link pair: its balls on each side and the (n_a, n_b) radius sums, +inf where the
        # pair list has no such ball pair (objects the SRDF or the kinematics exclude)
        self._groups = []
        for p in range(len(s.link_pairs)):
            a_balls = np.unique(s.pair_a[p])
            b_balls = np.unique(s.pair_b[p])
            offset = np.full((len(a_balls), len(b_balls)), np.inf)
            ia = np.searchsorted(a_balls, s.pair_a[p])
            ib = np.searchsorted(b_balls, s.pair_b[p])
            offset[ia, ib] = s.radius[s.pair_a[p]] + s.radius[s.pair_b[p]]
            self._groups.append((a_balls, b_balls, offset))
        self._consts: dict[tuple[str, torch.dtype], tuple] = {}

    def _const(self, device: torch.device, dtype: torch.dtype):
        key = (str(device), dtype)
        if key not in self._consts:
            t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype, device=device)  # noqa: E731
            s = self.spheres
            by_joint = [(j, torch.as_tensor(np.flatnonzero(s.joint == j), device=device), t(s.center[s.joint == j]))
                        for j in self._joints]
            groups = [(torch.as_tensor(a, device=device), torch.as_tensor(b, device=device), t(o))
                      for a, b, o in self._groups]
            # one gather over every link pair's ball pairs, padded to (P, M) (the GPU path: a few
            # launches instead of one per link pair)
            pa, pb = torch.as_tensor(s.pair_a.reshape(-1), device=device), torch.as_tensor(s.pair_b.reshape(-1), device=device)
            padded = (pa, pb, t((s.radius[s.pair_a] + s.radius[s.pair_b]).reshape(-1)))
            self._consts[key] = (by_joint, groups, padded)
        return self._consts[key]

    def centers(self, q: torch.Tensor, poses=None) -> torch.Tensor:
        """Ball centers (S, 3, B) m in the base frame for flat q (B, dof), batch last
        (``poses``: ``fk.joint_poses(q)`` if already computed)."""
        by_joint = self._const(q.device, q.dtype)[0]
        B = q.shape[0]
        upto = max(self._joints)
        if poses is not None:
            Rs, ps = poses
        else:
            Rs, ps = self.fk.joint_poses(q, upto=upto) if upto >= 0 else ([], [])
        out = torch.empty(self.spheres.count, 3, B, dtype=q.dtype, device=q.device)
        for j, idx, local in by_joint:
            if j < 0:  # on the base: fixed
                out[idx] = local[:, :, None]
            else:  # p_j + R_j c; BatchedFK's Rt[c, r, b] = R_b[r, c], so (c · Rt)[r, b] = (R_b c)[r]
                out[idx] = (local @ Rs[j].reshape(3, 3 * B)).reshape(-1, 3, B) + ps[j][None]
        return out

    def link_pair_distances(self, q: torch.Tensor, poses=None) -> torch.Tensor:
        """(..., P) m: per link pair (``link_pairs``) the sphere lower bound of its distance.
        ``poses``: ``fk.joint_poses`` of q flattened to (B, dof), if already computed."""
        q = self.fk._check(q)
        batch = q.shape[:-1]
        flat = q.reshape(-1, self.dof)
        P = len(self.link_pairs)
        if P == 0 or flat.shape[0] == 0:
            return flat.new_zeros(*batch, P)
        _, groups, (pa, pb, rsum) = self._const(q.device, q.dtype)
        gather = self.method == "gather" or (self.method == "auto" and q.device.type == "cuda")
        parts = []
        for start in range(0, flat.shape[0], CHUNK):  # bounded temporaries: (P·M, 3, CHUNK) at most
            chunk = flat[start : start + CHUNK]
            sub = None if poses is None else ([R[..., start : start + CHUNK] for R in poses[0]],
                                               [p[..., start : start + CHUNK] for p in poses[1]])
            X = self.centers(chunk, sub)  # (S, 3, B)
            if gather:  # one gather of every ball pair (P·M, 3, B): a few launches
                d = (X[pa] - X[pb]).norm(dim=1) - rsum[:, None]
                parts.append(d.reshape(P, -1, d.shape[-1]).amin(1).T)
            else:  # per link pair (n_a, n_b, 3, B), no padding: ~2× less work than the gather
                parts.append(torch.stack([((X[a][:, None] - X[b][None]).square_().sum(2).sqrt_() - offset[:, :, None])
                                          .flatten(0, 1).amin(0) for a, b, offset in groups], -1))
        out = parts[0] if len(parts) == 1 else torch.cat(parts)
        return out.reshape(*batch, P)
