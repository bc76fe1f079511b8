"""A distance query made from a worker thread while the main thread runs Python — the structure of
the MPPI controller (rollout query overlapped with FK and costs) and of QP-IK's ``--idf-pipeline``
— for several GIL switch intervals (``--switch-interval-ms`` of every service, idf/cpus.py).

    python -m bench.gil_contention [--out bench/results/gil-contention-cpu.json]

The worker's reply arrives on a Zenoh thread; the worker then needs the GIL back (to encode the
next query, to decode this reply), and a thread running Python keeps it for up to the switch
interval (5 ms by default) before it must hand it over. Server: a zero-compute distance service
in its own process (protocol.bench's answers), 1 × 1k min+grad queries, 2 ms apart. Reports p50
and p90 of the round trip per interval, with the main thread busy and idle.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import multiprocessing as mp
import sys
import threading
import time
from pathlib import Path

import numpy as np

NS = "gilbench"


def _busy(stop: threading.Event) -> None:
    """Python with small numpy steps, like a torch-eager controller between kernel launches."""
    a = np.ones(64)
    while not stop.is_set():
        for _ in range(50):
            a = a * 1.0000001 + 0.0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--intervals-ms", default="5,1,0.5,0.2")
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    from protocol import IdfClient, Keys, ZenohOptions, open_session
    from protocol.bench import _serve  # protocol.bench's zero-compute server process
    from services.orchestrate import free_port

    port = free_port()
    ctx = mp.get_context("spawn")
    ready, stop_server = ctx.Event(), ctx.Event()
    srv = ctx.Process(target=_serve, args=(port, NS, ready, stop_server), daemon=True)
    srv.start()
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (1, 7)).astype(np.float32)
    y = rng.uniform(-0.8, 0.8, (1000, 3)).astype(np.float32)
    rows = []
    default = sys.getswitchinterval()
    try:
        if not ready.wait(60):
            raise RuntimeError("the zero-compute server did not start")
        with open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as s:
            client = IdfClient(s, keys=Keys("panda", NS))
            client.wait_for_server(30)
            for busy in (True, False):
                for ms in (float(v) for v in args.intervals_ms.split(",")):
                    sys.setswitchinterval(ms / 1e3)
                    stop = threading.Event()
                    worker = threading.Thread(target=_busy, args=(stop,)) if busy else None
                    if worker:
                        worker.start()
                    xs = []
                    try:
                        for _ in range(args.queries + 20):
                            t0 = time.perf_counter()
                            client.query(q, y, mode="min", gradients=True, timeout=5)
                            xs.append(time.perf_counter() - t0)
                            time.sleep(0.002)
                    finally:
                        stop.set()
                        if worker:
                            worker.join()
                    xs = np.asarray(xs[20:]) * 1e3
                    rows.append({"switch_interval_ms": ms, "main_thread": "busy" if busy else "idle",
                                 "p50_ms": float(np.percentile(xs, 50)), "p90_ms": float(np.percentile(xs, 90)),
                                 "queries": args.queries})
                    r = rows[-1]
                    print(f"main thread {r['main_thread']:4s}  switch interval {ms:5.2f} ms  "
                          f"query p50 {r['p50_ms']:.3f} ms  p90 {r['p90_ms']:.3f} ms", flush=True)
    finally:
        sys.setswitchinterval(default)
        stop_server.set()
        srv.join(10)
    doc = {"bench": "gil-contention", "host": platform.node(), "cpus": os.cpu_count(),
           "date": time.strftime("%Y-%m-%d"), "what": __doc__.split("\n\n")[1].replace("\n", " "), "rows": rows}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
