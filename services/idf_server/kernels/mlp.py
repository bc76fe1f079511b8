"""The fused IDF kernel: MLP inference and forward-mode ∂Γ/∂q in one tiled Warp launch.

One block evaluates ``layout.rows`` rows: ``S = rows // (1 + tangents)`` (configuration, point)
pairs, each as one primal row ``h`` and, with ``tangents = dof``, one row per joint holding the
tangent ``∂h/∂q_j``. Rows are ordered tangent-major (rows ``[0, S)`` primal, rows
``[(j+1)S, (j+2)S)`` tangent ``j``), so every layer is ONE matmul of the whole activation tile
(rows × H) against the layer's transposed weights, streamed in (k_split × n_chunk) tiles (a
product over the whole K, or accumulated over hidden / k_split of them; see ``KernelLayout``)::

    Z      = A @ W_lᵀ                       (fp32 accumulation, shared memory)
    h'     = relu(Z_h + b_l)                (primal rows)
    t_j'   = [Z_h + b_l > 0] · Z_tj         (tangent rows: the ReLU mask of the primal row)

Activations stay in shared memory (tile memory on the CPU) for the whole network: ``A = [x | h]``
(rows × (F + H), storage precision: the input features and the current hidden layer), ``Z``
(rows × H, fp32 pre-activations) and ``Zo`` (rows × out_pad). Global memory is read for q, y,
radii and the weights, and written once with the results.
The input tangent of ``x = [q, cos q, sin q, y]`` for joint j is ``e_j`` at column j,
``-sin q_j`` at column dof + j and ``cos q_j`` at column 2 dof + j.

Modes (a runtime argument, so one compiled variant serves all of them):

``MODE_PAIRS``        sample n = pair (q[n], y[n]) → out_d (N, K), out_g (N, K, dof)
``MODE_GRID``         sample n = (q[n // P], y[n % P]) → out_d (B·P, K), out_g (B·P, K, dof)
``MODE_MIN_PARTIAL``  block (b, c) = configuration b × points [c·S, (c+1)·S): per link, min and
                      arg-min of Γ_k − r over the block's points → part_d/part_i (B·C, K)
``MODE_MIN_GRAD``     sample n = (q[b], y[argmin[b, kk]]) with b = n // K, kk = n % K: row kk of
                      the Jacobian → out_g (B, K, dof)

``links`` (K,) selects and orders the output columns in every mode. ``radii`` is indexed like
``y`` and subtracted from every output (a sphere's surface distance).

Precisions (storage of weights and activations; accumulation is always fp32):

``fp32``    fp32 CUDA-core matmuls.
``tf32``    fp32 storage, TF32 tensor-core matmuls on CUDA (fp32 on the CPU).
``fp16``, ``bf16``      half-precision storage, tensor-core matmuls.
``fp16x3``, ``bf16x3``  compensated: each operand is split into hi + lo halves (x = hi + lo,
            hi = half(x), lo = half(x − hi)) and a product is hi·hi + lo·hi + hi·lo, three
            tensor-core matmuls for close to fp32 accuracy (the ReLU masks then match fp32).
``fp16x2``  half compensated: the activations are split (hi·hi + lo·hi), the weights are only
            rounded to fp16, two tensor-core matmuls. On the shipped model the weight rounding
            alone costs ≈ 0.3 mm (max over 4k pairs, float64 simulation) against ≈ 0.7 mm for
            plain fp16, where activation rounding dominates (evenly over the layers).
"""

from __future__ import annotations

import functools

import warp as wp

from services.idf_server.kernels.layout import KernelLayout

MODE_PAIRS = 0
MODE_GRID = 1
MODE_MIN_PARTIAL = 2
MODE_MIN_GRAD = 3

STORAGE = {
    "fp32": wp.float32,
    "tf32": wp.float32,
    "fp16": wp.float16,
    "bf16": wp.bfloat16,
    "fp16x2": wp.float16,
    "fp16x3": wp.float16,
    "bf16x3": wp.bfloat16,
}
PRECISIONS = tuple(STORAGE)
ABLATIONS = ("load", "matmul", "epilogue")
EPILOGUES = ("layer", "chunk")
GEMMS = ("mathdx", "scalar")


def compensated(precision: str) -> bool:
    """Whether ``precision`` splits the activations into hi + lo halves (x2: two products per
    matmul; x3: the weights too, three products)."""
    return precision.endswith(("x2", "x3"))


