"""The device-side evaluator the IDF server calls: Γ(q, y) and ∂Γ/∂q with the fused Warp kernels.

Frames and units: q (rad, the model's joint order), y (m, robot base frame), radii (m), Γ (m,
a point's or sphere's surface distance to each link), ∂Γ/∂q (m/rad).

Three query shapes (the protocol's modes):

``pairs(q (N, dof), y (N, 3), radii (N,))``      → dist (N, K), grad (N, K, dof)
``grid(q (B, dof), y (P, 3), radii (P,))``        → dist (B, P, K), grad (B, P, K, dof)
``min(q (B, dof), y (P, 3), radii (P,))``         → dist (B, K), argmin (B, K), grad (B, K, dof)

``min`` is the closest point of y to each link: one forward-only launch over all B·P pairs that
reduces over the points inside the kernel, a tiny launch that finishes the reduction, and a
Jacobian launch at the B·K arg-min pairs only. ``links`` selects output columns (K = len(links)).

Device buffers are allocated once and grown geometrically; each distinct call signature gets a
cached plan (pre-recorded launches over views of those buffers), and on CUDA a plan that repeats
is captured into a CUDA graph — with the input upload and the result downloads, so a repeated
query is one replay and one synchronization — and replayed. :attr:`IdfEngine.last_timing` holds
the kernel time of the last call (CUDA events on the GPU, wall clock of the synchronous launches
on the CPU).
"""

from __future__ import annotations

import os
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import warp as wp

from idf import validate
from idf.errors import ConfigError, ValidationError
from idf.model.weights import IdfWeights
from services.idf_server.kernels.buffers import FlatBuffer
from services.idf_server.kernels.layout import STORAGE_BYTES, KernelLayout, pack_weights
from services.idf_server.kernels.mlp import (
    MODE_GRID,
    MODE_MIN_GRAD,
    MODE_MIN_PARTIAL,
    MODE_PAIRS,
    PRECISIONS,
    STORAGE,
    min_finish,
)
from services.idf_server.kernels.mma import MmaLayout, bits_value, half_bits, pack_mma
from services.idf_server.kernels.reduce import REDUCE_BLOCK, dense_min
from services.idf_server.kernels.simt import SimtLayout, pack_simt
from services.idf_server.selection import (  # EngineConfig also re-exported: the engine's config
    FP32_POINT_LIMIT_M,
    HALF_POINT_LIMIT_M,
    MAX_CPU_THREADS,
    EngineConfig,
    choose_layout,
    dense_min_is_faster,
    engine_layouts,
    min_blocks,
    resolve_precision,
    variant_kernel,
)

# Deployment knob: force Warp's CUDA output format ("cubin" | "ptx"), e.g. to use kernels compiled
# ahead of time for one format (tools/device/aot.py); unset, Warp decides from driver and toolkit.
if os.environ.get("IDF_WARP_CUDA_OUTPUT") in ("cubin", "ptx"):
    wp.config.cuda_output = os.environ["IDF_WARP_CUDA_OUTPUT"]

# Warp's CPU tile kernels reach their tile memory through one pointer per kernel module, so two
# CPU launches of one module must never overlap: every CPU engine shares this lock (CUDA engines
# have their own), and a launch split over threads gives each thread its own copy of the module.
_CPU_LAUNCH_LOCK = threading.Lock()
# the split launches' helper threads, shared by every CPU engine (used under the lock; the
# executor starts threads only as launches need them)
_CPU_POOL = ThreadPoolExecutor(MAX_CPU_THREADS - 1, thread_name_prefix="idf-cpu-launch")


class _Split:
    """One CPU launch as launches over disjoint block ranges, each of its own kernel copy, run at
    once: the first on the calling thread, the others on the pool (a worker's error is raised
    here once all have finished)."""

    def __init__(self, launches: list):
        self.launches = launches

    def launch(self) -> None:
        futures = [_CPU_POOL.submit(cmd.launch) for cmd in self.launches[1:]]
        try:
            self.launches[0].launch()
        finally:
            for f in futures:
                f.result()


