"""Where the fused kernel's time goes on the GPU: tile-layout variants and stage ablations.

Each variant is an :class:`~services.idf_server.selection.EngineConfig` (one layout: small = large
rows) in one precision; ablated variants skip a kernel stage (their results are wrong, only their
time counts): "load" (weight tiles streamed from global memory), "matmul" (the hidden-layer
products), "epilogue" (bias, ReLU, tangent masks). Cases, GPU time by CUDA events (median of 10):
pairs + gradients at 1k, 64k and 1M pairs, min + gradients for 1 × 1k and 1k × 1k.

    python -m bench.kernel_profile --device cuda --out $OUT/kernel-profile.jsonl
    python -m bench.kernel_profile --list          # the variant names
    python -m bench.kernel_profile --device cpu --quick --only fp32-layer-r64-n32,fp16x2-chunk-r64-n32

The variants' kernels are compiled ahead of time by ``tools/device/aot.py`` (no GPU needed), so a
run on the GPU machine only loads them.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "services/idf_server/models/panda.npz"


def _v(prec: str, rows: int, nc: int, block: int = 256, epi: str = "layer", ablate: tuple[str, ...] = (), ks: int = 0,
       gemm: str = "mathdx"):
    return prec, dict(
        rows_cuda_small=rows, rows_cuda_large=rows, n_chunk_cuda=nc, block_dim_cuda=block, epilogue=epi,
        ablate=ablate, k_split_cuda=ks, gemm_cuda=gemm,
    )  # fmt: skip


VARIANTS: dict[str, tuple[str, dict]] = {
    "fp32-layer-r64-n32": _v("fp32", 64, 32),
    "fp32-layer-r64-n32-noload": _v("fp32", 64, 32, ablate=("load",)),
    "fp32-layer-r64-n32-nomatmul": _v("fp32", 64, 32, ablate=("matmul",)),
    "fp32-layer-r64-n32-noepilogue": _v("fp32", 64, 32, ablate=("epilogue",)),
    "fp32-layer-r16-n128": _v("fp32", 16, 128),
    "fp32-layer-r16-n64-b512": _v("fp32", 16, 64, 512),
    "fp32-chunk-r64-n32": _v("fp32", 64, 32, epi="chunk"),
    "fp32-chunk-r32-n32": _v("fp32", 32, 32, epi="chunk"),
    "fp16-layer-r64-n64": _v("fp16", 64, 64),
    "fp16-layer-r64-n64-noload": _v("fp16", 64, 64, ablate=("load",)),
    "fp16-layer-r64-n64-nomatmul": _v("fp16", 64, 64, ablate=("matmul",)),
    "fp16-chunk-r64-n64": _v("fp16", 64, 64, epi="chunk"),
    "fp16-chunk-r128-n32": _v("fp16", 128, 32, epi="chunk"),
    "fp16-chunk-r128-n32-noload": _v("fp16", 128, 32, epi="chunk", ablate=("load",)),
    "bf16-chunk-r128-n32": _v("bf16", 128, 32, epi="chunk"),
    "tf32-chunk-r64-n32": _v("tf32", 64, 32, epi="chunk"),
    "fp16-chunk-r16-n256": _v("fp16", 16, 256, epi="chunk"),
    "fp16x3-chunk-r64-n32": _v("fp16x3", 64, 32, epi="chunk"),
    "fp16x2-chunk-r64-n32": _v("fp16x2", 64, 32, epi="chunk"),
    "fp16x2-chunk-r64-n64": _v("fp16x2", 64, 64, epi="chunk"),
    # K-split ("wide") weight tiles: larger products per matmul call (more output per thread)
    "fp32-layer-r64-n256-k32": _v("fp32", 64, 256, ks=32),
    "fp32-layer-r32-n256-k64": _v("fp32", 32, 256, ks=64),
    "fp32-layer-r64-n128-k64": _v("fp32", 64, 128, ks=64),
    "fp32-layer-r64-n256-k32-b128": _v("fp32", 64, 256, 128, ks=32),
    "fp32-layer-r16-n256-k32": _v("fp32", 16, 256, ks=32),
    "fp16-layer-r16-n256-k64": _v("fp16", 16, 256, ks=64),
    "fp32-chunk-r32-n128-k64": _v("fp32", 32, 128, epi="chunk", ks=64),
    "fp32-chunk-r64-n64-k64": _v("fp32", 64, 64, epi="chunk", ks=64),
    "tf32-layer-r64-n256-k32": _v("tf32", 64, 256, ks=32),
    "fp16-layer-r64-n256-k64": _v("fp16", 64, 256, ks=64),
    "fp16-chunk-r128-n64-k128": _v("fp16", 128, 64, epi="chunk", ks=128),
    "fp16x2-layer-r64-n256-k32": _v("fp16x2", 64, 256, ks=32),
    "fp16x2-chunk-r64-n128-k64": _v("fp16x2", 64, 128, epi="chunk", ks=64),
    # deeper K tiles, the scalar GEMM, ablations of the fp32 design (profiled on the H200 in
    # session 5: fp16 k128 became the default, the scalar GEMM is slower)
    "fp32-layer-r64-n128-k128": _v("fp32", 64, 128, ks=128),
    "fp16-layer-r64-n256-k128": _v("fp16", 64, 256, ks=128),
    "fp32-layer-r64-n128-k64-scalar": _v("fp32", 64, 128, ks=64, gemm="scalar"),
    "fp32-layer-r16-n128-k64-scalar": _v("fp32", 16, 128, ks=64, gemm="scalar"),
    "fp32-layer-r64-n128-k64-nomatmul": _v("fp32", 64, 128, ks=64, ablate=("matmul",)),
    "fp32-layer-r64-n128-k64-noload": _v("fp32", 64, 128, ks=64, ablate=("load",)),
}


def variant_kernels(weights, names: list[str] | None = None) -> list:
    """Every kernel of every variant, or of the ``names`` given (for tools/device/aot.py)."""
    from services.idf_server.selection import EngineConfig, engine_kernels

    unknown = set(names or ()) - set(VARIANTS)
    if unknown:
        raise SystemExit(f"unknown variants {sorted(unknown)}; see --list")
    out = []
    for name, (prec, kw) in VARIANTS.items():
        if names is None or name in names:
            out += engine_kernels(weights, prec, EngineConfig(**kw), cuda=True)
    return out


def run(device: str, out: Path | None, only: list[str] | None, quick: bool = False) -> None:
    import warp as wp

    from idf.model.weights import load_weights
    from services.idf_server.engine import EngineConfig, IdfEngine

    weights = load_weights(MODEL)
    rng = np.random.default_rng(2)
    dof = weights.arch.dof
    cases = {}
    for n in (256, 1_024) if quick else (1_000, 65_536, 1_048_576):
        cases[f"pairs{n}"] = ("pairs", rng.uniform(-2.6, 2.6, (n, dof)).astype(np.float32),
                              rng.uniform(-1, 1, (n, 3)).astype(np.float32), n)  # fmt: skip
    y1k = rng.uniform(-1, 1, (1000, 3)).astype(np.float32)
    cases["min1x1k"] = ("min", rng.uniform(-2.6, 2.6, (1, dof)).astype(np.float32), y1k, 1000)
    nb = 4 if quick else 1000
    cases["min1kx1k"] = ("min", rng.uniform(-2.6, 2.6, (nb, dof)).astype(np.float32), y1k, nb * 1000)
    ref = None
    dev_name = wp.get_device(device).name
    rows = []
    for name, (prec, kw) in VARIANTS.items():
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        try:
            eng = IdfEngine(weights, device, prec, EngineConfig(timing=True, **kw))
            eng.warmup()
        except Exception as exc:  # noqa: BLE001 - a variant that does not fit/compile is reported
            print(f"{name:34} failed: {exc}")
            continue
        load_s = time.perf_counter() - t0
        row = dict(bench="kernel-profile", variant=name, device=dev_name, precision=prec, load_s=round(load_s, 2),
                   **{k: (list(v) if isinstance(v, tuple) else v) for k, v in kw.items()})  # fmt: skip
        for cname, (mode, q, y, pairs) in cases.items():
            call = (lambda q=q, y=y: eng.pairs(q, y, gradients=True)) if mode == "pairs" else (
                lambda q=q, y=y: eng.min(q, y, gradients=True))  # fmt: skip
            samples = []
            for _ in range(4 if quick else 12):
                res = call()
                samples.append(eng.last_timing.kernel_ms)
            us = float(np.median(samples[2:])) * 1e3
            row[f"{cname}_us"] = round(us, 1)
            row[f"{cname}_pairs_per_s"] = pairs / (us * 1e-6)
            if cname == ("pairs1024" if quick else "pairs65536") and not kw.get("ablate"):
                d, g = res
                if ref is None and prec == "fp32":
                    ref = (d, g)
                if ref is not None:
                    row["max_dist_err_m"] = float(np.abs(d - ref[0]).max())
                    row["grad_rel_err"] = float(np.linalg.norm(g - ref[1]) / np.linalg.norm(ref[1]))
        rows.append(row)
        print(f"{name:34} load {load_s:6.1f}s  " + "  ".join(
            f"{c} {row[f'{c}_us']:9.1f}us" for c in cases) + (  # fmt: skip
            f"  err {row['max_dist_err_m'] * 1e3:.3f}mm {row['grad_rel_err'] * 100:.3f}%" if "grad_rel_err" in row else ""))
        if out:
            with open(out, "a") as f:
                f.write(json.dumps(row) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--only", default=None, help="comma list of variant names")
    p.add_argument("--list", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny sizes (a CPU smoke run of this script)")
    a = p.parse_args()
    if a.list:
        print("\n".join(VARIANTS))
        return
    run(a.device, a.out, a.only.split(",") if a.only else None, a.quick)


if __name__ == "__main__":
    main()
