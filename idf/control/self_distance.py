"""Batched lower bounds of the robot's self-distances, per link pair, in torch.

A sampling MPC needs a self-collision term for every rollout state (N·H = 15 000 at STORM's
defaults), far more than the exact coal evaluation (~1 ms a configuration) affords. The sphere
models of :mod:`idf.spheres` cover every collision object by balls fixed in its joint's frame;
one FK pass places them, and per link pair the smallest ``|c_a − c_b| − r_a − r_b`` over the
pair's ball pairs is a lower bound of the exact distance (never above it: a state it calls
clear is clear).

Two levels: every state is bounded with the coarse model (38 balls on the Panda, each within
4 cm of its object); the (state, link pair) entries it puts below ``refine_below`` are bounded
again with the fine one (204 balls, within 1.5 cm: the bound is then within 3 cm of coal's
distance) and keep the larger of the two bounds. A hinge cost at margin m needs the fine bound
only where the coarse one is below m (elsewhere both leave it at zero), so MPPI refines there.

Three evaluations of the same bound: "groups" (per link pair, no padding: the CPU's), "gather"
(every ball pair in one padded gather: few launches) and "warp" (both levels in one Warp launch,
:mod:`idf.control.self_distance_warp`: no temporaries, no host sync; float32, at most two models:
CUDA's).

Example::

    sd = SelfDistance(robot)                 # fits (or reuses) the robot's sphere models
    d = sd.link_pair_distances(q)            # q (..., dof) → (..., P) m; sd.link_pairs (P, 2)
    d = sd.link_pair_distances(q, refine_below=0.01)   # fine bound only where the coarse is < 1 cm
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from idf.control.batched_fk import BatchedFK
from idf.control.self_distance_warp import WarpLevel, self_bounds_warp
from idf.errors import ConfigError
from idf.spheres import RobotSpheres, robot_spheres

__all__ = ["METHODS", "SelfDistance", "robot_spheres"]
METHODS = ("auto", "gather", "groups", "warp")

CHUNK = 1 << 15  # states per coarse pass (the gather's temporaries: ~280 MB in float32 on the Panda)
REFINE_CHUNK = 1 << 22  # ball pairs × entries per refining pass (~50 MB in float32)


class _Level:
    """One sphere model's constants: its balls by joint, per link pair its balls on each side
    with the radius sums (+inf where the pair list has no such ball pair: objects the SRDF or
    the kinematics exclude), and the padded gather of every ball pair."""

    def __init__(self, spheres: RobotSpheres):
        self.spheres = s = spheres
        self.joints = sorted({int(j) for j in s.joint})
        self.groups = []
        for p in range(len(s.link_pairs)):
            a_balls = np.unique(s.pair_a[p])
            b_balls = np.unique(s.pair_b[p])
            offset = np.full((len(a_balls), len(b_balls)), np.inf)
            ia = np.searchsorted(a_balls, s.pair_a[p])
            ib = np.searchsorted(b_balls, s.pair_b[p])
            offset[ia, ib] = s.radius[s.pair_a[p]] + s.radius[s.pair_b[p]]
            self.groups.append((a_balls, b_balls, offset))
        self._consts: dict[tuple[str, torch.dtype], tuple] = {}
        self._warp: WarpLevel | None = None

    @property
    def warp(self) -> WarpLevel:
        """The model as the Warp kernel reads it (built on first use)."""
        if self._warp is None:
            self._warp = WarpLevel(self.spheres)
        return self._warp

    def const(self, device: torch.device, dtype: torch.dtype):
        key = (str(device), dtype)
        if key not in self._consts:
            t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype, device=device)  # noqa: E731
            s = self.spheres
            by_joint = [(j, torch.as_tensor(np.flatnonzero(s.joint == j), device=device), t(s.center[s.joint == j]))
                        for j in self.joints]
            groups = [(torch.as_tensor(a, device=device), torch.as_tensor(b, device=device), t(o))
                      for a, b, o in self.groups]
            # one gather over every link pair's ball pairs, padded to (P, M) (the GPU path: a few
            # launches instead of one per link pair)
            pa, pb = torch.as_tensor(s.pair_a.reshape(-1), device=device), torch.as_tensor(s.pair_b.reshape(-1), device=device)
            padded = (pa, pb, t((s.radius[s.pair_a] + s.radius[s.pair_b]).reshape(-1)))
            self._consts[key] = (by_joint, groups, padded)
        return self._consts[key]

    def centers(self, q: torch.Tensor, poses) -> torch.Tensor:
        """Ball centers (S, 3, B) m in the base frame from the joint poses of flat q (B, dof)."""
        by_joint = self.const(q.device, q.dtype)[0]
        B = q.shape[0]
        Rs, ps = poses
        out = torch.empty(self.spheres.count, 3, B, dtype=q.dtype, device=q.device)
        for j, idx, local in by_joint:
            if j < 0:  # on the base: fixed
                out[idx] = local[:, :, None]
            else:  # p_j + R_j c; BatchedFK's Rt[c, r, b] = R_b[r, c], so (c · Rt)[r, b] = (R_b c)[r]
                out[idx] = (local @ Rs[j].reshape(3, 3 * B)).reshape(-1, 3, B) + ps[j][None]
        return out


def _pair_bound(xa: torch.Tensor, xb: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """(B,) min over ball pairs of |a − b| − offset, from centers xa (n_a, 3, B), xb (n_b, 3, B)
    and radius sums offset (n_a, n_b): the squared distance built one axis at a time (fewer,
    smaller temporaries than the (n_a, n_b, 3, B) difference; the same arithmetic)."""
    d = (xa[:, None, 0] - xb[None, :, 0]).square_()
    for k in (1, 2):
        d.add_((xa[:, None, k] - xb[None, :, k]).square_())
    return (d.sqrt_() - offset[:, :, None]).flatten(0, 1).amin(0)


class SelfDistance:
    """Per-link-pair sphere distances for batches of configurations.

    Args:
        robot: the loaded robot (its ``self_collision_pairs``).
        fk: a :class:`BatchedFK` of the same robot to reuse (one is built otherwise).
        spheres: the sphere models, coarse first (default :func:`robot_spheres`: coarse and
            fine); each later model refines the entries the bound so far puts below
            ``refine_below``. One model (or a bare :class:`RobotSpheres`): no refinement.
        method: the evaluation, every level: "gather" (every ball pair in one gather, padded:
            few launches), "groups" (a loop over link pairs, no padding: less work, for the
            CPU), "warp" (one Warp launch; float32 and at most two models) or "auto": "warp" on
            CUDA where it applies (else "gather"), "groups" on the CPU.
        refine_below: m, the default of :meth:`link_pair_distances` (inf: refine every entry).
    """

    def __init__(self, robot, fk: BatchedFK | None = None, spheres: Sequence[RobotSpheres] | RobotSpheres | None = None,
                 method: str = "auto", refine_below: float = math.inf):
        if method not in METHODS:
            raise ConfigError(f"SelfDistance method: {method!r}, expected one of {METHODS}")
        self.method = method
        self.refine_below = self._check_below(refine_below)
        self.fk = fk or BatchedFK(robot)
        if isinstance(spheres, RobotSpheres):  # one model: no refinement
            spheres = (spheres,)
        models = tuple(robot_spheres(robot) if spheres is None else spheres)
        if not models or any(not np.array_equal(m.link_pairs, models[0].link_pairs) for m in models):
            raise ConfigError("SelfDistance: one or more sphere models of the same link pairs")
        if method == "warp" and len(models) > 2:
            raise ConfigError(f"SelfDistance method 'warp': at most two sphere models, got {len(models)}")
        self.levels = [_Level(m) for m in models]
        self.spheres = models[0]
        self.link_pairs = self.spheres.link_pairs
        self.dof = self.fk.dof
        self._upto = max((j for lv in self.levels for j in lv.joints), default=-1)

    @staticmethod
    def _check_below(value: float) -> float:
        value = float(value)
        if math.isnan(value):
            raise ConfigError("SelfDistance refine_below: NaN")
        return value

    def link_pair_distances(self, q: torch.Tensor, poses=None, refine_below: float | None = None) -> torch.Tensor:
        """(..., P) m: per link pair (``link_pairs``) the sphere lower bound of its distance.
        ``poses``: ``fk.joint_poses`` of q flattened to (B, dof), if already computed.
        ``refine_below`` (m; default the constructor's): entries whose bound is below it are
        bounded again with the next model, keeping the larger bound."""
        below = self.refine_below if refine_below is None else self._check_below(refine_below)
        q = self.fk._check(q)
        batch = q.shape[:-1]
        flat = q.reshape(-1, self.dof)
        P = len(self.link_pairs)
        if P == 0 or flat.shape[0] == 0:
            return flat.new_zeros(*batch, P)
        if poses is None:
            poses = self.fk.joint_poses(flat, upto=self._upto) if self._upto >= 0 else ([], [])
        if self.evaluation(flat.device, flat.dtype) == "warp":
            used = (poses[0][: self._upto + 1], poses[1][: self._upto + 1])  # the joints balls hang on
            fine = self.levels[1].warp if len(self.levels) > 1 else None
            out = self_bounds_warp(used, flat.shape[0], flat.device, self.levels[0].warp, fine, below, P)
            return out.reshape(*batch, P)
        out = self._coarse(flat, poses)
        for level in self.levels[1:]:
            self._refine(level, flat, poses, out, below)
        return out.reshape(*batch, P)

    def evaluation(self, device: torch.device, dtype: torch.dtype) -> str:
        """The method that evaluates configurations of ``dtype`` on ``device``: ``method``, or for
        "auto" warp on CUDA (float32, at most two models; else gather), groups on the CPU."""
        if self.method == "warp":
            if dtype != torch.float32:
                raise ConfigError(f"SelfDistance method 'warp': float32 configurations only, got {dtype}")
            return "warp"
        if self.method != "auto":
            return self.method
        if device.type != "cuda":
            return "groups"
        return "warp" if dtype == torch.float32 and len(self.levels) <= 2 else "gather"

    def _coarse(self, flat: torch.Tensor, poses) -> torch.Tensor:
        level = self.levels[0]
        _, groups, (pa, pb, rsum) = level.const(flat.device, flat.dtype)
        P = len(self.link_pairs)
        gather = self.evaluation(flat.device, flat.dtype) == "gather"
        parts = []
        for start in range(0, flat.shape[0], CHUNK):  # bounded temporaries: (P·M, 3, CHUNK) at most
            chunk = flat[start : start + CHUNK]
            sub = ([R[..., start : start + CHUNK] for R in poses[0]], [p[..., start : start + CHUNK] for p in poses[1]])
            X = level.centers(chunk, sub)  # (S, 3, B)
            if gather:  # one gather of every ball pair (P·M, 3, B): a few launches
                d = (X[pa] - X[pb]).norm(dim=1) - rsum[:, None]
                parts.append(d.reshape(P, -1, d.shape[-1]).amin(1).T)
            else:  # per link pair (n_a, n_b, B), no padding: ~2× less work than the gather
                parts.append(torch.stack([_pair_bound(X[a], X[b], offset) for a, b, offset in groups], -1))
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def _refine(self, level: _Level, flat: torch.Tensor, poses, out: torch.Tensor, below: float) -> None:
        """Raise ``out`` (B, P), in place, to ``level``'s bound where it is below ``below``."""
        if below == -math.inf:
            return
        state, pair = (out < below).nonzero(as_tuple=True)
        if state.numel() == 0:
            return
        states, column = torch.unique(state, return_inverse=True)  # the states to place balls for
        sub = ([R.index_select(-1, states) for R in poses[0]], [p.index_select(-1, states) for p in poses[1]])
        X = level.centers(flat.index_select(0, states), sub)  # (S, 3, U)
        _, groups, (pa, pb, rsum) = level.const(flat.device, flat.dtype)
        if self.evaluation(flat.device, flat.dtype) == "gather":  # every entry's padded ball pairs at once
            P = len(groups)
            pa, pb, rsum = pa.view(P, -1), pb.view(P, -1), rsum.view(P, -1)
            Xt = X.permute(2, 0, 1).contiguous()  # (U, S, 3)
            step = max(1, REFINE_CHUNK // pa.shape[1])
            for lo in range(0, state.numel(), step):
                s_, p_, c_ = state[lo : lo + step], pair[lo : lo + step], column[lo : lo + step]
                d = (Xt[c_[:, None], pa[p_]] - Xt[c_[:, None], pb[p_]]).norm(dim=-1) - rsum[p_]  # (E, M)
                out[s_, p_] = torch.maximum(out[s_, p_], d.amin(1))
            return
        order = torch.argsort(pair, stable=True)  # per link pair (n_a, n_b, E), no padding
        counts = torch.bincount(pair, minlength=len(groups)).tolist()
        start = 0
        for p, n in enumerate(counts):
            a, b, offset = groups[p]
            step = max(1, REFINE_CHUNK // max(1, offset.numel()))
            for lo in range(start, start + n, step):
                e = order[lo : min(lo + step, start + n)]
                cols = column[e]
                xa, xb = (X.index_select(0, i).index_select(2, cols) for i in (a, b))  # (n_a | n_b, 3, E)
                d = _pair_bound(xa, xb, offset)
                rows = state[e]
                out[rows, p] = torch.maximum(out[rows, p], d)
            start += n
