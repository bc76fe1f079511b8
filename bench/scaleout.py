"""Scale-out: distance throughput with 1, 2, 4, 8 ``idf-server`` processes behind one FleetClient.

    python -m bench.scaleout --devices cuda:0,cuda:1,cuda:2,cuda:3   # one server per GPU
    python -m bench.scaleout                                          # every GPU found, else 2 CPU servers

One server is started per entry of ``--devices`` (``idf-server --device cuda:N``; the first alone so
it fills the Warp kernel cache, then the others), all on this host, joined over loopback Zenoh.
For each server count n (the first n servers; the rest stay idle) two workloads run:

* large: one MIN query with gradients of ``--configs`` × ``--points`` (65 536 × 1 024 on GPUs) at a
  time; the fleet cuts it along B across the n servers (and into ≤ 2^24-evaluation shares, the
  servers' limit). pairs/s = B·P / median wall time over ``--reps`` (client side: encode, transfer,
  compute, decode, reassembly);
* small: ``--client-procs`` processes × ``--client-threads`` threads of closed-loop clients, each
  sending ``--small-configs`` × ``--small-points`` MIN queries with gradients for ``--duration-s``;
  aggregate pairs/s, queries/s and latency percentiles.

Efficiency = pairs/s(n) / (n · pairs/s(1)). Writes ``<out>.json`` — ``{"device", "query", "gpus",
"pairs_per_s", "efficiency", ...}`` with ``gpus`` the server counts, plus ``small`` for the second
workload — and ``<out>.png``. Default ``<out>``: bench/results/scaleout (GPUs) or scaleout-cpu.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm
from services.orchestrate import free_port, set_parent_death_signal

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
LOGS = Path(tempfile.gettempdir()) / "idf-scaleout-logs"   # one stderr log per server


@dataclass(frozen=True)
class Workload:
    configs: int            # B of the large query
    points: int             # P of the large query
    reps: int               # timed large queries per server count
    small_configs: int      # B of each small query
    small_points: int       # P of each small query
    client_procs: int       # processes of small clients
    client_threads: int     # closed-loop clients per process
    duration_s: float       # s of small-client load per server count


GPU = Workload(65_536, 1_024, 10, 1, 1_024, 8, 16, 10.0)
CPU = Workload(256, 64, 5, 1, 64, 2, 4, 3.0)


# ---------------------------------------------------------------- servers



def start_server(sid: str, device: str, ns: str, port: int, precision: str, log_dir: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.idf_server", "--device", device, "--server-id", sid, "--namespace", ns,
           "--precision", precision, "--log-level", "WARNING", "--connect", f"tcp/127.0.0.1:{port}", "--no-rendezvous"]
    err = open(log_dir / f"{sid}.log", "wb")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # SIGTERMed if this bench dies, however (PR_SET_PDEATHSIG): no orphan server left running
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=err,
                            preexec_fn=set_parent_death_signal)


def wait_ready(proc: subprocess.Popen, sid: str, timeout: float) -> None:
    ready = threading.Event()

    def read() -> None:  # to the end, so the pipe never fills
        for line in iter(proc.stdout.readline, b""):  # type: ignore[union-attr]
            if line.startswith(b'{"event": "ready"'):
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    if not ready.wait(timeout):
        raise RuntimeError(f"server {sid} not ready within {timeout} s (rc={proc.poll()}; see its log in {LOGS})")


def stop_servers(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()


# ---------------------------------------------------------------- inputs


def inputs(b: int, p: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q (b, 7) rad within the Panda's limits, points (p, 3) m (base frame), radii (p,) m."""
    from idf.robot import load_robot

    robot = load_robot("panda", shared=True)
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.lower, robot.upper, (b, 7)).astype(np.float32)
    return q, rng.uniform(-0.8, 0.8, (p, 3)).astype(np.float32), rng.uniform(0.0, 0.05, p).astype(np.float32)


# ---------------------------------------------------------------- workloads


