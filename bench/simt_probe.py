"""GPU probe of the exact-fp32 SIMT kernel (:mod:`services.idf_server.kernels.simt`): equivalence
against the float64 reference, then pairs + ∂Γ/∂q and ``min`` timings against torch autograd and
the fp32 tile kernel, for several block sizes and prefetch depths, in one run. Each result is a
JSON line (written as it comes, so a trip cut short keeps what it measured).

    python -m bench.simt_probe --out bench/results/simt-probe-gpu.jsonl
    python -m bench.simt_probe --variants 64:3,64:1,128:3 --pairs 1048576 --skip-check
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--variants", default="64:3,64:1,64:3:dense,128:3,32:3",
                   help="ROWS:PREFETCH[:dense] of the simt layouts to time (dense: simt_sparse off)")
    p.add_argument("--pairs", default="1000,65536,1048576")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--skip-check", action="store_true")
    p.add_argument("--no-min", action="store_true")
    p.add_argument("--variants-only", action="store_true",
                   help="check only the listed variants, not the engine's default simt config first")
    a = p.parse_args()
    import torch

    from bench.check_gpu import check_equivalence
    from bench.kernels import PROBE_MIN_CASES, _median_time, _torch_timer, engine_time, min_inputs
    from idf.control.provider import TorchProvider
    from idf.model.torch_model import IdfMLP, distances_and_jacobian_autograd
    from idf.model.weights import load_weights
    from services.idf_server.engine import EngineConfig, IdfEngine
    from services.idf_server.kernels.simt import simt_layout_for

    w = load_weights(ROOT / "services/idf_server/models/panda.npz")
    name = torch.cuda.get_device_name()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    out = open(a.out, "w")

    def emit(**r):
        r.update(device=name)
        print(json.dumps(r), flush=True)
        out.write(json.dumps(r) + "\n")
        out.flush()

    variants = [(int(v.split(":")[0]), int(v.split(":")[1]), not v.endswith(":dense")) for v in a.variants.split(",")]
    simt = EngineConfig(kernel="simt", timing=True)
    if not a.skip_check and not a.variants_only:
        emit(bench="equivalence", precision="fp32", kernel="simt",
             passed=bool(check_equivalence(w, "cuda", "fp32", simt)))  # fmt: skip
    if not a.skip_check:
        for rows, pf, sp in variants:  # each layout alone: its CUDA loops against the reference
            cfg = dataclasses.replace(simt, simt_prefetch=pf, simt_sparse=sp, rows_cuda_small=rows, rows_cuda_large=rows)
            emit(bench="equivalence", precision="fp32", kernel="simt", rows=rows, prefetch=pf, sparse=sp,
                 passed=bool(check_equivalence(w, "cuda", "fp32", cfg)))  # fmt: skip

    rng = np.random.default_rng(0)
    net = IdfMLP.from_weights(w).to("cuda").eval()
    ttime = _torch_timer("cuda")

    def engine(rows=None, pf=3, kernel="simt", sparse=True):
        cfg = dataclasses.replace(simt, kernel=kernel, simt_prefetch=pf, simt_sparse=sparse)
        eng = IdfEngine(w, "cuda", "fp32", cfg)
        if rows is not None:  # only this block size
            eng._layouts = {rows: simt_layout_for(w, True, rows, pf, sparse)}
        return eng

    for n in (int(x) for x in a.pairs.split(",")):
        q = rng.uniform(-2.6, 2.6, (n, 7)).astype(np.float32)
        y = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32)
        qt, yt = torch.from_numpy(q).cuda(), torch.from_numpy(y).cuda()
        _, t_ms = _median_time(lambda: ttime(lambda: distances_and_jacobian_autograd(net, qt, yt)), a.repeats)
        emit(bench="pairs", impl="torch-autograd", precision="fp32", pairs=n, gpu_ms=t_ms)
        torch.cuda.empty_cache()
        ref = None
        for kern, rows, pf, sp in [("tile", None, 3, True)] + [("simt", r, f, sp) for r, f, sp in variants]:
            eng = engine(rows, pf, kern, sp)
            _, ms = engine_time(lambda eng=eng: eng.pairs(q, y, gradients=True), eng, a.repeats)
            d, g = eng.pairs(q, y, gradients=True)
            row = dict(bench="pairs", impl=f"warp-{kern}", precision="fp32", rows=rows, prefetch=pf, sparse=sp, pairs=n,
                       gpu_ms=ms, pairs_per_s=n / (ms * 1e-3), x_torch=t_ms / ms)  # fmt: skip
            if ref is None:
                ref = (d, g)
            else:  # against the tile kernel (both fp32; differences: summation order, ReLU kinks)
                row.update(max_dist_diff_m=float(np.abs(d - ref[0]).max()),
                           grad_rel_diff=float(np.linalg.norm(g - ref[1]) / np.linalg.norm(ref[1])))  # fmt: skip
            emit(**row)
            del eng
    if a.no_min:
        return
    provider = TorchProvider(w, "cuda")
    for B, P in PROBE_MIN_CASES:
        qb, yb, rb = min_inputs(rng, B, P)
        tw, _ = _median_time(lambda: provider.min_distances(qb, yb, rb, gradients=True) and None, a.repeats)
        emit(bench="min", impl="torch-eager", precision="fp32", configs=B, points=P, wall_ms=tw * 1e3)
        for kern in ("tile", "simt"):
            eng = engine(None, 3, kern)
            wall, ms = engine_time(lambda eng=eng: eng.min(qb, yb, rb, gradients=True), eng,
                                   max(a.repeats, 21 if B == 1 else 7))  # fmt: skip
            emit(bench="min", impl=f"warp-{kern}", precision="fp32", configs=B, points=P, gpu_ms=ms,
                 wall_ms=wall * 1e3, x_torch=tw / wall)  # wall against wall: torch-eager has no GPU time here  # fmt: skip
    out.close()


if __name__ == "__main__":
    main()
