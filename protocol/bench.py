"""Protocol overhead: codec time and loopback round trip of distance queries, without a model.

``python -m protocol.bench [--out bench/results/protocol-loopback]`` starts a server process
whose handler returns zeros of the right shapes (no compute), sweeps the batch size B of MIN
queries with gradients against P spheres, and writes ``<out>.json`` and ``<out>.png``
(latency percentiles vs B). What it measures is the floor a real server adds its compute to.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import socket
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from protocol.codec import decode_query, decode_reply, encode, encode_reply
from protocol.keys import Keys
from protocol.messages import DistanceQuery, QueryMode

K = 9


def _zeros(query: DistanceQuery):
    shape = query.distances_shape(K)
    d = np.zeros(shape, np.float32)
    g = np.zeros((*shape, query.dof), np.float32) if query.gradients else None
    a = np.zeros(shape, np.int32) if query.mode is QueryMode.MIN else None
    return d, g, a


def _serve(port: int, ns: str, ready, stop) -> None:
    from protocol.server import ServerInfo, serve_distance
    from protocol.zenoh_config import ZenohOptions, open_session

    with open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as s:
        with serve_distance(s, Keys("panda", ns), _zeros, ServerInfo("bench0", "zeros")):
            ready.set()
            stop.wait()


def _percentiles(x: list[float]) -> dict[str, float]:
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"p50_s": float(p50), "p90_s": float(p90), "p99_s": float(p99), "mean_s": float(np.mean(x))}


def codec_time(query: DistanceQuery, reps: int) -> list[float]:
    """Seconds for encode query → decode_query → encode_reply → decode_reply (both sides' codec work)."""
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        dq = decode_query(encode(query))
        decode_reply(encode_reply(dq, *_zeros(dq)), query)
        out.append(time.perf_counter() - t0)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/protocol-loopback"))
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 10, 100, 1000, 10000])
    parser.add_argument("--points", type=int, default=16, help="P spheres per query")
    parser.add_argument("--reps", type=int, default=200)
    args = parser.parse_args(argv)

    from protocol.client import IdfClient
    from protocol.zenoh_config import ZenohOptions, open_session

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    ns = f"bench{port}"
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    server = ctx.Process(target=_serve, args=(port, ns, ready, stop), daemon=True)
    server.start()
    rows = []
    try:
        if not ready.wait(60):
            raise RuntimeError("bench server did not start within 60 s")
        with open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as session:
            client = IdfClient(session, keys=Keys("panda", ns))
            client.wait_for_server(timeout=10)
            rng = np.random.default_rng(0)
            points, radii = rng.uniform(-1, 1, (args.points, 3)), rng.uniform(0, 0.1, args.points)
            for b in tqdm(args.batches, desc="batch sizes"):
                q = rng.uniform(-1, 1, (b, 7)).astype(np.float32)
                reps = max(10, min(args.reps, 200_000 // b))
                query = DistanceQuery(q=q, points=points.astype(np.float32), radii=radii.astype(np.float32),
                                      mode="min", gradients=True)
                codec = codec_time(query, reps)
                for _ in range(3):  # warm up
                    client.query(q, points, mode="min", gradients=True, radii=radii)
                rtt, compute = [], []
                for _ in tqdm(range(reps), desc=f"B={b}", leave=False):
                    r = client.query(q, points, mode="min", gradients=True, radii=radii, timeout=5.0)
                    rtt.append(r.latency_s)
                    compute.append(r.compute_time_s)
                rows.append({"B": b, "P": args.points, "reps": reps, "request_bytes": len(encode(query)),
                             "round_trip": _percentiles(rtt), "server_compute": _percentiles(compute),
                             "codec": _percentiles(codec)})
    finally:
        stop.set()
        server.join(10)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {"what": "MIN queries with gradients, zero-compute server, loopback TCP, separate processes",
              "rows": rows}
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    _plot(rows, args.out.with_suffix(".png"))
    for r in rows:
        print(f"B={r['B']:>6}  round trip p50 {r['round_trip']['p50_s'] * 1e3:7.3f} ms  p99 "
              f"{r['round_trip']['p99_s'] * 1e3:7.3f} ms  codec p50 {r['codec']['p50_s'] * 1e3:7.3f} ms")
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.png')}")
    return 0


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = [r["B"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label, style in [("round_trip", "round trip", "-o"), ("codec", "codec only", "--s"),
                              ("server_compute", "server compute_time_s (decode + handler)", ":^")]:
        ax.plot(b, [r[key]["p50_s"] * 1e3 for r in rows], style, label=f"{label} p50")
    ax.fill_between(b, [r["round_trip"]["p50_s"] * 1e3 for r in rows], [r["round_trip"]["p99_s"] * 1e3 for r in rows],
                    alpha=0.2, label="round trip p50–p99")
    ax.set(xscale="log", yscale="log", xlabel="configurations per query B", ylabel="latency [ms]",
           title=f"idf protocol overhead, MIN + gradients, P = {rows[0]['P']}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
