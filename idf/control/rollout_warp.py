"""The MPPI rollout (double integrator with velocity limits) as one Warp launch.

:func:`idf.control.mppi.rollout` steps all N samples together in a Python loop over the horizon:
about six tensor operations per step, so on a GPU its time is kernel launches (≈ 2.4 ms for
H = 30 on an H100). Here one thread per (sample, joint) runs the same recurrence over H in
registers, in the same float32 operation order::

    v' = clamp(v + u_h · dt_h, −v_max, v_max)
    q' = q + (v + v') · (dt_h / 2)

Torch tensors are shared with Warp without copies, on torch's current stream. CPU and CUDA.
"""

from __future__ import annotations

import warp as wp
import torch


@wp.kernel(enable_backward=False)
def _rollout_kernel(
    q0: wp.array[float],
    qd0: wp.array[float],
    u: wp.array3d[float],
    dt: wp.array[float],
    v_max: wp.array[float],
    q_out: wp.array3d[float],
    v_out: wp.array3d[float],
):
    n, j = wp.tid()
    q = q0[j]
    v = qd0[j]
    vm = v_max[j]
    for h in range(u.shape[1]):
        d = dt[h]
        vn = wp.clamp(v + u[n, h, j] * d, -vm, vm)
        q = q + (v + vn) * (0.5 * d)
        v = vn
        q_out[n, h, j] = q
        v_out[n, h, j] = v


def _wp(t: torch.Tensor) -> wp.array:
    return wp.from_torch(t.detach().contiguous().to(torch.float32), requires_grad=False)


def rollout_warp(
    q0: torch.Tensor, qd0: torch.Tensor, u: torch.Tensor, dt: torch.Tensor, v_max: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Same contract as :func:`idf.control.mppi.rollout` without ``correct``: controls u (N, H, dof)
    rad/s² from (q0, qd0) (dof,) → q (N, H, dof) rad, q̇ (N, H, dof) rad/s (float32, u's device)."""
    N, H, dof = u.shape
    wp.init()  # idempotent; from_torch needs the runtime
    qs = torch.empty((N, H, dof), dtype=torch.float32, device=u.device)
    vs = torch.empty_like(qs)
    if N == 0 or H == 0:
        return qs, vs
    args = [_wp(q0.reshape(dof)), _wp(qd0.reshape(dof)), _wp(u), _wp(dt.reshape(H)), _wp(v_max.reshape(dof)),
            wp.from_torch(qs), wp.from_torch(vs)]  # fmt: skip
    stream = wp.stream_from_torch(u.device) if u.is_cuda else None  # torch's current stream
    wp.launch(_rollout_kernel, dim=(N, dof), inputs=args[:5], outputs=args[5:], device=args[0].device, stream=stream)
    return qs, vs
