"""Kernel-level benchmark: the fused Warp kernels against the torch reference.

Cases (one run):

* ``pairs`` with gradients (Γ and the full 9×7 Jacobian) at 1k, 64k and 1M pairs: Warp in every
  precision (fp32, tf32, fp16, bf16, fp16x2, fp16x3 on CUDA; bf16x3 with --precisions; fp32 on the CPU unless
  ``--precisions``; on CUDA also fp32 on the simt kernel, impl ``warp-simt``) against torch eager
  autograd and torch.func (vmap of jacfwd), both fp32;
* ``min`` with gradients for 1 configuration × 1k and × 10k points and 1k configurations × 1k
  points: Warp against torch eager (:class:`idf.control.provider.TorchProvider`).

On the CPU the sizes shrink, and the simt kernel runs each launch split over the engine's
``cpu_threads`` (impl ``warp``) and, as the baseline of that split, on one thread
(``warp-1thread``). Every result is one JSON
line (keys: bench, impl, device, precision, mode, configs, points, pairs, gradients, pairs_per_s,
wall_us, gpu_time_us where measured, and for reduced precision its accuracy against Warp fp32:
max_dist_err_m, p99_dist_err_m, grad_rel_err = ‖ΔJ‖_F/‖J‖_F). ``pairs_per_s`` uses the GPU time
(CUDA events around the kernels; around torch's calls on tensors already on the GPU) where there
is one, the wall clock otherwise. ``min`` compares wall clock, numpy in and out, on both sides.

    python -m bench.kernels --device cuda            # full run, bench/results/kernels-gpu.jsonl
    python -m bench.kernels --device cpu --quick     # a minute on a laptop
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass(frozen=True)
class Sizes:
    pairs: tuple[int, ...]
    min: tuple[tuple[int, int], ...]  # (configs, points)
    repeats: int


def sizes_for(device: str, quick: bool) -> Sizes:
    if device.startswith("cuda"):
        if quick:
            return Sizes((1_000, 65_536), ((1, 1_000), (1_000, 1_000)), 5)
        return Sizes((1_000, 65_536, 1_048_576), ((1, 1_000), (1, 10_000), (1_000, 1_000)), 20)
    if quick:
        return Sizes((256,), ((1, 1_000),), 2)
    return Sizes((1_000, 4_096), ((1, 1_000), (1, 10_000), (16, 1_000)), 5)


def timed_calls(fn: Callable[[], object], repeats: int, warmup: int = 2) -> tuple[list[float], list[object]]:
    """Wall seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones, and what each returned."""
    for _ in range(warmup):
        fn()
    walls, results = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = fn()
        walls.append(time.perf_counter() - t0)
        results.append(r)
    return walls, results


def _median_time(fn: Callable[[], float | None], repeats: int, warmup: int = 2) -> tuple[float, float | None]:
    """(median wall s, median GPU ms or None); ``fn`` returns its GPU ms (or None)."""
    walls, results = timed_calls(fn, repeats, warmup)
    gpus = [g for g in results if g is not None]
    return statistics.median(walls), (statistics.median(gpus) if gpus else None)


def engine_time(call: Callable[[], object], eng, repeats: int, warmup: int = 2) -> tuple[float, float | None]:
    """(median wall s, median kernel GPU ms or None) of ``call``, a query of the engine ``eng``
    (its GPU time from the engine's own timing: ``EngineConfig(timing=True)`` on CUDA)."""

    def timed():
        call()
        return eng.last_timing.kernel_ms if eng.last_timing.gpu_events else None

    return _median_time(timed, repeats, warmup)


def min_inputs(rng: np.random.Generator, configs: int, points: int, dof: int = 7):
    """Random (q, y, radii) in float32 for a ``min`` query of ``configs`` × ``points``."""
    q = rng.uniform(-2.6, 2.6, (configs, dof)).astype(np.float32)
    y = rng.uniform(-1.0, 1.0, (points, 3)).astype(np.float32)
    return q, y, rng.uniform(0.0, 0.1, points).astype(np.float32)


# the min cases of the GPU probes: 1k configurations × 1k points, 1 × 1k, 1 × 10k
PROBE_MIN_CASES = ((1000, 1000), (1, 1000), (1, 10000))


def _torch_timer(device: str):
    """Wrap a torch callable: returns its GPU ms (CUDA events) or None on the CPU."""
    import torch

    if not device.startswith("cuda"):

        def run_cpu(fn):
            fn()
            return None

        return run_cpu
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)

    def run(fn):
        start.record()
        fn()
        end.record()
        end.synchronize()
        return start.elapsed_time(end)

    return run


