"""MPPI's self-collision bound (:class:`idf.control.self_distance.SelfDistance`) as one Warp launch.

On a GPU the torch version is launches, temporaries and a host sync: the coarse pass gathers every
ball pair of every link pair, padded to the longest row (P·M = 1352 ball pairs a state on the
Panda where 376 are real: ~1 GB of temporaries at N·H = 15 000 states), and the refinement finds
its entries with ``nonzero``/``unique`` (a device → host sync in the middle of the MPPI step).
Here one thread per (link pair, state) — pair-major, so a warp's threads run one loop length
and read consecutive states' poses — places the balls it needs from the FK joint poses and
takes the min over the pair's ball pairs of the coarse model, of ``|a − b| − r_a − r_b``; where
that bound is below ``below`` it takes the fine model's min too and keeps the larger. No
temporaries, no sync; float32. The same kernel runs on the CPU (one thread: slower than torch's
vectorised passes there, so :class:`SelfDistance` picks it on CUDA only), which the tests compare
with the torch paths.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

INF = wp.constant(float("inf"))


@wp.func
def _center(Rt: wp.array4d[float], p: wp.array3d[float], j: int, c: wp.vec3, b: int) -> wp.vec3:
    """Ball center c (joint j's frame; j < 0: the base) in the base frame at state b, from the
    batch-last joint poses of :meth:`BatchedFK.joint_poses`: Rt[j, c, r, b] = R_b[r, c]."""
    if j < 0:
        return c
    return wp.vec3(
        p[j, 0, b] + Rt[j, 0, 0, b] * c[0] + Rt[j, 1, 0, b] * c[1] + Rt[j, 2, 0, b] * c[2],
        p[j, 1, b] + Rt[j, 0, 1, b] * c[0] + Rt[j, 1, 1, b] * c[1] + Rt[j, 2, 1, b] * c[2],
        p[j, 2, b] + Rt[j, 0, 2, b] * c[0] + Rt[j, 1, 2, b] * c[1] + Rt[j, 2, 2, b] * c[2],
    )


@wp.func
def _pair_min(
    Rt: wp.array4d[float],
    p: wp.array3d[float],
    joint: wp.array[int],
    center: wp.array[wp.vec3],
    radius: wp.array[float],
    start: wp.array[int],
    pa: wp.array[int],
    pb: wp.array[int],
    pair: int,
    b: int,
) -> float:
    best = INF
    last = int(-1)
    xa = wp.vec3()
    for k in range(start[pair], start[pair + 1]):
        ia = pa[k]
        ib = pb[k]
        if ia != last:  # the pairs are sorted by their first ball: place it once
            xa = _center(Rt, p, joint[ia], center[ia], b)
            last = ia
        xb = _center(Rt, p, joint[ib], center[ib], b)
        best = wp.min(best, wp.length(xa - xb) - (radius[ia] + radius[ib]))
    return best


@wp.kernel(enable_backward=False)
def _self_bound_kernel(
    Rt: wp.array4d[float],
    p: wp.array3d[float],
    c_joint: wp.array[int],
    c_center: wp.array[wp.vec3],
    c_radius: wp.array[float],
    c_start: wp.array[int],
    c_pa: wp.array[int],
    c_pb: wp.array[int],
    f_joint: wp.array[int],
    f_center: wp.array[wp.vec3],
    f_radius: wp.array[float],
    f_start: wp.array[int],
    f_pa: wp.array[int],
    f_pb: wp.array[int],
    refine: int,
    below: float,
    out: wp.array2d[float],
):
    # pair-major: the threads of a warp share a link pair (one loop length, uniform CSR reads)
    # and read consecutive states' poses (batch-last: coalesced)
    tid = wp.tid()
    B = out.shape[0]
    pair = tid // B
    b = tid - pair * B
    d = _pair_min(Rt, p, c_joint, c_center, c_radius, c_start, c_pa, c_pb, pair, b)
    if refine != 0 and d < below:
        d = wp.max(d, _pair_min(Rt, p, f_joint, f_center, f_radius, f_start, f_pa, f_pb, pair, b))
    out[b, pair] = d


class WarpLevel:
    """One sphere model as the kernel reads it: per ball its joint, center and radius; per link
    pair its distinct ball pairs (CSR: ``start`` (P + 1), ``pa``, ``pb``), on each device."""

    def __init__(self, spheres):
        rows = [sorted(set(zip(a.tolist(), b.tolist()))) for a, b in zip(spheres.pair_a, spheres.pair_b)]
        self.start = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int32)
        flat = [ab for r in rows for ab in r]
        self.pa = np.array([a for a, _ in flat], np.int32)
        self.pb = np.array([b for _, b in flat], np.int32)
        self.joint = np.asarray(spheres.joint, np.int32)
        self.center = np.asarray(spheres.center, np.float32)
        self.radius = np.asarray(spheres.radius, np.float32)
        self._on: dict[str, tuple[dict, list]] = {}  # device → (torch tensors, the Warp views of them)

    def arrays(self, device: torch.device) -> list:
        """The kernel's arguments on ``device``: torch tensors shared with Warp (copied on
        torch's stream, which the kernel launches on), made once per device."""
        key = str(device)
        if key not in self._on:
            t = {k: torch.as_tensor(getattr(self, k), device=device)
                 for k in ("joint", "center", "radius", "start", "pa", "pb")}
            views = [wp.from_torch(t["joint"], dtype=wp.int32), wp.from_torch(t["center"], dtype=wp.vec3),
                     wp.from_torch(t["radius"], dtype=wp.float32), wp.from_torch(t["start"], dtype=wp.int32),
                     wp.from_torch(t["pa"], dtype=wp.int32), wp.from_torch(t["pb"], dtype=wp.int32)]
            self._on[key] = (t, views)  # the tensors kept: the views share their memory
        return self._on[key][1]


def self_bounds_warp(poses, B: int, device: torch.device, coarse: WarpLevel, fine: WarpLevel | None, below: float,
                     pairs: int) -> torch.Tensor:
    """(B, pairs) m: per state and link pair the coarse bound, raised to the fine one where it is
    below ``below`` (no fine model: the coarse bound). ``poses``: ``BatchedFK.joint_poses`` of
    the B states (float32, on ``device``), covering every joint a ball hangs on."""
    out = torch.empty((B, pairs), dtype=torch.float32, device=device)
    if B == 0 or pairs == 0:
        return out
    Rs, ps = poses
    if not Rs:  # every ball on the base: the poses are never read
        Rs, ps = [torch.zeros(3, 3, B, device=device)], [torch.zeros(3, B, device=device)]
    wp.init()  # idempotent; from_torch needs the runtime
    Rt = wp.from_torch(torch.stack(Rs).contiguous(), requires_grad=False)  # (J, 3, 3, B)
    p = wp.from_torch(torch.stack(ps).contiguous(), requires_grad=False)  # (J, 3, B)
    c = coarse.arrays(device)
    f = (fine or coarse).arrays(device)
    refine = int(fine is not None and below > -np.inf)
    stream = wp.stream_from_torch(device) if device.type == "cuda" else None  # torch's current stream
    wp.launch(_self_bound_kernel, dim=B * pairs,
              inputs=[Rt, p, *c, *f, refine, float(below)],
              outputs=[wp.from_torch(out, requires_grad=False)], device=Rt.device, stream=stream)  # fmt: skip
    return out
