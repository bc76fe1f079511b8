"""The fused IDF kernel in exact fp32 on the CUDA cores: a register-blocked SIMT product per layer
(a Warp kernel whose body is a native snippet, ``wp.func_native``), for precision "fp32" on CUDA.

Why a third kernel: fp32 has no tensor-core path, and the tile kernel's cuBLASDx products reach
about a third of the FFMA peak (5.3 M pairs/s with ∂Γ/∂q on an H100/H200, the same as torch);
the issue's 2× needs ~70 %. Here each thread keeps an 8-row × H/16-column slice of a layer's
output in registers for the whole K loop (128 accumulators at H = 256) and per K step reads 8
activations (two 128-bit shared loads) and H/16 weights (128-bit read-only global loads, the next
steps' weights in flight while this one multiplies): 128 FFMA per 6 loads.

The Jacobian variants (tangents) run sparse by default (``SimtLayout.sparse``): a warp per pair,
lane ln holding the 8 rows × H/32 columns cg + 16 (8 h + i) (cg = ln mod 16, h = ln / 16, i < H/32),
and the K loop visits only the steps whose 8 activations are not all zero — per layer a ballot
per 32 steps writes the warp's list of active steps to shared memory, and the loop walks it with
one (``prefetch`` 1) or two (3) steps of weights in flight. A unit that is off in the primal row is off in
its tangents too, and ~70 % of the shipped model's hidden units are off for a given pair (layers 1–4:
31–39 % active), so ~2.7× fewer FMAs, and still exact (what is skipped is 0 · w). The warps never
share a row: no block barrier inside the layers. 127 registers (sm_90, prefetch 3), 256 threads for
64 rows; per active step 64 FFMA and ~15 other instructions (the list read, addresses, loads).
The dense variant below (``sparse=False``) and every forward kernel (8 different pairs a thread:
their zeros rarely coincide) keep the register-blocked loop.

Rows: a pair's primal and its tangent rows are the 8 consecutive rows of one thread
(``IDF_ROW(s, j) = 8 s + j``; rows j > dof are zero), so the tangents' ReLU masks are
thread-local; without tangents a thread's 8 rows are 8 pairs. A block of ``16 · G`` threads holds
``8 · G`` rows (thread t: rows [8 ⌊t/16⌋, +8), columns c ≡ t mod 16). Shared memory: the
activations column-major, ``At[c · RS + r]`` for c in [0, H + F) (columns [H, H + F) the input
features and their tangents, kept for the skip layer), RS = rows + 4 (conflict-free stores of
the epilogue), then the fp32 output rows ``Zo`` (rows × (OP + 1)).

Weights (one fp32 array, passed as uint32 words): per layer, K rows of H words in thread order
(word ``k · H + cg · H/16 + i`` holds W[cg + 16 i, k], so a thread's H/16 weights of a K step are
contiguous), then the output layer (word ``k · OP + n`` holds W_L[n, k]).

The CPU branch (Warp runs a CPU block on one lane) evaluates the same products row group by row
group with scalar loops over the same packed arrays (contiguous weight rows; row groups without a
pair and zero activations skipped, which changes no bit), so CI tests the packing, row order, masks
and result stages — and it is the engine's fp32 default on the CPU, 3–6× faster there than the
tile kernel. The CUDA loops are checked on the GPU (``bench.check_gpu``, ``bench.simt_probe``):
on an H200 (2026-12-16) every variant passes the fp32 equivalence check (max |Δd| 8.5e-7 m
against the float64 reference, 1.2e-6 m against the tile kernel), and pairs + ∂Γ/∂q at 1M run
in 63.6 ms — 2.86× torch autograd (181.5 ms; the tile kernel 0.92×) — with the sparse loop (the
dense one 1.10×; prefetch 1 and 3, 32 to 128 rows within 5 % of each other); min 1 × 1k 92 µs
of GPU time (tile 211 µs). Since then CUDA's fp32 default too
(``bench/results/simt-probe-gpu-h200.jsonl``, ``server-gpu.jsonl``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import warp as wp

from idf.errors import ConfigError
from idf.model.weights import IdfWeights
from services.idf_server.kernels.layout import layer_matrices, layout_for
from services.idf_server.kernels.native import check_variant, snippet_kernel

SIMT_PRECISIONS = ("fp32",)
CUDA_SHARED_BYTES = 227 * 1024
CPU_SHARED_BYTES = 256 * 1024
ROWS_PER_THREAD = 8
COLUMN_GROUPS = 16
MAX_HIDDEN = 256  # 8 × H/16 accumulators a thread: 128 at 256


@dataclass(frozen=True)
class SimtLayout:
    """Compile-time extents of one SIMT kernel variant: ``rows`` activation rows per block (a
    multiple of 8: ``rows / 8`` row groups of 16 threads on CUDA, one lane on the CPU),
    ``prefetch`` K steps of weights in flight (1 or 3), ``sparse``: the tangent kernels on CUDA
    run a warp per pair and skip the K steps whose activations are all zero (see the module doc),
    and the network."""

    rows: int
    block_dim: int
    hidden: int
    n_hidden: int
    skip_layer: int
    dof: int
    out_pad: int
    k_chunk: int = 32  # the padded feature count F (the tile kernel's name for it)
    prefetch: int = 3
    sparse: bool = True

    def threads(self, tangents: int) -> int:
        """Threads per block of the kernel with ``tangents`` (the sparse tangent kernel runs a
        warp per pair of 8 rows; every other one 16 threads per 8 rows, ``block_dim``)."""
        if tangents and self.sparse and self.block_dim > 1:
            return 32 * (self.rows // ROWS_PER_THREAD)
        return self.block_dim

    @property
    def row_stride(self) -> int:
        return self.rows + 4

    def pairs(self, tangents: int) -> int:
        """Pairs per block with ``tangents`` tangent rows each (0: this layout cannot hold them)."""
        if tangents == 0:
            return self.rows
        return self.rows // ROWS_PER_THREAD if tangents + 1 <= ROWS_PER_THREAD else 0

    def holds(self, tangents: int) -> bool:
        return self.pairs(tangents) >= 1

    @property
    def list_stride(self) -> int:
        """uint16 entries of a warp's list of active K steps (sparse: after ``Zo``), even."""
        return (self.hidden + self.k_chunk + 1) // 2 * 2

    def shared_bytes(self, precision: str = "fp32") -> int:
        lists = 2 * (self.rows // ROWS_PER_THREAD) * self.list_stride if self.sparse else 0
        return 4 * ((self.hidden + self.k_chunk) * self.row_stride + self.rows * (self.out_pad + 1)) + lists

    def check(self, tangents: int, precision: str, device_is_cuda: bool) -> None:
        if precision not in SIMT_PRECISIONS:
            raise ConfigError(f"the simt kernel runs {list(SIMT_PRECISIONS)}, not {precision!r}")
        if self.rows % ROWS_PER_THREAD or self.rows < ROWS_PER_THREAD:
            raise ConfigError(f"simt layout rows {self.rows}: expected a positive multiple of {ROWS_PER_THREAD}")
        want = COLUMN_GROUPS * self.rows // ROWS_PER_THREAD if device_is_cuda else 1
        if self.block_dim != want:
            raise ConfigError(f"simt layout block_dim {self.block_dim}: {self.rows} rows run {want} threads")
        if self.hidden % (4 * COLUMN_GROUPS) or self.hidden > MAX_HIDDEN:
            raise ConfigError(
                f"simt kernel: hidden width {self.hidden} must be a multiple of {4 * COLUMN_GROUPS} "
                f"and at most {MAX_HIDDEN}"
            )
        if self.out_pad % COLUMN_GROUPS:
            raise ConfigError(f"simt kernel: padded outputs {self.out_pad} must be a multiple of {COLUMN_GROUPS}")
        if self.prefetch not in (1, 3):
            raise ConfigError(f"simt layout prefetch {self.prefetch}: expected 1 or 3")
        if tangents and tangents + 1 > ROWS_PER_THREAD:
            raise ConfigError(f"simt kernel: {tangents} tangents and the primal exceed a thread's {ROWS_PER_THREAD} rows")
        limit = CUDA_SHARED_BYTES if device_is_cuda else CPU_SHARED_BYTES
        if self.shared_bytes() > limit:
            raise ConfigError(f"simt layout {self} needs {self.shared_bytes()} B of shared memory")


def simt_layout_for(
    weights: IdfWeights, device_is_cuda: bool, rows: int, prefetch: int = 3, sparse: bool = True
) -> SimtLayout:
    """The simt layout of ``rows`` rows for ``weights`` (:func:`~.layout.layout_for` validates the
    architecture)."""
    t = layout_for(weights, device_is_cuda, rows)
    block_dim = COLUMN_GROUPS * rows // ROWS_PER_THREAD if device_is_cuda else 1
    return SimtLayout(rows=rows, block_dim=block_dim, hidden=t.hidden, n_hidden=t.n_hidden,
                      skip_layer=t.skip_layer, dof=t.dof, out_pad=t.out_pad, k_chunk=t.k_chunk,
                      prefetch=prefetch, sparse=sparse)  # fmt: skip


# ------------------------------------------------------------------------------------ weights
def pack_simt(weights: IdfWeights, layout: SimtLayout) -> np.ndarray:
    """The weights of every layer in the kernel's order (see the module doc), as uint32 words of
    the fp32 values."""
    *hidden, out = layer_matrices(weights, layout)  # (N, K) each, the output layer (OP, H)
    cpt = layout.hidden // COLUMN_GROUPS
    # row k of a hidden layer: output c = cg + 16 i at position cg · cpt + i
    parts = [m.T.reshape(m.shape[1], cpt, COLUMN_GROUPS).transpose(0, 2, 1).reshape(-1) for m in hidden]
    parts.append(out.T.reshape(-1))  # (H, OP): k · OP + n
    return np.ascontiguousarray(np.concatenate(parts), np.float32).view(np.uint32)


# ------------------------------------------------------------------------------------ kernel
_SNIPPET = r"""
constexpr int R = @R@, S = @S@, TPR = @TPR@, NT = @NT@, DOF = @DOF@, H = @H@, F = @F@, OP = @OP@;
constexpr int L = @L@, SKIP = @SKIP@, NTH = @NTH@, RS = R + 4, ZS = OP + 1, CG = 16, CPT = H / CG;
constexpr int PF = @PF@;
const int lane_ = lane;
const int blk_ = blk;
float* At = reinterpret_cast<float*>(smem.data.ptr);
float* Zo = At + (H + F) * RS;
const float* W = reinterpret_cast<const float*>(wf.data);
const int n_links = links.shape[0];
#define IDF_ROW(s, j) ((s) * TPR + (j))

@SAMPLE_FEATURE@

auto k_of = [](int l) -> int { return l == 0 ? F : (l == SKIP ? H + F : H); };
auto woff = [&](int l) -> int {  // float offset of layer l's weights (l = L: the output layer)
    int off = 0;
    for (int i = 0; i < l; ++i) off += k_of(i) * H;
    return off;
};

// ---- input features x and their tangents, into columns [H, H + F) of every row ----
for (int e = lane_; e < R * F; e += NTH) {
    const int c = e / R, r = e % R;
    float v = 0.0f;
    const int s = r / TPR, j = r % TPR;
    if (j <= NT) {
        int qi, yi;
        if (sample(s, qi, yi)) v = feature(qi, yi, j, c);
    }
    At[(H + c) * RS + r] = v;
}

#if defined(__CUDA_ARCH__) && @SP@
@SPARSE@
#elif defined(__CUDA_ARCH__)
static_assert(NTH == CG * (R / 8), "the simt kernel runs 16 threads per 8 rows");
static_assert(CPT % 4 == 0, "hidden width: a multiple of 64");
__syncthreads();
const int rg = lane_ / CG, cg = lane_ % CG;
const float* arow = At + 8 * rg;

#define IDF_LDW(dst, k) \
    { const float4* src_ = reinterpret_cast<const float4*>(wl + (k) * H); \
      _Pragma("unroll") for (int v_ = 0; v_ < CPT / 4; ++v_) dst[v_] = __ldg(src_ + v_); }
#define IDF_STEP(wv, k) \
    { const float4 a0_ = *reinterpret_cast<const float4*>(arow + (c0 + (k)) * RS); \
      const float4 a1_ = *reinterpret_cast<const float4*>(arow + (c0 + (k)) * RS + 4); \
      const float a_[8] = {a0_.x, a0_.y, a0_.z, a0_.w, a1_.x, a1_.y, a1_.z, a1_.w}; \
      _Pragma("unroll") for (int v_ = 0; v_ < CPT / 4; ++v_) { \
          const float w_[4] = {wv[v_].x, wv[v_].y, wv[v_].z, wv[v_].w}; \
          _Pragma("unroll") for (int u_ = 0; u_ < 4; ++u_) \
              _Pragma("unroll") for (int i_ = 0; i_ < 8; ++i_) acc[i_][4 * v_ + u_] = fmaf(a_[i_], w_[u_], acc[i_][4 * v_ + u_]); } }

// ---- hidden layers: thread (rg, cg) owns rows [8 rg, 8 rg + 8) × columns cg + 16 i ----
for (int l = 0; l < L; ++l) {
    const int K = k_of(l), c0 = l == 0 ? H : 0;
    const float* wl = W + woff(l) + cg * CPT;
    float acc[8][CPT];
#pragma unroll
    for (int i = 0; i < 8; ++i)
#pragma unroll
        for (int j = 0; j < CPT; ++j) acc[i][j] = 0.0f;
    if (PF == 3) {  // ring of 4 weight steps, 3 in flight (K is a multiple of 16)
        float4 w0[CPT / 4], w1[CPT / 4], w2[CPT / 4], w3[CPT / 4];
        IDF_LDW(w0, 0); IDF_LDW(w1, 1); IDF_LDW(w2, 2);
        for (int k = 0; k < K; k += 4) {
            if (k + 3 < K) IDF_LDW(w3, k + 3);
            IDF_STEP(w0, k);
            if (k + 4 < K) IDF_LDW(w0, k + 4);
            IDF_STEP(w1, k + 1);
            if (k + 5 < K) IDF_LDW(w1, k + 5);
            IDF_STEP(w2, k + 2);
            if (k + 6 < K) IDF_LDW(w2, k + 6);
            IDF_STEP(w3, k + 3);
        }
    } else {  // two weight steps, one in flight
        float4 w0[CPT / 4], w1[CPT / 4];
        IDF_LDW(w0, 0);
        for (int k = 0; k < K; k += 2) {
            IDF_LDW(w1, k + 1);
            IDF_STEP(w0, k);
            if (k + 2 < K) IDF_LDW(w0, k + 2);
            IDF_STEP(w1, k + 1);
        }
    }
    __syncthreads();  // every thread has read At: overwrite the hidden columns
    const float* bias = &wp::index(b_hid, l, 0);
#pragma unroll
    for (int j = 0; j < CPT; ++j) {
        const int c = cg + CG * j;
        const float bb = bias[c];
        float v[8];
        if (NT > 0) {
            const float zp = acc[0][j] + bb;
            const bool on = zp > 0.0f;
            v[0] = on ? zp : 0.0f;
#pragma unroll
            for (int i = 1; i < 8; ++i) v[i] = on ? acc[i][j] : 0.0f;
        } else {
#pragma unroll
            for (int i = 0; i < 8; ++i) v[i] = fmaxf(acc[i][j] + bb, 0.0f);
        }
        float4* dst = reinterpret_cast<float4*>(At + c * RS + 8 * rg);
        dst[0] = make_float4(v[0], v[1], v[2], v[3]);
        dst[1] = make_float4(v[4], v[5], v[6], v[7]);
    }
    __syncthreads();
}

// ---- output layer: thread (rg, cg) computes rows [8 rg, +8) of outputs cg, cg + 16, …; Zo = h W_Lᵀ ----
{
    const float* wo = W + woff(L);
    for (int n = cg; n < OP; n += CG) {
        float o[8];
#pragma unroll
        for (int i = 0; i < 8; ++i) o[i] = 0.0f;
        for (int k = 0; k < H; ++k) {
            const float w = __ldg(wo + k * OP + n);
            const float4 a0 = *reinterpret_cast<const float4*>(arow + k * RS);
            const float4 a1 = *reinterpret_cast<const float4*>(arow + k * RS + 4);
            o[0] = fmaf(a0.x, w, o[0]); o[1] = fmaf(a0.y, w, o[1]); o[2] = fmaf(a0.z, w, o[2]); o[3] = fmaf(a0.w, w, o[3]);
            o[4] = fmaf(a1.x, w, o[4]); o[5] = fmaf(a1.y, w, o[5]); o[6] = fmaf(a1.z, w, o[6]); o[7] = fmaf(a1.w, w, o[7]);
        }
#pragma unroll
        for (int i = 0; i < 8; ++i) Zo[(8 * rg + i) * ZS + n] = o[i];
    }
}
__syncthreads();
#undef IDF_LDW
#undef IDF_STEP
#else
// ---- CPU: the same products with scalar loops, one row group at a time (a group's rows are read
// and written by it alone; the input columns [H, H + F) are never overwritten). z holds the
// outputs in the weights' thread order: position j = cg · CPT + i is output n = cg + 16 i. Row
// groups without a pair of this block (a partly filled last block, a small query) are skipped ----
float z[8][H];
bool live[R / 8];
for (int g = 0; g < R / 8; ++g) {
    live[g] = false;
    for (int r = 8 * g; r < 8 * g + 8; ++r) {
        int qi, yi;
        if (r % TPR == 0 && sample(r / TPR, qi, yi)) live[g] = true;
    }
}
for (int l = 0; l < L; ++l) {
    const int K = k_of(l), c0 = l == 0 ? H : 0;
    const float* bias = &wp::index(b_hid, l, 0);
    const float* wl = W + woff(l);
    for (int g = 0; g < R / 8; ++g) {
        if (!live[g]) continue;
        for (int i = 0; i < 8; ++i)
            for (int j = 0; j < H; ++j) z[i][j] = 0.0f;
        for (int k = 0; k < K; ++k) {
            const float* wk = wl + k * H;
            for (int i = 0; i < 8; ++i) {
                const float a = At[(c0 + k) * RS + 8 * g + i];
                if (a == 0.0f) continue;  // ReLU zeros and sparse input tangents: adding 0 · w changes nothing
                for (int j = 0; j < H; ++j) z[i][j] += a * wk[j];
            }
        }
        for (int j = 0; j < H; ++j) {
            const int n = (j / CPT) + CG * (j % CPT);
            if (NT > 0) {
                const float zp = z[0][j] + bias[n];
                At[n * RS + 8 * g] = zp > 0.0f ? zp : 0.0f;
                for (int i = 1; i < 8; ++i) At[n * RS + 8 * g + i] = zp > 0.0f ? z[i][j] : 0.0f;
            } else {
                for (int i = 0; i < 8; ++i) {
                    const float v = z[i][j] + bias[n];
                    At[n * RS + 8 * g + i] = v > 0.0f ? v : 0.0f;
                }
            }
        }
    }
}
for (int r = 0; r < R; ++r) {
    if (!live[r / 8]) continue;
    float o[OP];
    for (int n = 0; n < OP; ++n) o[n] = 0.0f;
    for (int k = 0; k < H; ++k) {
        const float a = At[k * RS + r];
        if (a == 0.0f) continue;
        const float* wk = W + woff(L) + k * OP;
        for (int n = 0; n < OP; ++n) o[n] += a * wk[n];
    }
    for (int n = 0; n < OP; ++n) Zo[r * ZS + n] = o[n];
}
#endif

@RESULTS@
#undef IDF_ROW
"""


_SPARSE = r"""
// ---- tangent kernel, sparse: warp w holds pair w (rows [8w, 8w + 8): its primal and tangents)
// and lane ln the columns cg + 16 (8 h + i), cg = ln mod 16, h = ln / 16, i < CW = H/32: the
// warps never share a row, so a layer needs no block barrier, and the K steps whose 8 activations
// are all zero (ReLU zeros: a unit off in the primal is off in its tangents; ~70 % of the hidden
// units of the shipped model) are skipped warp-uniformly: per layer a ballot per 32 K steps writes
// the warp's list of active steps to shared memory (act), and the K loop walks that list with
// weight buffers used in turn (prefetch 1: two buffers, one step in flight; 3: three, two in
// flight). Skipping adds nothing that was not 0 · w. ----
static_assert(NTH == 32 * (R / 8), "the sparse simt kernel runs a warp per 8 rows");
static_assert(CPT % 2 == 0, "hidden width: a multiple of 32 columns per lane half");
constexpr int CW = CPT / 2, NCH = (H + F + 31) / 32, LS = @LS@;
__syncthreads();
const int pw = lane_ >> 5, ln = lane_ & 31, scg = ln & 15, sh = ln >> 4;
const float* arow = At + 8 * pw;
unsigned short* act = reinterpret_cast<unsigned short*>(Zo + R * ZS) + pw * LS;  // this warp's active K steps
auto nonzero8 = [&](int col) -> bool {
    const float4 a0 = *reinterpret_cast<const float4*>(arow + col * RS);
    const float4 a1 = *reinterpret_cast<const float4*>(arow + col * RS + 4);
    return (a0.x != 0.0f) | (a0.y != 0.0f) | (a0.z != 0.0f) | (a0.w != 0.0f) |
           (a1.x != 0.0f) | (a1.y != 0.0f) | (a1.z != 0.0f) | (a1.w != 0.0f);
};
// the K steps k < K whose activations (columns c0 + k) are not all zero, in order, into act;
// returns how many (warp-uniform): a ballot per 32 steps, each set lane writes its k at its rank
auto active = [&](int c0, int K) -> int {
    int n = 0;
    for (int ch = 0; ch < (K + 31) / 32; ++ch) {
        const int k = 32 * ch + ln;
        const bool on = k < K && nonzero8(c0 + k);
        const unsigned m = __ballot_sync(0xffffffffu, on);
        if (on) act[n + __popc(m & ((1u << ln) - 1u))] = static_cast<unsigned short>(k);
        n += __popc(m);
    }
    __syncwarp();
    return n;
};
#define IDF_SLDW(dst, k) \
    { const float* src_ = wl + (k) * H; \
      if constexpr (CW % 4 == 0) { \
          _Pragma("unroll") for (int v_ = 0; v_ < CW / 4; ++v_) { \
              const float4 t_ = __ldg(reinterpret_cast<const float4*>(src_) + v_); \
              dst[4 * v_] = t_.x; dst[4 * v_ + 1] = t_.y; dst[4 * v_ + 2] = t_.z; dst[4 * v_ + 3] = t_.w; } \
      } else { _Pragma("unroll") for (int v_ = 0; v_ < CW; ++v_) dst[v_] = __ldg(src_ + v_); } }
#define IDF_SSTEP(wv, k) \
    { const float4 a0_ = *reinterpret_cast<const float4*>(arow + (c0 + (k)) * RS); \
      const float4 a1_ = *reinterpret_cast<const float4*>(arow + (c0 + (k)) * RS + 4); \
      const float a_[8] = {a0_.x, a0_.y, a0_.z, a0_.w, a1_.x, a1_.y, a1_.z, a1_.w}; \
      _Pragma("unroll") for (int j_ = 0; j_ < CW; ++j_) \
          _Pragma("unroll") for (int i_ = 0; i_ < 8; ++i_) acc[i_][j_] = fmaf(a_[i_], wv[j_], acc[i_][j_]); }
for (int l = 0; l < L; ++l) {
    const int K = k_of(l), c0 = l == 0 ? H : 0;
    const float* wl = W + woff(l) + scg * CPT + sh * CW;
    const int n = active(c0, K);
    float acc[8][CW];
#pragma unroll
    for (int i = 0; i < 8; ++i)
#pragma unroll
        for (int j = 0; j < CW; ++j) acc[i][j] = 0.0f;
    if (PF == 3) {  // three weight buffers in turn, two steps in flight
        float w0[CW], w1[CW], w2[CW];
        if (n > 0) IDF_SLDW(w0, act[0]);
        if (n > 1) IDF_SLDW(w1, act[1]);
        int t = 0;
        for (; t + 2 < n; t += 3) {  // here w0, w1 hold steps act[t], act[t + 1]
            const int k0 = act[t], k1 = act[t + 1], k2 = act[t + 2];
            IDF_SLDW(w2, k2);
            IDF_SSTEP(w0, k0);
            if (t + 3 < n) IDF_SLDW(w0, act[t + 3]);
            IDF_SSTEP(w1, k1);
            if (t + 4 < n) IDF_SLDW(w1, act[t + 4]);
            IDF_SSTEP(w2, k2);
        }
        if (t < n) IDF_SSTEP(w0, act[t]);
        if (t + 1 < n) IDF_SSTEP(w1, act[t + 1]);
    } else {  // two weight buffers in turn (ping-pong), one step in flight
        float w0[CW], w1[CW];
        if (n > 0) IDF_SLDW(w0, act[0]);
        int t = 0;
        for (; t + 1 < n; t += 2) {  // here w0 holds step act[t]
            const int k0 = act[t], k1 = act[t + 1];
            IDF_SLDW(w1, k1);
            IDF_SSTEP(w0, k0);
            if (t + 2 < n) IDF_SLDW(w0, act[t + 2]);
            IDF_SSTEP(w1, k1);
        }
        if (t < n) IDF_SSTEP(w0, act[t]);
    }
    __syncwarp();  // the warp has read its rows and its list: overwrite their hidden columns
    const float* bias = &wp::index(b_hid, l, 0);
#pragma unroll
    for (int j = 0; j < CW; ++j) {
        const int c = scg + CG * (sh * CW + j);
        const float zp = acc[0][j] + bias[c];
        const bool on = zp > 0.0f;
        float v[8];
        v[0] = on ? zp : 0.0f;
#pragma unroll
        for (int i = 1; i < 8; ++i) v[i] = on ? acc[i][j] : 0.0f;
        float4* dst = reinterpret_cast<float4*>(At + c * RS + 8 * pw);
        dst[0] = make_float4(v[0], v[1], v[2], v[3]);
        dst[1] = make_float4(v[4], v[5], v[6], v[7]);
    }
    __syncwarp();
}
// ---- output layer: lane ln computes rows [8 pw + 4 h, +4) of outputs n ≡ ln mod 16 over the
// active K steps of the last hidden layer; Zo = h W_Lᵀ (Zo rows of other warps are not touched) ----
{
    const float* wo = W + woff(L);
    const int n_act = active(0, H);
    const float* ar = arow + 4 * sh;
    for (int n = scg; n < OP; n += CG) {
        float o[4] = {0.0f, 0.0f, 0.0f, 0.0f};
        for (int t = 0; t < n_act; ++t) {
            const int k = act[t];
            const float w = __ldg(wo + k * OP + n);
            const float4 a = *reinterpret_cast<const float4*>(ar + k * RS);
            o[0] = fmaf(a.x, w, o[0]); o[1] = fmaf(a.y, w, o[1]); o[2] = fmaf(a.z, w, o[2]); o[3] = fmaf(a.w, w, o[3]);
        }
#pragma unroll
        for (int i = 0; i < 4; ++i) Zo[(8 * pw + 4 * sh + i) * ZS + n] = o[i];
    }
}
__syncthreads();
#undef IDF_SLDW
#undef IDF_SSTEP
"""


@functools.cache
def simt_kernel(layout: SimtLayout, tangents: int, precision: str = "fp32", copy: int = 0) -> wp.Kernel:
    """The SIMT kernel for ``layout`` and ``tangents`` (0 or dof); the arguments are those of
    :func:`.mma.mma_kernel` (``wf``: :func:`pack_simt`'s words, ``wf_lo`` unused). ``copy`` > 0:
    the same kernel in a module of its own (Warp's CPU tile memory is one pointer per module, so
    CPU launches that overlap in threads each need their own copy)."""
    check_variant("simt", SIMT_PRECISIONS, layout, tangents, precision)
    S = layout.pairs(tangents)
    R = layout.rows
    words = layout.shared_bytes() // 4
    subs = dict(
        R=R, S=S, TPR=ROWS_PER_THREAD if tangents else 1, NT=tangents, DOF=layout.dof, H=layout.hidden,
        F=layout.k_chunk, OP=layout.out_pad, L=layout.n_hidden, SKIP=layout.skip_layer, NTH=layout.threads(tangents),
        PF=layout.prefetch, SP=int(bool(tangents) and layout.sparse), LS=layout.list_stride,
    )  # fmt: skip
    nth = layout.threads(tangents)
    sparse = "s" if tangents and layout.sparse else ""
    key = f"idf_simt_{precision}_t{tangents}_r{R}_p{layout.prefetch}{sparse}_b{nth}"
    key += f"_c{copy}" if copy else ""
    return snippet_kernel(_SNIPPET.replace("@SPARSE@", _SPARSE), subs, key, words, nth)