def _row(device_name, impl, precision, mode, configs, points, pairs, wall_s, gpu_ms, **extra) -> dict:
    t = gpu_ms * 1e-3 if gpu_ms is not None else wall_s
    row = dict(
        bench="kernels", impl=impl, device=device_name, precision=precision, mode=mode,
        configs=configs, points=points, pairs=pairs, gradients=True,
        pairs_per_s=pairs / t, wall_us=wall_s * 1e6,
    )  # fmt: skip
    if gpu_ms is not None:
        row["gpu_time_us"] = gpu_ms * 1e3
    row.update(extra)
    return row


def _accuracy(d, g, d_ref, g_ref) -> dict:
    err = np.abs(d - d_ref)
    return dict(
        max_dist_err_m=float(err.max()),
        p99_dist_err_m=float(np.quantile(err, 0.99)),
        grad_rel_err=float(np.linalg.norm(g - g_ref) / max(np.linalg.norm(g_ref), 1e-30)),
    )


def run_kernel_benchmarks(
    weights,
    device: str = "cpu",
    quick: bool = False,
    precisions: tuple[str, ...] | None = None,
    torch_impls: bool = True,
    progress: bool = True,
) -> list[dict]:
    """Run every case; returns the JSON rows (also used by bench.server)."""
    import torch
    from tqdm.auto import tqdm

    from idf.control.provider import TorchProvider
    from idf.model.torch_model import IdfMLP, distances_and_jacobian_autograd, distances_and_jacobian_func
    from services.idf_server.engine import EngineConfig, IdfEngine

    is_cuda = device.startswith("cuda")
    if precisions is None:
        precisions = ("fp32", "tf32", "fp16", "bf16", "fp16x2", "fp16x3") if is_cuda else ("fp32",)
    sizes = sizes_for(device, quick)
    rng = np.random.default_rng(0)
    cfg = dataclasses.replace(EngineConfig.from_env(), timing=True)  # $IDF_ENGINE overrides
    engines = {("warp", p): IdfEngine(weights, device, p, cfg) for p in precisions}
    if is_cuda and "fp32" in precisions and cfg.kernel is None:  # exact fp32 on the CUDA cores too
        engines["warp-simt", "fp32"] = IdfEngine(weights, device, "fp32", dataclasses.replace(cfg, kernel="simt"))
    one = next(iter(engines.values()))
    if not is_cuda and one.cpu_threads > 1:  # the same kernel on one thread: what the split buys
        engines["warp-1thread", one.precision] = IdfEngine(weights, device, one.precision,
                                                           dataclasses.replace(cfg, cpu_threads=1))
    name = next(iter(engines.values())).device_name
    tdev = "cuda" if device == "cuda" else device
    net = IdfMLP.from_weights(weights).to(tdev).eval()
    provider = TorchProvider(weights, tdev)
    ttime = _torch_timer(tdev)
    rows: list[dict] = []

    cases = [("pairs", n, n) for n in sizes.pairs] + [("min", b, p) for b, p in sizes.min]
    bar = tqdm(cases, desc=f"kernels on {device}", unit="case", disable=not progress)
    for mode, a, b in bar:
        bar.set_postfix_str(f"{mode} {a}×{b}" if mode == "min" else f"{mode} {a}")
        if mode == "pairs":
            n = a
            q = rng.uniform(-2.6, 2.6, (n, weights.arch.dof)).astype(np.float32)
            y = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32)
            ref = None
            for (impl, p), eng in engines.items():
                out = eng.pairs(q, y, gradients=True)
                acc = {}
                if (impl, p) == ("warp", "fp32"):
                    ref = out
                elif ref is not None:
                    acc = _accuracy(out[0], out[1], *ref)
                wall, gpu = engine_time(lambda eng=eng: eng.pairs(q, y, gradients=True), eng, sizes.repeats)
                rows.append(_row(name, impl, p, "pairs", n, n, n, wall, gpu, cpu_threads=eng.cpu_threads, **acc))
            if torch_impls:
                qt = torch.from_numpy(q).to(tdev)
                yt = torch.from_numpy(y).to(tdev)
                for impl, fn in (("torch-autograd", distances_and_jacobian_autograd),
                                 ("torch-func", distances_and_jacobian_func)):  # fmt: skip
                    try:
                        wall, gpu = _median_time(lambda fn=fn: ttime(lambda: fn(net, qt, yt)), sizes.repeats)
                        rows.append(_row(name, impl, "fp32", "pairs", n, n, n, wall, gpu))
                    except torch.OutOfMemoryError:
                        rows.append(dict(bench="kernels", impl=impl, device=name, mode="pairs", pairs=n, error="oom"))
                    if is_cuda:
                        torch.cuda.empty_cache()
        else:
            B, P = a, b
            q, y, r = min_inputs(rng, B, P, weights.arch.dof)
            for (impl, p), eng in engines.items():
                wall, gpu = engine_time(lambda eng=eng: eng.min(q, y, r, gradients=True), eng, sizes.repeats)
                row = _row(name, impl, p, "min", B, P, B * P, wall, None, cpu_threads=eng.cpu_threads)
                if gpu is not None:
                    row["gpu_time_us"] = gpu * 1e3
                rows.append(row)
            if torch_impls:
                wall, _ = _median_time(lambda: provider.min_distances(q, y, r, gradients=True) and None, sizes.repeats)
                rows.append(_row(name, "torch-eager", "fp32", "min", B, P, B * P, wall, None))
    return rows