def split_ranges(n: int, pieces: int) -> list[tuple[int, int]]:
    """At most ``pieces`` non-empty ranges [a, b) covering [0, n) in order, sizes differing by at most one."""
    p = max(1, min(pieces, n))
    bounds = [n * i // p for i in range(p + 1)]
    return [(a, b) for a, b in zip(bounds, bounds[1:]) if b > a]


@dataclass(frozen=True)
class Timing:
    """Timing of the last call: kernel_ms (GPU time by CUDA events on CUDA when timing is on,
    else wall clock of the launches to completion — for a CUDA-graph replay without timing, of the
    replay with its captured upload and downloads), total_ms (the whole call, wall clock)."""

    kernel_ms: float
    total_ms: float
    gpu_events: bool


@dataclass
class _Plan:
    launches: list
    n_in: int
    n_out: int
    n_outi: int
    uses: int = 0
    graph: object = None
    keep: tuple = ()  # device arrays the launches point at that no buffer owns (the link selection)


def _align(n: int) -> int:
    return -(-n // 16) * 16


class IdfEngine:
    """Γ and ∂Γ/∂q for batches, on ``device`` ("cpu" | "cuda" | "cuda:N") in ``precision``:
    "fp32"; "tf32" (fp32 storage, TF32 tensor-core matmuls on CUDA, plain fp32 on the CPU);
    "fp16" | "bf16" (weights and activations stored in that type, fp32 accumulation);
    "fp16x2" (activations split into hi + lo halves, two tensor-core products per matmul);
    "fp16x3" | "bf16x3" (compensated hi + lo halves, three tensor-core products per matmul,
    close to fp32 accuracy). Thread-safe (calls are serialized; on the CPU across all engines of the process);
    inputs float32/float64 numpy, outputs float32 (argmin int32). On the CPU each simt launch is
    split over :attr:`cpu_threads` threads by block ranges (:attr:`EngineConfig.cpu_threads`).
    """

    def __init__(
        self,
        weights: IdfWeights,
        device: str = "cpu",
        precision: str = "fp32",
        config: EngineConfig | None = None,
    ):
        if not isinstance(weights, IdfWeights):
            raise ConfigError(f"weights: expected an IdfWeights, got {type(weights).__name__}")
        if precision != "auto" and precision not in PRECISIONS:
            raise ConfigError(f"precision: {precision!r} is not one of {['auto', *PRECISIONS]}")
        self.config = config or EngineConfig.from_env()
        self.weights = weights
        self.dof = weights.arch.dof
        self.n_links = weights.arch.outputs
        self.model_id = weights.model_id
        self.device = self._resolve_device(device)
        self._dev = wp.get_device(self.device)
        self.is_cuda = self._dev.is_cuda
        self.precision = precision = resolve_precision(precision, weights, self.config, self.is_cuda)
        # half-precision storage overflows (65504) for points ~4 km out (pre-activations grow
        # ≈ 16 per metre on the shipped model): such points are refused, not answered with inf.
        # fp32 overflows too, from ~1e37 m, and the kernels' ReLU turns the resulting NaN into 0:
        # the answer is then a finite, plausible distance (a point 1e38 m out "0.47 m" from link0)
        self._point_limit = HALF_POINT_LIMIT_M if STORAGE_BYTES[precision] == 2 else FP32_POINT_LIMIT_M
        self.device_name = self._dev.name if self.is_cuda else _cpu_name()

        self._layouts = engine_layouts(weights, precision, self.config, self.is_cuda)
        any_layout = next(iter(self._layouts.values()))  # packing is independent of rows
        self.kernel = {MmaLayout: "mma", SimtLayout: "simt"}.get(type(any_layout), "tile")
        # threads a CPU launch is split over (CUDA and the CPU tile kernel: one launch)
        self.cpu_threads = 1 if self.is_cuda or self.kernel != "simt" else self.config.resolved_cpu_threads()
        packed = pack_weights(weights, any_layout)  # (MmaLayout has the network fields packing reads)
        dt = STORAGE[precision]
        with wp.ScopedDevice(self._dev):
            if self.kernel == "mma":  # the weights as mma fragments; biases as for the tile kernel
                hi, lo = pack_mma(weights, any_layout, precision)
                self._w_frag = wp.array(hi, dtype=wp.uint32, device=self._dev)
                self._w_frag_lo = wp.array(lo, dtype=wp.uint32, device=self._dev)
            elif self.kernel == "simt":  # fp32 weights in thread order (as words); biases as for the tile kernel
                self._w_frag = wp.array(pack_simt(weights, any_layout), dtype=wp.uint32, device=self._dev)
                self._w_frag_lo = wp.zeros(2, dtype=wp.uint32, device=self._dev)
            else:
                self._w_rows = wp.array(packed.w_rows, dtype=dt, device=self._dev)
                self._w_x = wp.array(packed.w_x, dtype=wp.float32, device=self._dev)
                self._w_out = wp.array(packed.w_out, dtype=dt, device=self._dev)
                if precision.endswith("x3"):  # lo halves of the weights: what the storage type dropped
                    self._w_rows_lo = wp.array(packed.w_rows - _rounded(packed.w_rows, dt), dtype=dt, device=self._dev)
                    self._w_out_lo = wp.array(packed.w_out - _rounded(packed.w_out, dt), dtype=dt, device=self._dev)
                else:
                    self._w_rows_lo = self._w_out_lo = wp.zeros((1, 1), dtype=dt, device=self._dev)
            self._b_hid = wp.array(packed.b_hid, dtype=wp.float32, device=self._dev)
            self._b_out = wp.array(packed.b_out, dtype=wp.float32, device=self._dev)
            self._in = FlatBuffer(self._dev, wp.float32, staged=True)
            self._out = FlatBuffer(self._dev, wp.float32, staged=True)
            self._outi = FlatBuffer(self._dev, wp.int32, staged=True)
            self._part_d = FlatBuffer(self._dev, wp.float32, staged=False)
            self._part_i = FlatBuffer(self._dev, wp.int32, staged=False)
            self._dummy_i2 = wp.zeros((1, 1), dtype=wp.int32, device=self._dev)
            self._dummy_f2 = wp.zeros((1, 1), dtype=wp.float32, device=self._dev)
            self._dummy_f3 = wp.zeros((1, 1, 1), dtype=wp.float32, device=self._dev)
            self._events = (
                (wp.Event(self._dev, enable_timing=True), wp.Event(self._dev, enable_timing=True))
                if self.is_cuda and self.config.timing
                else None
            )
        # link selections on the device, least recently used dropped beyond plan_cache (a plan's
        # recorded launches keep the arrays they were built with: Launch.fwd_args, _Plan.keep)
        self._links_dev: OrderedDict[tuple[int, ...], wp.array] = OrderedDict()
        self._plans: OrderedDict = OrderedDict()
        self._lock = threading.Lock() if self.is_cuda else _CPU_LAUNCH_LOCK
        self.last_timing: Timing | None = None
        self.graph_replays = 0

    # ------------------------------------------------------------------------------- public API
    def pairs(self, q, y, radii=None, gradients: bool = False, links=None):
        """Γ for pairs (q[n], y[n]): dist (N, K) m, grad (N, K, dof) m/rad or None."""
        q = validate.array(q, "q", (None, self.dof), np.float32)
        n = len(q)
        y = validate.array(y, "y", (n, 3), np.float32)
        self._check_points(y)
        r = self._radii(radii, n)
        lk = self._links(links)
        gradients = _flag(gradients, "gradients")
        self._check_pairs(n, "pairs: N")
        K = len(lk)
        if n == 0:
            return np.zeros((0, K), np.float32), (np.zeros((0, K, self.dof), np.float32) if gradients else None)
        with self._lock:
            plan = self._plan(("pairs", n, gradients, lk), lambda: self._build_dense(MODE_PAIRS, n, n, gradients, lk))
            self._stage_inputs(q, y, r)
            self._execute(plan)
            return self._read_dense(n, K, gradients)

    def grid(self, q, y, radii=None, gradients: bool = False, links=None):
        """Γ for every configuration × point: dist (B, P, K) m, grad (B, P, K, dof) m/rad or None."""
        q = validate.array(q, "q", (None, self.dof), np.float32)
        y = validate.array(y, "y", (None, 3), np.float32)
        self._check_points(y)
        B, P = len(q), len(y)
        r = self._radii(radii, P)
        lk = self._links(links)
        gradients = _flag(gradients, "gradients")
        self._check_pairs(B * P, f"grid: B·P = {B}·{P}")
        K = len(lk)
        if B * P == 0:
            d = np.zeros((B, P, K), np.float32)
            return d, (np.zeros((B, P, K, self.dof), np.float32) if gradients else None)
        with self._lock:
            plan = self._plan(("grid", B, P, gradients, lk), lambda: self._build_dense(MODE_GRID, B, P, gradients, lk))
            self._stage_inputs(q, y, r)
            self._execute(plan)
            d, g = self._read_dense(B * P, K, gradients)
        return d.reshape(B, P, K), (g.reshape(B, P, K, self.dof) if gradients else None)

    def min(self, q, y, radii=None, gradients: bool = False, links=None, argmin: bool = True):
        """Per configuration and link, the closest point: dist (B, K) m = min_p Γ_k(q_b, y_p) − r_p,
        argmin (B, K) int32 (lowest index on ties; None with ``argmin=False``, which saves its
        copy), grad (B, K, dof) m/rad at the arg-min or None."""
        q = validate.array(q, "q", (None, self.dof), np.float32)
        y = validate.array(y, "y", (None, 3), np.float32)
        self._check_points(y)
        B, P = len(q), len(y)
        if P == 0:
            raise ValidationError("y: min needs at least one point, got shape (0, 3)")
        r = self._radii(radii, P)
        lk = self._links(links)
        gradients = _flag(gradients, "gradients")
        self._check_pairs(B * P, f"min: B·P = {B}·{P}")
        K = len(lk)
        argmin = _flag(argmin, "argmin")
        if B == 0:
            g = np.zeros((0, K, self.dof), np.float32) if gradients else None
            return np.zeros((0, K), np.float32), (np.zeros((0, K), np.int32) if argmin else None), g
        with self._lock:
            plan = self._plan(("min", B, P, gradients, lk), lambda: self._build_min(B, P, gradients, lk))
            self._stage_inputs(q, y, r)
            self._execute(plan)
            d = np.array(self._out.host_view(0, B * K)).reshape(B, K)
            g = None
            if gradients:
                g = np.array(self._out.host_view(_align(B * K), B * K * self.dof)).reshape(B, K, self.dof)
            a = np.array(self._outi.host_view(0, B * K)).reshape(B, K) if argmin else None
        return d, a, g

    def min_runs_dense(self, B: int, P: int, K: int, gradients: bool) -> bool:
        """Whether ``min`` with B configurations, P points and K links runs as one dense launch
        (grid with Jacobians + on-device reduction): with gradients, when that evaluates fewer
        rows — P·(1+dof) against min mode's P forward + K·(1+dof) at the arg-mins, i.e. fewer
        points than links (a handful of spheres) — when B·P ≤ ``min_dense_max_pairs``, or on
        CUDA when the cost model estimates it faster (:func:`dense_min_is_faster`: 1 × 1k runs as
        one wave of 125 blocks instead of two dependent waves)."""
        if not gradients:
            return False
        t1 = 1 + self.dof
        if P * t1 < P + K * t1 or B * P <= self.config.min_dense_max_pairs:
            return True
        return self.is_cuda and dense_min_is_faster(B, P, K, self.dof, self._layouts.values(), self._dev.sm_count)

    def _variants(self) -> list:
        """Every fused-kernel variant this engine may launch (each layout, with and without
        tangents, and on the CPU each thread's copy)."""
        return [self._kernel(l, t, c) for l in self._layouts.values() for t in (0, self.dof) if l.holds(t)
                for c in range(self.cpu_threads)]  # fmt: skip

    def kernel_modules(self) -> list:
        """The Warp modules of every fused-kernel variant this engine may launch."""
        return [k.module for k in self._variants()]

    def warmup(self, max_workers: int | None = None) -> float:
        """Compile (in parallel) and load every kernel variant, then run one tiny call per mode;
        returns the seconds taken. Warp caches the binaries on disk, so later starts are fast; a
        server calls this before it declares itself ready."""
        t0 = time.perf_counter()
        workers = max_workers if max_workers is not None else min(os.cpu_count() or 1, 8)
        by_block: dict[int, list] = {}  # (the simt variants' thread counts differ by rows and tangents)
        for k in self._variants():
            by_block.setdefault(k.module.options["block_dim"], []).append(k.module)
        for block_dim, modules in by_block.items():
            wp.force_load(device=self._dev, modules=modules, block_dim=block_dim, max_workers=workers)
        q = np.zeros((1, self.dof), np.float32)
        y = np.zeros((1, 3), np.float32)
        self.pairs(q, y, gradients=False)
        self.pairs(q, y, gradients=True)
        self.min(q, y, gradients=True)
        return time.perf_counter() - t0

    def describe(self) -> dict:
        """What a status query reports: model, device, precision, variants, memory, graph use."""
        return dict(
            model_id=self.model_id,
            device=self.device,
            device_name=self.device_name,
            precision=self.precision,
            cpu_threads=self.cpu_threads,
            kernel_variants=self.kernel_variants,
            allocated_bytes=self.allocated_bytes,
            cached_plans=len(self._plans),
            graph_replays=self.graph_replays,
        )

    @property
    def allocated_bytes(self) -> int:
        """Bytes of device memory held by the call buffers (they grow, never shrink)."""
        bufs = (self._in, self._out, self._outi, self._part_d, self._part_i)
        return sum(b.capacity * 4 for b in bufs)

    @property
    def kernel_variants(self) -> list[str]:
        """Names of the fused-kernel variants (precision, tangents, rows, chunks, threads; not the
        CPU threads' copies)."""
        return [self._kernel(l, t).key for l in self._layouts.values() for t in (0, self.dof) if l.holds(t)]

    def _kernel(self, layout: KernelLayout, tangents: int, copy: int = 0):
        return variant_kernel(layout, tangents, self.precision, self.config, self.is_cuda, copy)

    # ------------------------------------------------------------------------------ validation
    def _radii(self, radii, n: int) -> np.ndarray | None:
        if radii is None:
            return None
        r = validate.array(radii, "radii", (n,), np.float32)
        if np.any(r < 0):
            i = int(np.argmax(r < 0))
            raise ValidationError(f"radii: expected values ≥ 0 m, got {r[i]} at index {i}")
        return r

    def _links(self, links) -> tuple[int, ...]:
        if links is None:
            return tuple(range(self.n_links))
        if isinstance(links, (str, bytes)) or not isinstance(links, (Sequence, np.ndarray)):
            raise ValidationError(f"links: expected a list of output indices, got {links!r}")
        arr = np.asarray(links)
        if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
            raise ValidationError(
                f"links: expected a non-empty list of integers in [0, {self.n_links}), got {list(links)!r}"
            )
        bad = [int(v) for v in arr if not 0 <= v < self.n_links]
        if bad:
            raise ValidationError(f"links: indices {bad} outside [0, {self.n_links})")
        if len(set(arr.tolist())) != arr.size:
            raise ValidationError(f"links: duplicate indices in {arr.tolist()}")
        return tuple(int(v) for v in arr)

    def _check_points(self, y: np.ndarray) -> None:
        if y.size and float(np.abs(y).max()) > self._point_limit:
            raise ValidationError(
                f"y: coordinates beyond ±{self._point_limit:g} m are outside what precision {self.precision} "
                f"represents (max |y| = {float(np.abs(y).max()):.3g} m)"
            )

    def _check_pairs(self, n: int, what: str) -> None:
        if n > self.config.max_pairs:
            raise ValidationError(f"{what} = {n} pairs exceeds the engine's max_pairs {self.config.max_pairs}")

    @staticmethod
    def _resolve_device(device: str) -> str:
        """``"auto"`` → ``cuda:0`` when Warp sees a GPU, else ``cpu``; ``"cuda"`` → ``cuda:0``."""
        if device == "auto":
            return "cuda:0" if wp.is_cuda_available() else "cpu"
        if not isinstance(device, str) or not (
            device == "cpu" or device == "cuda" or (device.startswith("cuda:") and device[5:].isdigit())
        ):
            raise ConfigError(f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
        if device.startswith("cuda"):
            if not wp.is_cuda_available():
                raise ConfigError(f"device: {device!r} requested but no CUDA device is available")
            ordinal = 0 if device == "cuda" else int(device[5:])
            if ordinal >= wp.get_cuda_device_count():
                raise ConfigError(f"device: {device!r}, but only {wp.get_cuda_device_count()} CUDA device(s)")
            return f"cuda:{ordinal}"
        return "cpu"

    # ------------------------------------------------------------------------------ plans
    def _plan(self, key, build) -> _Plan:
        plan = self._plans.get(key)
        if plan is None:
            plan = build()
            self._plans[key] = plan
            while len(self._plans) > self.config.plan_cache:
                self._plans.popitem(last=False)
        else:
            self._plans.move_to_end(key)
        return plan

    def _layout(self, tangents: int, blocks_of) -> KernelLayout:
        """On CUDA the layout of least estimated time: waves (blocks / SMs, rounded up) × the time
        of one block, modelled as rows + :data:`BLOCK_FIXED_ROWS`; CPU: the only one."""
        layouts = [lay for lay in self._layouts.values() if lay.holds(tangents)]
        if not self.is_cuda:
            return layouts[0]
        return choose_layout(layouts, blocks_of, self._dev.sm_count)[0]

    def _reserve(self, n_in: int, n_out: int, n_outi: int = 0, n_part: int = 0) -> None:
        moved = self._in.reserve(n_in) | self._out.reserve(n_out) | self._outi.reserve(n_outi)
        moved |= self._part_d.reserve(n_part) | self._part_i.reserve(n_part)
        if moved:  # every recorded launch points at the old storage
            self._plans.clear()

    def _inputs(self, nq: int, ny: int):
        """Views of the packed input buffer [q | y | radii] (each 16-element aligned)."""
        oy, orad = self._in_offsets_for(nq, ny)
        return self._in.view(0, (nq, self.dof)), self._in.view(oy, (ny, 3)), self._in.view(orad, (ny,))

    def _links_array(self, lk: tuple[int, ...]) -> wp.array:
        arr = self._links_dev.get(lk)
        if arr is None:
            arr = wp.array(np.asarray(lk, np.int32), dtype=wp.int32, device=self._dev)
            self._links_dev[lk] = arr
            while len(self._links_dev) > self.config.plan_cache:
                self._links_dev.popitem(last=False)
        else:
            self._links_dev.move_to_end(lk)
        return arr

    def _launch(self, layout: KernelLayout, tangents: int, blocks: int, args: list):
        """The fused kernel over ``blocks`` blocks. The mma and simt kernels take the first
        block's index as a last argument, so on the CPU (cpu_threads > 1: simt) the launch is one
        per range of blocks, each of its own kernel copy, run at once on up to
        :attr:`cpu_threads` threads, each given at least ``cpu_min_blocks`` blocks (:class:`_Split`)."""
        offset = self.kernel in ("mma", "simt")  # (native.snippet_kernel's blk0)
        ranges = split_ranges(blocks, min(self.cpu_threads, blocks // self.config.cpu_min_blocks)) or [(0, 0)]
        cmds = []
        for c, (a, b) in enumerate(ranges):
            kernel = self._kernel(layout, tangents, c)
            cmds.append(wp.launch_tiled(kernel, dim=(b - a,), inputs=[*args, a] if offset else args,
                                        block_dim=kernel.module.options["block_dim"], device=self._dev,
                                        record_cmd=True))  # fmt: skip
        return cmds[0] if len(cmds) == 1 else _Split(cmds)

    def _weights_args(self):
        if self.kernel in ("mma", "simt"):
            return [self._w_frag, self._w_frag_lo, self._b_hid, self._b_out]
        return [self._w_rows, self._w_x, self._w_out, self._w_rows_lo, self._w_out_lo, self._b_hid, self._b_out]

    def _build_dense(self, mode: int, nq: int, ny: int, gradients: bool, lk: tuple[int, ...]) -> _Plan:
        """pairs (nq = ny = N) or grid (nq = B, ny = P)."""
        n = nq if mode == MODE_PAIRS else nq * ny
        K, T = len(lk), (self.dof if gradients else 0)
        n_in = _align(nq * self.dof) + _align(ny * 3) + _align(ny)
        n_out = _align(n * K) + (n * K * self.dof if gradients else 0)
        self._reserve(n_in, n_out)
        qv, yv, rv = self._inputs(nq, ny)
        lay = self._layout(T, lambda l: -(-n // l.pairs(T)))
        S = lay.pairs(T)
        out_d = self._out.view(0, (n, K))
        out_g = self._out.view(_align(n * K), (n, K, self.dof)) if gradients else self._dummy_f3
        links = self._links_array(lk)
        args = [qv, yv, rv, *self._weights_args(), links, self._dummy_i2,
                mode, n, ny, 0, 0, out_d, out_g, self._dummy_f2, self._dummy_i2]  # fmt: skip
        launch = self._launch(lay, T, -(-n // S), args)
        return _Plan([launch], n_in, n_out, 0, keep=(links,))

    def _build_min(self, B: int, P: int, gradients: bool, lk: tuple[int, ...]) -> _Plan:
        K = len(lk)
        if self.min_runs_dense(B, P, K, gradients):
            return self._build_min_dense(B, P, lk)
        lay_f = self._layout(0, lambda l: min_blocks(B, P, l.rows)[0])
        blocks, C, G = min_blocks(B, P, lay_f.rows)
        n_in = _align(B * self.dof) + _align(P * 3) + _align(P)
        n_out = _align(B * K) + (B * K * self.dof if gradients else 0)
        self._reserve(n_in, n_out, B * K, B * C * K)
        qv, yv, rv = self._inputs(B, P)
        links = self._links_array(lk)
        part_d = self._part_d.view(0, (B * C, K))
        part_i = self._part_i.view(0, (B * C, K))
        out_d = self._out.view(0, (B, K))
        out_i = self._outi.view(0, (B, K))
        fwd = [qv, yv, rv, *self._weights_args(), links, self._dummy_i2,
               MODE_MIN_PARTIAL, B, P, C, G, self._dummy_f2, self._dummy_f3, part_d, part_i]  # fmt: skip
        launches = [
            self._launch(lay_f, 0, blocks, fwd),
            wp.launch(min_finish, dim=(B, K), inputs=[part_d, part_i, C, out_d, out_i], device=self._dev,
                      record_cmd=True),  # fmt: skip
        ]
        if gradients:
            T = self.dof
            n = B * K
            lay_g = self._layout(T, lambda l: -(-n // l.pairs(T)))
            S = lay_g.pairs(T)
            out_g = self._out.view(_align(B * K), (B, K, self.dof))
            jac = [qv, yv, rv, *self._weights_args(), links, out_i,
                   MODE_MIN_GRAD, n, P, 0, 0, self._dummy_f2, out_g, self._dummy_f2, self._dummy_i2]  # fmt: skip
            launches.append(self._launch(lay_g, T, -(-n // S), jac))
        return _Plan(launches, n_in, n_out, B * K, keep=(links,))

    def _build_min_dense(self, B: int, P: int, lk: tuple[int, ...]) -> _Plan:
        """min with gradients as grid (all B·P pairs, Jacobians included) + :func:`dense_min`."""
        K, T, n = len(lk), self.dof, B * P
        n_in = _align(B * self.dof) + _align(P * 3) + _align(P)
        n_out = _align(B * K) + B * K * self.dof
        scratch = _align(n * K) + n * K * self.dof
        self._reserve(n_in, n_out, B * K, scratch)
        qv, yv, rv = self._inputs(B, P)
        links = self._links_array(lk)
        dense_d = self._part_d.view(0, (n, K))
        dense_g = self._part_d.view(_align(n * K), (n, K, self.dof))
        lay = self._layout(T, lambda l: -(-n // l.pairs(T)))
        S = lay.pairs(T)
        args = [qv, yv, rv, *self._weights_args(), links, self._dummy_i2,
                MODE_GRID, n, P, 0, 0, dense_d, dense_g, self._dummy_f2, self._dummy_i2]  # fmt: skip
        out_d = self._out.view(0, (B, K))
        out_g = self._out.view(_align(B * K), (B, K, self.dof))
        out_i = self._outi.view(0, (B, K))
        launches = [
            self._launch(lay, T, -(-n // S), args),
            wp.launch_tiled(dense_min, dim=(B, K), inputs=[dense_d, dense_g, P, 1, out_d, out_i, out_g],
                            block_dim=REDUCE_BLOCK if self.is_cuda else 1, device=self._dev, record_cmd=True),  # fmt: skip
        ]
        return _Plan(launches, n_in, n_out, B * K, keep=(links,))

    # ------------------------------------------------------------------------------ execution
    def _stage_inputs(self, q: np.ndarray, y: np.ndarray, r: np.ndarray | None) -> None:
        oy, orad = self._in_offsets_for(len(q), len(y))
        h = self._in
        h.host_view(0, q.size)[:] = q.reshape(-1)
        h.host_view(oy, y.size)[:] = y.reshape(-1)
        if r is None:
            h.host_view(orad, len(y))[:] = 0.0
        else:
            h.host_view(orad, len(y))[:] = r

    def _in_offsets_for(self, nq: int, ny: int) -> tuple[int, int]:
        oy = _align(nq * self.dof)
        return oy, oy + _align(ny * 3)

    def _execute(self, plan: _Plan) -> None:
        t0 = time.perf_counter()
        plan.uses += 1
        use_graph = self.is_cuda and self.config.cuda_graphs
        if use_graph and plan.graph is None and plan.uses >= self.config.graph_after:
            plan.graph = self._capture(plan)
        with wp.ScopedDevice(self._dev):
            if plan.graph is not None and self._events is None:
                # One replay: the upload, the kernels and the downloads were captured together.
                tk = time.perf_counter()
                wp.capture_launch(plan.graph)
                self.graph_replays += 1
                wp.synchronize_device(self._dev)
                self.last_timing = Timing((time.perf_counter() - tk) * 1e3, (time.perf_counter() - t0) * 1e3, False)
                return
            self._in.upload(plan.n_in)
            if self._events is not None:
                wp.record_event(self._events[0])
            tk = time.perf_counter()
            if plan.graph is not None:
                wp.capture_launch(plan.graph)
                self.graph_replays += 1
            else:
                for cmd in plan.launches:
                    cmd.launch()
            if self._events is not None:
                wp.record_event(self._events[1])
            if not self.is_cuda:
                wp.synchronize_device(self._dev)
            tk = time.perf_counter() - tk
            self._download(plan)
            wp.synchronize_device(self._dev)
        if self._events is not None:
            kernel_ms = wp.get_event_elapsed_time(self._events[0], self._events[1])
        else:
            kernel_ms = tk * 1e3
        self.last_timing = Timing(kernel_ms, (time.perf_counter() - t0) * 1e3, self._events is not None)

    def _download(self, plan: _Plan) -> None:
        self._out.download(plan.n_out)
        if plan.n_outi:
            self._outi.download(plan.n_outi)

    def _capture(self, plan: _Plan):
        """The plan's launches as a CUDA graph; without GPU-event timing, with the input upload
        before them and the result downloads after (pinned staging buffers: capturable copies),
        so a replay is one driver call. Buffers that move (``_reserve``) drop every plan."""
        copies = self._events is None
        with wp.ScopedDevice(self._dev):
            wp.capture_begin(device=self._dev)
            try:
                if copies:
                    self._in.upload(plan.n_in)
                for cmd in plan.launches:
                    cmd.launch()
                if copies:
                    self._download(plan)
            finally:
                graph = wp.capture_end(device=self._dev)
        return graph

    def _read_dense(self, n: int, K: int, gradients: bool):
        d = np.array(self._out.host_view(0, n * K)).reshape(n, K)
        g = None
        if gradients:
            g = np.array(self._out.host_view(_align(n * K), n * K * self.dof)).reshape(n, K, self.dof)
        return d, g


def _flag(v, name: str) -> bool:
    if not isinstance(v, (bool, np.bool_)):
        raise ValidationError(f"{name}: expected True or False, got {v!r}")
    return bool(v)


def _rounded(a: np.ndarray, dtype) -> np.ndarray:
    """``a`` (float32) rounded to ``dtype`` the way Warp stores it (nearest even), as float32."""
    bf16 = dtype == wp.bfloat16
    return bits_value(half_bits(a, bf16), bf16).reshape(a.shape)


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "cpu"