def large_query(session, keys, ids: list[str], w: Workload) -> dict:
    """Median wall time of the large query on the servers ``ids``."""
    from protocol.fleet import FleetClient, FleetConfig

    q, y, r = inputs(w.configs, w.points, 0)
    # (at least) one share per server, whatever the size
    split = max(1, min(1 << 16, w.configs * w.points // (2 * len(ids))))
    cfg = FleetConfig(servers=tuple(ids), split_evaluations=split)
    with FleetClient(session, keys=keys, config=cfg) as fleet:
        fleet.wait_for_servers(len(ids), timeout=60)
        for _ in range(2):  # per-shape plans, CUDA graphs
            fleet.query(q, y, mode="min", gradients=True, radii=r, timeout=120)
        walls, compute = [], []
        for _ in tqdm(range(w.reps), desc=f"large query, {len(ids)} server(s)", leave=False):
            res = fleet.query(q, y, mode="min", gradients=True, radii=r, timeout=120)
            walls.append(res.latency_s)
            compute.append(res.compute_time_s)
        trace = fleet.last_trace
    wall = statistics.median(walls)
    return {"wall_s": wall, "max_share_compute_s": statistics.median(compute),
            "pairs_per_s": w.configs * w.points / wall, "shares": len(trace.shares)}


def _client_proc(port: int, ns: str, ids: list[str], w: Workload, start, out) -> None:
    """One process of small closed-loop clients (spawned)."""
    from protocol import Keys, ZenohOptions, open_session
    from protocol.fleet import FleetClient, FleetConfig

    q, y, r = inputs(w.small_configs, w.small_points, os.getpid())
    with open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as session, \
            FleetClient(session, keys=Keys("panda", ns), config=FleetConfig(servers=tuple(ids))) as fleet:
        fleet.wait_for_servers(len(ids), timeout=60)
        for _ in range(3):
            fleet.query(q, y, mode="min", gradients=True, radii=r, timeout=10)
        out.put(("ready", None))
        start.wait()
        stop_at = time.monotonic() + w.duration_s
        lat: list[list[float]] = [[] for _ in range(w.client_threads)]
        errors = [0]

        def loop(mine: list[float]) -> None:
            while time.monotonic() < stop_at:
                try:
                    mine.append(fleet.query(q, y, mode="min", gradients=True, radii=r, timeout=10).latency_s)
                except Exception:  # noqa: BLE001 - counted
                    errors[0] += 1

        threads = [threading.Thread(target=loop, args=(lat[i],)) for i in range(w.client_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    out.put(("done", ([x for xs in lat for x in xs], errors[0])))


def small_clients(port: int, ns: str, ids: list[str], w: Workload) -> dict:
    ctx = mp.get_context("spawn")
    start, out = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_client_proc, args=(port, ns, ids, w, start, out), daemon=True)
             for _ in range(w.client_procs)]
    for p in procs:
        p.start()
    for _ in range(w.client_procs):
        kind, _ = out.get(timeout=120)
        assert kind == "ready"
    start.set()
    lat: list[float] = []
    errors = 0
    for _ in tqdm(range(w.client_procs), desc=f"small clients, {len(ids)} server(s)", leave=False):
        kind, (got, errs) = out.get(timeout=w.duration_s + 120)
        lat += got
        errors += errs
    for p in procs:
        p.join(30)
    n = len(lat)
    return {"queries_per_s": n / w.duration_s, "pairs_per_s": n * w.small_configs * w.small_points / w.duration_s,
            "latency_p50_s": float(np.percentile(lat, 50)) if lat else None,
            "latency_p99_s": float(np.percentile(lat, 99)) if lat else None, "errors": errors}


# ---------------------------------------------------------------- main


def default_devices() -> list[str]:
    import warp as wp

    wp.config.quiet = True
    n = wp.get_cuda_device_count() if wp.is_cuda_available() else 0
    return [f"cuda:{i}" for i in range(n)] or ["cpu", "cpu"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", help="comma-separated, one server each: cuda:0,cuda:1,... or cpu,cpu (default: "
                                     "every CUDA device, else two CPU servers)")
    p.add_argument("--counts", help="server counts to measure, e.g. 1,2,4 (default 1,2,4,8 up to the devices)")
    p.add_argument("--precision", default="fp32", help="server precision (see idf-server --precision)")
    for f in Workload.__dataclass_fields__:
        p.add_argument(f"--{f.replace('_', '-')}", type=float if f == "duration_s" else int, default=None,
                       help=f"default {getattr(GPU, f)} on GPUs, {getattr(CPU, f)} on the CPU")
    p.add_argument("--skip-small", action="store_true", help="only the large query")
    p.add_argument("--out", type=Path, help="output path without suffix")
    args = p.parse_args(argv)

    devices = args.devices.split(",") if args.devices else default_devices()
    on_gpu = all(d.startswith("cuda") for d in devices)
    base = GPU if on_gpu else CPU
    w = Workload(**{f: getattr(args, f) if getattr(args, f) is not None else getattr(base, f)
                    for f in Workload.__dataclass_fields__})
    counts = ([int(c) for c in args.counts.split(",")] if args.counts
              else sorted({c for c in (1, 2, 4, 8) if c <= len(devices)} | {len(devices)}))
    if max(counts) > len(devices) or min(counts) < 1:
        p.error(f"--counts {counts}: expected 1..{len(devices)} (one server per --devices entry)")
    out = args.out or RESULTS / ("scaleout" if on_gpu else "scaleout-cpu")
    out.parent.mkdir(parents=True, exist_ok=True)
    LOGS.mkdir(parents=True, exist_ok=True)

    from protocol import IdfClient, Keys, ZenohOptions, open_session

    port, ns = free_port(), f"scaleout{os.getpid()}"
    keys = Keys("panda", ns)
    ids = [f"srv{i}-{d.replace(':', '')}" for i, d in enumerate(devices)]
    procs: list[subprocess.Popen] = []
    large, small = [], []
    with open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as session:
        try:
            for i, (sid, dev) in enumerate(tqdm(list(zip(ids, devices)), desc="starting servers")):
                procs.append(start_server(sid, dev, ns, port, args.precision, LOGS))
                if i == 0:  # the first one compiles the kernels into the cache
                    wait_ready(procs[0], sid, 900)
            for sid, proc in zip(ids[1:], procs[1:]):
                wait_ready(proc, sid, 900)
            statuses = {s.server_id: s for s in IdfClient(session, keys=keys).statuses(timeout=5)}
            for n in tqdm(counts, desc="server counts"):
                large.append(large_query(session, keys, ids[:n], w))
                if not args.skip_small:
                    small.append(small_clients(port, ns, ids[:n], w))
        finally:
            stop_servers(procs)

    def efficiency(rates: list[float]) -> list[float]:
        return [r / (n * rates[0]) for n, r in zip(counts, rates)] if counts[0] == 1 else [None] * len(rates)

    rates = [x["pairs_per_s"] for x in large]
    result = {
        "device": statuses[ids[0]].device if ids[0] in statuses else devices[0],
        "query": f"min, gradients, {w.configs} configs x {w.points} points (one query at a time, split by FleetClient)",
        "gpus": counts, "pairs_per_s": rates, "efficiency": efficiency(rates),
        "wall_s": [x["wall_s"] for x in large], "shares": [x["shares"] for x in large],
        "max_share_compute_s": [x["max_share_compute_s"] for x in large],
        "servers": [{"server_id": sid, "device": statuses[sid].device if sid in statuses else dev}
                    for sid, dev in zip(ids, devices)],
        "workload": asdict(w), "host": platform.node(), "cpu_count": os.cpu_count(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "note": "counts are idf-server processes, one per --devices entry, all on this host over loopback Zenoh",
    }
    if small:
        srates = [x["pairs_per_s"] for x in small]
        result["small"] = {"query": f"min, gradients, {w.small_configs} x {w.small_points}, "
                                    f"{w.client_procs * w.client_threads} closed-loop clients",
                           "pairs_per_s": srates, "efficiency": efficiency(srates),
                           **{k: [x[k] for x in small] for k in ("queries_per_s", "latency_p50_s", "latency_p99_s",
                                                                "errors")}}
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    plot(result, out.with_suffix(".png"))
    for i, n in enumerate(counts):
        line = f"{n} server(s): large {rates[i]:.3g} pairs/s (eff {result['efficiency'][i] or float('nan'):.2f})"
        if small:
            s = result["small"]
            line += (f", small {s['pairs_per_s'][i]:.3g} pairs/s {s['queries_per_s'][i]:.0f} q/s "
                     f"(eff {s['efficiency'][i] or float('nan'):.2f})")
        print(line)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")
    return 0


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = result["gpus"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    series = [("large query", result["pairs_per_s"], result["efficiency"], "-o")]
    if "small" in result:
        series.append(("small clients", result["small"]["pairs_per_s"], result["small"]["efficiency"], "-s"))
    for label, rates, eff, style in series:
        a.plot(n, rates, style, label=label)
        a.plot(n, [rates[0] * k / n[0] for k in n], ":", color=a.lines[-1].get_color(), alpha=0.6)
        if eff[0] is not None:
            b.plot(n, eff, style, label=label)
    a.set(xlabel="servers", ylabel="pairs/s", title=f"throughput (dotted: linear)\n{result['device']}",
          xticks=n, yscale="log")
    b.axhline(0.8, color="gray", ls="--", lw=1, label="target 0.8")
    b.set(xlabel="servers", ylabel="efficiency vs linear", ylim=(0, 1.1), xticks=n, title="scaling efficiency")
    for ax in (a, b):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(result["query"], fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
