"""The fused IDF kernel on tensor cores through warp-level MMA: a Warp kernel whose body is a native
snippet (``wp.func_native``), for the half-precision storage types on CUDA.

Why a second kernel: the tile kernel of :mod:`.mlp` takes its matmul operands from shared memory
through cuBLASDx and Warp reserves shared memory for every tile expression, so one block of 8 warps
runs per SM and the products reach a few percent of the tensor-core peak (session 5 notes). Here
each warp keeps its slice of a layer's output in registers for the whole K loop, reads the
activations with ``ldmatrix`` from one shared-memory array and the weights straight from global
memory (L2), pre-packed on the host in the order ``mma.sync.m16n8k16`` wants them, with the next
K step's weights loaded while the current one multiplies.

Rows and tangents as in :mod:`.mlp`: a block holds ``rows`` activation rows, ``S`` (configuration,
point) pairs in tangent-major order (rows ``[0, S)`` primal, ``[(j+1)S, (j+2)S)`` tangent ``j``).
``S`` is a multiple of 8, so the thread that holds row ``r`` of an MMA accumulator also holds its
primal row ``r mod S`` at the same columns: the ReLU masks of the tangents are thread-local.

Shared memory (one array): ``A`` (rows × AS halves, AS = H + F + 8: columns [0, H) the current
hidden layer, [H, H + F) the input features x and their tangents, 8 padding columns that make the
row stride 16·odd bytes, free of ldmatrix bank conflicts), ``A_lo`` (compensated precisions: what
rounding the activations to half dropped) and ``Zo`` (rows × (OP + 1) fp32, the outputs).

Layer l reads A columns [c0, c0 + 16·ks_l): the input layer [H, H + F), the skip layer [0, H + F)
(its weights are [h | x], the model file's column order, padded), the others [0, H).

Weights: one uint32 array of fragments. For each layer (then the output layer), for each 8-column
n tile ``nt`` of its outputs, each 16-row k step ``ks`` and each lane (g = lane / 4, t = lane % 4)
two words: W[8nt + g, 16ks + 2t .. +1] and W[8nt + g, 16ks + 2t + 8 .. +9] (low half first) —
a warp's 32 lanes read 256 contiguous bytes per (nt, ks).

Precisions: "fp16" / "bf16" (weights and activations rounded to that type), "fp16x2" (activations
split hi + lo: two products), "fp16x3" / "bf16x3" (weights split too: three products, close to fp32).
Accumulation is fp32 throughout.

The CPU branch of the snippet (Warp runs a CPU block on one lane) evaluates the same arithmetic —
the same rounding points, the same fragment-packed weights, fp32 accumulation in another order —
with scalar loops, so CI tests the packing, features, masks and result stages of this kernel; the
MMA fragment mapping itself is verified on the GPU (``bench.check_gpu``).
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

MMA_PRECISIONS = ("fp16", "bf16", "fp16x2", "fp16x3", "bf16x3")
CUDA_SHARED_BYTES = 227 * 1024
CPU_SHARED_BYTES = 256 * 1024
WARPS = 8
F_PAD = 32  # input features padded to two k steps


@dataclass(frozen=True)
class MmaLayout:
    """Compile-time extents of one MMA kernel variant: ``rows`` activation rows per block (a
    multiple of 16), ``block_dim`` threads (256 on CUDA, 1 on the CPU), and the network."""

    rows: int
    block_dim: int
    hidden: int
    n_hidden: int
    skip_layer: int
    dof: int
    out_pad: int
    k_chunk: int = F_PAD  # the padded feature count (the tile kernel's name for it)

    def pairs(self, tangents: int) -> int:
        """Pairs per block with ``tangents`` tangent rows each (0: this layout cannot hold them)."""
        s = self.rows // (tangents + 1)
        return s if tangents == 0 else (s // 8) * 8

    def holds(self, tangents: int) -> bool:
        return self.pairs(tangents) >= (1 if tangents == 0 else 8)

    def shared_bytes(self, precision: str) -> int:
        halves = 2 if precision.endswith(("x2", "x3")) else 1
        AS = self.hidden + self.k_chunk + 8
        return halves * self.rows * AS * 2 + self.rows * (self.out_pad + 1) * 4

    def check(self, tangents: int, precision: str, device_is_cuda: bool) -> None:
        if precision not in MMA_PRECISIONS:
            raise ConfigError(f"the mma kernel runs {list(MMA_PRECISIONS)}, not {precision!r}")
        if self.rows % 16 or self.rows < 16:
            raise ConfigError(f"mma layout rows {self.rows}: expected a positive multiple of 16")
        if device_is_cuda and self.block_dim != 32 * WARPS:
            raise ConfigError(f"mma layout block_dim {self.block_dim}: the CUDA kernel runs {32 * WARPS} threads")
        if self.hidden % (8 * WARPS):
            raise ConfigError(f"mma kernel: hidden width {self.hidden} must be a multiple of {8 * WARPS}")
        limit = CUDA_SHARED_BYTES if device_is_cuda else CPU_SHARED_BYTES
        if self.shared_bytes(precision) > limit:
            raise ConfigError(f"mma layout {self} needs {self.shared_bytes(precision)} B of shared memory in {precision}")


def mma_layout_for(weights: IdfWeights, device_is_cuda: bool, rows: int) -> MmaLayout:
    """The mma layout of ``rows`` rows for ``weights``: the network's extents as the tile kernel
    reads them (:func:`~.layout.layout_for` validates the architecture)."""
    t = layout_for(weights, device_is_cuda, rows)
    return MmaLayout(rows=rows, block_dim=32 * WARPS if device_is_cuda else 1, hidden=t.hidden, n_hidden=t.n_hidden,
                     skip_layer=t.skip_layer, dof=t.dof, out_pad=t.out_pad, k_chunk=t.k_chunk)  # fmt: skip


# ------------------------------------------------------------------------------------ weights
def half_bits(a: np.ndarray, bf16: bool) -> np.ndarray:
    """uint16 bit patterns of ``a`` rounded to fp16 / bf16 the way Warp stores them (nearest even)."""
    a = np.ascontiguousarray(a, np.float32)
    if not bf16:
        return a.astype(np.float16).view(np.uint16)
    return wp.array(a, dtype=wp.bfloat16, device="cpu").numpy().view(np.uint16)


def bits_value(b: np.ndarray, bf16: bool) -> np.ndarray:
    if not bf16:
        return b.view(np.float16).astype(np.float32)
    return (b.astype(np.uint32) << 16).view(np.float32)


def fragments(m: np.ndarray) -> np.ndarray:
    """(N, K) uint16 → flat uint16 in fragment order (nt, ks, lane, 4)."""
    N, K = m.shape
    assert N % 8 == 0 and K % 16 == 0
    t = m.reshape(N // 8, 8, K // 16, 2, 4, 2)  # nt, g, ks, half8 (reg), t, pair
    t = t.transpose(0, 2, 1, 4, 3, 5)  # nt, ks, g, t, reg, pair
    return np.ascontiguousarray(t).reshape(-1)


def pack_mma(weights: IdfWeights, layout: MmaLayout, precision: str) -> tuple[np.ndarray, np.ndarray]:
    """(hi, lo) uint32 fragment arrays (lo: the weights' rounding residue, x3 precisions only, else
    one word) for :func:`mma_kernel`."""
    bf16 = precision.startswith("bf16")
    hi_parts, lo_parts = [], []
    for m in layer_matrices(weights, layout):
        hb = half_bits(m, bf16)
        hi_parts.append(fragments(hb))
        if precision.endswith("x3"):
            lo_parts.append(fragments(half_bits(m - bits_value(hb, bf16), bf16)))
    hi = np.concatenate(hi_parts).view(np.uint32)
    lo = np.concatenate(lo_parts).view(np.uint32) if lo_parts else np.zeros(2, np.uint32)
    return hi, lo


# ------------------------------------------------------------------------------------ kernel
_SNIPPET = r"""
constexpr int R = @R@, S = @S@, RU = @RU@, NT = @NT@, DOF = @DOF@, H = @H@, F = @F@;
constexpr int AS = H + F + 8, ZS = @OP@ + 1, OP = @OP@, L = @L@, SKIP = @SKIP@, MT = R / 16;
constexpr int NTH = @NTH@, NTW = H / 64, KSH = H / 16, KSF = F / 16, NOT = OP / 8;
constexpr bool COMP = @COMP@, COMP_W = @COMP_W@, BF16 = @BF16@;
const int lane_ = lane;
const int blk_ = blk;
unsigned short* A = reinterpret_cast<unsigned short*>(smem.data.ptr);
unsigned short* Alo = A + R * AS;
float* Zo = reinterpret_cast<float*>(A + (COMP ? 2 : 1) * R * AS);
const unsigned* W = reinterpret_cast<const unsigned*>(wf.data);
const unsigned* Wlo = reinterpret_cast<const unsigned*>(wf_lo.data);
const int n_links = links.shape[0];

