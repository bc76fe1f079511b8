"""Reduction of a dense (configuration × point) result to ``min`` mode's answer, on the device.

For small latency-bound ``min`` queries with gradients (one configuration × 1k points) one launch
of the fused kernel over every pair with its Jacobian fills the GPU in one wave; ``min`` mode
instead runs two dependent waves (forward over all points, then the Jacobian at each link's
arg-min). :func:`dense_min` turns the dense answer (B·P, K) and (B·P, K, dof) into min mode's
(B, K) distances, arg-min (lowest point index on ties) and (B, K, dof) gradients.
"""

from __future__ import annotations

import warp as wp

REDUCE_BLOCK = 128


@wp.kernel(enable_backward=False)
def dense_min(
    d: wp.array2d[float],
    g: wp.array3d[float],
    n_points: int,
    with_grad: int,
    out_d: wp.array2d[float],
    out_i: wp.array2d[wp.int32],
    out_g: wp.array3d[float],
):
    """Block (b, kk), REDUCE_BLOCK threads: thread t scans the contiguous points
    [t·c, (t + 1)·c) (c = ⌈P / threads⌉), so the lowest thread holding the minimum holds its lowest
    point index; then one block-wide arg-min."""
    b, kk, lane = wp.tid()
    P = n_points
    threads = wp.block_dim()
    c = (P + threads - 1) // threads
    best = float(3.4e38)
    arg = int(P)
    for i in range(c):
        p = lane * c + i
        if p < P:
            v = d[b * P + p, kk]
            if v < best:
                best = v
                arg = p
    # pack (value, index) so that one min picks the lowest value, then the lowest index: the block
    # reduces values first, then indices among the threads that hold the minimum value
    vmin = wp.tile_min(wp.tile(best))
    m = vmin[0]
    cand = int(P)
    if best == m:
        cand = arg
    imin = wp.tile_min(wp.tile(cand))
    a = imin[0]
    if lane == 0:
        out_d[b, kk] = m
        out_i[b, kk] = wp.int32(a)
    if with_grad != 0:
        for j in range(lane, g.shape[2], threads):
            out_g[b, kk, j] = g[b * P + a, kk, j]
