"""The fused Warp kernels (services/idf_server) against the float64 torch reference.

Every test runs once per Warp device (CPU always; CUDA when present), so CPU CI covers the GPU code
path. Tolerances (fp32):

* distances: |Γ − Γ_ref| ≤ 1e-5 m;
* gradients: |∂Γ/∂q − ref| ≤ 1e-4 · max(|ref|, 0.05 m/rad), element-wise, over the pairs whose
  ReLU pattern is numerically determined: a ReLU network's Jacobian jumps where a hidden
  pre-activation crosses 0, so pairs with any |pre-activation| < 2e-5 (float64) are left out —
  both one-sided derivatives are right there; the test reports how many (≈1-2 %).
"""

from __future__ import annotations

import dataclasses
import gc
import itertools
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from idf.errors import ConfigError, IdfError, ModelFormatError, ValidationError
from idf.model.torch_model import reference
from idf.model.weights import Architecture, IdfWeights, load_weights
from services.idf_server.engine import EngineConfig, IdfEngine
from services.idf_server.server import DEFAULT_MODEL
from services.idf_server.kernels import EPILOGUES
from services.idf_server.kernels.mma import MMA_PRECISIONS, fragments, mma_layout_for, pack_mma

wp.config.log_level = wp.LOG_WARNING

DIST_TOL = 1e-5  # m
GRAD_RTOL = 1e-4
GRAD_FLOOR = 0.05  # m/rad
RELU_MARGIN = 2e-5

DEVICES = ["cpu"] + (["cuda"] if wp.is_cuda_available() else [])


@pytest.fixture(scope="module")
def weights() -> IdfWeights:
    return IdfWeights.random(seed=3)


# Kernel designs under test: each epilogue with whole-K weight tiles, and K-split ("wide") tiles:
# full-width products accumulated over 64-row weight tiles (layer), 64 × 64 tiles (chunk).
DESIGNS = {e: dict(epilogue=e) for e in EPILOGUES} | {
    "layer-wide": dict(epilogue="layer", n_chunk_cpu=256, k_split_cpu=64, n_chunk_cuda=256, k_split_cuda=32),
    "chunk-k64": dict(epilogue="chunk", n_chunk_cpu=64, k_split_cpu=64, n_chunk_cuda=64, k_split_cuda=64),
    # the warp-level MMA kernel in its compensated precision, held to the fp32 criteria (on the CPU
    # its scalar branch: the fragment packing, features, masks and result stages)
    "mma-fp16x3": dict(kernel="mma", precision="fp16x3"),
    # the register-blocked fp32 SIMT kernel (on the CPU its scalar branch: packing, row order,
    # masks and result stages)
    "simt": dict(kernel="simt"),
}


@pytest.fixture(scope="module", params=[(d, e) for d in DEVICES for e in DESIGNS], ids=lambda p: f"{p[0]}-{p[1]}")
def engine(request, weights) -> IdfEngine:
    device, design = request.param
    kw = dict(DESIGNS[design])
    precision = kw.pop("precision", "fp32")
    return IdfEngine(weights, device=device, precision=precision, config=EngineConfig(**kw))


def sample(rng, n: int, dof: int = 7):
    q = rng.uniform(-2.6, 2.6, (n, dof))
    y = rng.uniform(-1.0, 1.0, (n, 3))
    return q, y


