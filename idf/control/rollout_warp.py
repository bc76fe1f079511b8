"""The MPPI step's sampling, eq. (4) reprojection, clamping and rollout as one Warp launch.

On a GPU the torch version of these stages is kernel launches, not arithmetic: building the
particles (mean, brake, coasting, μ + σ ⊙ ε: ~10 small ops), the reprojection (~15), the clamp
and the rollout loop over H (≈ 6 per step; 2.4 ms for H = 30 on an H100 before it was one launch)
— about 1.5 ms of every iteration on the H100 and H200 hosts. Here one thread per particle runs,
for each horizon step h:

1. the controls u_h (dof,): particle 0 the mean μ_h; with ``brake`` particle 1 the full-braking
   sequence (|q̇| decreases at a_max until 0); the coasting particles up to ``first_sampled`` 0;
   the others μ_h + σ_h ⊙ ε_h (ε: the knot noise already interpolated over the horizon, from torch);
2. with a :class:`Reprojection`, for particles from ``first_row`` on and h < ``steps``: eq. (4)
   with one f_c (:func:`idf.control.reprojection.reproject`, ``evaluation="current"``)::

       n = u·ĝ,  u* = (1 − f_c) u + f_c ((u − n ĝ) + (m(n) + β) ĝ),  m = max(n, 0) | |n| (reflect)

3. the clamp to ±a_max, then the double integrator with velocity limits::

       v' = clamp(v + u_h · dt_h, −v_max, v_max)
       q' = q + (v + v') · (dt_h / 2)

in the float32 operation order of the torch reference (:meth:`idf.control.mppi.Mppi._sample`,
``reproject``, :func:`idf.control.mppi.rollout`), which the tests compare it with. Torch tensors
are shared with Warp without copies, on torch's current stream. CPU and CUDA.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import warp as wp


@dataclass(frozen=True)
class Reprojection:
    """Eq. (4) with one f_c for particles ``first_row``… and the first ``steps`` horizon steps."""

    g_hat: torch.Tensor  # (dof,) unit ∂Γ_k̃/∂q direction (+ĝ points away from collision)
    fc: float  # f_c ∈ [0, 1]
    first_row: int
    steps: int
    reflect: bool = False  # mode "reflect" (|n|) instead of "project" (max(n, 0))
    repulsion: float = 0.0  # β [rad/s²]


@wp.kernel(enable_backward=False)
def _sample_rollout_kernel(
    q0: wp.array[float],
    qd0: wp.array[float],
    mean: wp.array2d[float],
    std: wp.array2d[float],
    eps: wp.array3d[float],
    a_max: wp.array[float],
    t_start: wp.array[float],
    dt: wp.array[float],
    v_max: wp.array[float],
    brake: int,
    first_sampled: int,
    g_hat: wp.array[float],
    fc: float,
    first_row: int,
    steps: int,
    reflect: int,
    beta: float,
    u_out: wp.array3d[float],
    q_out: wp.array3d[float],
    v_out: wp.array3d[float],
):
    n = wp.tid()
    H = eps.shape[1]
    dof = eps.shape[2]
    correct = n >= first_row and fc > 0.0
    for h in range(H):
        d = dt[h]
        for j in range(dof):
            uj = float(0.0)
            if n == 0:
                uj = mean[h, j]
            elif brake != 0 and n == 1:
                v0 = qd0[j]
                a = a_max[j]
                va = wp.sign(v0) * wp.max(wp.abs(v0) - a * t_start[h], 0.0)
                vb = wp.sign(v0) * wp.max(wp.abs(v0) - a * (t_start[h] + d), 0.0)
                uj = (vb - va) / d
            elif n >= first_sampled:
                uj = mean[h, j] + std[h, j] * eps[n, h, j]
            u_out[n, h, j] = uj
        if correct and h < steps:
            nrm = float(0.0)
            for j in range(dof):
                nrm = nrm + u_out[n, h, j] * g_hat[j]
            mag = wp.max(nrm, 0.0)
            if reflect != 0:
                mag = wp.abs(nrm)
            for j in range(dof):
                uj = u_out[n, h, j]
                u_out[n, h, j] = (1.0 - fc) * uj + fc * ((uj - nrm * g_hat[j]) + (mag + beta) * g_hat[j])
        for j in range(dof):
            uj = wp.clamp(u_out[n, h, j], -a_max[j], a_max[j])
            u_out[n, h, j] = uj
            q = q0[j]
            v = qd0[j]
            if h > 0:
                q = q_out[n, h - 1, j]
                v = v_out[n, h - 1, j]
            vm = v_max[j]
            vn = wp.clamp(v + uj * d, -vm, vm)
            q_out[n, h, j] = q + (v + vn) * (0.5 * d)
            v_out[n, h, j] = vn


def _wp(t: torch.Tensor) -> wp.array:
    return wp.from_torch(t.detach().contiguous().to(torch.float32), requires_grad=False)


def sample_rollout_warp(
    q0: torch.Tensor,
    qd0: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    eps: torch.Tensor,
    a_max: torch.Tensor,
    t_start: torch.Tensor,
    dt: torch.Tensor,
    v_max: torch.Tensor,
    *,
    brake: bool,
    first_sampled: int,
    reprojection: Reprojection | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The particles' controls, reprojected and clamped, and their rollouts, in one launch.

    q0, qd0 (dof,) rad, rad/s; mean, std (H, dof) rad/s²; eps (N, H, dof) interpolated noise;
    a_max, v_max (dof,); t_start, dt (H,) s. Returns u (N, H, dof) rad/s², q (N, H, dof) rad,
    q̇ (N, H, dof) rad/s (float32, on eps's device).
    """
    N, H, dof = eps.shape
    wp.init()  # idempotent; from_torch needs the runtime
    us = torch.empty((N, H, dof), dtype=torch.float32, device=eps.device)
    qs, vs = torch.empty_like(us), torch.empty_like(us)
    if N == 0 or H == 0:
        return us, qs, vs
    r = reprojection
    g_hat = r.g_hat if r is not None else qd0  # unused without a reprojection (no allocation per call)
    inputs = [_wp(q0.reshape(dof)), _wp(qd0.reshape(dof)), _wp(mean), _wp(std), _wp(eps), _wp(a_max.reshape(dof)),
              _wp(t_start.reshape(H)), _wp(dt.reshape(H)), _wp(v_max.reshape(dof)), int(brake), int(first_sampled),
              _wp(g_hat.reshape(dof)), float(r.fc) if r else 0.0, int(r.first_row) if r else N,
              int(r.steps) if r else 0, int(bool(r and r.reflect)), float(r.repulsion) if r else 0.0]  # fmt: skip
    stream = wp.stream_from_torch(eps.device) if eps.is_cuda else None  # torch's current stream
    wp.launch(_sample_rollout_kernel, dim=N, inputs=inputs, outputs=[wp.from_torch(us), wp.from_torch(qs),
              wp.from_torch(vs)], device=inputs[0].device, stream=stream)  # fmt: skip
    return us, qs, vs