auto to_bits = [](float v) -> unsigned short {
    if (BF16) return wp::float_to_bfloat16(v).u;
    return wp::float_to_half(v).u;
};
auto from_bits = [](unsigned short b) -> float {
    if (BF16) { wp::bfloat16 h; h.u = b; return wp::bfloat16_to_float(h); }
    wp::half h; h.u = b; return wp::half_to_float(h);
};
auto ks_of = [](int l) -> int { return l == 0 ? KSF : (l == SKIP ? KSH + KSF : KSH); };
auto woff = [&](int l) -> int {  // uint2 offset of layer l's fragments
    int off = 0;
    for (int i = 0; i < l; ++i) off += (H / 8) * ks_of(i) * 32;
    return off;
};
@SAMPLE_FEATURE@

// ---- input features x and their tangents, into columns [H, H + F) of every row ----
for (int e = lane_; e < R * F; e += NTH) {
    const int r = e / F, c = e % F;
    float v = 0.0f;
    if (r < RU) {
        int qi, yi;
        if (sample(r % S, qi, yi)) v = feature(qi, yi, r / S, c);
    }
    const unsigned short hb = to_bits(v);
    A[r * AS + H + c] = hb;
    if (COMP) Alo[r * AS + H + c] = to_bits(v - from_bits(hb));
}

