"""A replanning client that abandons queries: the server's goodput with cancelling (protocol 1.4
CancelQuery) against without, measured in the same run.

    python -m bench.cancel [--device cpu] [--seconds 30] [--replan-ms 1000] [--out bench/results/cancel-cpu.json]

A planner sends a point-cloud query (B × 256 min with ∂Γ/∂q, B drawn so that its compute time on
this server is 0.3–3 × the replanning period, the same draws in both settings) with a generous timeout (10 s), waits at most one
period (``--replan-ms``), and otherwise abandons it (its asyncio task is cancelled) for a fresh
one. With cancelling, the abandoned query's CancelQuery stops it on the server; without (the
client's ``client_id`` 0: a 1.3 client), the server computes every abandoned query to its end or
its deadline, and the fresh ones queue behind it. One ``idf-server`` process per setting. Reports
answered queries per second (goodput), their latency, what the server computed for nobody, the
ratios cancel / no cancel, a JSON and a PNG.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.head_of_line import HOME, NS, _percentiles, _server

ROOT = Path(__file__).resolve().parents[1]
POINTS = 256
TIMEOUT_S = 10.0


def _inputs(rng: np.random.Generator, b: int) -> tuple[np.ndarray, np.ndarray]:
    q = (HOME + rng.uniform(-0.3, 0.3, (b, 7))).astype(np.float32)
    return q, rng.uniform(-0.8, 0.8, (POINTS, 3)).astype(np.float32)


def calibrate(client, period_s: float) -> tuple[int, int, float]:
    """(B_lo, B_hi, s per row): rows whose compute time is 0.3 and 3 × the period."""
    rng = np.random.default_rng(1)
    b = 8
    while True:
        q, y = _inputs(rng, b)
        client.query(q, y, gradients=True, timeout=600)  # warm this shape's plan
        t = min(client.query(q, y, gradients=True, timeout=600).compute_time_s for _ in range(2))
        if t >= 0.1 * period_s or b >= 65536:
            break
        b *= 4
    per_row = t / b
    lo, hi = (max(1, min(65536, int(f * period_s / per_row))) for f in (0.3, 3.0))
    return lo, hi, per_row


async def _plan_loop(client, args: argparse.Namespace, rows: tuple[int, int]) -> dict:
    rng = np.random.default_rng(0)
    period = args.replan_ms / 1e3
    answered, abandoned, failed = [], 0, 0
    start = time.monotonic()
    end = start + args.seconds
    pending: set[asyncio.Task] = set()
    while time.monotonic() < end:
        q, y = _inputs(rng, int(rng.integers(rows[0], rows[1] + 1)))
        task = asyncio.ensure_future(client.query_async(q, y, gradients=True, timeout=TIMEOUT_S))
        done, _ = await asyncio.wait({task}, timeout=period)
        if task in done:
            try:
                answered.append(task.result().latency_s)
            except Exception:  # noqa: BLE001 - counted (UNAVAILABLE, TIMEOUT...)
                failed += 1
        else:
            abandoned += 1
            task.cancel()  # IdfClient puts a CancelQuery, unless its client_id is 0
            pending.add(task)
    elapsed = time.monotonic() - start  # up to one period beyond --seconds
    await asyncio.gather(*pending, return_exceptions=True)
    return {"answered": len(answered), "abandoned": abandoned, "failed": failed, "latency": answered,
            "elapsed_s": elapsed}


def measure(rdv: str, args: argparse.Namespace, cancel: bool, rows: tuple[int, int] | None = None) -> dict:
    """One setting on a fresh server; ``rows`` (B range) calibrated here when None."""
    from protocol import IdfClient, Keys, ZenohOptions, open_session

    log_dir = Path(tempfile.mkdtemp(prefix="idf-cancel-"))
    proc = _server(rdv, args.device, None, log_dir)
    try:
        with open_session(ZenohOptions(rendezvous=rdv)) as session:
            client = IdfClient(session, keys=Keys("panda", NS))
            client.wait_for_server(timeout=300)
            lo, hi, per_row = calibrate(client, args.replan_ms / 1e3)
            if rows is not None:  # the first setting's: the same queries in both
                lo, hi = rows
            if not cancel:
                client.client_id = 0  # its queries cannot be cancelled, as a 1.3 client's
            before = client.status()
            print(f"cancel={cancel}: B in [{lo}, {hi}] × {POINTS} points, {per_row * 1e3:.3g} ms per row", flush=True)
            run = asyncio.run(_plan_loop(client, args, (lo, hi)))
            # what the server still computes for nobody, after the planner stopped: wait until idle
            t_stop, drained = time.monotonic(), None
            while time.monotonic() - t_stop < TIMEOUT_S + 5:
                s = client.status()
                if (s.requests_ok + s.requests_failed + s.requests_invalid
                        - before.requests_ok - before.requests_failed - before.requests_invalid) >= \
                        run["answered"] + run["abandoned"] + run["failed"]:
                    drained = time.monotonic() - t_stop
                    break
                time.sleep(0.1)
            after = client.status()
    finally:
        proc.stop()
    return {"cancel": cancel, "device": after.device, "rows": [lo, hi], "s_per_row": per_row,
            "answered": run["answered"], "abandoned": run["abandoned"], "failed": run["failed"],
            "goodput_per_s": run["answered"] / run["elapsed_s"], "planning_s": run["elapsed_s"], "latency": _percentiles(run["latency"]),
            "server": {"ok": after.requests_ok - before.requests_ok,
                       "cancelled": after.requests_cancelled - before.requests_cancelled,
                       "expired": after.requests_expired - before.requests_expired,
                       "computed_for_nobody": after.requests_ok - before.requests_ok - run["answered"]},
            "busy_after_stop_s": drained}


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(7.6, 3.4))
    labels = ["cancel" if r["cancel"] else "no cancel" for r in doc["runs"]]
    a.bar(labels, [r["goodput_per_s"] for r in doc["runs"]], color=["tab:green", "tab:red"])
    a.set_ylabel("answered queries / s")
    bottom = np.zeros(len(labels))
    for name, values, color in (
            ("answered", [r["answered"] for r in doc["runs"]], "tab:green"),
            ("computed for nobody", [r["server"]["computed_for_nobody"] for r in doc["runs"]], "tab:red"),
            ("cancelled", [r["server"]["cancelled"] for r in doc["runs"]], "tab:gray"),
            ("expired (timeout)", [r["server"]["expired"] for r in doc["runs"]], "tab:orange")):
        b.bar(labels, values, bottom=bottom, color=color, label=name)
        bottom += np.asarray(values, float)
    b.set_ylabel("the server's queries")
    b.set_ylim(0, max(1.0, bottom.max()) * 1.5)  # room for the legend
    b.legend(fontsize=7, loc="upper center", ncol=2)
    fig.suptitle(f"replanning every {doc['replan_ms']:g} ms, abandoned queries cancelled or not\n{doc['device']}",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seconds", type=float, default=30.0, help="planning time per setting (s)")
    ap.add_argument("--replan-ms", type=float, default=1000.0, help="the planner's period (ms)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if not (0 < args.seconds <= 3600 and 1 <= args.replan_ms <= 10_000):
        ap.error("--seconds in (0, 3600], --replan-ms in [1, 10000]")
    out = args.out or ROOT / "bench" / "results" / f"cancel-{args.device.split(':')[0]}.json"
    from bench.results_io import checked_out, write_result
    from services.orchestrate import free_port

    checked_out(ap, out)
    rdv = f"tcp/127.0.0.1:{free_port()}"
    first = measure(rdv, args, True)
    runs = [first, measure(rdv, args, False, tuple(first["rows"]))]
    yes, no = runs
    doc = {
        "benchmark": "cancel", "date": datetime.date.today().isoformat(), "device": yes["device"],
        "host": platform.node(), "cpus": os.cpu_count(), "replan_ms": args.replan_ms, "seconds": args.seconds,
        "points": POINTS, "timeout_s": TIMEOUT_S, "runs": runs,
        "answered": {"cancel": yes["answered"], "no_cancel": no["answered"]},
        "computed_for_nobody": {"cancel": yes["server"]["computed_for_nobody"],
                                "no_cancel": no["server"]["computed_for_nobody"]},
        # None when the no-cancel run answered nothing (its backlog never cleared)
        "goodput_cancel_over_no_cancel": yes["goodput_per_s"] / no["goodput_per_s"] if no["goodput_per_s"] else None,
        "p50_no_cancel_over_cancel": (no["latency"]["p50_ms"] / yes["latency"]["p50_ms"]
                                      if yes["answered"] and no["answered"] else None),
    }
    print(json.dumps({k: doc[k] for k in ("device", "answered", "computed_for_nobody", "goodput_cancel_over_no_cancel",
                                          "p50_no_cancel_over_cancel")}))
    write_result(out, doc, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
