"""Protocol overhead: our request path against raw Zenoh get/reply, without a model.

``python -m protocol.bench [--out bench/results/protocol-loopback]`` starts one server process
(its own loopback port, no rendezvous) that serves

* the distance service with a handler returning zeros of the right shapes (no compute), and
* two raw queryables answering any query with a fixed byte string of the length of our reply:
  ``raw`` from Zenoh's callback, ``raw-worker`` from a worker thread (the hop our server makes).

For each case (MIN queries with gradients: 1 configuration × 1000 points, 1 × 1, then a sweep of
the batch B at P points) the client sends, interleaved query by query, a raw get with the encoded
query's bytes, a raw-worker get and an ``IdfClient.query`` (build, validate, encode, get, decode,
check: the whole client call), in ``--rounds`` rounds. Per round it takes p50/p99 of each path;
the report is the median over rounds, and the ratio idf p50 / raw p50. ``server_compute`` is the
server's ``compute_time_s`` (decode to encode), ``codec`` both sides' codec work in one process.
Writes ``<out>.json`` and ``<out>.png``. Numbers are only comparable within one run (one machine,
its load at the time).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

from protocol.codec import decode_query, decode_reply, encode, encode_reply
from protocol.keys import Keys
from protocol.messages import DistanceQuery, QueryMode

K = 9
PATHS = ("raw", "raw-worker", "idf")


def _zeros(query: DistanceQuery):
    shape = query.distances_shape(K)
    d = np.zeros(shape, np.float32)
    g = np.zeros((*shape, query.dof), np.float32) if query.gradients else None
    a = np.zeros(shape, np.int32) if query.mode is QueryMode.MIN else None
    return d, g, a


def _reply_bytes(query: DistanceQuery) -> bytes:
    """What the zeros server answers to ``query`` (same length as the real reply)."""
    return encode_reply(query, *_zeros(query), compute_time_s=1e-4, model_id="zeros", server_id="bench0")


def raw_answer():
    """A raw Zenoh query callback: copies the payload out (as our server does) and replies with
    zeros of the length the selector parameter ``n`` asks for (the real reply's length)."""
    replies: dict[int, bytes] = {}

    def raw(query) -> None:
        n = int(query.parameters.get("n"))
        query.payload.to_bytes()  # the same payload copy our server makes
        query.reply(query.key_expr, replies.setdefault(n, bytes(n)))

    return raw


def _serve(port: int, ns: str, ready, stop) -> None:
    from protocol.server import ServerInfo, serve_distance
    from protocol.zenoh_config import ZenohOptions, open_session

    raw = raw_answer()

    pending: queue.SimpleQueue = queue.SimpleQueue()

    def worker() -> None:
        while True:
            query = pending.get()
            raw(query)
            query.drop()

    threading.Thread(target=worker, daemon=True).start()
    with open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as s:
        raw_q = s.declare_queryable(f"{ns}/raw", raw, complete=True)
        worker_q = s.declare_queryable(f"{ns}/raw-worker", pending.put, complete=True)
        with serve_distance(s, Keys("panda", ns), _zeros, ServerInfo("bench0", "zeros")):
            ready.set()
            stop.wait()
        raw_q.undeclare()
        worker_q.undeclare()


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


def _cases(args: argparse.Namespace) -> list[tuple[int, int]]:
    """(B, P) of every case: the small queries first, then the B sweep."""
    return [(1, 1000), (1, 1)] + [(b, args.points) for b in args.batches]


def _measure(session, client, ns: str, b: int, p: int, rounds: int, reps: int, rng) -> dict:
    import zenoh

    q = rng.uniform(-1, 1, (b, 7)).astype(np.float32)
    points = rng.uniform(-1, 1, (p, 3)).astype(np.float32)
    query = DistanceQuery(q=q, points=points, mode="min", gradients=True)
    payload, n_reply = encode(query), len(_reply_bytes(query))
    opts = dict(payload=payload, timeout=5.0, target=zenoh.QueryTarget.BEST_MATCHING,
                consolidation=zenoh.ConsolidationMode.NONE)

    def raw(key: str):
        def get() -> None:
            for reply in session.get(f"{ns}/{key}?n={n_reply}", **opts):
                reply.ok.payload.to_bytes()
                break
        return get

    calls = {"raw": raw("raw"), "raw-worker": raw("raw-worker"),
             "idf": lambda: client.query(q, points, mode="min", gradients=True, timeout=5.0)}
    for _ in range(20):  # warm up
        for call in calls.values():
            call()
    per_round: dict[str, list[dict]] = {k: [] for k in PATHS}
    compute: list[float] = []
    for _ in range(rounds):
        times: dict[str, list[float]] = {k: [] for k in PATHS}
        for _ in range(reps):
            for name in PATHS:  # interleaved: the three paths see the same load
                t0 = time.perf_counter()
                result = calls[name]()
                times[name].append(time.perf_counter() - t0)
            compute.append(result.compute_time_s)  # idf's, the last path
        for name in PATHS:
            per_round[name].append(_percentiles(times[name]))
    row = {"B": b, "P": p, "rounds": rounds, "reps": reps, "request_bytes": len(payload), "reply_bytes": n_reply}
    for name in PATHS:
        row[name] = {stat: float(np.median([r[stat] for r in per_round[name]])) for stat in ("p50_s", "p90_s", "p99_s")}
    row["ratio_p50"] = row["idf"]["p50_s"] / row["raw"]["p50_s"]
    row["server_compute"] = _percentiles(compute)
    row["codec"] = _percentiles(codec_time(query, min(reps, 500)))
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/protocol-loopback"))
    parser.add_argument("--batches", type=int, nargs="*", default=[10, 100, 1000, 10000],
                        help="B of the sweep (after the 1×1000 and 1×1 cases)")
    parser.add_argument("--points", type=int, default=16, help="P spheres per query of the sweep")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--reps", type=int, default=400, help="queries per path, round and case (fewer for large B)")
    parser.add_argument("--cpus", default="", metavar="LIST",
                        help="pin the client and its server process to these CPUs (e.g. 1: one core for both; idf/cpus.py)")
    args = parser.parse_args(argv)
    if args.cpus:
        from idf.cpus import parse_cpus, pin_process

        pin_process(parse_cpus(args.cpus))  # the spawned server process inherits it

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
            for b, p in _cases(args):
                reps = min(args.reps, max(10, 2_000_000 // (b * p)))
                rows.append(_measure(session, client, ns, b, p, args.rounds, reps, rng))
                _print(rows[-1])
    finally:
        stop.set()
        server.join(10)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {"what": "MIN queries with gradients, zero-compute server, loopback TCP, separate processes; "
                      "raw = Zenoh get/reply of the same bytes, idf = IdfClient.query end to end; "
                      "medians over rounds of per-round percentiles",
              "host": {"cpus": os.cpu_count(), "loadavg_1m_at_end": os.getloadavg()[0], "python": sys.version.split()[0],
                       "pinned_cpus": args.cpus or None, "date": time.strftime("%Y-%m-%d")},
              "rows": rows}
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    _plot(rows, args.out.with_suffix(".png"))
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.png')}")
    return 0


def _print(r: dict) -> None:
    ms = lambda path, stat: r[path][stat] * 1e3  # noqa: E731
    print(f"B={r['B']:>5} P={r['P']:>5}  " + "  ".join(
        f"{path} p50 {ms(path, 'p50_s'):6.3f} p99 {ms(path, 'p99_s'):6.3f} ms" for path in PATHS)
        + f"  ratio {r['ratio_p50']:4.2f}  server {r['server_compute']['p50_s'] * 1e3:6.3f}"
        f"  codec {r['codec']['p50_s'] * 1e3:6.3f} ms")


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['B']}×{r['P']}" for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(8, 4))
    for i, name in enumerate(PATHS):
        p50 = np.array([r[name]["p50_s"] for r in rows]) * 1e3
        p99 = np.array([r[name]["p99_s"] for r in rows]) * 1e3
        ax.bar(x + (i - 1) * 0.27, p50, 0.27, yerr=[np.zeros_like(p50), p99 - p50], capsize=2,
               label=f"{name} p50 (bar to p99)")
    ax.plot(x + 0.27, [r["codec"]["p50_s"] * 1e3 for r in rows], "k_", markersize=12, label="codec p50 (in process)")
    ax.set(xticks=x, xticklabels=labels, yscale="log", xlabel="B configurations × P points", ylabel="latency [ms]",
           title="idf protocol vs raw Zenoh get/reply, MIN + gradients, zero-compute server")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