#if defined(__CUDA_ARCH__)
static_assert(NTH == 256, "the mma kernel runs 8 warps");
__syncthreads();
const int warp = lane_ >> 5, ln = lane_ & 31, g = ln >> 2, t = ln & 3;
unsigned sA, sAlo;
asm("{ .reg .u64 t; cvta.to.shared.u64 t, %1; cvt.u32.u64 %0, t; }" : "=r"(sA) : "l"(A));
asm("{ .reg .u64 t; cvta.to.shared.u64 t, %1; cvt.u32.u64 %0, t; }" : "=r"(sAlo) : "l"(Alo));
// ldmatrix: lane ln supplies the address of row (ln % 16), column 8·(ln / 16) of a 16 × 16 A tile
const unsigned a_lane = static_cast<unsigned>(((ln & 15) * AS + 8 * (ln >> 4)) * 2);

#define IDF_LDM(r0, r1, r2, r3, addr) \
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n" \
                 : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3) : "r"(addr))
#define IDF_LDG(x0, x1, ptr) \
    asm volatile("ld.global.nc.v2.u32 {%0,%1}, [%2];\n" : "=r"(x0), "=r"(x1) : "l"(ptr))
#define IDF_MMA(c, a, b0, b1) \
    asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.@MMA_T@.@MMA_T@.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n" \
                 : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3]) \
                 : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1))