def print_table(rows: list[dict]) -> None:
    base = {(r["mode"], r["configs"], r["points"]): r["pairs_per_s"] for r in rows
            if r.get("impl") in ("torch-autograd", "torch-eager") and "pairs_per_s" in r}  # fmt: skip
    print(f"{'mode':6} {'configs':>8} {'points':>7} {'impl':15} {'prec':5} {'pairs/s':>11} {'gpu µs':>10} "
          f"{'wall µs':>10} {'× torch':>7} {'max Δd m':>9} {'ΔJ rel':>7}")  # fmt: skip
    for r in rows:
        if "pairs_per_s" not in r:
            print(f"{r['mode']:6} {r.get('pairs', ''):>8} {'':>7} {r['impl']:15} error: {r.get('error')}")
            continue
        b = base.get((r["mode"], r["configs"], r["points"]))
        speed = f"{r['pairs_per_s'] / b:7.2f}" if b else f"{'':7}"
        gpu = f"{r['gpu_time_us']:10.1f}" if "gpu_time_us" in r else f"{'':>10}"
        acc = f"{r['max_dist_err_m']:9.2e} {r['grad_rel_err']:7.1e}" if "max_dist_err_m" in r else ""
        print(f"{r['mode']:6} {r['configs']:>8} {r['points']:>7} {r['impl']:15} {r['precision']:5} "
              f"{r['pairs_per_s']:11.4g} {gpu} {r['wall_us']:10.1f} {speed} {acc}")  # fmt: skip


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if "pairs_per_s" in r]
    cases = list(dict.fromkeys((r["mode"], r["configs"], r["points"]) for r in rows))
    impls = list(dict.fromkeys((r["impl"], r["precision"]) for r in rows))
    colors = {impl: f"C{i}" for i, impl in enumerate(impls)}
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(cases)), 4.5))
    labelled = set()
    for j, c in enumerate(cases):
        here = [r for r in rows if (r["mode"], r["configs"], r["points"]) == c]
        width = 0.8 / len(here)
        for i, r in enumerate(here):
            key = (r["impl"], r["precision"])
            label = None if key in labelled else f"{key[0]} {key[1]}"
            labelled.add(key)
            ax.bar(j - 0.4 + (i + 0.5) * width, r["pairs_per_s"], width, color=colors[key], label=label)
    ax.set_xticks(range(len(cases)))
    ax.set_xticklabels([f"{m}+grad\n{c}×{p}" if m == "min" else f"{m}+grad\n{c}" for m, c, p in cases])
    ax.set_yscale("log")
    ax.set_ylabel("pairs / s (with ∂Γ/∂q)")
    ax.set_title(f"IDF kernels on {rows[0]['device']}" if rows else "IDF kernels")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(
    device: str,
    quick: bool,
    model: str | None,
    precisions: tuple[str, ...] | None,
    out: Path | None,
    torch_threads: int | None = None,
) -> None:
    import torch
    import warp as wp

    from idf.model.weights import IdfWeights, load_weights

    wp.config.log_level = wp.LOG_WARNING
    if torch_threads:
        torch.set_num_threads(torch_threads)
    weights = load_weights(model) if model else IdfWeights.random(seed=0)
    rows = run_kernel_benchmarks(weights, device, quick, precisions)
    out = out or RESULTS / f"kernels-{'gpu' if device.startswith('cuda') else 'cpu'}.jsonl"
    out.parent.mkdir(parents=True, exist_ok=True)
    stamp = dict(model=weights.model_id, host=platform.node(), quick=quick, torch_threads=torch.get_num_threads(),
                 time=time.strftime("%Y-%m-%dT%H:%M:%S"))  # fmt: skip
    with open(out, "w") as f:
        for r in rows:
            f.write(json.dumps({**r, **stamp}) + "\n")
    print_table(rows)
    plot(rows, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    parser.add_argument("--model", default=None, help="weights file (.npz); default: random weights")
    parser.add_argument("--precisions", default=None, help="comma list, e.g. fp32,fp16 (default: all on CUDA)")
    parser.add_argument("--out", type=Path, default=None, help="JSON lines file (default bench/results/...)")
    parser.add_argument("--torch-threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    precisions = tuple(args.precisions.split(",")) if args.precisions else None
    main(args.device, args.quick, args.model, precisions, args.out, args.torch_threads)
