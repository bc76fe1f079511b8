"""GPU self-check of the fused Warp kernels: equivalence, reduced-precision cost, timings, targets.

Run on the GPU machine (exit status 1 if an fp32 equivalence check fails)::

    python -m bench.check_gpu                    # compile, check, time (writes kernels-gpu.jsonl)
    python -m bench.check_gpu --quick            # smaller timing sizes
    python -m bench.check_gpu --sweep            # also time other tile configurations
    python -m bench.check_gpu --model services/idf_server/models/panda.npz
    python -m bench.check_gpu --precisions fp32,fp16x3 --no-bench   # compile + check only

The first run on a fresh machine compiles every kernel variant (cuBLASDx LTOs; 4 per precision,
in parallel); Warp caches them under ~/.cache/warp, so later runs on the same machine start fast.

Equivalence uses the criteria of tests/test_kernels.py (which also runs its CUDA cases with
``pytest tests/test_kernels.py`` on a GPU machine): distances within 1e-5 m of the float64 torch
reference, gradients within 1e-4·max(|ref|, 0.05) on pairs whose ReLU pattern is determined.
Reduced precision is measured against Warp fp32 on 64k pairs: max and p99 |Δd| (target 0.5 mm)
and ‖ΔJ‖_F/‖J‖_F (target 1 %), plus the per-pair relative Jacobian error (median, p99).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PRECISIONS = ("fp32", "tf32", "fp16", "bf16", "fp16x2", "fp16x3", "bf16x3")
TENSOR_CORE = PRECISIONS[1:]


def _status(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def check_equivalence(weights, device: str, precision: str = "fp32", config=None) -> bool:
    """The ``precision`` engine (fp32; fp16x3, which claims fp32 accuracy) on ``device`` against
    the float64 reference, all modes, odd sizes, with the fp32 criteria (``config``: an
    EngineConfig, e.g. another kernel)."""
    from idf.model.torch_model import reference
    from services.idf_server.engine import IdfEngine
    from tests.test_kernels import DIST_TOL, GRAD_FLOOR, GRAD_RTOL, RELU_MARGIN, relu_margin

    eng = IdfEngine(weights, device, precision, config)
    rng = np.random.default_rng(0)
    dof, K = weights.arch.dof, weights.arch.outputs
    ok_all = True

    def report(name, d_err, g_worst, extra=""):
        nonlocal ok_all
        ok = d_err <= DIST_TOL and g_worst <= 1.0
        ok_all &= ok
        print(f"  {_status(ok)} {name:28} max|Δd| {d_err:.2e} m   grad err/tol {g_worst:.2f} {extra}")

    def grad_worst(g, ref, keep):
        tol = GRAD_RTOL * np.maximum(np.abs(ref[keep]), GRAD_FLOOR)
        return float(np.max(np.abs(g[keep] - ref[keep]) / tol)) if keep.any() else 0.0

    print(f"equivalence, {precision} ({eng.kernel} kernel) on {eng.device_name}:")
    for n in (1, 7, 33, 1000, 4099):
        q = rng.uniform(-2.6, 2.6, (n, dof))
        y = rng.uniform(-1, 1, (n, 3))
        r = rng.uniform(0, 0.1, n)
        d, g = eng.pairs(q, y, r, gradients=True)
        rd, rg = reference(weights, q, y)
        keep = relu_margin(weights, q, y) > RELU_MARGIN
        report(f"pairs N={n}", float(np.abs(d - (rd - r[:, None])).max()), grad_worst(g, rg, keep),
               f"({(~keep).sum()} pairs at a ReLU kink skipped)")  # fmt: skip
    links = [8, 0, 3, 5]
    for B, P in ((3, 13), (17, 65)):
        q = rng.uniform(-2.6, 2.6, (B, dof))
        y = rng.uniform(-1, 1, (P, 3))
        r = rng.uniform(0, 0.1, P)
        qq, yy = np.repeat(q, P, 0), np.tile(y, (B, 1))
        rd, rg = reference(weights, qq, yy)
        keep = relu_margin(weights, qq, yy) > RELU_MARGIN
        d, g = eng.grid(q, y, r, gradients=True, links=links)
        report(f"grid {B}×{P} links={links}", float(np.abs(d.reshape(-1, 4) - (rd[:, links] - np.tile(r, B)[:, None])).max()),
               grad_worst(g.reshape(-1, 4, dof), rg[:, links], keep))  # fmt: skip
        dm, am, gm = eng.min(q, y, r, gradients=True)
        rdm = rd.reshape(B, P, K) - r[None, :, None]
        chosen = np.take_along_axis(rdm, am[:, None, :].astype(np.int64), 1)[:, 0]
        g_ref = np.stack([[rg.reshape(B, P, K, dof)[b, am[b, k], k] for k in range(K)] for b in range(B)])
        kp = keep.reshape(B, P)
        kk = np.stack([[kp[b, am[b, k]] for k in range(K)] for b in range(B)])
        argmin_ok = bool(np.all(chosen - rdm.min(1) <= DIST_TOL))
        report(f"min {B}×{P}", float(np.abs(dm - rdm.min(1)).max()), grad_worst(gm, g_ref, kk),
               f"argmin {'ok' if argmin_ok else 'WRONG'}")  # fmt: skip
        ok_all &= argmin_ok
    return ok_all


def check_graph_replays(weights, device: str, precision: str = "auto", calls: int = 5) -> bool:
    """CUDA-graph replays (the upload, kernels and downloads captured together) give the same
    bits as the same engine without graphs, call after call with new inputs, in every mode — and
    the replays really happened."""
    from services.idf_server.engine import EngineConfig, IdfEngine

    graphs = IdfEngine(weights, device, precision)
    plain = IdfEngine(weights, device, precision, config=EngineConfig(cuda_graphs=False))
    rng = np.random.default_rng(7)
    ok = True
    for name, call in (
        ("pairs+grad", lambda e, q, y: e.pairs(q, y[: len(q)], gradients=True)),
        ("grid", lambda e, q, y: e.grid(q[:4], y[:50])),
        ("min+grad 1x1k", lambda e, q, y: e.min(q[:1], y, gradients=True)),
        ("min 300x1k", lambda e, q, y: e.min(q, y)),
    ):
        same = True
        for _ in range(calls):
            q = rng.uniform(-1.0, 1.0, (300, weights.arch.dof)).astype(np.float32)
            y = rng.uniform(-0.8, 0.8, (1000, 3)).astype(np.float32)
            a, b = call(graphs, q, y), call(plain, q, y)
            for x, z in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,)):
                same &= (x is None and z is None) or bool(np.array_equal(x, z))
        print(f"  graph replays {graphs.precision} {name}: {_status(same)}")
        ok &= same
    ok &= graphs.graph_replays > 0 and plain.graph_replays == 0
    print(f"graph replays ({graphs.graph_replays}): {_status(ok)}")
    return ok


def check_mppi_launch(device: str, model: str | None = None) -> bool:
    """One MPPI step with eq. (4) active, the one-launch Warp path (the default on CUDA) against the
    torch path on ``device``, same seed: the rolled-out controls and the action must agree."""
    import torch

    from idf.control.mppi import Mppi, MppiConfig
    from idf.control.provider import TorchProvider
    from idf.control.reprojection import closest_pair
    from idf.model.weights import load_weights
    from idf.robot import load_robot

    robot = load_robot()
    provider = TorchProvider(load_weights(model or ROOT / "services/idf_server/models/panda.npz"), device)
    q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    obstacle = (robot.ee_pose(q)[:3, 3] + [0.0, 0.12, 0.0])[None]
    radius = np.array([0.03])
    g = closest_pair(provider.min_distances(q[None], obstacle, radius)).gradient
    qd = -0.5 * g / np.linalg.norm(g)  # moving straight into it: f_c > 0
    out = {}
    for impl in ("torch", "warp"):
        m = Mppi(robot, provider, MppiConfig(rollout_impl=impl, overlap_query=False), device=device)
        m.mean[:] = torch.as_tensor(qd, dtype=torch.float32)
        step = m.step(q, qd, robot.ee_pose(q + 0.3), obstacle, radius)
        out[impl] = (step, m.last_controls.cpu())
    (s_t, u_t), (s_w, u_w) = out["torch"], out["warp"]
    err = float((u_t - u_w).abs().max())
    ok = s_w.fc > 0 and err < 1e-4 and np.allclose(s_t.action, s_w.action, atol=1e-4)
    print(f"MPPI one-launch sampling/eq. (4)/rollout vs torch on {device}: f_c {s_w.fc:.3f}, "
          f"max |Δu| {err:.2e} rad/s²: {_status(ok)}")
    return ok


def check_reduced_precision(weights, device: str, precisions, n: int = 65_536) -> list[dict]:
    from services.idf_server.engine import IdfEngine

    rng = np.random.default_rng(1)
    dof = weights.arch.dof
    q = rng.uniform(-2.6, 2.6, (n, dof)).astype(np.float32)
    y = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    d32, g32 = IdfEngine(weights, device, "fp32").pairs(q, y, gradients=True)
    rows = []
    print(f"reduced precision vs Warp fp32 on {n} pairs (targets: |Δd| ≤ 0.5 mm, ‖ΔJ‖/‖J‖ ≤ 1 %):")
    for p in precisions:
        if p == "fp32":
            continue
        d, g = IdfEngine(weights, device, p).pairs(q, y, gradients=True)
        err = np.abs(d - d32)
        per = np.linalg.norm((g - g32).reshape(n, -1), axis=1) / np.maximum(
            np.linalg.norm(g32.reshape(n, -1), axis=1), 1e-12
        )
        row = dict(
            precision=p,
            max_dist_err_m=float(err.max()),
            p99_dist_err_m=float(np.quantile(err, 0.99)),
            grad_rel_err=float(np.linalg.norm(g - g32) / np.linalg.norm(g32)),
            grad_pair_rel_p50=float(np.median(per)),
            grad_pair_rel_p99=float(np.quantile(per, 0.99)),
        )
        rows.append(row)
        ok = row["max_dist_err_m"] <= 5e-4 and row["grad_rel_err"] <= 0.01
        print(f"  {'ok  ' if ok else 'over'} {p:5} max|Δd| {row['max_dist_err_m'] * 1e3:.3f} mm  "
              f"p99 {row['p99_dist_err_m'] * 1e3:.3f} mm  ‖ΔJ‖/‖J‖ {row['grad_rel_err'] * 100:.2f} %  "
              f"per-pair p50 {row['grad_pair_rel_p50'] * 100:.3f} % p99 {row['grad_pair_rel_p99'] * 100:.2f} %")  # fmt: skip
    return rows


def summarize_targets(rows: list[dict], accuracy: list[dict]) -> None:
    def get(impl, prec, mode, c, p, key="pairs_per_s"):
        for r in rows:
            if (r.get("impl"), r.get("precision"), r.get("mode"), r.get("configs"), r.get("points")) == (impl, prec, mode, c, p):
                return r.get(key)
        return None

    print("targets:")
    n = 1_048_576
    torch_ag = get("torch-autograd", "fp32", "pairs", n, n)
    for impl in ("warp", "warp-simt"):
        w32 = get(impl, "fp32", "pairs", n, n)
        if torch_ag and w32:
            print(f"  {_status(w32 / torch_ag >= 2)} pairs+grad 1M fp32 ({impl}): {w32 / torch_ag:.2f}× torch autograd (≥ 2×)")
    acc = {a["precision"]: a for a in accuracy}
    for p in TENSOR_CORE:
        wp_ = get("warp", p, "pairs", n, n)
        if torch_ag and wp_:
            a = acc.get(p, {})
            within = a and a["max_dist_err_m"] <= 5e-4 and a["grad_rel_err"] <= 0.01
            print(f"  {_status(wp_ / torch_ag >= 5 and bool(within))} pairs+grad 1M {p}: {wp_ / torch_ag:.2f}× torch "
                  f"autograd (≥ 5× within 0.5 mm / 1 %: accuracy {'ok' if within else 'over'})")  # fmt: skip
    te = get("torch-eager", "fp32", "min", 1000, 1000)
    for impl in ("warp", "warp-simt"):
        wm = get(impl, "fp32", "min", 1000, 1000)
        if te and wm:
            print(f"  {_status(wm / te >= 5)} min+grad 1k×1k fp32 ({impl}): {wm / te:.2f}× torch eager (≥ 5×)")
    for p in PRECISIONS:
        g = get("warp", p, "min", 1, 1000, "gpu_time_us")
        if g is not None:
            print(f"  {_status(g <= 100)} min+grad 1×1k {p}: {g:.1f} µs GPU time (≤ 100 µs)")


def sweep(weights, device: str) -> None:
    """Time the target cases under other tile configurations (each compiles new variants)."""
    from services.idf_server.engine import EngineConfig, IdfEngine

    rng = np.random.default_rng(2)
    dof = weights.arch.dof
    q1 = rng.uniform(-2.6, 2.6, (1, dof)).astype(np.float32)
    y1k = rng.uniform(-1, 1, (1000, 3)).astype(np.float32)
    n = 1_048_576
    qn = rng.uniform(-2.6, 2.6, (n, dof)).astype(np.float32)
    yn = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    configs = [
        ("fp32", dict(rows_cuda_small=8)),
        ("fp32", dict(rows_cuda_small=16)),
        ("fp32", dict(rows_cuda_small=32)),
        ("fp32", dict(rows_cuda_small=16, block_dim_cuda=128)),
        ("fp32", dict(rows_cuda_large=32)),
        ("fp32", dict(n_chunk_cuda=64)),
        ("fp16", dict(n_chunk_cuda=32)),
        ("fp16", dict(n_chunk_cuda=64)),
        ("tf32", dict(n_chunk_cuda=64)),
        ("fp16x3", dict(rows_cuda_large=32, n_chunk_cuda=64)),
    ]
    print("sweep (GPU µs, median of 10): min+grad 1×1k | pairs+grad 1M")
    for prec, kw in configs:
        try:
            eng = IdfEngine(weights, device, prec, EngineConfig(timing=True, **kw))
            eng.warmup()
            ts = []
            for call in (lambda: eng.min(q1, y1k, gradients=True), lambda: eng.pairs(qn, yn, gradients=True)):
                samples = []
                for _ in range(12):
                    call()
                    samples.append(eng.last_timing.kernel_ms * 1e3)
                ts.append(float(np.median(samples[2:])))
            print(f"  {prec:5} {kw}: {ts[0]:9.1f} | {ts[1]:11.1f}")
        except Exception as exc:  # noqa: BLE001 - a configuration that does not fit is reported
            print(f"  {prec:5} {kw}: failed: {exc}")


def main(
    device: str,
    model: str | None,
    quick: bool,
    do_sweep: bool,
    out: Path | None,
    precisions: tuple[str, ...] = PRECISIONS,
    bench: bool = True,
) -> int:
    import torch
    import warp as wp

    from bench.kernels import RESULTS, plot, print_table, run_kernel_benchmarks
    from idf.model.weights import IdfWeights, load_weights
    from services.idf_server.engine import EngineConfig, IdfEngine

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if not wp.is_cuda_available():
        print("no CUDA device: run this on the GPU machine", file=sys.stderr)
        return 2
    weights = load_weights(model) if model else IdfWeights.random(seed=0)
    print(f"warp {wp.__version__}, torch {torch.__version__}, mathdx "
          f"{bool(wp._src.context.runtime.core.wp_is_mathdx_enabled())}, model {weights.model_id}")  # fmt: skip

    t0 = time.perf_counter()
    engines = [IdfEngine(weights, device, p) for p in dict.fromkeys(("fp32", *precisions))]
    for e in engines:  # each variant with the block size it launches with
        e.warmup()
    n_mods = sum(len(e.kernel_modules()) for e in engines)
    print(f"compiled {n_mods} kernel variants in {time.perf_counter() - t0:.1f} s")
    for e in engines:
        print(f"  {e.precision}: {e.kernel_variants}")

    ok = check_equivalence(weights, device)
    # "auto" (the server's default on CUDA) is fp16x3 on the mma kernel: it must pass the fp32 bar too
    ok &= check_equivalence(weights, device, "fp16x3")
    # the register-blocked SIMT kernel (exact fp32 on the CUDA cores)
    ok &= check_equivalence(weights, device, "fp32", EngineConfig(kernel="simt"))
    ok &= check_graph_replays(weights, device, "auto") & check_graph_replays(weights, device, "fp32")
    ok &= check_mppi_launch(device)
    accuracy = check_reduced_precision(weights, device, precisions)
    if not bench:
        print(f"equivalence: {_status(ok)}")
        return 0 if ok else 1
    rows = run_kernel_benchmarks(weights, device, quick, tuple(dict.fromkeys(("fp32", *precisions))))
    out = out or RESULTS / "kernels-gpu.jsonl"
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w") as f:
        for r in rows:
            f.write(json.dumps({**r, "model": weights.model_id, "quick": quick}) + "\n")
        for a in accuracy:
            f.write(json.dumps({"bench": "kernels-accuracy", "device": engines[0].device_name, **a}) + "\n")
    print_table(rows)
    plot(rows, out.with_suffix(".png"))
    summarize_targets(rows, accuracy)
    print(f"wrote {out} and {out.with_suffix('.png')}")
    if do_sweep:
        sweep(weights, device)
    print(f"equivalence: {_status(ok)}")
    return 0 if ok else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--model", default=None, help="weights file (.npz); default: random weights")
    parser.add_argument("--quick", action="store_true", help="smaller timing sizes")
    parser.add_argument("--sweep", action="store_true", help="also time other tile configurations")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--precisions", default=",".join(PRECISIONS), help="comma list (fp32 is always included)")
    parser.add_argument("--no-bench", action="store_true", help="only compile and check (no timings)")
    args = parser.parse_args()
    sys.exit(
        main(args.device, args.model, args.quick, args.sweep, args.out, tuple(args.precisions.split(",")),
             not args.no_bench)  # fmt: skip
    )
