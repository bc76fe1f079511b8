"""GPU probe of the warp-level MMA kernel (:mod:`services.idf_server.kernels.mma`): equivalence,
reduced-precision accuracy and timings against torch and the tile kernel, in one run.

    python -m bench.mma_probe --out bench/results/mma-probe-gpu.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--precisions", default="fp16,fp16x2,fp16x3,bf16")
    p.add_argument("--pairs", type=int, default=1 << 20)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--skip-check", action="store_true")
    a = p.parse_args()
    import torch

    from bench.check_gpu import check_equivalence, check_reduced_precision
    from bench.kernels import PROBE_MIN_CASES, _median_time, _torch_timer, engine_time, min_inputs
    from idf.control.provider import TorchProvider
    from idf.model.torch_model import IdfMLP, distances_and_jacobian_autograd
    from idf.model.weights import load_weights
    from services.idf_server.engine import EngineConfig, IdfEngine
    from services.idf_server.kernels.mma import mma_layout_for

    w = load_weights(ROOT / "services/idf_server/models/panda.npz")
    precs = a.precisions.split(",")
    rows_out: list[dict] = []
    name = torch.cuda.get_device_name()

    def emit(**r):
        r.update(device=name)
        rows_out.append(r)
        print(json.dumps(r), flush=True)

    if not a.skip_check:
        for prec in ("fp32", "fp16x3"):
            emit(bench="equivalence", precision=prec, passed=bool(check_equivalence(w, "cuda", prec)))
        for acc in check_reduced_precision(w, "cuda", precs):
            emit(bench="accuracy", **acc)

    rng = np.random.default_rng(0)
    cfg = EngineConfig(timing=True)
    net = IdfMLP.from_weights(w).to("cuda").eval()
    ttime = _torch_timer("cuda")

    def engine(prec, rows=None, kernel=None):
        eng = IdfEngine(w, "cuda", prec, dataclasses.replace(cfg, kernel=kernel))
        if rows is not None:  # only these block sizes (any rows, not just the engine's defaults)
            eng._layouts = {r: mma_layout_for(w, True, r) for r in rows}
        return eng

    n = a.pairs
    q = rng.uniform(-2.6, 2.6, (n, 7)).astype(np.float32)
    y = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32)
    qt, yt = torch.from_numpy(q).cuda(), torch.from_numpy(y).cuda()
    _, t_ms = _median_time(lambda: ttime(lambda: distances_and_jacobian_autograd(net, qt, yt)), a.repeats)
    emit(bench="pairs", impl="torch-autograd", precision="fp32", pairs=n, gpu_ms=t_ms)
    torch.cuda.empty_cache()
    variants = [("fp32", None, "tile")] + [(pr, r, "mma") for pr in precs for r in ((64,), (128,))]
    for prec, rows, kern in variants:
        eng = engine(prec, rows, kern)
        _, ms = engine_time(lambda eng=eng: eng.pairs(q, y, gradients=True), eng, a.repeats)
        emit(bench="pairs", impl=f"warp-{kern}", precision=prec, rows=rows, pairs=n, gpu_ms=ms, x_torch=t_ms / ms)
        del eng

    provider = TorchProvider(w, "cuda")
    for B, P in PROBE_MIN_CASES:
        qb, yb, rb = min_inputs(rng, B, P)
        tw, _ = _median_time(lambda: provider.min_distances(qb, yb, rb, gradients=True) and None, a.repeats)
        emit(bench="min", impl="torch-eager", precision="fp32", configs=B, points=P, wall_ms=tw * 1e3)
        for prec, kern in [("fp32", "tile")] + [(pr, "mma") for pr in precs]:
            for rows in ((None,) if kern == "tile" else (None, (16, 64), (64,), (128,), (16, 128))):
                eng = engine(prec, rows, kern)
                wall, ms = engine_time(lambda eng=eng: eng.min(qb, yb, rb, gradients=True), eng,
                                       max(a.repeats, 21 if B == 1 else 7))  # fmt: skip
                dense = eng.min_runs_dense(B, P, 9, True)
                emit(bench="min", impl=f"warp-{kern}", precision=prec, rows=rows, configs=B, points=P, gpu_ms=ms,
                     wall_ms=wall * 1e3, dense=dense, x_torch=tw / wall)  # wall against wall: torch-eager has no GPU time here  # fmt: skip
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "w") as f:
        for r in rows_out:
            f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
