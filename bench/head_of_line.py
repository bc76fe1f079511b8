"""A controller's small query behind point-cloud queries: latency with the server's slicing of long
queries (``--slice-evaluations``, the default) against without (0), measured in the same run.

    python -m bench.head_of_line [--device cpu] [--seconds 20] [--out bench/results/head-of-line-cpu.json]

One ``idf-server`` process per setting (same model, device and flags otherwise). A loader thread
sends long queries back to back (``--long`` B × P min with ∂Γ/∂q, by default 256 × 512 = 131 072
evaluations: seconds on a CPU); a probe sends a small query (1 × 16 min with ∂Γ/∂q, a
controller's) every ``--period-ms`` and records its round trip. Reports p50 / p90 / p99 / max of
the probe and the loader's throughput per setting, the ratios sliced / unsliced, a JSON and a PNG.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NS = "holbench"
HOME = np.float32([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])  # the Panda's ready pose (rad): queries around it


def _server(rdv: str, device: str, slice_evaluations: int | None, log_dir: Path):
    """An ``idf-server`` process (services.orchestrate.ServiceProcess: logs in ``log_dir``)."""
    from services.orchestrate import ServiceProcess, idf_server_argv

    flags = ["--namespace", NS, "--log-level", "WARNING", "--server-id", f"hol-{os.getpid()}"]
    if slice_evaluations is not None:
        flags += ["--slice-evaluations", str(slice_evaluations)]
    return ServiceProcess("idf-server", idf_server_argv(*flags, device=device), log_dir,
                          env={"IDF_ZENOH_RENDEZVOUS": rdv})


def _percentiles(samples: list[float]) -> dict:
    """count, p50/p90/p99/max in ms (protocol.messages.LatencyStats, as servers report theirs)."""
    from protocol.messages import LatencyStats

    st = LatencyStats.of(samples)
    return {"count": st.count, "p50_ms": st.p50_s * 1e3, "p90_ms": st.p90_s * 1e3, "p99_ms": st.p99_s * 1e3,
            "max_ms": st.max_s * 1e3}


def measure(rdv: str, args: argparse.Namespace, slice_evaluations: int | None) -> dict:
    """Probe latencies and loader throughput against one server with ``slice_evaluations``."""
    from protocol import IdfClient, Keys, ProtocolError, ZenohOptions, open_session
    from tqdm import tqdm

    log_dir = Path(tempfile.mkdtemp(prefix="idf-hol-"))
    proc = _server(rdv, args.device, slice_evaluations, log_dir)
    try:
        with open_session(ZenohOptions(rendezvous=rdv)) as session:
            client = IdfClient(session, keys=Keys("panda", NS))
            client.wait_for_server(timeout=300)
            rng = np.random.default_rng(0)
            b, p = args.long
            q_long = (HOME + rng.uniform(-0.3, 0.3, (b, 7))).astype(np.float32)
            y_long = rng.uniform(-0.8, 0.8, (p, 3)).astype(np.float32)
            q_small, y_small = HOME[None], rng.uniform(-0.8, 0.8, (16, 3)).astype(np.float32)
            for _ in range(5):  # warm: plans for both shapes
                client.query(q_small, y_small, gradients=True, timeout=60)
            stop, long_done = threading.Event(), []

            def loader() -> None:
                while not stop.is_set():
                    t0 = time.perf_counter()
                    try:
                        client.query(q_long, y_long, gradients=True, timeout=600)
                        long_done.append(time.perf_counter() - t0)
                    except ProtocolError:
                        pass

            t = threading.Thread(target=loader, daemon=True)
            t.start()
            time.sleep(0.2)
            lat, end = [], time.monotonic() + args.seconds
            with tqdm(total=int(args.seconds), desc=f"slice_evaluations={slice_evaluations}", unit="s") as bar:
                last = time.monotonic()
                while time.monotonic() < end:
                    t0 = time.perf_counter()
                    client.query(q_small, y_small, gradients=True, timeout=600)
                    lat.append(time.perf_counter() - t0)
                    time.sleep(max(0.0, args.period_ms / 1e3 - (time.perf_counter() - t0)))
                    if time.monotonic() - last >= 1.0:
                        bar.update(1)
                        last = time.monotonic()
            stop.set()
            t.join(600)
            status = client.status()
    finally:
        proc.stop()
    evaluations = b * p
    return {"slice_evaluations": slice_evaluations if slice_evaluations is not None else "default",
            "device": status.device, "probe": _percentiles(lat),
            "long_queries": len(long_done), "long_mean_s": float(np.mean(long_done)) if long_done else None,
            "long_evaluations_per_s": evaluations * len(long_done) / sum(long_done) if long_done else None}


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    names = ["p50_ms", "p90_ms", "p99_ms", "max_ms"]
    x = np.arange(len(names))
    for i, run in enumerate(doc["runs"]):
        ax.bar(x + (i - 0.5) * 0.38, [run["probe"][n] for n in names], 0.38,
               label=f"--slice-evaluations {run['slice_evaluations']}")
    ax.set_xticks(x, [n.replace("_ms", "") for n in names])
    ax.set_yscale("log")
    ax.set_ylabel("small-query round trip (ms)")
    ax.set_title(f"1×16 min+grad behind {doc['long'][0]}×{doc['long'][1]} min+grad queries\n{doc['device']}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seconds", type=float, default=20.0, help="probe time per setting (s)")
    ap.add_argument("--period-ms", type=float, default=50.0, help="between probe queries (ms)")
    ap.add_argument("--long", type=int, nargs=2, default=(256, 512), metavar=("B", "P"), help="the loader's query")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if not (0 < args.seconds <= 3600 and 0 < args.period_ms <= 10_000 and min(args.long) >= 1):
        ap.error("--seconds in (0, 3600], --period-ms in (0, 10000], --long B P ≥ 1")
    out = args.out or ROOT / "bench" / "results" / f"head-of-line-{args.device.split(':')[0]}.json"
    from bench.results_io import checked_out, write_result
    from services.orchestrate import free_port

    checked_out(ap, out)
    rdv = f"tcp/127.0.0.1:{free_port()}"
    runs = [measure(rdv, args, None), measure(rdv, args, 0)]
    sliced, whole = runs[0]["probe"], runs[1]["probe"]
    doc = {
        "benchmark": "head_of_line", "date": datetime.date.today().isoformat(), "device": runs[0]["device"],
        "host": platform.node(), "cpus": os.cpu_count(), "long": list(args.long), "period_ms": args.period_ms,
        "seconds": args.seconds, "runs": runs,
        "ratios_unsliced_over_sliced": {k: whole[k] / sliced[k] for k in ("p50_ms", "p90_ms", "p99_ms", "max_ms")},
        "throughput_sliced_over_unsliced": (runs[0]["long_evaluations_per_s"] / runs[1]["long_evaluations_per_s"]
                                            if runs[0]["long_evaluations_per_s"] and runs[1]["long_evaluations_per_s"]
                                            else None),
    }
    print(json.dumps({k: doc[k] for k in ("device", "ratios_unsliced_over_sliced", "throughput_sliced_over_unsliced")}))
    write_result(out, doc, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
