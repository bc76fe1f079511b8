"""Which kernel, layout and precision an :class:`~services.idf_server.engine.IdfEngine` uses.

:class:`EngineConfig` holds the tuning knobs; the functions here turn a config, a model and a
device kind into the kernel ("tile", "mma" or "simt"), its block layouts, the resolved precision
and the launch shape, with no device needed (ahead-of-time compilation and the tests use them on
a machine without a GPU). The cost model that picks a layout per launch lives here too.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

from idf.cpus import available_cpus
from idf.errors import ConfigError, ModelFormatError
from idf.model.weights import IdfWeights
from idf.overrides import replace_from_text
from services.idf_server.kernels.layout import KernelLayout, layout_for
from services.idf_server.kernels.mlp import ABLATIONS, EPILOGUES, GEMMS, mlp_kernel
from services.idf_server.kernels.mma import MMA_PRECISIONS, MmaLayout, mma_kernel, mma_layout_for
from services.idf_server.kernels.simt import SIMT_PRECISIONS, SimtLayout, simt_kernel, simt_layout_for

AUTO_CPU_THREADS = 8  # cpu_threads = 0 takes at most this many (each is a kernel module to compile)
MAX_CPU_THREADS = 64


@dataclass(frozen=True)
class EngineConfig:
    """Tuning knobs of :class:`~services.idf_server.engine.IdfEngine` (the defaults suit CPU CI and an H100).

    max_pairs: largest number of (configuration, point) pairs one call may evaluate.
    rows_cpu, n_chunk_cpu: activation rows and weight-tile columns per block on the CPU (tile
        memory there is 256 KiB).
    rows_cuda_small / rows_cuda_large: rows per block on CUDA; the small tile is used when the
        large one would not fill the GPU (latency-bound queries such as 1 × 1k ``min``).
    n_chunk_cuda, k_split_cuda: the hidden-layer weight tiles on CUDA (k_split × n_chunk; k_split
        0: the whole hidden width; see :class:`~services.idf_server.kernels.layout.KernelLayout`).
    epilogue: the kernels' bias/ReLU stage, "layer" or "chunk".
        On CUDA, None fields take the measured per-precision design of :data:`CUDA_DESIGNS`
        (an epilogue other than the design's falls back to that epilogue's whole-K tiles). On the
        CPU, None is "chunk" (same results as "layer" in fp32, same speed there).
    block_dim_cuda: threads per block on CUDA.
    k_split_cpu: K tile rows on the CPU (0: whole).
    ablate: profiling only (wrong results): kernel stages to skip (see ``mlp_kernel``).
    gemm_cuda: "mathdx" (cuBLASDx tile products) or "scalar" (Warp's cooperative GEMM) on CUDA.
    kernel: "tile" (:mod:`~services.idf_server.kernels.mlp`, every precision), "mma" (warp-level
        tensor-core MMA, :mod:`~services.idf_server.kernels.mma`, the half-precision storage types)
        or "simt" (register-blocked CUDA-core products, :mod:`~services.idf_server.kernels.simt`,
        fp32); None: "simt" for fp32 where the model fits it (on CUDA 2.86× torch autograd at 1M
        pairs + ∂Γ/∂q on an H200, the tile kernel 0.92×; on the CPU its scalar branch is 3–6×
        faster than the tile kernel's), on CUDA "mma" for the half-precision types, "tile"
        otherwise (the mma kernel's scalar branch runs only for tests).
    simt_prefetch: K steps of weights the simt kernel keeps in flight (1 or 3).
    simt_sparse: the simt kernel's Jacobian variants on CUDA run a warp per pair and skip the K
        steps whose activations are all zero (False: the dense register-blocked loop).
    min_dense_max_pairs: ``min`` with gradients for at most this many pairs (B·P) runs as one
        dense launch (every pair with its Jacobian) plus an on-device reduction, instead of the
        two dependent waves of min mode (latency-bound small queries); 0: only where the dense
        launch has fewer rows anyway or, on CUDA, where :func:`dense_min_is_faster` estimates it
        faster (see :meth:`~services.idf_server.engine.IdfEngine.min_runs_dense`).
    cuda_graphs: capture a repeated call signature into a CUDA graph.
    graph_after: capture on this many-th call of one signature (the first call compiles/loads).
    plan_cache: most call signatures remembered (least recently used are dropped).
    timing: record CUDA events around the kernels of every call (see ``last_timing``).
    cpu_threads: threads one CPU call's simt launches are split over (Warp runs a CPU launch on
        one thread; each thread gets its own copy of the kernel module, as Warp's CPU tile memory
        is one pointer per module). 0: the CPUs this process may run on (its affinity, so
        ``--cpus`` pins it too), at most :data:`AUTO_CPU_THREADS`; 1: one thread. The tile
        kernel on the CPU (chosen only by config) always runs on one thread.
    cpu_min_blocks: fewest blocks a CPU launch gives a thread (~0.6 ms of work each on the 2-core
        VM): smaller launches, such as a controller's few-sphere queries, run on fewer threads or
        one, where waking another thread would cost more than it saves.
    """

    max_pairs: int = 1 << 24
    rows_cpu: int = 64
    n_chunk_cpu: int = 32
    rows_cuda_small: int = 16
    rows_cuda_large: int | None = None
    n_chunk_cuda: int | None = None
    block_dim_cuda: int = 256
    k_split_cpu: int = 0
    k_split_cuda: int | None = None
    epilogue: str | None = None
    ablate: tuple[str, ...] = ()
    gemm_cuda: str = "mathdx"
    kernel: str | None = None
    simt_prefetch: int = 3
    simt_sparse: bool = True
    min_dense_max_pairs: int = 0
    cuda_graphs: bool = True
    graph_after: int = 2
    plan_cache: int = 64
    timing: bool = False
    cpu_threads: int = 0
    cpu_min_blocks: int = 4

    def __post_init__(self) -> None:
        if isinstance(self.min_dense_max_pairs, bool) or not isinstance(self.min_dense_max_pairs, int) \
                or self.min_dense_max_pairs < 0:
            raise ConfigError(f"EngineConfig.min_dense_max_pairs: expected an integer ≥ 0, got {self.min_dense_max_pairs!r}")
        for name in ("k_split_cpu", "k_split_cuda"):
            v = getattr(self, name)
            if v is None and name == "k_split_cuda":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"EngineConfig.{name}: expected an integer ≥ 0 (0: whole), got {v!r}")
        names = ["max_pairs", "rows_cpu", "n_chunk_cpu", "rows_cuda_small", "block_dim_cuda", "graph_after",
                 "plan_cache", "cpu_min_blocks"] + [n for n in ("n_chunk_cuda", "rows_cuda_large") if getattr(self, n) is not None]  # fmt: skip
        for name in names:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"EngineConfig.{name}: expected a positive integer, got {v!r}")
        for name in ("rows_cpu", "rows_cuda_small", "rows_cuda_large"):
            if getattr(self, name) is not None and getattr(self, name) % 8:
                raise ConfigError(f"EngineConfig.{name}: expected a multiple of 8, got {getattr(self, name)}")
        if self.epilogue is not None and self.epilogue not in EPILOGUES:
            raise ConfigError(f"EngineConfig.epilogue: {self.epilogue!r}, expected one of {list(EPILOGUES)}")
        if self.gemm_cuda not in GEMMS:
            raise ConfigError(f"EngineConfig.gemm_cuda: {self.gemm_cuda!r}, expected one of {list(GEMMS)}")
        if not set(self.ablate) <= set(ABLATIONS):
            raise ConfigError(f"EngineConfig.ablate: {self.ablate!r}, expected a subset of {list(ABLATIONS)}")
        if self.kernel is not None and self.kernel not in KERNELS:
            raise ConfigError(f"EngineConfig.kernel: {self.kernel!r}, expected one of {list(KERNELS)}")
        if self.simt_prefetch not in (1, 3) or isinstance(self.simt_prefetch, bool):
            raise ConfigError(f"EngineConfig.simt_prefetch: expected 1 or 3, got {self.simt_prefetch!r}")
        if not isinstance(self.simt_sparse, bool):
            raise ConfigError(f"EngineConfig.simt_sparse: expected a bool, got {self.simt_sparse!r}")
        if isinstance(self.cpu_threads, bool) or not isinstance(self.cpu_threads, int) \
                or not 0 <= self.cpu_threads <= MAX_CPU_THREADS:
            raise ConfigError(f"EngineConfig.cpu_threads: expected an integer in [0, {MAX_CPU_THREADS}] (0: auto), "
                              f"got {self.cpu_threads!r}")

    def resolved_cpu_threads(self) -> int:
        """:attr:`cpu_threads` with 0 resolved: the CPUs this process may run on now, at most
        :data:`AUTO_CPU_THREADS`."""
        if self.cpu_threads:
            return self.cpu_threads
        return max(1, min(AUTO_CPU_THREADS, len(available_cpus())))


    @classmethod
    def parse(cls, text: str, base: "EngineConfig | None" = None) -> "EngineConfig":
        """``base`` (default: the defaults) with overrides "name=value,name=value", e.g.
        "rows_cuda_large=128,epilogue=layer" (ints, booleans true/false, strings; ``ablate``
        as "load+matmul"; :func:`idf.overrides.replace_from_text`)."""
        return replace_from_text(base or cls(), text, "engine override")

    @classmethod
    def from_env(cls) -> "EngineConfig":
        """The defaults with the overrides in $IDF_ENGINE (see :meth:`parse`): how a deployment
        tunes every engine of a process (server, benchmarks) without code changes."""
        return cls.parse(os.environ.get("IDF_ENGINE", ""))


# The CUDA kernel design per precision: (epilogue, n_chunk, k_split, rows of the large layout).
# Fastest for pairs + ∂Γ/∂q at 1M pairs of the designs profiled on an H200 (2026-12-16,
# bench/results/kernel-profile-gpu-h200.jsonl): wide products accumulated over K tiles give each
# thread a larger output tile, which relieves the shared-memory pipe that limited the whole-K
# (rows × n_chunk = 64 × 32) products (ncu: L1/MIO-bound, 12.5 % occupancy). fp32 1.37×, fp16
# 1.73×, fp16x2 1.71× faster than the previous defaults (chunk, n_chunk 32, whole K).
# Tried and dropped (H100, session 5, bench/results/kernel-profile-gpu-h100.jsonl): weight tiles
# loaded straight into shared memory (128-bit loads) — the same time as the register load; the
# next tile prefetched into registers during each product — 1.43× slower in fp16 (the loop-carried
# register tile), and in fp32 it did not fit: Warp reserves shared memory for every tile
# expression of the kernel, live or not (the launch asked for 254 KiB).
CUDA_DESIGNS: dict[str, tuple[str, int, int, int]] = {
    "fp32": ("layer", 128, 64, 64),
    "tf32": ("layer", 256, 32, 64),
    "fp16": ("layer", 256, 128, 64),  # k128: 105.8 vs 124.6 ms (k64) at 1M pairs (H100, session 5)
    "bf16": ("layer", 256, 128, 64),  # as fp16 (not profiled)
    "fp16x2": ("layer", 256, 32, 64),
    "fp16x3": ("layer", 128, 32, 64),  # not profiled: fp16x2's design at half the width (their
    "bf16x3": ("layer", 128, 32, 64),  # weight lo-halves need a second weight tile)
}


def cuda_design(precision: str, config: EngineConfig) -> tuple[str, int, int, int]:
    """(epilogue, n_chunk, k_split, large rows) on CUDA: ``config``'s fields where set, else
    :data:`CUDA_DESIGNS`; an epilogue other than the design's gets that epilogue's whole-K tiles
    (n_chunk 32, or 64 for fp16/bf16 with "layer"; 128 rows for fp16/bf16 with "chunk")."""
    c = config
    epi, nc, ks, large = CUDA_DESIGNS[precision]
    if c.epilogue is not None and c.epilogue != epi:
        half = precision in ("fp16", "bf16")
        epi, ks = c.epilogue, 0
        nc = 64 if half and epi == "layer" else 32
        large = 128 if half and epi == "chunk" else 64
    return (epi, c.n_chunk_cuda or nc, ks if c.k_split_cuda is None else c.k_split_cuda, c.rows_cuda_large or large)


# A block's time grows with its rows plus a fixed part (the serial chain of weight-tile loads,
# products and barriers through 5 layers), here in rows: H200 fp32, pairs + ∂Γ/∂q, one block per
# SM busy: 16 rows 130 µs, 64 rows 197 µs (bench/results/kernel-profile-gpu-h200.jsonl) → ≈ 1.4 µs
# a row + 108 µs ≈ 77 rows. So a 16-row tile only wins where it needs no more waves than the
# 64-row one: 1 000 pairs + ∂Γ/∂q dense (125 blocks of 64 rows, one wave) took 206 µs with 64 rows
# and 527 µs with 16 (4 waves); the 1 000-row forward wave of min 1 × 1k is faster with 16.
BLOCK_FIXED_ROWS = 80


def choose_layout(layouts, blocks_of, sms: int) -> tuple[KernelLayout, int]:
    """(layout, cost) of least estimated time for a launch of ``blocks_of(layout)`` blocks on
    ``sms`` SMs: waves × (rows + BLOCK_FIXED_ROWS), ties to the larger tile."""
    def cost(lay: KernelLayout) -> int:
        return -(-blocks_of(lay) // sms) * (lay.rows + BLOCK_FIXED_ROWS)

    best = min(layouts, key=lambda lay: (cost(lay), -lay.rows))
    return best, cost(best)


def dense_min_is_faster(B: int, P: int, K: int, dof: int, layouts, sms: int) -> bool:
    """Whether ``min`` with gradients is estimated faster as one dense launch (B·P pairs with
    Jacobians, then an on-device reduction) than as two dependent waves (B·P forward rows, then
    K Jacobian rows per configuration); only for batches the dense launch covers in at most two
    waves of the largest tile (its scratch is B·P·K·(1+dof) floats)."""
    t1 = 1 + dof
    n = B * P
    largest = max(lay.rows for lay in layouts)
    if n * t1 > 2 * sms * largest:
        return False
    jac = [lay for lay in layouts if lay.holds(dof)]
    _, dense = choose_layout(jac, lambda l: -(-n // l.pairs(dof)), sms)
    _, fwd = choose_layout(layouts, lambda l: min_blocks(B, P, l.rows)[0], sms)
    _, grad = choose_layout(jac, lambda l: -(-(B * K) // l.pairs(dof)), sms)
    return dense < fwd + grad


def engine_layouts(weights: IdfWeights, precision: str, config: EngineConfig, cuda: bool) -> dict[int, KernelLayout]:
    """The kernel layouts (by rows) an engine with ``config`` uses on a CUDA device or the CPU,
    checked to fit; no device needed (ahead-of-time compilation uses it too)."""
    c = config
    if kernel_choice(precision, config, cuda) == "simt":
        rows = (c.rows_cuda_small, c.rows_cuda_large or SIMT_ROWS_CUDA[1]) if cuda else (c.rows_cpu,)
        try:
            layouts = {r: simt_layout_for(weights, cuda, r, c.simt_prefetch, c.simt_sparse) for r in rows}
            for lay in layouts.values():
                lay.check(weights.arch.dof, precision, cuda)
                lay.check(0, precision, cuda)
            return layouts
        except (ConfigError, ModelFormatError):
            if c.kernel == "simt":
                raise
            c = replace(c, kernel="tile")  # the default choice: a model the simt kernel cannot hold
    if kernel_choice(precision, c, cuda) == "mma":
        rows = MMA_ROWS_CUDA if cuda else (c.rows_cpu,)
        layouts = {r: mma_layout_for(weights, cuda, r) for r in rows}
        if not any(lay.holds(weights.arch.dof) for lay in layouts.values()):
            raise ConfigError(f"mma kernel: no layout of rows {rows} holds a pair with its {weights.arch.dof} tangents")
        for lay in layouts.values():
            lay.check(0, precision, cuda)
        return layouts
    if cuda:
        epi, n_chunk, k_split, large = cuda_design(precision, c)
        rows = (c.rows_cuda_small, large)
        layouts = {r: layout_for(weights, True, r, n_chunk, c.block_dim_cuda, epi, k_split) for r in rows}
    else:
        layouts = {c.rows_cpu: layout_for(weights, False, c.rows_cpu, c.n_chunk_cpu, epilogue=c.epilogue or "chunk",
                                          k_split=c.k_split_cpu)}
    for lay in layouts.values():
        lay.check(weights.arch.dof, precision, cuda)
        lay.check(0, precision, cuda)
    return layouts


def engine_kernels(weights: IdfWeights, precision: str, config: EngineConfig, cuda: bool) -> list:
    """Every fused-kernel variant an engine with ``config`` may launch (for ahead-of-time builds)."""
    lays = engine_layouts(weights, precision, config, cuda).values()
    return [variant_kernel(l, t, precision, config, cuda) for l in lays for t in (0, weights.arch.dof) if l.holds(t)]


KERNELS = ("tile", "mma", "simt")
# Rows per block of the simt kernel on CUDA (rows_cuda_small / rows_cuda_large override them):
# 16 for forward waves of small min queries, 64 for 8 pairs with their Jacobians (83 KB of shared
# memory: two blocks an SM); 16 threads per 8 rows, the sparse Jacobian variants a warp per 8 rows
SIMT_ROWS_CUDA = (16, 64)
# Rows per block of the mma kernel on CUDA: 16 (forward waves of small min queries) and 64 (8 pairs
# with their Jacobians). 128-row blocks (166 registers a thread: one block per SM) were slower in
# every case measured (H200, bench/results/mma-probe-gpu-h200.jsonl): 1M pairs + ∂Γ/∂q fp16
# 21.3 vs 14.7 ms, min 1k × 1k fp16 3.39 vs 2.23 ms.
MMA_ROWS_CUDA = (16, 64)
# precision "auto": the fastest that passes the fp32 equivalence bar (1e-5 m, 1e-4 relative) on
# the device — fp16x3 on the mma kernel (bench.check_gpu, H200), plain fp32 on the CPU
AUTO_PRECISION = {"cuda": "fp16x3", "cpu": "fp32"}
HALF_POINT_LIMIT_M = 1000.0
FP32_POINT_LIMIT_M = 1.0e6  # far beyond any workspace, far below fp32 overflow inside the MLP


def resolve_precision(precision: str, weights: IdfWeights, config: EngineConfig, cuda: bool) -> str:
    """``precision``, with "auto" resolved: :data:`AUTO_PRECISION` for the device, or fp32 where
    the model does not fit the mma kernel (e.g. a hidden width that is not a multiple of 64, or
    too many joints for 8 pairs of tangent rows in a 64-row block)."""
    if precision != "auto":
        return precision
    choice = AUTO_PRECISION["cuda" if cuda else "cpu"]
    try:
        engine_layouts(weights, choice, config, cuda)
    except (ConfigError, ModelFormatError):
        return "fp32"
    return choice


# EngineConfig fields that only shape the tile kernel: setting one (profiling, tuning) without
# naming a kernel means the tile kernel
TILE_FIELDS = ("rows_cuda_large", "n_chunk_cuda", "k_split_cuda", "epilogue", "ablate", "gemm_cuda")


def kernel_choice(precision: str, config: EngineConfig, cuda: bool) -> str:
    """"tile", "mma" or "simt" for ``precision`` under ``config`` (see :attr:`EngineConfig.kernel`; a
    config that sets a tile-only field, :data:`TILE_FIELDS`, and no kernel gets the tile kernel)."""
    if config.kernel is not None:
        if config.kernel == "mma" and precision not in MMA_PRECISIONS:
            raise ConfigError(f"EngineConfig.kernel 'mma' runs {list(MMA_PRECISIONS)}, not {precision!r}")
        if config.kernel == "simt" and precision not in SIMT_PRECISIONS:
            raise ConfigError(f"EngineConfig.kernel 'simt' runs {list(SIMT_PRECISIONS)}, not {precision!r}")
        return config.kernel
    defaults = EngineConfig()
    if any(getattr(config, f) != getattr(defaults, f) for f in TILE_FIELDS):
        return "tile"
    if precision in SIMT_PRECISIONS:  # exact fp32, on CUDA and the CPU (see EngineConfig.kernel)
        return "simt"
    return "mma" if cuda and precision in MMA_PRECISIONS else "tile"


def variant_kernel(layout, tangents: int, precision: str, config: EngineConfig, cuda: bool, copy: int = 0):
    """The fused kernel ``config`` asks for with ``layout`` (the GEMM choice applies to CUDA only);
    ``copy`` > 0: the simt kernel in a module of its own (:attr:`EngineConfig.cpu_threads`)."""
    if copy and not isinstance(layout, SimtLayout):
        raise ConfigError(f"kernel copies are made of the simt kernel only, not of {type(layout).__name__}")
    if isinstance(layout, MmaLayout):
        return mma_kernel(layout, tangents, precision)
    if isinstance(layout, SimtLayout):
        return simt_kernel(layout, tangents, precision, copy)
    return mlp_kernel(layout, tangents, precision, tuple(config.ablate), config.gemm_cuda if cuda else "mathdx")


def min_blocks(B: int, P: int, rows: int) -> tuple[int, int, int]:
    """(blocks, chunks per configuration C, configurations per block G) of the ``min`` forward
    pass with ``rows`` pairs per block: P ≥ rows/2 splits each configuration's points into C
    chunks (G = 1); smaller point sets pack G = rows // P configurations into one block (C = 1)."""
    if 2 * P <= rows:
        G = rows // P
        return -(-B // G), 1, G
    C = -(-P // rows)
    return B * C, C, 1