@functools.cache
def mlp_kernel(
    layout: KernelLayout, tangents: int, precision: str, ablate: tuple[str, ...] = (), gemm: str = "mathdx"
) -> wp.Kernel:
    """The fused kernel for one tile layout, tangent count (0: forward only, dof: Jacobian) and
    precision (see :data:`PRECISIONS`). Cached: one compiled module per variant.

    ``ablate`` (profiling only: the results are wrong) removes stages to see where the time goes:
    "load" streams no weight tiles (one tile is loaded once and reused), "matmul" skips the
    hidden-layer products, "epilogue" skips bias, ReLU and the tangent masks.

    ``gemm`` (CUDA): "mathdx" — tile products by cuBLASDx; "scalar" — Warp's cooperative scalar
    GEMM (``enable_mathdx_gemm=False``; no LTO build, but 1.13× slower on the H200). The CPU
    always uses the scalar path."""
    if precision not in STORAGE:
        raise ValueError(f"precision {precision!r}; expected one of {list(STORAGE)}")
    if tangents not in (0, layout.dof):
        raise ValueError(f"tangents {tangents}; expected 0 or dof={layout.dof}")
    if gemm not in GEMMS:
        raise ValueError(f"gemm {gemm!r}; expected one of {list(GEMMS)}")
    if not set(ablate) <= set(ABLATIONS):
        raise ValueError(f"ablate {ablate!r}; expected a subset of {list(ABLATIONS)}")

    DT = STORAGE[precision]
    TF32 = precision == "tf32"
    COMP = compensated(precision)  # activations split into hi + lo
    COMP_W = precision.endswith("x3")  # weights split too
    DOF = layout.dof
    NT = tangents
    R = layout.rows
    S = R // (NT + 1)  # pairs per block
    RU = S * (NT + 1)  # rows in use; rows [RU, R) stay zero (dof + 1 need not divide R)
    F = layout.k_chunk  # padded input feature count
    KC = layout.k_chunk  # K chunk of the output layer
    NC = layout.n_chunk  # N chunk (output columns) of a hidden-layer matmul
    H = layout.hidden
    NNC = H // NC
    KS = layout.k_tile  # rows of a streamed hidden weight tile
    NKS = H // KS
    NKH = H // KC
    EC = layout.e_chunk
    NEC = H // EC
    OP = layout.out_pad
    L = layout.n_hidden
    SKIP = layout.skip_layer
    BLOCK = layout.block_dim
    N_FILL = R * F // BLOCK
    ROW_SKIP_X = F + (L - 1) * H  # first row of the skip layer's x-part in w_rows
    FH = F + H  # columns of the activation tile [x | h]
    CHUNK = layout.epilogue == "chunk"
    if CHUNK:  # two hidden buffers (ping-pong; x has its own fp32 tile) and one chunk of Z
        FH = 2 * H
        ZR, ZC = R, NC
    else:
        ZR, ZC = R, H
    LO_ROWS = R if COMP else 1  # the lo-half tile is a 1-row placeholder when unused
    LO_COLS = FH if COMP else 1
    NO_LOAD = "load" in ablate
    NO_MATMUL = "matmul" in ablate
    NO_EPI = "epilogue" in ablate
    WF_R, WF_C = (KS, NC) if NO_LOAD else (1, 1)
    N_EPI = -(-(R * NC) // BLOCK)  # SIMT epilogue iterations per chunk (chunk mode)
    HOUT = ((L - 1) % 2) * H if CHUNK else F  # first column of the last hidden layer in A
    XR, XC = (R, F) if CHUNK else (1, 1)  # chunk mode: the input features in fp32, their own tile

    @wp.func
    def hi(v: float):
        return DT(v)

    @wp.func
    def lo(v: float):
        return DT(v - float(DT(v)))

    @wp.func
    def relu_bias(z: float, b: float):
        return DT(wp.max(z + b, 0.0))

    @wp.func
    def relu_bias_lo(z: float, b: float):
        return lo(wp.max(z + b, 0.0))

    @wp.func
    def relu_tangent(z: float, b: float, t: float):
        if z + b > 0.0:
            return DT(t)
        return DT(0.0)

    @wp.func
    def relu_tangent_lo(z: float, b: float, t: float):
        if z + b > 0.0:
            return lo(t)
        return DT(0.0)

    @wp.func
    def sample_index(
        mode: int,
        blk: int,
        s: int,
        n_samples: int,
        n_points: int,
        n_chunks: int,
        n_group: int,
        n_links: int,
        argmin: wp.array2d[wp.int32],
    ):
        """(q row, y row, valid) of sample s of block blk."""
        qi = int(0)
        yi = int(0)
        valid = int(0)
        if mode == MODE_MIN_PARTIAL:
            if n_group > 1:  # several configurations per block, all P points of each
                g = s // n_points
                qi = blk * n_group + g
                yi = s % n_points
                if g < n_group and qi < n_samples:
                    valid = 1
            else:
                qi = blk // n_chunks
                yi = (blk % n_chunks) * S + s
                if yi < n_points:
                    valid = 1
        else:
            n = blk * S + s
            if n < n_samples:
                valid = 1
                if mode == MODE_PAIRS:
                    qi = n
                    yi = n
                elif mode == MODE_GRID:
                    qi = n // n_points
                    yi = n % n_points
                else:
                    qi = n // n_links
                    yi = int(argmin[qi, n % n_links])
        return wp.vec3i(qi, yi, valid)

    @wp.func
    def feature(q: wp.array2d[float], y: wp.array2d[float], qi: int, yi: int, j: int, c: int):
        """Element c of x (j = 0) or of ∂x/∂q_{j-1} (j ≥ 1)."""
        v = float(0.0)
        if j == 0:
            if c < DOF:
                v = q[qi, c]
            elif c < 2 * DOF:
                v = wp.cos(q[qi, c - DOF])
            elif c < 3 * DOF:
                v = wp.sin(q[qi, c - 2 * DOF])
            elif c < 3 * DOF + 3:
                v = y[yi, c - 3 * DOF]
        else:
            jj = j - 1
            if c == jj:
                v = 1.0
            elif c == DOF + jj:
                v = -wp.sin(q[qi, jj])
            elif c == 2 * DOF + jj:
                v = wp.cos(q[qi, jj])
        return v

    def mlp(
        q: wp.array2d[float],
        y: wp.array2d[float],
        radii: wp.array[float],
        w_rows: wp.array2d[DT],
        w_x: wp.array2d[float],
        w_out: wp.array2d[DT],
        w_rows_lo: wp.array2d[DT],
        w_out_lo: wp.array2d[DT],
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
    ):
        blk, lane = wp.tid()
        n_links = links.shape[0]
        # Warp 1.19 phi-merges a closure constant whose first read happens inside both branches
        # of a runtime `if` into a runtime value (and tile shapes must be compile-time): read
        # every extent once here, outside any branch, so they stay constants.
        R + S + RU + F + KC + NC + NNC + KS + NKS + H + NKH + EC + NEC + OP + L + SKIP + BLOCK + N_FILL + ROW_SKIP_X + FH
        DOF + NT + LO_ROWS + LO_COLS + ZR + ZC + WF_R + WF_C + N_EPI + HOUT + XR + XC
        TF32
        COMP
        COMP_W
        CHUNK

        # One activation tile A = [x | h], (R, F + H): columns [0, F) hold the input features
        # (and their tangents) for the whole network (layer 0 and the skip layer read them),
        # columns [F, F + H) the current hidden layer. Z holds a layer's fp32 pre-activations.
        # (Tiles are passed inline in the loops below: a named tile re-assigned in a dynamic loop
        # would be a loop-carried variable, which Warp cannot materialize for views.)
        A = wp.tile_zeros(shape=(R, FH), dtype=DT)
        A_lo = wp.tile_zeros(shape=(LO_ROWS, LO_COLS), dtype=DT)
        Z = wp.tile_zeros(shape=(ZR, ZC), dtype=float)
        X = wp.tile_zeros(shape=(XR, XC), dtype=float)
        W_fixed = wp.tile_zeros(shape=(WF_R, WF_C), dtype=DT)  # ablation "load" only
        if wp.static(NO_LOAD):
            W_fixed = wp.tile_load(w_rows, shape=(WF_R, WF_C), offset=(F, 0))

        # ---- input features x and their tangents ∂x/∂q_j ----
        for it in range(N_FILL):
            e = it * BLOCK + lane
            r = e // F
            c = e % F
            idx = sample_index(mode, blk, r % S, n_samples, n_points, n_chunks, n_group, n_links, argmin)
            v = float(0.0)
            if idx[2] != 0 and r < RU:
                v = feature(q, y, idx[0], idx[1], r // S, c)
            if wp.static(CHUNK):
                X[r, c] = v
            else:
                A[r, c] = hi(v)
                if COMP:
                    A_lo[r, c] = lo(v)

        # ---- hidden layers, "chunk" epilogue: per N chunk, Z = A_src @ W_lᵀ[:, chunk], then bias +
        # ReLU straight into the other hidden buffer (A holds [x | h_even | h_odd]) ----
        if wp.static(CHUNK):
            for l in range(L):
                src = ((l + 1) % 2) * H  # layer l - 1's output (l ≥ 1)
                dst = (l % 2) * H
                xrow = int(0)
                xbeta = float(0.0)
                if l == SKIP:
                    xrow = ROW_SKIP_X
                    xbeta = 1.0
                for nc in range(NNC):
                    n0 = nc * NC
                    if wp.static(not NO_MATMUL):
                        if l > 0:  # Z = h @ W_lᵀ[:, chunk], accumulated over NKS (KS × NC) weight tiles
                            for ks in range(NKS):
                                k0 = ks * KS
                                hrow = F + (l - 1) * H + k0
                                kb = float(0.0)
                                if ks > 0:
                                    kb = 1.0
                                if wp.static(NO_LOAD):
                                    wp.tile_matmul(wp.tile_view(A, offset=(0, src + k0), shape=(R, KS)), W_fixed, Z, 1.0, kb)
                                    if wp.static(COMP):
                                        wp.tile_matmul(wp.tile_view(A_lo, offset=(0, src + k0), shape=(R, KS)), W_fixed, Z, 1.0, 1.0)
                                else:  # one load of the weight tile serves the hi and (compensated) lo products
                                    Wh = wp.tile_load(w_rows, shape=(KS, NC), offset=(hrow, n0))
                                    if wp.static(TF32):
                                        wp.tile_matmul(
                                            wp.tile_view(A, offset=(0, src + k0), shape=(R, KS)), Wh, Z, 1.0, kb, precision="tf32"
                                        )  # fmt: skip
                                    else:
                                        wp.tile_matmul(wp.tile_view(A, offset=(0, src + k0), shape=(R, KS)), Wh, Z, 1.0, kb)
                                    if wp.static(COMP):
                                        wp.tile_matmul(wp.tile_view(A_lo, offset=(0, src + k0), shape=(R, KS)), Wh, Z, 1.0, 1.0)
                                if wp.static(COMP_W):
                                    wp.tile_matmul(
                                        wp.tile_view(A, offset=(0, src + k0), shape=(R, KS)),
                                        wp.tile_load(w_rows_lo, shape=(KS, NC), offset=(hrow, n0)), Z, 1.0, 1.0,
                                    )  # fmt: skip
                    if l == 0 or l == SKIP:  # x-part in fp32 (K = F is small): (R, F) @ (F, NC)
                        xr = int(0)
                        if l == SKIP:
                            xr = F
                        wp.tile_matmul(X, wp.tile_load(w_x, shape=(F, NC), offset=(xr, n0)), Z, 1.0, xbeta)
                    # SIMT epilogue: row r = j·S + s (j = 0 primal, j ≥ 1 tangent j − 1)
                    if wp.static(not NO_EPI):
                        for it in range(N_EPI):
                            e = it * BLOCK + lane
                            if e < R * NC:
                                r = e // NC
                                c = e % NC
                                v = float(0.0)
                                if r < RU:
                                    z = Z[r % S, c] + b_hid[l, n0 + c]
                                    if z > 0.0:
                                        if r < S:
                                            v = z
                                        else:
                                            v = Z[r, c]
                                A[r, dst + n0 + c] = hi(v)
                                if wp.static(COMP):
                                    A_lo[r, dst + n0 + c] = lo(v)
        else:
            # ---- hidden layers: Z = A @ W_lᵀ in N chunks (full K per matmul), then bias + ReLU ----
            for l in range(L):
                xrow = int(0)
                xbeta = float(0.0)
                if l == SKIP:
                    xrow = ROW_SKIP_X
                    xbeta = 1.0
                for nc in range(NNC):
                    n0 = nc * NC
                    for ks in range(NKS if l > 0 else 0):  # h-part: (R, H) @ (H, NC) in NKS K tiles
                        k0 = ks * KS
                        hrow = F + (l - 1) * H + k0
                        kb = float(0.0)
                        if ks > 0:
                            kb = 1.0
                        if wp.static(NO_LOAD and not NO_MATMUL):
                            wp.tile_matmul(
                                wp.tile_view(A, offset=(0, F + k0), shape=(R, KS)), W_fixed,
                                wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, kb,
                            )  # fmt: skip
                        if wp.static(not (NO_LOAD or NO_MATMUL)):
                            Wh = wp.tile_load(w_rows, shape=(KS, NC), offset=(hrow, n0))
                            if TF32:
                                wp.tile_matmul(
                                    wp.tile_view(A, offset=(0, F + k0), shape=(R, KS)), Wh,
                                    wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, kb, precision="tf32",
                                )  # fmt: skip
                            else:
                                wp.tile_matmul(
                                    wp.tile_view(A, offset=(0, F + k0), shape=(R, KS)), Wh,
                                    wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, kb,
                                )  # fmt: skip
                            if COMP:
                                wp.tile_matmul(
                                    wp.tile_view(A_lo, offset=(0, F + k0), shape=(R, KS)), Wh,
                                    wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, 1.0,
                                )  # fmt: skip
                            if wp.static(COMP_W):
                                wp.tile_matmul(
                                    wp.tile_view(A, offset=(0, F + k0), shape=(R, KS)),
                                    wp.tile_load(w_rows_lo, shape=(KS, NC), offset=(hrow, n0)),
                                    wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, 1.0,
                                )  # fmt: skip
                    if l == 0 or l == SKIP:  # x-part: (R, F) @ (F, NC)
                        Wx = wp.tile_load(w_rows, shape=(F, NC), offset=(xrow, n0))
                        if TF32:
                            wp.tile_matmul(
                                wp.tile_view(A, offset=(0, 0), shape=(R, F)), Wx,
                                wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, xbeta, precision="tf32",
                            )  # fmt: skip
                        else:
                            wp.tile_matmul(
                                wp.tile_view(A, offset=(0, 0), shape=(R, F)), Wx,
                                wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, xbeta,
                            )  # fmt: skip
                        if COMP:
                            wp.tile_matmul(
                                wp.tile_view(A_lo, offset=(0, 0), shape=(R, F)), Wx,
                                wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, 1.0,
                            )  # fmt: skip
                        if wp.static(COMP_W):
                            wp.tile_matmul(
                                wp.tile_view(A, offset=(0, 0), shape=(R, F)),
                                wp.tile_load(w_rows_lo, shape=(F, NC), offset=(xrow, n0)),
                                wp.tile_view(Z, offset=(0, n0), shape=(R, NC)), 1.0, 1.0,
                            )  # fmt: skip
                # h' = relu(Z_h + b) on the primal rows, t_j' = [Z_h + b > 0]·Z_tj on the tangents
                for ch in range(NEC if wp.static(not NO_EPI) else 0):
                    c0 = ch * EC
                    bb = wp.tile_broadcast(
                        wp.tile_load(b_hid, shape=(1, EC), offset=(l, c0), storage="shared"), shape=(S, EC)
                    )
                    wp.tile_assign(
                        A, wp.tile_map(relu_bias, wp.tile_view(Z, offset=(0, c0), shape=(S, EC)), bb), offset=(0, F + c0)
                    )
                    if COMP:
                        wp.tile_assign(
                            A_lo,
                            wp.tile_map(relu_bias_lo, wp.tile_view(Z, offset=(0, c0), shape=(S, EC)), bb),
                            offset=(0, F + c0),
                        )
                    for j in range(NT):
                        wp.tile_assign(
                            A,
                            wp.tile_map(
                                relu_tangent,
                                wp.tile_view(Z, offset=(0, c0), shape=(S, EC)),
                                bb,
                                wp.tile_view(Z, offset=((j + 1) * S, c0), shape=(S, EC)),
                            ),
                            offset=((j + 1) * S, F + c0),
                        )
                        if COMP:
                            wp.tile_assign(
                                A_lo,
                                wp.tile_map(
                                    relu_tangent_lo,
                                    wp.tile_view(Z, offset=(0, c0), shape=(S, EC)),
                                    bb,
                                    wp.tile_view(Z, offset=((j + 1) * S, c0), shape=(S, EC)),
                                ),
                                offset=((j + 1) * S, F + c0),
                            )

        # ---- output layer (no activation): Zo = h @ W_outᵀ, (R, OP); b_out is added on store ----
        Zo = wp.tile_zeros(shape=(R, OP), dtype=float)
        for kc in range(NKH):
            Wo = wp.tile_load(w_out, shape=(KC, OP), offset=(kc * KC, 0))
            if TF32:
                wp.tile_matmul(
                    wp.tile_view(A, offset=(0, HOUT + kc * KC), shape=(R, KC)), Wo, Zo, 1.0, 1.0, precision="tf32"
                )
            else:
                wp.tile_matmul(wp.tile_view(A, offset=(0, HOUT + kc * KC), shape=(R, KC)), Wo, Zo, 1.0, 1.0)
            if COMP:
                wp.tile_matmul(wp.tile_view(A_lo, offset=(0, HOUT + kc * KC), shape=(R, KC)), Wo, Zo, 1.0, 1.0)
            if wp.static(COMP_W):
                wp.tile_matmul(
                    wp.tile_view(A, offset=(0, HOUT + kc * KC), shape=(R, KC)),
                    wp.tile_load(w_out_lo, shape=(KC, OP), offset=(kc * KC, 0)),
                    Zo, 1.0, 1.0,
                )  # fmt: skip

        # ---- results (SIMT over the block's threads) ----
        if mode == MODE_MIN_PARTIAL:
            if n_group > 1:  # configuration blk·G + g: rows [g·P, (g + 1)·P), one partial each
                for e in range(lane, n_group * n_links, BLOCK):
                    g = e // n_links
                    kk = e % n_links
                    b = blk * n_group + g
                    if b < n_samples:
                        k = int(links[kk])
                        best = float(3.4e38)
                        arg = int(-1)
                        for p in range(n_points):
                            d = Zo[g * n_points + p, k] + b_out[k] - radii[p]
                            if d < best:
                                best = d
                                arg = p
                        part_d[b, kk] = best
                        part_i[b, kk] = wp.int32(arg)
            else:
                p0 = (blk % n_chunks) * S
                for kk in range(lane, n_links, BLOCK):
                    k = int(links[kk])
                    best = float(3.4e38)
                    arg = int(-1)
                    for s in range(S):
                        p = p0 + s
                        if p < n_points:
                            d = Zo[s, k] + b_out[k] - radii[p]
                            if d < best:
                                best = d
                                arg = p
                    part_d[blk, kk] = best
                    part_i[blk, kk] = wp.int32(arg)
        elif mode == MODE_MIN_GRAD:
            for e in range(lane, S * DOF, BLOCK):
                s = e // DOF
                j = e % DOF
                n = blk * S + s
                if n < n_samples:
                    b = n // n_links
                    kk = n % n_links
                    out_g[b, kk, j] = Zo[(j + 1) * S + s, int(links[kk])]
        else:
            for e in range(lane, S * n_links, BLOCK):
                s = e // n_links
                kk = e % n_links
                n = blk * S + s
                if n < n_samples:
                    k = int(links[kk])
                    yi = n
                    if mode == MODE_GRID:
                        yi = n % n_points
                    out_d[n, kk] = Zo[s, k] + b_out[k] - radii[yi]
                    for j in range(NT):
                        out_g[n, kk, j] = Zo[(j + 1) * S + s, k]

    key = f"idf_mlp_{precision}_t{NT}_r{R}_n{NC}_e{EC}_b{BLOCK}" + ("_cep" if CHUNK else "")
    key += f"_k{KS}" if layout.k_split else ""
    key += "".join(f"_no{a}" for a in sorted(ablate))
    key += "_sgemm" if gemm == "scalar" else ""
    mlp.__name__ = key
    mlp.__qualname__ = key
    # max_unroll 1: every loop stays a loop (small code, fast clang/NVRTC builds); no backward
    # pass (bf16 tile_matmul operands require it, and nothing differentiates through Warp here).
    # block_dim in the module options: an ahead-of-time build (tools/device/aot.py) then compiles
    # the variant the engine launches.
    options = {"enable_backward": False, "max_unroll": 1, "block_dim": BLOCK}
    if gemm == "scalar":
        options["enable_mathdx_gemm"] = False
    return wp.kernel(mlp, module="unique", module_options=options)


@wp.kernel(enable_backward=False)
def min_finish(
    part_d: wp.array2d[float],
    part_i: wp.array2d[wp.int32],
    n_chunks: int,
    out_d: wp.array2d[float],
    out_i: wp.array2d[wp.int32],
):
    """Reduce the per-block minima of MODE_MIN_PARTIAL over the C chunks of each configuration:
    thread (b, kk) → out_d/out_i[b, kk] (ties: the lowest point index)."""
    b, kk = wp.tid()
    best = float(3.4e38)
    arg = wp.int32(-1)
    for c in range(n_chunks):
        d = part_d[b * n_chunks + c, kk]
        if d < best:
            best = d
            arg = part_i[b * n_chunks + c, kk]
    out_d[b, kk] = best
    out_i[b, kk] = arg