// ---- hidden layers: warp w owns output columns [8·NTW·w, 8·NTW·(w + 1)) of every row ----
for (int l = 0; l < L; ++l) {
    const int ksl = ks_of(l);
    const int c0 = l == 0 ? H : 0;
    const unsigned* wl = W + 2 * (woff(l) + (NTW * warp) * ksl * 32 + ln);
    const unsigned* wll = Wlo + 2 * (woff(l) + (NTW * warp) * ksl * 32 + ln);
    float acc[MT][NTW][4];
#pragma unroll
    for (int mt = 0; mt < MT; ++mt)
#pragma unroll
        for (int j = 0; j < NTW; ++j)
#pragma unroll
            for (int i = 0; i < 4; ++i) acc[mt][j][i] = 0.0f;
    unsigned b[NTW][2], bl[NTW][2];
#pragma unroll
    for (int j = 0; j < NTW; ++j) {
        IDF_LDG(b[j][0], b[j][1], wl + 2 * (j * ksl * 32));
        if (COMP_W) IDF_LDG(bl[j][0], bl[j][1], wll + 2 * (j * ksl * 32));
    }
    for (int ks = 0; ks < ksl; ++ks) {
        unsigned bn[NTW][2], bln[NTW][2];
        const int kn = ks + 1 < ksl ? ks + 1 : ks;
#pragma unroll
        for (int j = 0; j < NTW; ++j) {
            IDF_LDG(bn[j][0], bn[j][1], wl + 2 * ((j * ksl + kn) * 32));
            if (COMP_W) IDF_LDG(bln[j][0], bln[j][1], wll + 2 * ((j * ksl + kn) * 32));
        }
        const unsigned col = static_cast<unsigned>((c0 + 16 * ks) * 2);
#pragma unroll
        for (int mt = 0; mt < MT; ++mt) {
            unsigned a[4];
            const unsigned off = a_lane + static_cast<unsigned>(mt * 16 * AS * 2) + col;
            IDF_LDM(a[0], a[1], a[2], a[3], sA + off);
#pragma unroll
            for (int j = 0; j < NTW; ++j) IDF_MMA(acc[mt][j], a, b[j][0], b[j][1]);
            if (COMP) {
                unsigned al[4];
                IDF_LDM(al[0], al[1], al[2], al[3], sAlo + off);
#pragma unroll
                for (int j = 0; j < NTW; ++j) IDF_MMA(acc[mt][j], al, b[j][0], b[j][1]);
            }
            if (COMP_W) {
#pragma unroll
                for (int j = 0; j < NTW; ++j) IDF_MMA(acc[mt][j], a, bl[j][0], bl[j][1]);
            }
        }
#pragma unroll
        for (int j = 0; j < NTW; ++j) {
            b[j][0] = bn[j][0]; b[j][1] = bn[j][1];
            if (COMP_W) { bl[j][0] = bln[j][0]; bl[j][1] = bln[j][1]; }
        }
    }
    __syncthreads();  // every warp has read A: overwrite the hidden columns
    const float* bias = &wp::index(b_hid, l, 0);
#pragma unroll
    for (int mt = 0; mt < MT; ++mt)
#pragma unroll
        for (int h2 = 0; h2 < 2; ++h2) {
            const int rr = mt * 16 + 8 * h2;  // this row group's first row (row rr + g)
            const int sp = rr % S;            // its primal row group (tangent rows)
            const int mtp = sp / 16, h2p = (sp / 8) % 2;
#pragma unroll
            for (int j = 0; j < NTW; ++j) {
                const int c = (NTW * warp + j) * 8 + 2 * t;
                float v[2];
#pragma unroll
                for (int e = 0; e < 2; ++e) {
                    const float bb = bias[c + e];
                    const float z = acc[mt][j][2 * h2 + e];
                    if (rr >= RU) v[e] = 0.0f;
                    else if (rr < S) v[e] = z + bb > 0.0f ? z + bb : 0.0f;
                    else v[e] = acc[mtp][j][2 * h2p + e] + bb > 0.0f ? z : 0.0f;
                }
                const int o = (rr + g) * AS + c;
                const unsigned short h0 = to_bits(v[0]), h1 = to_bits(v[1]);
                *reinterpret_cast<unsigned*>(A + o) = static_cast<unsigned>(h0) | (static_cast<unsigned>(h1) << 16);
                if (COMP) {
                    const unsigned short l0 = to_bits(v[0] - from_bits(h0)), l1 = to_bits(v[1] - from_bits(h1));
                    *reinterpret_cast<unsigned*>(Alo + o) = static_cast<unsigned>(l0) | (static_cast<unsigned>(l1) << 16);
                }
            }
        }
    __syncthreads();
}

