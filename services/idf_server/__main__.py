"""``idf-server`` (also ``python -m services.idf_server``): serve a learned distance model over Zenoh.

    idf-server                                   # shipped Panda model, GPU if present else CPU Warp
    idf-server --device cuda:1 --server-id gpu1  # one server per GPU (see docs/scale-out.md)
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading

from idf.alloc import tune_allocator
from idf.cpus import add_cpu_args, apply_cpu_args
from idf.errors import IdfError
from protocol.zenoh_config import add_zenoh_args, open_session
from services.idf_server.server import DEFAULT_MODEL, IdfServer, ServerConfig


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="idf-server", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    d = ServerConfig()
    p.add_argument("--model", default=str(DEFAULT_MODEL), help="weights file (default: the shipped Panda model)")
    p.add_argument("--device", default=d.device, help="auto | cpu | cuda | cuda:N (default auto)")
    p.add_argument("--precision", default=d.precision, help="auto | fp32 | tf32 | fp16 | bf16 | fp16x2 | fp16x3 | bf16x3 (default auto: fp16x3 on CUDA, "
                   "fp32-equivalent there; fp32 on the CPU)")
    p.add_argument("--namespace", default=d.namespace, help="key-expression namespace (default idf)")
    p.add_argument("--server-id", default="", help="id in liveliness/status keys (default <host>-<pid>)")
    p.add_argument("--max-batch", type=int, default=d.max_batch, help="queries coalesced per launch at most")
    p.add_argument("--batch-wait-ms", type=float, default=d.batch_wait_s * 1e3,
                   help="after a query arrives, wait at most this long for more to batch (ms)")
    p.add_argument("--queue-size", type=int, default=d.queue_size, help="queued queries before UNAVAILABLE")
    p.add_argument("--spin-ms", type=float, default=d.spin_s * 1e3,
                   help="after each query, poll this long for the next before blocking (ms; 0: off): lower "
                        "latency for frequent queries, a busy core while they come")
    p.add_argument("--q-tolerance", type=float, default=d.q_tolerance, help="rad accepted beyond the joint limits")
    p.add_argument("--slice-evaluations", type=int, default=None,
                   help="a query costing more evaluations than this runs in slices, other queries answered between "
                        "them, stopping once its client's timeout passed (default: 8192 on the CPU, 1048576 on "
                        "CUDA; 0: never)")
    p.add_argument("--no-warmup", action="store_true", help="report ready before compiling the kernels")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"), type=str.upper)
    add_cpu_args(p)
    add_zenoh_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    tune_allocator()  # megabyte messages without page-fault storms (idf/alloc.py)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        apply_cpu_args(args)
        config = ServerConfig(
            model=args.model, device=args.device, precision=args.precision, namespace=args.namespace,
            server_id=args.server_id, max_batch=args.max_batch, batch_wait_s=args.batch_wait_ms / 1e3,
            queue_size=args.queue_size, q_tolerance=args.q_tolerance, warmup=not args.no_warmup,
            spin_s=args.spin_ms / 1e3, slice_evaluations=args.slice_evaluations,
        )
        with open_session(args) as session:
            server = IdfServer(session, config)
            print(json.dumps({"event": "ready", "server_id": server.service.info.server_id,
                              "model_id": server.engine.model_id, "device": server.service.info.device,
                              "startup_s": round(server.startup_s, 3)}), flush=True)
            try:
                while not stop.wait(0.2):
                    pass
            finally:
                status = server.service.status()
                server.close()
        print(json.dumps({"event": "stopped", "requests_ok": status.requests_ok,
                          "requests_invalid": status.requests_invalid, "requests_failed": status.requests_failed,
                          "requests_expired": status.requests_expired}),
              flush=True)
        return 0
    except IdfError as exc:
        print(f"idf-server: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
