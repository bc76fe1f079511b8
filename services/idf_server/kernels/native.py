"""Pieces of native CUDA/C++ shared by the snippet kernels (:mod:`.mma`, :mod:`.simt`).

Both kernels take the same arguments (those of :func:`.mlp.mlp_kernel` with the weights replaced by
(wf, wf_lo, b_hid, b_out)) and hold a block's ``S`` pairs as activation rows; they differ in where a
pair's rows lie, which each snippet says with ``IDF_ROW(s, j)`` (row of pair ``s``, tangent ``j``,
0 = primal) before :data:`RESULTS`. Constants the pieces read: ``S``, ``DOF``, ``NT`` (tangents),
``NTH`` (threads), ``ZS`` (row stride of the fp32 output rows ``Zo``); variables ``lane_``,
``blk_``, ``n_links`` and the kernel arguments.
"""

# sample(s, qi, yi): the configuration and point of pair s of this block (false: none);
# feature(qi, yi, j, c): input feature c of that pair (j = 0) or its tangent j - 1 (∂x_c/∂q_{j-1}).
SAMPLE_FEATURE = r"""
auto sample = [&](int s, int& qi, int& yi) -> bool {
    qi = 0; yi = 0;
    if (mode == 2) {
        if (n_group > 1) {
            int gq = s / n_points;
            qi = blk_ * n_group + gq; yi = s % n_points;
            return gq < n_group && qi < n_samples;
        }
        qi = blk_ / n_chunks; yi = (blk_ % n_chunks) * S + s;
        return yi < n_points;
    }
    int n = blk_ * S + s;
    if (n >= n_samples) return false;
    if (mode == 0) { qi = n; yi = n; }
    else if (mode == 1) { qi = n / n_points; yi = n % n_points; }
    else { qi = n / n_links; yi = wp::index(argmin, qi, n % n_links); }
    return true;
};
auto feature = [&](int qi, int yi, int j, int c) -> float {
    if (j == 0) {
        if (c < DOF) return wp::index(q, qi, c);
        if (c < 2 * DOF) return wp::cos(wp::index(q, qi, c - DOF));
        if (c < 3 * DOF) return wp::sin(wp::index(q, qi, c - 2 * DOF));
        if (c < 3 * DOF + 3) return wp::index(y, yi, c - 3 * DOF);
        return 0.0f;
    }
    const int jj = j - 1;
    if (c == jj) return 1.0f;
    if (c == DOF + jj) return -wp::sin(wp::index(q, qi, jj));
    if (c == 2 * DOF + jj) return wp::cos(wp::index(q, qi, jj));
    return 0.0f;
};
"""

# The results stage (SIMT over the block's threads): min partials, Jacobians at the arg-min, or
# pairs/grid distances and gradients, from the output rows Zo (b_L is added to distances here).
RESULTS = r"""
// ---- results (SIMT over the block's threads) ----
if (mode == 2) {
    if (n_group > 1) {  // configuration blk·G + gq: rows [gq·P, (gq + 1)·P)
        for (int e = lane_; e < n_group * n_links; e += NTH) {
            const int gq = e / n_links, kk = e % n_links, bq = blk_ * n_group + gq;
            if (bq < n_samples) {
                const int k = wp::index(links, kk);
                float best = 3.4e38f; int arg = -1;
                for (int p = 0; p < n_points; ++p) {
                    const float d = Zo[IDF_ROW(gq * n_points + p, 0) * ZS + k] + wp::index(b_out, k) - wp::index(radii, p);
                    if (d < best) { best = d; arg = p; }
                }
                wp::index(part_d, bq, kk) = best;
                wp::index(part_i, bq, kk) = arg;
            }
        }
    } else {
        const int p0 = (blk_ % n_chunks) * S;
        for (int kk = lane_; kk < n_links; kk += NTH) {
            const int k = wp::index(links, kk);
            float best = 3.4e38f; int arg = -1;
            for (int s = 0; s < S; ++s) {
                const int p = p0 + s;
                if (p < n_points) {
                    const float d = Zo[IDF_ROW(s, 0) * ZS + k] + wp::index(b_out, k) - wp::index(radii, p);
                    if (d < best) { best = d; arg = p; }
                }
            }
            wp::index(part_d, blk_, kk) = best;
            wp::index(part_i, blk_, kk) = arg;
        }
    }
} else if (mode == 3) {
    for (int e = lane_; e < S * DOF; e += NTH) {
        const int s = e / DOF, j = e % DOF, n = blk_ * S + s;
        if (n < n_samples) {
            const int bq = n / n_links, kk = n % n_links;
            wp::index(out_g, bq, kk, j) = Zo[IDF_ROW(s, j + 1) * ZS + wp::index(links, kk)];
        }
    }
} else {
    for (int e = lane_; e < S * n_links; e += NTH) {
        const int s = e / n_links, kk = e % n_links, n = blk_ * S + s;
        if (n < n_samples) {
            const int k = wp::index(links, kk);
            const int yi = mode == 1 ? n % n_points : n;
            wp::index(out_d, n, kk) = Zo[IDF_ROW(s, 0) * ZS + k] + wp::index(b_out, k) - wp::index(radii, yi);
            for (int j = 0; j < NT; ++j) wp::index(out_g, n, kk, j) = Zo[IDF_ROW(s, j + 1) * ZS + k];
        }
    }
}
"""