// ---- output layer: (row tile, 8-column tile) pairs over the warps; Zo = h W_Lᵀ (b_L is added to distances) ----
{
    const int ooff = woff(L);
    for (int p = warp; p < MT * NOT; p += NTH / 32) {
        const int mt = p / NOT, nt = p % NOT;
        float o[4] = {0.0f, 0.0f, 0.0f, 0.0f};
        const unsigned* wo = W + 2 * (ooff + nt * KSH * 32 + ln);
        const unsigned* wol = Wlo + 2 * (ooff + nt * KSH * 32 + ln);
        for (int ks = 0; ks < KSH; ++ks) {
            unsigned b0, b1, a[4];
            IDF_LDG(b0, b1, wo + 2 * (ks * 32));
            const unsigned off = a_lane + static_cast<unsigned>((mt * 16 * AS + 16 * ks) * 2);
            IDF_LDM(a[0], a[1], a[2], a[3], sA + off);
            IDF_MMA(o, a, b0, b1);
            if (COMP) {
                unsigned al[4];
                IDF_LDM(al[0], al[1], al[2], al[3], sAlo + off);
                IDF_MMA(o, al, b0, b1);
            }
            if (COMP_W) {
                unsigned c0w, c1w;
                IDF_LDG(c0w, c1w, wol + 2 * (ks * 32));
                IDF_MMA(o, a, c0w, c1w);
            }
        }
        const int r = mt * 16 + g, c = nt * 8 + 2 * t;
        Zo[r * ZS + c] = o[0];
        Zo[r * ZS + c + 1] = o[1];
        Zo[(r + 8) * ZS + c] = o[2];
        Zo[(r + 8) * ZS + c + 1] = o[3];
    }
}
__syncthreads();
#undef IDF_LDM
#undef IDF_LDG
#undef IDF_MMA
#else
// ---- CPU: the same arithmetic with scalar loops, one row at a time (a layer is row-wise; a
// tangent row needs its primal row's pre-activation, computed first and kept) ----
auto wval = [&](const unsigned* base, int off, int ksl, int n, int k) -> float {
    const int k16 = k % 16;
    const int u = 2 * (off + ((n / 8) * ksl + k / 16) * 32 + (n % 8) * 4 + (k16 % 8) / 2) + k16 / 8;
    return from_bits(static_cast<unsigned short>((base[u] >> (16 * (k16 % 2))) & 0xffffu));
};
float zp[H], zt[H];
auto row_product = [&](int l, int r, int c0, int n_out, float* z) {
    const int ksl = ks_of(l), off = woff(l);
    for (int n = 0; n < n_out; ++n) {
        float s = 0.0f;
        for (int k = 0; k < 16 * ksl; ++k) {
            const float w = wval(W, off, ksl, n, k);
            const float a = from_bits(A[r * AS + c0 + k]);
            s += a * w;
            if (COMP) s += from_bits(Alo[r * AS + c0 + k]) * w;
            if (COMP_W) s += a * wval(Wlo, off, ksl, n, k);
        }
        z[n] = s;
    }
};
auto layer_row = [&](int l, int r, float* z) { row_product(l, r, l == 0 ? H : 0, H, z); };
auto store = [&](int r, int c, float v) {
    const unsigned short hb = to_bits(v);
    A[r * AS + c] = hb;
    if (COMP) Alo[r * AS + c] = to_bits(v - from_bits(hb));
};
for (int l = 0; l < L; ++l) {
    const float* bias = &wp::index(b_hid, l, 0);
    for (int s = 0; s < S; ++s) {
        layer_row(l, s, zp);
        for (int n = 0; n < H; ++n) zp[n] += bias[n];
        for (int j = 1; j <= NT; ++j) {
            const int r = j * S + s;
            layer_row(l, r, zt);
            for (int n = 0; n < H; ++n) store(r, n, zp[n] > 0.0f ? zt[n] : 0.0f);
        }
        for (int n = 0; n < H; ++n) store(s, n, zp[n] > 0.0f ? zp[n] : 0.0f);
    }
    for (int r = RU; r < R; ++r)
        for (int n = 0; n < H; ++n) store(r, n, 0.0f);
}
for (int r = 0; r < R; ++r) {
    row_product(L, r, 0, OP, zt);
    for (int n = 0; n < OP; ++n) Zo[r * ZS + n] = zt[n];
}
#endif

#define IDF_ROW(s, j) ((j) * S + (s))
@RESULTS@
#undef IDF_ROW
"""


@functools.cache
def mma_kernel(layout: MmaLayout, tangents: int, precision: str) -> wp.Kernel:
    """The MMA kernel for ``layout``, ``tangents`` (0 or dof) and ``precision`` (one of
    :data:`MMA_PRECISIONS`); the arguments are those of :func:`.mlp.mlp_kernel` with the weights
    replaced by (fragments, lo fragments, b_hid, b_out)."""
    check_variant("mma", MMA_PRECISIONS, layout, tangents, precision)
    S = layout.pairs(tangents)
    R = layout.rows
    words = layout.shared_bytes(precision) // 4
    subs = dict(
        R=R, S=S, RU=S * (tangents + 1), NT=tangents, DOF=layout.dof, H=layout.hidden, F=layout.k_chunk,
        OP=layout.out_pad, L=layout.n_hidden, SKIP=layout.skip_layer, NTH=layout.block_dim,
        COMP=str(precision.endswith(("x2", "x3"))).lower(), COMP_W=str(precision.endswith("x3")).lower(),
        BF16=str(precision.startswith("bf16")).lower(), MMA_T="bf16" if precision.startswith("bf16") else "f16",
    )  # fmt: skip
    key = f"idf_mma_{precision}_t{tangents}_r{R}_b{layout.block_dim}"
    return snippet_kernel(_SNIPPET, subs, key, words, layout.block_dim)
