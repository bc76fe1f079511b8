"""Where the end-to-end time of one distance query goes, hop by hop, across the client and server
processes — for issue #5's 1 configuration × 1k points ``min`` query with gradients, or (``--case
rollout``) MPPI's rollout query: 15 000 configurations × 2 spheres, distances only, no arg-mins
(and, as "predicted6", the same states in 6 gathered queries, as with obstacle prediction).

    python -m bench.e2e_trace --device cuda [--case rollout] [--out bench/results/e2e-trace-gpu.json]

For each variant (the server's worker blocking or polling — ``--spin-ms`` —, or blocking with
idle-priority spinners keeping both sides' CPUs awake — ``warm``, idf/cpus.py —, and the server
and client processes pinned to CPUs or not: ``spin@2-3/4-5``, ``warm@2/3``) a real server
process (:class:`~services.idf_server.server.IdfServer`, the shipped model, its default precision)
is started with timestamps added around its steps (Zenoh callback entry, worker start, decode,
handler, encode, reply sent), and the client records its own (build + encode, the reply's arrival
on Zenoh's thread, the waiting thread's wake-up, decode + checks). ``time.perf_counter`` is
CLOCK_MONOTONIC on Linux, one clock for both processes. Per variant: p50 of plain
``IdfClient.query`` round trips (the number the issue's target is about), then the median of each
segment over the traced queries, and a raw Zenoh get/reply of the same byte sizes from the same
server process (the transport's floor in this run).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import queue
import signal
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from bench.kernels import timed_calls
from bench.server import latency_percentiles
from idf.cpus import add_cpu_args, apply_cpu_args, pinned

SEGMENTS = ("client_build_encode", "get_call", "to_server", "hand_over", "decode", "handler", "encode",
            "reply_call", "to_client", "client_wake", "client_decode")
VARIANTS = {"blocking": [], "spin": ["--spin-ms", "5"], "warm": ["--keep-warm"]}  # warm: needs CPUs


def parse_variant(text: str) -> tuple[list[str], str, str]:
    """``name[@SERVER/CLIENT]`` → (server args, server CPU list, client CPU list), e.g. spin@2-3/4-5."""
    name, _, cpus = text.partition("@")
    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {name!r}, expected one of {', '.join(VARIANTS)}[@cpus/cpus]")
    server_cpus, _, client_cpus = cpus.partition("/")
    return VARIANTS[name], server_cpus, client_cpus


def _serve(args: argparse.Namespace) -> int:
    """The instrumented server process (``--serve``): an IdfServer, plus a raw queryable."""
    import protocol.server as ps
    from protocol.bench import raw_answer
    from protocol.keys import Keys
    from protocol.transport import QueryWorker
    from protocol.zenoh_config import ZenohOptions, open_session
    from services.idf_server.server import IdfServer, ServerConfig

    apply_cpu_args(args)  # --cpus / --keep-warm as the services take them
    pc = time.perf_counter
    trace: list[dict] = []

    def wrap_function(mod, name, before: str | None, after: str | None):
        fn = getattr(mod, name)

        def wrapped(*a, **k):
            if before:
                trace[-1][before] = pc()
            out = fn(*a, **k)
            if after:
                trace[-1][after] = pc()
            return out

        setattr(mod, name, wrapped)

    on_query, handle = QueryWorker._on_query, ps.DistanceService._handle

    def traced_on_query(self, query):
        trace.append({"cb": pc()})
        return on_query(self, query)

    def traced_handle(self, queries, received):
        record = trace[-1]  # (after the reply the client's next query may append the next one)
        record["handle"] = pc()
        out = handle(self, queries, received)
        record["done"] = pc()
        return out

    QueryWorker._on_query, ps.DistanceService._handle = traced_on_query, traced_handle
    wrap_function(ps, "decode_query", None, "decoded")
    wrap_function(ps, "encode_reply", "enc0", "enc1")
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    config = ServerConfig(device=args.device, spin_s=args.spin_ms / 1e3)
    with open_session(ZenohOptions(rendezvous=args.rendezvous)) as session:
        raw_q = session.declare_queryable(f"{Keys().prefix}/raw", raw_answer(), complete=True)
        if args.zeros:  # the protocol path alone: protocol.bench's zero-compute answers
            from idf.robot import load_robot
            from protocol.bench import _zeros

            server = ps.serve_distance(session, Keys(), _zeros, ps.ServerInfo(
                "zeros0", "zeros", link_names=tuple(load_robot(shared=True).link_names)), spin_s=config.spin_s)
            ready = {"event": "ready", "precision": "none", "device": "zero-compute handler"}
        else:
            server = IdfServer(session, config)
            ready = {"event": "ready", "precision": server.engine.precision, "device": server.engine.device_name}
        print(json.dumps(ready), flush=True)
        while not stop:
            time.sleep(0.05)
        server.close()
        raw_q.undeclare()
    Path(args.trace).write_text(json.dumps(trace))
    return 0


def _segments(c: dict, s: dict) -> dict:
    return {
        "client_build_encode": c["encoded"] - c["t0"],
        "get_call": c["sent"] - c["encoded"],
        "to_server": s["cb"] - c["encoded"],
        "hand_over": s["handle"] - s["cb"],
        "decode": s["decoded"] - s["handle"],
        "handler": s["enc0"] - s["decoded"],
        "encode": s["enc1"] - s["enc0"],
        "reply_call": s["done"] - s["enc1"],
        "to_client": c["arrived"] - s["enc1"],
        "client_wake": c["woke"] - c["arrived"],
        "client_decode": c["end"] - c["woke"],
        "total": c["end"] - c["t0"],
    }


def _variant(name: str, args: argparse.Namespace, trace_path: Path) -> dict:
    import zenoh

    from idf.robot import load_robot
    from protocol import IdfClient
    from protocol.client import _CONSOLIDATION, _QUERY_ENCODING, _TARGET
    from protocol.codec import encode
    from protocol.transport import ReplyData, spin_until
    from protocol.zenoh_config import ZenohOptions, open_session
    from services.orchestrate import ServiceProcess, free_port, module_argv

    extra, server_cpus, client_cpus = parse_variant(name)
    keep_warm = "--keep-warm" in extra
    if keep_warm and not (server_cpus and client_cpus):
        raise SystemExit(f"{name}: keep-warm variants need CPUs for both sides, e.g. warm@2/3")
    spin_s = 0.005 if "--spin-ms" in extra else 0.0
    rdv = f"tcp/127.0.0.1:{free_port()}"
    proc = ServiceProcess("trace-server", module_argv("bench.e2e_trace", "--serve", "--device", args.device,
                          "--rendezvous", rdv, "--trace", str(trace_path), "--cpus", server_cpus, *extra,
                          *(["--zeros"] if args.zeros else [])), trace_path.parent)  # fmt: skip
    rng = np.random.default_rng(0)
    robot = load_robot(shared=True)
    if args.case == "rollout":  # as Mppi sends it (float32 states, min_distance_values)
        q = robot.random_configurations(args.configs, rng).astype(np.float32)
        y = rng.uniform(-0.8, 0.8, (2, 3)).astype(np.float32)
        radii, gradients, argmin = np.full(2, 0.05, np.float32), False, False
    else:
        q = robot.random_configurations(1, rng)
        y = rng.uniform(-0.8, 0.8, (args.points, 3)).astype(args.points_dtype)
        radii, gradients, argmin = None, True, True
    pc = time.perf_counter
    client_trace: list[dict] = []
    try:
        ready = None
        while ready is None:  # Warp prints its banner on stdout too
            proc.check_alive()
            ready = next((json.loads(x) for x in proc.stdout_lines() if x.startswith('{"event": "ready"')), None)
            time.sleep(0.05)
        with pinned(client_cpus, keep_warm), open_session(ZenohOptions(rendezvous=rdv)) as session:
            client = IdfClient(session, spin_s=spin_s)
            client.wait_for_server(timeout=600)
            key = client.keys.distance

            def plain():
                client.query(q, y, mode="min", gradients=gradients, radii=radii, timeout=5, argmin=argmin)

            def traced():
                c = {"t0": pc()}
                dq = client._build(q, y, "min", gradients, radii, None, 5.0, argmin)
                payload = encode(dq)
                box: queue.SimpleQueue = queue.SimpleQueue()

                def on_reply(reply):
                    c["arrived"] = pc()
                    box.put(ReplyData.of(reply))

                c["encoded"] = pc()
                session.get(key, zenoh.handlers.Callback(on_reply, lambda: None, indirect=False), payload=payload,
                            encoding=_QUERY_ENCODING, timeout=5.0, target=_TARGET, consolidation=_CONSOLIDATION)
                c["sent"] = pc()
                if spin_s:
                    spin_until(box, spin_s)
                first = box.get(timeout=6.0)
                c["woke"] = pc()
                client._finish(dq, first, c["t0"], 5.0, key)
                c["end"] = pc()
                client_trace.append(c)

            from protocol.bench import _reply_bytes  # the zeros answer: the real reply's length

            sample = client._build(q, y, "min", gradients, radii, None, 5.0, argmin)
            request_bytes, reply_bytes = len(encode(sample)), len(_reply_bytes(sample))

            def raw():
                for _ in session.get(f"{client.keys.prefix}/raw?n={reply_bytes}", payload=bytes(request_bytes),
                                     timeout=5.0, target=_TARGET, consolidation=_CONSOLIDATION):
                    break

            calls = [("plain", plain), ("raw", raw)]
            if args.case == "rollout":
                # MPPI with obstacle prediction (τ = 0.3 s, dt = 0.05 s): the same states in 6 groups,
                # each against the spheres at its predicted time, all in flight at once as
                # ClientProvider.min_distance_values_many sends them (the server fuses them); not
                # that method itself: services.controller.common imports pinocchio, which the lite
                # device pack this bench runs from lacks
                groups = [(qs, y + np.float32(0.01 * i)) for i, qs in enumerate(np.array_split(q, 6))]

                async def all_of():
                    return await asyncio.gather(*(client.query_async(qs, pts, mode="min", radii=radii, timeout=5,
                                                                     argmin=False) for qs, pts in groups))

                loop = asyncio.new_event_loop()  # kept (asyncio.run per call: +35–150 ms on the main thread here)
                calls.append(("predicted6", lambda: loop.run_until_complete(all_of())))
            out = {label: latency_percentiles(timed_calls(fn, args.queries, warmup=20)[0]) for label, fn in calls}
            for _ in range(args.queries + 20):
                traced()
    finally:
        proc.stop(grace_s=30)  # SIGINT: the server writes its trace file
    server_trace = json.loads(trace_path.read_text())
    # The server saw the plain queries (warm-up + timed) first, then the traced ones.
    server_trace = server_trace[-len(client_trace):]
    keys = ("cb", "handle", "decoded", "enc0", "enc1", "done")
    segs = [_segments(c, s) for c, s in zip(client_trace[20:], server_trace[20:]) if all(k in s for k in keys)]
    med = {k: statistics.median(s[k] for s in segs) * 1e3 for k in (*SEGMENTS, "total")}
    return {"variant": name, "server_args": extra, "server_cpus": server_cpus, "client_cpus": client_cpus,
            "precision": ready["precision"], "device": ready["device"],
            "request_bytes": request_bytes, "reply_bytes": reply_bytes, "queries": args.queries,
            "plain": out["plain"], "raw": out["raw"], **({"predicted6": out["predicted6"]} if "predicted6" in out else {}),
            "traced_median_ms": med}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--case", default="min", choices=("min", "rollout"),
                   help="min: 1 configuration × --points, with gradients; rollout: --configs × 2 spheres, distances only")
    p.add_argument("--points", type=int, default=1000)
    p.add_argument("--configs", type=int, default=15000, help="rollout: configurations (MPPI: N·H)")
    p.add_argument("--queries", type=int, default=400)
    p.add_argument("--points-dtype", default="float64", choices=("float64", "float32"),
                   help="the points' wire datatype (float32 halves the request)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help="comma list of NAME[@SERVER_CPUS/CLIENT_CPUS], e.g. spin@2-3/4-5 (default: all, unpinned)")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--zeros", action="store_true",
                   help="a zero-compute handler instead of the model (the protocol path alone)")
    p.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--rendezvous", default="", help=argparse.SUPPRESS)
    p.add_argument("--trace", default="", help=argparse.SUPPRESS)
    p.add_argument("--spin-ms", type=float, default=0.0, help=argparse.SUPPRESS)
    add_cpu_args(p.add_argument_group("the --serve process (set by the variants)"))
    args = p.parse_args()
    if args.serve:
        return _serve(args)
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.variants.split(","):
            row = _variant(name, args, Path(tmp) / f"{name.replace('/', '_')}.json")
            rows.append(row)
            t = row["traced_median_ms"]
            pred = f"predicted6 p50 {row['predicted6']['p50_ms']:.3f} ms  " if "predicted6" in row else ""
            print(f"{name:18s} plain p50 {row['plain']['p50_ms']:.3f} ms  {pred}raw p50 {row['raw']['p50_ms']:.3f} ms  "
                  f"traced total {t['total']:.3f} ms  " + " ".join(f"{k}={t[k] * 1e3:.0f}µs" for k in SEGMENTS), flush=True)
    result = {"bench": "e2e-trace", "host": platform.node(), "cpu_count": os.cpu_count(), "case": args.case,
              "points": args.points if args.case == "min" else 2, "configs": 1 if args.case == "min" else args.configs,
              "date": time.strftime("%Y-%m-%d"), "rows": rows}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
