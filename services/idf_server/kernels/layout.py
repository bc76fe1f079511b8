"""Tile layout of the fused kernel and the device-side packing of an :class:`IdfWeights` model.

The layout fixes every compile-time tile extent. Tile memory per block (see ``shared_bytes``):
the activations A = [x | h] (rows × (F + H), storage type), the fp32 pre-activations Z (rows × H),
one streamed (H × n_chunk) and one (F × n_chunk) weight tile, and the small output-layer tiles;
the compensated precisions hold a lo half of A and of each weight tile too.
Warp's CPU tile arena is 256 KiB and an H100 block may use up to 227 KiB, so weights are streamed
in column chunks instead of being held whole (a 256×256 fp32 tile alone is 256 KiB).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from idf.errors import ConfigError, ModelFormatError
from idf.model.weights import IdfWeights

STORAGE_BYTES = {"fp32": 4, "tf32": 4, "fp16": 2, "bf16": 2, "fp16x2": 2, "fp16x3": 2, "bf16x3": 2}
CPU_SHARED_BYTES = 256 * 1024
CUDA_SHARED_BYTES = 227 * 1024


@dataclass(frozen=True)
class KernelLayout:
    """Compile-time extents of one kernel variant.

    rows: activation rows per block (pairs × (1 + tangents)).
    k_chunk: padded input feature count F, and the K chunk of the output layer.
    n_chunk: output columns per hidden-layer matmul.
    k_split: rows of each streamed hidden-layer weight tile (the tile is k_split × n_chunk and a
        product accumulates over hidden/k_split of them); 0: K whole (hidden × n_chunk). Wide
        products (n_chunk = hidden) give each thread a larger register tile of the output.
    e_chunk: column chunk of the elementwise (bias, ReLU, tangent mask) stage.
    block_dim: threads per block (1 on CPU, where Warp runs blocks on one lane).
    hidden, n_hidden, skip_layer, dof, out_pad: the network (hidden width, hidden layer count,
    the layer re-injecting the input, joints, outputs padded to a multiple of 16).
    epilogue: "layer" — a layer's pre-activations Z (rows × hidden, fp32) are complete before
    bias/ReLU (tile maps) write the hidden layer back in place; "chunk" — bias/ReLU run (SIMT)
    on each (rows × n_chunk) product as soon as it is done and write into the other of two
    hidden buffers (ping-pong): no full Z tile, so half-precision layouts fit twice the rows; the
    input features x (and the input-layer products) stay fp32 in every precision.
    """

    rows: int
    k_chunk: int
    n_chunk: int
    e_chunk: int
    block_dim: int
    hidden: int
    n_hidden: int
    skip_layer: int
    dof: int
    out_pad: int
    epilogue: str = "layer"
    k_split: int = 0

    def pairs(self, tangents: int) -> int:
        """(configuration, point) pairs per block with ``tangents`` tangent rows each."""
        return self.rows // (tangents + 1)

    def holds(self, tangents: int) -> bool:
        return self.rows >= tangents + 1

    @property
    def k_tile(self) -> int:
        """Rows of a streamed hidden-layer weight tile."""
        return self.k_split or self.hidden

    def shared_bytes(self, precision: str) -> int:
        sb = STORAGE_BYTES[precision]
        halves = 2 if precision.endswith(("x2", "x3")) else 1  # compensated: hi and lo activations
        w_halves = 2 if precision.endswith("x3") else 1  # and weights
        r, f, h, nc, op = self.rows, self.k_chunk, self.hidden, self.n_chunk, self.out_pad
        if self.epilogue == "chunk":  # [h_even | h_odd], Z chunk, fp32 x and its fp32 weights
            activations = halves * r * 2 * h * sb + r * nc * 4 + r * f * 4
            weight_tiles = w_halves * (self.k_tile * nc * sb + f * op * sb) + f * nc * 4
        else:
            activations = halves * r * (f + h) * sb + r * h * 4
            weight_tiles = w_halves * ((self.k_tile + f) * nc * sb + f * op * sb)
        return activations + weight_tiles + r * op * 4 + self.e_chunk * 4

    def check(self, tangents: int, precision: str, device_is_cuda: bool) -> None:
        """Raise ConfigError if this layout cannot hold ``tangents`` or does not fit the device."""
        t1 = tangents + 1
        if self.epilogue not in ("layer", "chunk"):
            raise ConfigError(f"layout epilogue {self.epilogue!r}; expected 'layer' or 'chunk'")
        if self.rows < t1:
            raise ConfigError(f"layout rows {self.rows} cannot hold one pair and its {tangents} tangents")
        if (self.rows * self.k_chunk) % self.block_dim:
            raise ConfigError(
                f"layout rows·k_chunk = {self.rows * self.k_chunk} is not a multiple of block_dim {self.block_dim}"
            )
        if self.hidden % self.k_chunk or self.hidden % self.e_chunk or self.hidden % self.n_chunk \
                or self.k_split < 0 or self.hidden % self.k_tile:
            raise ConfigError(
                f"layout: hidden width {self.hidden} must be a multiple of k_chunk {self.k_chunk}, "
                f"n_chunk {self.n_chunk}, e_chunk {self.e_chunk} and k_split {self.k_split} (0: whole)"
            )
        limit = CUDA_SHARED_BYTES if device_is_cuda else CPU_SHARED_BYTES
        need = self.shared_bytes(precision)
        if need > limit:
            raise ConfigError(
                f"layout {self} needs {need} B of tile memory in {precision}, more than the {limit} B available"
            )


def layout_for(
    weights: IdfWeights,
    device_is_cuda: bool,
    rows: int,
    n_chunk: int = 32,
    block_dim: int = 256,
    epilogue: str = "layer",
    k_split: int = 0,
) -> KernelLayout:
    """The layout for ``weights`` with ``rows`` activation rows and ``n_chunk``-column weight tiles
    per block; ``block_dim`` threads on CUDA (always 1 on the CPU); ``epilogue`` "layer" | "chunk";
    ``k_split`` rows per streamed hidden weight tile (0: whole K)."""
    arch = weights.arch
    widths = set(arch.hidden)
    if len(widths) != 1:
        raise ModelFormatError(f"architecture: hidden widths {arch.hidden} must all be equal for the Warp kernels")
    hidden = widths.pop()
    k_chunk = 32
    if arch.n_features > k_chunk:
        raise ModelFormatError(
            f"architecture: {arch.n_features} input features exceed the kernel's {k_chunk} (dof ≤ 9 supported)"
        )
    if hidden % k_chunk:
        raise ModelFormatError(f"architecture: hidden width {hidden} must be a multiple of {k_chunk}")
    return KernelLayout(
        rows=rows,
        k_chunk=k_chunk,
        n_chunk=n_chunk,
        e_chunk=64 if hidden % 64 == 0 else 32,
        block_dim=block_dim if device_is_cuda else 1,
        hidden=hidden,
        n_hidden=len(arch.hidden),
        skip_layer=arch.skip_layer,
        dof=arch.dof,
        out_pad=-(-arch.outputs // 16) * 16,
        epilogue=epilogue,
        k_split=0 if k_split == hidden else k_split,
    )


@dataclass(frozen=True)
class PackedWeights:
    """Host arrays in the kernel's layout (transposed, padded); cast to the storage dtype on upload.

    w_rows: (F + (L-1)·H + F, H) float32: W0ᵀ (features padded to F rows), then W_lᵀ for
        l = 1 .. L-1 (the h-part of the skip layer), then the skip layer's x-part ᵀ (padded).
    w_x: (2F, H) float32: the input-feature rows of w_rows (W0ᵀ, then the skip layer's x-part ᵀ),
        kept in fp32 for the "chunk" kernels in every precision.
    w_out: (H, out_pad) float32, W_Lᵀ padded with zero columns.
    b_hid: (L, H) float32; b_out: (out_pad,) float32.
    """

    w_rows: np.ndarray
    w_x: np.ndarray
    w_out: np.ndarray
    b_hid: np.ndarray
    b_out: np.ndarray


def pack_weights(weights: IdfWeights, layout: KernelLayout) -> PackedWeights:
    arch = weights.arch
    F, H, L, s = layout.k_chunk, layout.hidden, layout.n_hidden, layout.skip_layer
    nf = arch.n_features
    w_rows = np.zeros((F + (L - 1) * H + F, H), np.float32)
    w_rows[:nf] = weights.weights[0].T
    for l in range(1, L):
        w = weights.weights[l]
        w_rows[F + (l - 1) * H : F + l * H] = w[:, :H].T
    w_rows[F + (L - 1) * H : F + (L - 1) * H + nf] = weights.weights[s][:, H:].T
    w_out = np.zeros((H, layout.out_pad), np.float32)
    w_out[:, : arch.outputs] = weights.weights[L].T
    b_hid = np.stack([weights.biases[l] for l in range(L)]).astype(np.float32)
    b_out = np.zeros(layout.out_pad, np.float32)
    b_out[: arch.outputs] = weights.biases[L]
    w_x = np.concatenate([w_rows[:F], w_rows[F + (L - 1) * H : F + (L - 1) * H + F]])
    return PackedWeights(w_rows, w_x, w_out, b_hid, b_out)


def layer_matrices(weights: IdfWeights, layout) -> list[np.ndarray]:
    """W0 .. WL as float32 (N, K) in the kernel's column order, padded as the tile kernel packs
    them (:func:`pack_weights`; ``layout``: any layout with the network fields): W0's features
    and the skip layer's x-part to k_chunk, the output rows to out_pad; the skip layer is [h | x],
    its A columns [0, H + F). The mma and simt kernels pack their weights from these."""
    p = pack_weights(weights, layout)
    F, H, L, s = layout.k_chunk, layout.hidden, layout.n_hidden, layout.skip_layer
    hidden = [p.w_rows[F + (l - 1) * H : F + l * H].T for l in range(1, L)]
    hidden[s - 1] = np.concatenate([hidden[s - 1], p.w_rows[F + (L - 1) * H :].T], axis=1)
    return [p.w_rows[:F].T, *hidden, p.w_out.T]