def relu_margin(w: IdfWeights, q: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smallest |hidden pre-activation| per pair (float64)."""
    x = w.features(np.asarray(q, np.float64), np.asarray(y, np.float64))
    h, margin = x, np.full(len(x), np.inf)
    for i, (W, b) in enumerate(zip(w.weights[:-1], w.biases[:-1])):
        inp = np.concatenate([h, x], -1) if i == w.arch.skip_layer else h
        z = inp @ W.T.astype(np.float64) + b
        margin = np.minimum(margin, np.abs(z).min(-1))
        h = np.maximum(z, 0.0)
    return margin


def assert_dist(d, ref):
    err = np.abs(d - ref).max() if d.size else 0.0
    assert err <= DIST_TOL, f"distance error {err:.3g} m > {DIST_TOL} m"


def assert_grad(g, ref, keep):
    """Element-wise relative check on the pairs selected by ``keep`` (leading axis), which must
    be most of them (a check on a near-empty selection would prove nothing)."""
    assert np.mean(keep) >= 0.8, f"only {np.mean(keep):.0%} of the pairs away from ReLU kinks"
    g, ref = g[keep], ref[keep]
    tol = GRAD_RTOL * np.maximum(np.abs(ref), GRAD_FLOOR)
    worst = np.max(np.abs(g - ref) / tol) if g.size else 0.0
    assert worst <= 1.0, f"gradient error {worst:.3g}× the tolerance"


# ------------------------------------------------------------------------------------- pairs
@pytest.mark.parametrize("n", [1, 7, 33])
def test_pairs_match_reference(engine, weights, n):
    rng = np.random.default_rng(n)
    q, y = sample(rng, n)
    r = rng.uniform(0.0, 0.1, n)
    d, g = engine.pairs(q, y, r, gradients=True)
    rd, rg = reference(weights, q, y)
    assert d.dtype == np.float32 and d.shape == (n, 9) and g.shape == (n, 9, 7)
    assert_dist(d, rd - r[:, None])
    keep = relu_margin(weights, q, y) > RELU_MARGIN
    assert keep.sum() >= 0.8 * n
    assert_grad(g, rg, keep)


def test_pairs_links_subset_without_gradients(engine, weights):
    rng = np.random.default_rng(11)
    q, y = sample(rng, 13)
    links = [8, 0, 3]
    d, g = engine.pairs(q.astype(np.float32), y.astype(np.float32), gradients=False, links=links)
    assert g is None and d.shape == (13, 3)
    assert_dist(d, reference(weights, q.astype(np.float32), y.astype(np.float32))[0][:, links])


def test_gradients_match_finite_differences(engine, weights):
    """Independent of torch: central differences of the float64 numpy forward."""
    rng = np.random.default_rng(5)
    q, y = sample(rng, 8)
    keep = relu_margin(weights, q, y) > 1e-4  # the FD step (1e-6 rad) must not cross a ReLU kink
    _, g = engine.pairs(q, y, gradients=True)
    eps = 1e-6
    fd = np.stack(
        [
            (weights.forward(q + eps * e, y) - weights.forward(q - eps * e, y)) / (2 * eps)
            for e in np.eye(7)
        ],
        axis=-1,
    )
    assert keep.any()
    np.testing.assert_allclose(g[keep], fd[keep], atol=2e-5)


# ------------------------------------------------------------------------------------- grid
def test_grid_matches_reference(engine, weights):
    rng = np.random.default_rng(2)
    B, P, links = 3, 13, [5, 1, 8, 2]
    q, _ = sample(rng, B)
    y = rng.uniform(-1, 1, (P, 3))
    r = rng.uniform(0, 0.05, P)
    d, g = engine.grid(q, y, r, gradients=True, links=links)
    assert d.shape == (B, P, 4) and g.shape == (B, P, 4, 7)
    qq, yy = np.repeat(q, P, 0), np.tile(y, (B, 1))
    rd, rg = reference(weights, qq, yy)
    assert_dist(d.reshape(B * P, 4), rd[:, links] - np.tile(r, B)[:, None])
    assert_grad(g.reshape(B * P, 4, 7), rg[:, links], relu_margin(weights, qq, yy) > RELU_MARGIN)


# ------------------------------------------------------------------------------------- min
@pytest.mark.parametrize("B,P", [(1, 1), (2, 70), (3, 33), (70, 2), (9, 20)])
@pytest.mark.parametrize("dense", [False, True], ids=["min", "dense"])
def test_min_matches_brute_force(engine, weights, B, P, dense):
    if dense:  # the same engine, min with gradients as one dense launch + on-device reduction
        engine = IdfEngine(weights, device=engine.device, precision=engine.precision,
                           config=dataclasses.replace(engine.config, min_dense_max_pairs=10**6))
    rng = np.random.default_rng(B * 100 + P)
    q, _ = sample(rng, B)
    y = rng.uniform(-1, 1, (P, 3))
    r = rng.uniform(0, 0.1, P)
    d, a, g = engine.min(q, y, r, gradients=True)
    assert d.shape == (B, 9) and a.shape == (B, 9) and a.dtype == np.int32 and g.shape == (B, 9, 7)
    qq, yy = np.repeat(q, P, 0), np.tile(y, (B, 1))
    rd, rg = reference(weights, qq, yy)
    rd = rd.reshape(B, P, 9) - r[None, :, None]
    assert_dist(d, rd.min(1))
    # the chosen point is a minimizer (up to the distance tolerance: near-ties may pick either)
    chosen = np.take_along_axis(rd, a[:, None, :].astype(np.int64), 1)[:, 0]
    assert np.all(chosen - rd.min(1) <= DIST_TOL) and np.all((0 <= a) & (a < P))
    # gradient is the reference Jacobian row at (q_b, y_argmin) for each link
    rg = rg.reshape(B, P, 9, 7)
    g_ref = np.stack([[rg[b, a[b, k], k] for k in range(9)] for b in range(B)])
    keep = relu_margin(weights, qq, yy).reshape(B, P)
    keep = np.stack([[keep[b, a[b, k]] > RELU_MARGIN for k in range(9)] for b in range(B)])
    tol = GRAD_RTOL * np.maximum(np.abs(g_ref), GRAD_FLOOR)
    assert np.mean(keep) >= 0.8, f"only {np.mean(keep):.0%} of the arg-min pairs away from ReLU kinks"
    assert np.all((np.abs(g - g_ref) <= tol) | ~keep[..., None])
    # without gradients min mode always runs (small P: several configurations packed per tile)
    d0, a0, g0 = engine.min(q, y, r, gradients=False)
    assert g0 is None
    assert_dist(d0, rd.min(1))
    chosen = np.take_along_axis(rd, a0[:, None, :].astype(np.int64), 1)[:, 0]
    assert np.all(chosen - rd.min(1) <= DIST_TOL)


def test_min_links_subset_without_gradients_matches_grid(engine):
    rng = np.random.default_rng(9)
    q, _ = sample(rng, 2)
    y = rng.uniform(-1, 1, (45, 3))
    r = rng.uniform(0, 0.1, 45)
    links = [7, 2]
    d, a, g = engine.min(q, y, r, gradients=False, links=links)
    dg, _ = engine.grid(q, y, r, links=links)
    assert g is None
    np.testing.assert_allclose(d, dg.min(1), atol=DIST_TOL)
    np.testing.assert_array_equal(a, dg.argmin(1))
    # argmin=False (a query that omits it): the same distances and gradients, no arg-min
    for gradients in (False, True):
        d1, a1, g1 = engine.min(q, y, r, gradients=gradients, links=links)
        d2, a2, g2 = engine.min(q, y, r, gradients=gradients, links=links, argmin=False)
        assert a2 is None and a1 is not None
        np.testing.assert_array_equal(d1, d2)
        if gradients:
            np.testing.assert_array_equal(g1, g2)
    with pytest.raises(ValidationError, match="argmin"):
        engine.min(q, y, r, argmin="no")


# ------------------------------------------------------------------------------ edge cases
def test_empty_batches(engine):
    d, g = engine.pairs(np.zeros((0, 7)), np.zeros((0, 3)), gradients=True)
    assert d.shape == (0, 9) and g.shape == (0, 9, 7)
    d, g = engine.grid(np.zeros((2, 7)), np.zeros((0, 3)), links=[1])
    assert d.shape == (2, 0, 1) and g is None
    d, a, g = engine.min(np.zeros((0, 7)), np.zeros((4, 3)), gradients=True)
    assert d.shape == a.shape == (0, 9) and g.shape == (0, 9, 7)


def test_repeated_shapes_allocate_nothing(engine):
    rng = np.random.default_rng(4)
    q, y = sample(rng, 20)
    first = engine.pairs(q, y, gradients=True)
    held = engine.allocated_bytes
    again = engine.pairs(q, y, gradients=True)
    engine.pairs(q[:5], y[:5], gradients=True)  # smaller: fits the same buffers
    assert engine.allocated_bytes == held
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    assert engine.last_timing is not None and engine.last_timing.kernel_ms > 0
    if engine.is_cuda:  # the repeated signature was captured into a CUDA graph and replayed
        assert engine.graph_replays > 0


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda e: e.pairs(np.zeros((3, 6)), np.zeros((3, 3))), "q: expected shape"),
        (lambda e: e.pairs(np.zeros((3, 7)), np.zeros((2, 3))), "y: expected shape"),
        (lambda e: e.pairs(np.zeros((1, 7)), [[0.0, np.nan, 0.0]]), "y: expected finite"),
        (lambda e: e.pairs(np.full((1, 7), np.inf), np.zeros((1, 3))), "q: expected finite"),
        (lambda e: e.pairs(np.zeros((2, 7)), np.zeros((2, 3)), radii=[0.1]), "radii: expected shape"),
        (lambda e: e.grid(np.zeros((2, 7)), np.zeros((2, 3)), radii=[0.1, -0.2]), "radii: expected values ≥ 0"),
        (lambda e: e.min(np.zeros((1, 7)), np.zeros((0, 3))), "y: min needs at least one point"),
        (lambda e: e.pairs(np.zeros((1, 7)), np.zeros((1, 3)), links=[9]), r"links: indices \[9\]"),
        (lambda e: e.pairs(np.zeros((1, 7)), np.zeros((1, 3)), links=[1, 1]), "links: duplicate"),
        (lambda e: e.pairs(np.zeros((1, 7)), np.zeros((1, 3)), links=[]), "links: expected a non-empty"),
        (lambda e: e.pairs(np.zeros((1, 7)), np.zeros((1, 3)), links=[0.5]), "links: expected a non-empty"),
        (lambda e: e.pairs(np.zeros((1, 7)), np.zeros((1, 3)), links="hand"), "links: expected a list"),
        (lambda e: e.pairs(np.zeros((1, 7)), np.zeros((1, 3)), gradients="yes"), "gradients: expected True"),
        (lambda e: e.pairs(np.array([["a"] * 7]), np.zeros((1, 3))), "q: expected a numeric array"),
    ],
)
def test_bad_input_is_a_validation_error(engine, call, match):
    with pytest.raises(ValidationError, match=match):
        call(engine)


def test_oversized_request_is_refused(weights):
    eng = IdfEngine(weights, config=EngineConfig(max_pairs=100))
    with pytest.raises(ValidationError, match=r"min: B·P = 11·10 = 110 pairs exceeds the engine's max_pairs 100"):
        eng.min(np.zeros((11, 7)), np.zeros((10, 3)))


def test_bad_configuration_is_a_config_error(weights):
    with pytest.raises(ConfigError, match="precision: 'fp8' is not one of"):
        IdfEngine(weights, precision="fp8")
    with pytest.raises(ConfigError, match="device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got 'gpu0'"):
        IdfEngine(weights, device="gpu0")
    assert IdfEngine(weights, device="auto").device == ("cuda:0" if wp.is_cuda_available() else "cpu")
    if not wp.is_cuda_available():
        with pytest.raises(ConfigError, match="no CUDA device is available"):
            IdfEngine(weights, device="cuda:0")
    with pytest.raises(ConfigError, match="needs .* B of tile memory"):
        IdfEngine(weights, config=EngineConfig(rows_cpu=512))
    with pytest.raises(ConfigError, match="rows_cpu: expected a multiple of 8"):
        EngineConfig(rows_cpu=12)
    unequal = Architecture(hidden=(256, 128, 256, 256, 256))
    with pytest.raises(ModelFormatError, match="hidden widths"):
        IdfEngine(IdfWeights.random(unequal, seed=0))
    assert issubclass(ConfigError, IdfError)


# ------------------------------------------------------------------------------ generality
@pytest.mark.parametrize("device,kernel", [(d, k) for d in DEVICES for k in ("tile", "mma", "simt")])
def test_other_architecture(device, kernel):
    """Another joint count, width, depth, skip layer and output count (the mma kernel in fp16x3,
    held to the fp32 criteria like the tile kernel in fp32)."""
    arch = Architecture(dof=6, hidden=(64, 64, 64, 64), skip_layer=2, outputs=5)
    w = IdfWeights.random(arch, seed=1)
    eng = IdfEngine(w, device=device, precision="fp16x3" if kernel == "mma" else "fp32",
                    config=EngineConfig(kernel=kernel))
    assert eng.kernel == kernel
    rng = np.random.default_rng(0)
    q, y = sample(rng, 9, dof=6)
    d, g = eng.pairs(q, y, gradients=True, links=[4, 0])
    rd, rg = reference(w, q, y)
    assert g.shape == (9, 2, 6)
    assert_dist(d, rd[:, [4, 0]])
    assert_grad(g, rg[:, [4, 0]], relu_margin(w, q, y) > RELU_MARGIN)


# ------------------------------------------------------------------------------ reduced precision
# Loose bounds for the untrained He-initialized model (|Γ| up to ~8, far larger than a trained
# model's metres); the accuracy cost on the trained model is measured by bench/check_gpu.py.
REDUCED = {
    "tf32": (1e-2, 0.05),
    "fp16": (2e-2, 0.08),
    "bf16": (0.15, 0.3),
    "fp16x2": (5e-3, 0.06),  # activations compensated, weights rounded
    "fp16x3": (2e-5, 1e-4),  # compensated: close to fp32
    "bf16x3": (5e-4, 0.03),
}
# The CPU's scalar branches (what CI runs), where the compensated types' errors are known: 3–5×
# the measured ones (fp16x3 tile 2.9e-6 / 6.4e-7, mma 5.0e-6 / 9.5e-7; bf16x3 4.3e-5 / 9.6e-6,
# 5.3e-5 / 1.0e-5), so a compensation that lost a term fails; tf32 is plain fp32 there (checked bit for bit)
REDUCED_CPU = REDUCED | {"tf32": (1e-5, 1e-5), "fp16x3": (2e-5, 5e-6), "bf16x3": (2e-4, 5e-5)}


@pytest.mark.parametrize("precision,kernel", [(p, "tile") for p in REDUCED] + [(p, "mma") for p in MMA_PRECISIONS])
def test_reduced_precision_accuracy(weights, precision, kernel):
    rng = np.random.default_rng(21)
    q, y = sample(rng, 33)
    eng = IdfEngine(weights, device=DEVICES[-1], precision=precision, config=EngineConfig(kernel=kernel))
    assert eng.kernel == kernel
    d, g = eng.pairs(q, y, gradients=True)
    rd, rg = reference(weights, q, y)
    cuda = eng.is_cuda
    dist_bound, grad_bound = (REDUCED if cuda else REDUCED_CPU)[precision]
    if precision == "tf32" and not cuda:  # no TF32 on the CPU: the fp32 kernel's results, bit for bit
        d32, g32 = IdfEngine(weights, device="cpu", precision="fp32", config=EngineConfig(kernel=kernel)).pairs(
            q, y, gradients=True)
        assert np.array_equal(d, d32) and np.array_equal(g, g32)
    dist_err = np.abs(d - rd).max()
    grad_rel = np.linalg.norm(g - rg) / np.linalg.norm(rg)  # relative Frobenius over the batch
    assert dist_err <= dist_bound, f"{precision}: distance error {dist_err:.3g}"
    assert grad_rel <= grad_bound, f"{precision}: gradient relative error {grad_rel:.3g}"


def test_engine_kernels_are_what_the_engine_launches(weights):
    """The ahead-of-time build (tools/device/aot.py) compiles engine_kernels(...): the same
    variants the engine uses, on CPU here (CUDA layouts need no device to be listed)."""
    from services.idf_server.selection import engine_kernels

    cfg = EngineConfig(epilogue="layer")
    eng = IdfEngine(weights, config=cfg)
    assert [k.key for k in engine_kernels(weights, "fp32", cfg, cuda=False)] == eng.kernel_variants
    cuda = engine_kernels(weights, "fp16", EngineConfig(rows_cuda_small=16, rows_cuda_large=128, n_chunk_cuda=32,
                                                        epilogue="chunk", kernel="tile"), cuda=True)  # fmt: skip
    assert len(cuda) == 4 and all("_cep" in k.key and k.module.options["block_dim"] == 256 for k in cuda)
    scalar = engine_kernels(weights, "fp32", EngineConfig(gemm_cuda="scalar"), cuda=True)
    assert all(k.key.endswith("_sgemm") and k.module.options["enable_mathdx_gemm"] is False for k in scalar)


def test_cuda_designs_fit_and_yield_to_overrides(weights):
    """Every precision's measured CUDA design fits an H100 block (checked without a device); an
    explicit other epilogue gets that epilogue's whole-K tiles; explicit tiles win."""
    from services.idf_server.kernels.mlp import PRECISIONS
    from services.idf_server.selection import CUDA_DESIGNS, cuda_design, engine_layouts

    assert set(CUDA_DESIGNS) == set(PRECISIONS)
    for prec in PRECISIONS:
        lays = engine_layouts(weights, prec, EngineConfig(kernel="tile"), cuda=True)
        epi, nc, ks, large = CUDA_DESIGNS[prec]
        assert sorted(lays) == [16, large] and all((l.epilogue, l.n_chunk, l.k_tile) == (epi, nc, ks or 256)
                                                    for l in lays.values())  # fmt: skip
    assert cuda_design("fp16", EngineConfig(epilogue="chunk")) == ("chunk", 32, 0, 128)
    assert cuda_design("fp32", EngineConfig(epilogue="layer", k_split_cuda=0, n_chunk_cuda=32)) == ("layer", 32, 0, 64)
    cpu = engine_layouts(weights, "fp32", EngineConfig(kernel="tile"), cuda=False)
    assert [(l.epilogue, l.k_split, l.block_dim) for l in cpu.values()] == [("chunk", 0, 1)]
    with pytest.raises(ConfigError, match="k_split_cuda"):
        EngineConfig(k_split_cuda=-1)
    with pytest.raises(ConfigError, match="k_split"):
        engine_layouts(weights, "fp32", EngineConfig(k_split_cuda=48), cuda=True)  # 256 % 48


def test_layout_and_dense_min_choices_follow_the_cost_model(weights):
    """The CUDA choices (no device needed): the H200 profile measured 1 000 pairs + ∂Γ/∂q at 206 µs
    with 64-row tiles (125 blocks, one wave on 132 SMs) and 527 µs with 16-row tiles (4 waves),
    while a 1 000-row forward wave is faster in 16-row tiles; min 1 × 1k then runs dense (one wave)
    rather than as two dependent waves, larger min batches as two waves."""
    from services.idf_server.selection import choose_layout, dense_min_is_faster, engine_layouts, min_blocks

    lays = engine_layouts(weights, "fp32", EngineConfig(), cuda=True).values()
    rows = lambda n, t1: (lambda l: -(-n // (l.rows // t1)))  # noqa: E731 - blocks of n samples
    assert choose_layout(lays, rows(1000, 8), 132)[0].rows == 64
    assert choose_layout(lays, lambda l: min_blocks(1, 1000, l.rows)[0], 132)[0].rows == 16
    assert choose_layout(lays, rows(1 << 20, 8), 132)[0].rows == 64 and choose_layout(lays, rows(1, 8), 132)[0].rows == 16
    assert dense_min_is_faster(1, 1000, 9, 7, lays, 132) and dense_min_is_faster(1, 100, 9, 7, lays, 132)
    assert not dense_min_is_faster(1, 10_000, 9, 7, lays, 132) and not dense_min_is_faster(1000, 1000, 9, 7, lays, 132)
    assert not dense_min_is_faster(1, 1000, 9, 7, lays, 8)  # a small GPU: dense would take many waves


def test_engine_overrides_parse_and_reject_bad_input(monkeypatch):
    cfg = EngineConfig.parse("rows_cuda_large=128, epilogue=layer, ablate=load+matmul, cuda_graphs=false")
    assert (cfg.rows_cuda_large, cfg.epilogue, cfg.ablate, cfg.cuda_graphs) == (128, "layer", ("load", "matmul"), False)
    monkeypatch.setenv("IDF_ENGINE", "rows_cpu=32")
    assert EngineConfig.from_env().rows_cpu == 32
    for bad, match in [("nope=1", "expected name=value"), ("rows_cpu=x", "integer"), ("rows_cpu=12", "multiple of 8"),
                       ("epilogue=tiles", "epilogue"), ("ablate=fast", "ablate"), ("cuda_graphs=maybe", "true or false"),
                       ("gemm_cuda=cublas", "gemm_cuda")]:
        with pytest.raises(ConfigError, match=match):
            EngineConfig.parse(bad)


def test_fp16x2_meets_the_accuracy_target_on_the_shipped_model():
    """Issue #5's reduced-precision bar on the trained model: distances within 0.5 mm and
    gradients within 1 % (relative, Frobenius) of fp32, on 2000 random pairs in the workspace."""
    from idf.model.weights import load_weights
    from idf.robot import load_robot

    w = load_weights(Path(__file__).resolve().parents[1] / "services/idf_server/models/panda.npz")
    rng = np.random.default_rng(4)
    q = load_robot().random_configurations(2000, rng)
    y = rng.uniform(-0.8, 0.8, (2000, 3))
    d0, g0 = IdfEngine(w).pairs(q, y, gradients=True)
    d, g = IdfEngine(w, precision="fp16x2").pairs(q, y, gradients=True)
    assert np.abs(d - d0).max() <= 5e-4
    assert np.linalg.norm(g - g0) / np.linalg.norm(g0) <= 0.01


# ------------------------------------------------------------------------------ the mma kernel
@pytest.mark.parametrize("precision", ["fp16", "bf16x3"])
def test_mma_fragments_hold_every_weight_once_in_mma_order(weights, precision):
    """Unpacking the fragment arrays by the mma.m16n8k16 B-operand map (lane = 4g + t holds
    W[8nt + g, 16ks + 2t + {0, 1, 8, 9}]) gives back each layer's padded matrix, hi + lo summing to
    the fp32 weights (x3) or rounded to the storage type."""
    from services.idf_server.kernels.layout import layer_matrices
    from services.idf_server.kernels.mma import bits_value

    lay = mma_layout_for(weights, False, 64)
    hi, lo = pack_mma(weights, lay, precision)
    bf16 = precision.startswith("bf16")
    hb, lb = hi.view(np.uint16), lo.view(np.uint16)
    off = 0
    for m in layer_matrices(weights, lay):
        N, K = m.shape
        n_idx, k_idx = np.meshgrid(np.arange(N), np.arange(K), indexing="ij")
        g, nt, ks, k16 = n_idx % 8, n_idx // 8, k_idx // 16, k_idx % 16
        t, reg, half = (k16 % 8) // 2, k16 // 8, k16 % 2
        u16 = off + ((((nt * (K // 16) + ks) * 32 + 4 * g + t) * 2 + reg) * 2 + half)
        w_hi = bits_value(hb[u16], bf16)
        if precision.endswith("x3"):
            np.testing.assert_allclose(w_hi + bits_value(lb[u16], bf16), m, rtol=2**-15, atol=1e-30)
        else:
            np.testing.assert_array_equal(w_hi, m.astype(np.float16).astype(np.float32))
        off += N * K
    assert off == hb.size
    with pytest.raises(AssertionError):
        fragments(np.zeros((8, 8), np.uint16))  # K must be whole k steps


def test_mma_kernel_choice_layouts_and_bad_configurations(weights):
    """CUDA defaults to the mma kernel for the half-precision storage types (rows 16 for forward
    waves only, 64 for Jacobians too), the tile kernel otherwise and on the CPU; the mma
    kernel refuses fp32/tf32 and layouts that cannot hold its tangent rows."""
    from services.idf_server.selection import MMA_ROWS_CUDA, engine_kernels, engine_layouts, kernel_choice
    from services.idf_server.kernels.mma import MmaLayout, mma_kernel

    for prec in MMA_PRECISIONS:
        assert kernel_choice(prec, EngineConfig(), cuda=True) == "mma"
        assert kernel_choice(prec, EngineConfig(), cuda=False) == "tile"
        lays = engine_layouts(weights, prec, EngineConfig(), cuda=True)
        assert tuple(sorted(lays)) == MMA_ROWS_CUDA and all(isinstance(l, MmaLayout) for l in lays.values())
        assert [l.holds(7) for l in lays.values()] == [False, True]
        assert len(engine_kernels(weights, prec, EngineConfig(), cuda=True)) == 3
    assert kernel_choice("fp32", EngineConfig(), cuda=True) == "simt"
    assert kernel_choice("tf32", EngineConfig(), cuda=True) == "tile"
    # tuning or profiling the tile kernel (bench.kernel_profile) keeps the tile kernel
    assert kernel_choice("fp16", EngineConfig(epilogue="chunk"), cuda=True) == "tile"
    assert kernel_choice("fp16", EngineConfig(ablate=("load",)), cuda=True) == "tile"
    assert kernel_choice("fp16", EngineConfig(epilogue="chunk", kernel="mma"), cuda=True) == "mma"
    with pytest.raises(ConfigError, match="mma"):
        IdfEngine(weights, precision="fp32", config=EngineConfig(kernel="mma"))
    with pytest.raises(ConfigError, match="kernel"):
        EngineConfig(kernel="cublas")
    with pytest.raises(ConfigError, match="holds"):
        IdfEngine(weights, precision="fp16", config=EngineConfig(kernel="mma", rows_cpu=32))
    with pytest.raises(ValueError, match="cannot hold"):
        mma_kernel(mma_layout_for(weights, True, 16), 7, "fp16")
    with pytest.raises(ConfigError, match="shared memory"):
        mma_layout_for(weights, True, 512).check(7, "fp16x3", True)


def test_auto_precision_and_the_half_precision_point_bound(weights):
    """"auto" is fp32 on the CPU (fp16x3, fp32-equivalent on the mma kernel, on CUDA); the half
    storage types refuse points they cannot represent instead of answering inf, fp32 takes them."""
    from services.idf_server.selection import AUTO_PRECISION, HALF_POINT_LIMIT_M

    assert IdfEngine(weights, precision="auto").precision == "fp32" and AUTO_PRECISION["cuda"] == "fp16x3"
    far = np.array([[2 * HALF_POINT_LIMIT_M, 0.0, 0.0]])
    for kernel in ("tile", "mma"):
        eng = IdfEngine(weights, precision="fp16x3", config=EngineConfig(kernel=kernel))
        with pytest.raises(ValidationError, match="beyond"):
            eng.min(np.zeros((1, 7)), far)
        with pytest.raises(ValidationError, match="beyond"):
            eng.pairs(np.zeros((1, 7)), far)
        d, _ = eng.pairs(np.zeros((1, 7)), far / 4)  # within the bound: finite
        assert np.isfinite(d).all()
    assert np.isfinite(IdfEngine(weights).pairs(np.zeros((1, 7)), far)[0]).all()
    with pytest.raises(ConfigError, match="auto"):
        IdfEngine(weights, precision="fp64")


def test_auto_precision_falls_back_to_fp32_where_the_mma_kernel_cannot_run():
    """"auto" on CUDA is fp16x3 for the shipped architecture, fp32 for a model the mma kernel
    cannot hold (hidden 96: not a multiple of 64; 9 joints: 10 rows a pair, no 8 pairs in 64 rows)."""
    from services.idf_server.selection import resolve_precision

    cfg = EngineConfig()
    assert resolve_precision("auto", IdfWeights.random(seed=0), cfg, cuda=True) == "fp16x3"
    assert resolve_precision("auto", IdfWeights.random(seed=0), cfg, cuda=False) == "fp32"
    for arch in (Architecture(hidden=(96, 96, 96, 96), skip_layer=2), Architecture(dof=9)):
        assert resolve_precision("auto", IdfWeights.random(arch, seed=0), cfg, cuda=True) == "fp32"
    assert resolve_precision("bf16", IdfWeights.random(seed=0), cfg, cuda=True) == "bf16"


# ------------------------------------------------------------------------------ the simt kernel
def test_simt_packing_holds_every_weight_once_in_thread_order(weights):
    """Word k·H + cg·H/16 + i of a hidden layer is W[cg + 16 i, k] (a thread's weights of one K
    step contiguous), the skip layer's K rows are [h | x], the output layer follows as k·OP + n:
    every fp32 weight once, bit for bit."""
    from services.idf_server.kernels.layout import layer_matrices
    from services.idf_server.kernels.simt import COLUMN_GROUPS, pack_simt, simt_layout_for

    lay = simt_layout_for(weights, False, 64)
    words = pack_simt(weights, lay).view(np.float32)
    mats = layer_matrices(weights, lay)  # (N, K) per layer in the A-column order, padded
    H, off = lay.hidden, 0
    cpt = H // COLUMN_GROUPS
    for m in mats[:-1]:
        N, K = m.shape
        n_idx, k_idx = np.meshgrid(np.arange(N), np.arange(K), indexing="ij")
        pos = off + k_idx * H + (n_idx % COLUMN_GROUPS) * cpt + n_idx // COLUMN_GROUPS
        np.testing.assert_array_equal(words[pos], m)
        off += N * K
    out = mats[-1]  # (OP, H)
    np.testing.assert_array_equal(words[off:].reshape(H, lay.out_pad), out.T)
    assert off + out.size == words.size


def test_simt_kernel_choice_layouts_and_bad_configurations(weights):
    """The simt kernel is opt-in (fp32 only) with 16 threads per 8 rows on CUDA; it refuses other
    precisions, prefetch depths other than 1 and 3, hidden widths it cannot hold in registers and
    layouts beyond shared memory."""
    from services.idf_server.selection import SIMT_ROWS_CUDA, engine_kernels, engine_layouts, kernel_choice
    from services.idf_server.kernels.simt import CUDA_SHARED_BYTES, SimtLayout, simt_kernel, simt_layout_for

    cfg = EngineConfig(kernel="simt")
    assert kernel_choice("fp32", cfg, cuda=True) == "simt"
    # the fp32 default on the CPU and on CUDA; a model it cannot hold falls back to the tile kernel
    assert kernel_choice("fp32", EngineConfig(), cuda=False) == "simt"
    assert kernel_choice("fp32", EngineConfig(), cuda=True) == "simt"
    assert kernel_choice("fp32", EngineConfig(epilogue="chunk"), cuda=True) == "tile"  # tuning the tile kernel
    assert kernel_choice("tf32", EngineConfig(), cuda=False) == "tile"
    assert IdfEngine(weights).kernel == "simt"
    assert IdfEngine(weights, config=EngineConfig(epilogue="layer")).kernel == "tile"  # tuning the tile kernel
    lays = engine_layouts(weights, "fp32", cfg, cuda=True)
    assert tuple(sorted(lays)) == SIMT_ROWS_CUDA and all(isinstance(l, SimtLayout) for l in lays.values())
    assert [(l.block_dim, l.pairs(0), l.pairs(7)) for _, l in sorted(lays.items())] == [(32, 16, 2), (128, 64, 8)]
    assert len(engine_kernels(weights, "fp32", cfg, cuda=True)) == 4
    # Jacobian variants: a warp per pair (sparse K loop) unless simt_sparse is off
    assert [(l.threads(0), l.threads(7)) for _, l in sorted(lays.items())] == [(32, 64), (128, 256)]
    assert [k.module.options["block_dim"] for k in engine_kernels(weights, "fp32", cfg, cuda=True)] == [32, 64, 128, 256]
    dense = engine_layouts(weights, "fp32", EngineConfig(kernel="simt", simt_sparse=False), cuda=True)
    assert [l.threads(7) for _, l in sorted(dense.items())] == [32, 128]
    # the sparse kernel's per-warp lists of active K steps (uint16, after Zo): at the paper's width
    # (H = 256) two 64-row blocks still fit an SM (the occupancy the K loop's latency hiding assumes)
    paper = simt_layout_for(IdfWeights.random(Architecture(), seed=0), True, 64)
    assert paper.hidden == 256 and paper.list_stride >= paper.hidden + paper.k_chunk
    plain = dataclasses.replace(paper, sparse=False)
    assert paper.shared_bytes() - plain.shared_bytes() == 2 * 8 * paper.list_stride
    assert 2 * paper.shared_bytes() <= CUDA_SHARED_BYTES
    with pytest.raises(ConfigError, match="simt_sparse"):
        EngineConfig(simt_sparse="yes")
    assert IdfEngine(weights, config=cfg).kernel == "simt"
    with pytest.raises(ConfigError, match="simt"):
        IdfEngine(weights, precision="fp16", config=cfg)
    with pytest.raises(ConfigError, match="simt_prefetch"):
        EngineConfig(kernel="simt", simt_prefetch=2)
    wide = IdfWeights.random(Architecture(hidden=(320, 320, 320, 320), skip_layer=2), seed=0)
    with pytest.raises(ConfigError, match="hidden width"):
        IdfEngine(wide, config=cfg)
    assert IdfEngine(wide).kernel == "tile"
    with pytest.raises(ConfigError, match="shared memory"):
        simt_layout_for(weights, True, 256).check(7, "fp32", True)
    with pytest.raises(ValueError, match="tangents"):
        simt_kernel(simt_layout_for(weights, True, 64), 3)


def test_a_cpu_launch_split_over_threads_answers_as_one_thread_bit_for_bit(weights):
    """On the CPU each simt launch runs as block ranges on several threads, a kernel copy each:
    with 3 threads (uneven ranges) every mode and path gives one thread's numbers exactly —
    pairs, grid, min with each configuration's points in chunks (C > 1), with configurations
    packed into a block (G > 1), its Jacobians at the arg-mins, the dense min, a one-block call."""
    from idf.cpus import available_cpus
    from services.idf_server.engine import _Split, split_ranges
    from services.idf_server.selection import AUTO_CPU_THREADS

    for n, p in [(1, 3), (2, 3), (7, 3), (10, 4), (5, 8)]:
        ranges = split_ranges(n, p)
        assert ranges[0][0] == 0 and ranges[-1][1] == n and len(ranges) == min(n, p)
        assert all(a < b for a, b in ranges) and all(b == c for (_, b), (c, _) in zip(ranges, ranges[1:]))
        assert max(b - a for a, b in ranges) - min(b - a for a, b in ranges) <= 1
    one = IdfEngine(weights, config=EngineConfig(kernel="simt", cpu_threads=1))
    three = IdfEngine(weights, config=EngineConfig(kernel="simt", cpu_threads=3, cpu_min_blocks=1))
    assert (one.cpu_threads, three.cpu_threads, three.describe()["cpu_threads"]) == (1, 3, 3)
    assert len(three.kernel_modules()) == 3 * len(one.kernel_modules()) and three.kernel_variants == one.kernel_variants
    assert IdfEngine(weights).cpu_threads == min(AUTO_CPU_THREADS, len(available_cpus()))
    assert IdfEngine(weights, config=EngineConfig(kernel="tile", cpu_threads=3)).cpu_threads == 1
    rng = np.random.default_rng(11)
    q, y = sample(rng, 301)
    r = rng.uniform(0.0, 0.1, 301)
    calls = [
        ("pairs", (q, y, r), dict(gradients=True)),
        ("pairs", (q, y, r), dict(gradients=False)),
        ("grid", (q[:37], y[:11], r[:11]), dict(gradients=True)),
        ("min", (q[:5], y, r), dict(gradients=True)),  # C > 1, Jacobians at the arg-mins
        ("min", (q, y[:3], r[:3]), dict(gradients=False)),  # G > 1
        ("min", (q, y[:3], r[:3]), dict(gradients=True)),  # dense: fewer points than links
        ("min", (q[:1], y[:2], r[:2]), dict(gradients=True)),  # one block
    ]
    for name, args, kw in calls:
        got, want = getattr(three, name)(*args, **kw), getattr(one, name)(*args, **kw)
        for g, w in zip(got, want):
            assert (g is None) == (w is None), name
            if g is not None:
                np.testing.assert_array_equal(g, w, err_msg=f"{name} {kw}")
    assert any(isinstance(c, _Split) for plan in three._plans.values() for c in plan.launches)
    # by default a thread gets at least cpu_min_blocks blocks: a 1 × 2-sphere query stays on one
    # thread, 4 × 64 pairs (4 blocks) on one, 12 × 64 on three
    picky = IdfEngine(weights, config=EngineConfig(kernel="simt", cpu_threads=3))
    for n, pieces in [(2, 1), (4 * 64, 1), (8 * 64, 2), (12 * 64, 3)]:
        picky.pairs(np.resize(q, (n, 7)), np.resize(y, (n, 3)))  # forward: 64 pairs a block
        (cmd,) = next(reversed(picky._plans.values())).launches
        assert (len(cmd.launches) if isinstance(cmd, _Split) else 1) == pieces, n
    with pytest.raises(ConfigError, match="cpu_min_blocks"):
        EngineConfig(cpu_min_blocks=0)
    with pytest.raises(ConfigError, match="cpu_threads"):
        EngineConfig(cpu_threads=-1)
    with pytest.raises(ConfigError, match="cpu_threads"):
        EngineConfig(cpu_threads=True)
    with pytest.raises(ConfigError, match="cpu_threads"):
        EngineConfig.parse("cpu_threads=65")


def test_fp32_refuses_points_where_the_mlp_overflows():
    """A point ~1e38 m out overflows inside the fp32 MLP; the kernels' ReLU maps the NaN to 0
    and the answer was a plausible 0.47 m. Such points are refused like the half types' far points."""
    eng = IdfEngine(load_weights(DEFAULT_MODEL))
    q = np.zeros((1, 7))
    far = np.array([[1e38, -1e38, 1e38]], np.float32)
    for call in (lambda: eng.min(q, far), lambda: eng.pairs(q, far), lambda: eng.grid(q, far)):
        with pytest.raises(ValidationError, match="beyond"):
            call()
    assert np.isfinite(eng.pairs(q, np.array([[2000.0, 0, 0]]))[0]).all()  # far but representable: answered


def test_link_selections_do_not_accumulate_device_arrays():
    eng = IdfEngine(load_weights(DEFAULT_MODEL))
    q, y = np.zeros((1, 7)), np.zeros((1, 3))
    ref = eng.pairs(q, y)[0]
    for lk in itertools.islice(itertools.permutations(range(9), 3), 300):
        d, _ = eng.pairs(q, y, links=list(lk))
        np.testing.assert_array_equal(d[0], ref[0, list(lk)])
    gc.collect()
    assert len(eng._links_dev) <= eng.config.plan_cache
    # plans still cached after their links array left the LRU answer with the right columns
    for lk in itertools.islice(itertools.permutations(range(9), 3), 300 - eng.config.plan_cache, 300):
        d, _ = eng.pairs(q, y, links=list(lk))
        np.testing.assert_array_equal(d[0], ref[0, list(lk)])
