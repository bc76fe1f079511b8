"""Where a distance query's time goes inside the server process, without the transport: decode,
the handler (checks + engine), encode — for the 1 × 1k min+grad query of issue #5's end-to-end
target and MPPI's rollout query (15 000 configurations × 2 spheres, distances only, no arg-min),
and that query split in 6 over predicted obstacle times: one fused batch against 6 launches.

    python -m bench.query_breakdown --device cuda [--out bench/results/query-breakdown-gpu.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _median_ms(fn, n: int) -> float:
    for _ in range(10):
        fn()
    xs = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        xs.append(time.perf_counter() - t0)
    return statistics.median(xs) * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="auto")
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    from idf.model.weights import load_weights
    from idf.robot import load_robot
    from protocol.codec import decode_query, encode, encode_reply
    from protocol.messages import DistanceQuery
    from idf.alloc import tune_allocator
    from services.idf_server.engine import IdfEngine
    from services.idf_server.server import DistanceHandler

    tune_allocator()  # as the server does
    w = load_weights(ROOT / "services/idf_server/models/panda.npz")
    robot = load_robot(shared=True)
    eng = IdfEngine(w, a.device, a.precision)
    h = DistanceHandler(eng, robot.lower, robot.upper)
    rng = np.random.default_rng(0)
    cases = {
        "min 1x1k +grad": DistanceQuery(q=robot.random_configurations(1, rng).astype(np.float32),
                                        points=rng.uniform(-0.8, 0.8, (1000, 3)).astype(np.float32),
                                        mode="min", gradients=True),
        "mppi rollout 15000x2": DistanceQuery(q=robot.random_configurations(15000, rng).astype(np.float32),
                                              points=rng.uniform(-0.8, 0.8, (2, 3)).astype(np.float32),
                                              radii=np.array([0.05, 0.05], np.float32), mode="min",
                                              gradients=False, omit_argmin=True),
    }  # fmt: skip
    rows = []
    for name, dq0 in cases.items():
        payload = encode(dq0)
        dq = decode_query(payload)
        ans = h(dq)
        n = a.repeats if dq0.q.shape[0] == 1 else max(a.repeats // 4, 20)
        row = dict(case=name, device=eng.device_name, precision=eng.precision, request_bytes=len(payload))
        row["decode_ms"] = _median_ms(lambda: decode_query(payload), n)
        row["handler_ms"] = _median_ms(lambda: h(dq), n)
        eng.min(dq.q, dq.points, dq.radii, gradients=dq.gradients)
        row["engine_kernel_ms"] = eng.last_timing.kernel_ms
        row["engine_ms"] = _median_ms(lambda: eng.min(dq.q, dq.points, dq.radii, gradients=dq.gradients), n)
        row["encode_ms"] = _median_ms(lambda: encode_reply(dq, ans.distances, ans.gradients, ans.argmin,
                                                           compute_time_s=1e-4, model_id="m", server_id="s"), n)  # fmt: skip
        row["reply_bytes"] = len(encode_reply(dq, ans.distances, ans.gradients, ans.argmin))
        rows.append(row)
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    # MPPI with obstacle prediction (τ = 0.3 s, dt = 0.05 s): the rollout states in 6 groups, each
    # against the spheres moved to its predicted time, sent together — the handler's batch (one
    # dense launch) against the 6 queries one by one (the launches before the batch fusion).
    states = robot.random_configurations(15000, rng).astype(np.float32)
    groups = [DistanceQuery(q=qs, points=rng.uniform(-0.8, 0.8, (2, 3)).astype(np.float32),
                            radii=np.array([0.05, 0.05], np.float32), mode="min", omit_argmin=True)
              for qs in np.array_split(states, 6)]  # fmt: skip
    n = max(a.repeats // 4, 20)
    row = dict(case="mppi prediction 6x(2500x2)", device=eng.device_name, precision=eng.precision,
               batch_ms=_median_ms(lambda: h.batch(groups), n),
               separate_ms=_median_ms(lambda: [h(g) for g in groups], n))
    row["fused_speedup"] = row["separate_ms"] / row["batch_ms"]
    rows.append(row)
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