def check_variant(kind: str, precisions: tuple, layout, tangents: int, precision: str) -> None:
    """Refuse (ValueError) a ``kind`` kernel variant for a precision outside ``precisions``, a
    tangent count other than 0 or the layout's dof, or a layout that cannot hold such a pair."""
    if precision not in precisions:
        raise ValueError(f"precision {precision!r}; the {kind} kernel runs {list(precisions)}")
    if tangents not in (0, layout.dof):
        raise ValueError(f"tangents {tangents}; expected 0 or dof={layout.dof}")
    if not layout.holds(tangents):
        raise ValueError(f"{kind} layout rows {layout.rows} cannot hold a block's pairs with {tangents} tangents each")


def snippet_kernel(snippet: str, subs: dict, key: str, words: int, block_dim: int):
    """The Warp kernel ``key`` whose body is ``snippet``: :data:`SAMPLE_FEATURE` and
    :data:`RESULTS` inserted at ``@SAMPLE_FEATURE@`` / ``@RESULTS@``, every ``@NAME@`` of ``subs``
    replaced, run with a shared-memory tile of ``words`` fp32 words and ``block_dim`` threads
    per block (``wp.launch_tiled``). The arguments are those of :func:`.mlp.mlp_kernel` with the
    weights replaced by (wf, wf_lo, b_hid, b_out) (uint32 words each kernel packs its own way),
    and one more, last: ``blk0``, the index of the launch's first block (a launch covers blocks
    [blk0, blk0 + dim): how the CPU engine splits one over threads; 0 otherwise)."""
    import warp as wp

    src = snippet.replace("@SAMPLE_FEATURE@", SAMPLE_FEATURE).replace("@RESULTS@", RESULTS)
    for k, v in subs.items():
        src = src.replace(f"@{k}@", str(v))

    def core(
        smem: "SMEM",  # the shared-memory tile, annotated below (its size is a closure value)
        q: wp.array2d[float],
        y: wp.array2d[float],
        radii: wp.array[float],
        wf: wp.array[wp.uint32],
        wf_lo: wp.array[wp.uint32],
        b_hid: wp.array2d[float],
        b_out: wp.array[float],
        links: wp.array[wp.int32],
        argmin: wp.array2d[wp.int32],
        mode: int,
        n_samples: int,
        n_points: int,
        n_chunks: int,
        n_group: int,
        out_d: wp.array2d[float],
        out_g: wp.array3d[float],
        part_d: wp.array2d[float],
        part_i: wp.array2d[wp.int32],
        blk: int,
        lane: int,
    ): ...

    core.__annotations__["smem"] = wp.tile[wp.float32, words]
    core.__name__ = key + "_core"
    core.__qualname__ = key + "_core"
    native = wp.func_native(src)(core)

    def kernel(
        q: wp.array2d[float],
        y: wp.array2d[float],
        radii: wp.array[float],
        wf: wp.array[wp.uint32],
        wf_lo: wp.array[wp.uint32],
        b_hid: wp.array2d[float],
        b_out: wp.array[float],
        links: wp.array[wp.int32],
        argmin: wp.array2d[wp.int32],
        mode: int,
        n_samples: int,
        n_points: int,
        n_chunks: int,
        n_group: int,
        out_d: wp.array2d[float],
        out_g: wp.array3d[float],
        part_d: wp.array2d[float],
        part_i: wp.array2d[wp.int32],
        blk0: int,
    ):
        blk, lane = wp.tid()
        smem = wp.tile_empty(shape=(words,), dtype=wp.float32, storage="shared")
        native(smem, q, y, radii, wf, wf_lo, b_hid, b_out, links, argmin, mode, n_samples, n_points, n_chunks,
               n_group, out_d, out_g, part_d, part_i, blk0 + blk, lane)  # fmt: skip

    kernel.__name__ = key
    kernel.__qualname__ = key
    options = {"enable_backward": False, "max_unroll": 1, "block_dim": block_dim}
    return wp.kernel(kernel, module="unique", module_options=options)
