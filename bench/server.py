"""``make bench``: the server benchmark — kernels against torch, and end to end over Zenoh.

One run writes JSON lines to ``bench/results/server-<cpu|gpu>.jsonl`` and prints a table:

* every case of :mod:`bench.kernels` (Warp against torch eager autograd / torch.func for pairs with
  gradients, ``min`` against torch eager), measured in this run;
* end to end: a real ``idf-server`` process on the same device, an :class:`protocol.IdfClient` on
  loopback, a 1 configuration × 1k points ``min`` query with gradients, p50/p99 of the round trip;
  the baseline in the same run is the same call on an in-process engine (``impl`` = ``warp-inprocess``),
  so ``× baseline`` is what Zenoh, the codec and the server loop add.

    python -m bench.server                 # CPU here (sizes shrink on CPU)
    python -m bench.server --device cuda   # on the GPU machine
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import sys
import time
from pathlib import Path

import numpy as np

from bench.kernels import RESULTS, plot, print_table, run_kernel_benchmarks, timed_calls
from services.orchestrate import ServiceProcess, free_port, idf_server_argv

ROOT = Path(__file__).resolve().parents[1]



def latency_percentiles(samples: list[float]) -> dict:
    """p50/p99/mean in ms of wall seconds."""
    a = np.asarray(samples) * 1e3
    return dict(p50_ms=float(np.percentile(a, 50)), p99_ms=float(np.percentile(a, 99)), mean_ms=float(a.mean()))


def _timed(call, queries: int, warmup: int) -> tuple[list[float], list[float]]:
    """Wall seconds of ``queries`` calls after ``warmup`` untimed ones, and each result's
    ``compute_time_s`` (NaN where the result has none)."""
    wall, results = timed_calls(call, queries, warmup)
    return wall, [getattr(res, "compute_time_s", float("nan")) for res in results]


def end_to_end(weights_path: str, device: str, device_name: str, queries: int, configs: int = 1,
               points: int = 1000, spin_s: float = 0.0, cpus: tuple[str, str] = ("", ""),
               keep_warm: bool = False, rust_client: Path | None = None) -> list[dict]:
    """Round trips of a min+gradients query through a real server process, and the in-process
    baseline; plus the same server answering a 1 × 1-point query without gradients (``tiny``:
    the fixed cost of Zenoh, encoding and the server's queue, next to its compute time).
    ``cpus`` = (server, client) CPU lists ("" = any CPU): the server's ``--cpus``, and this
    process pinned the same way while its client queries (idf/cpus.py); ``keep_warm`` adds
    idle-priority spinners on both sets (the server's ``--keep-warm``). ``rust_client``: the Rust
    client's ``idf-query`` (clients/rust) also times both queries against the same server, pinned
    and kept warm as this process (rows ``rust-zenoh``, ``rust-zenoh-tiny``)."""
    from idf.cpus import pinned
    from idf.model.weights import load_weights
    from idf.robot import load_robot
    from protocol import IdfClient
    from protocol.zenoh_config import ZenohOptions, open_session
    from services.idf_server.engine import IdfEngine

    rng = np.random.default_rng(0)
    robot = load_robot(shared=True)
    q = robot.random_configurations(configs, rng)
    y = rng.uniform(-0.8, 0.8, (points, 3))
    engine = IdfEngine(load_weights(weights_path), device=device, precision="auto")  # the server's default
    name = engine.device_name if device_name == device else device_name  # (--e2e-only: no kernel rows named it)
    base = dict(bench="server-e2e", device=name, precision=engine.precision, mode="min", configs=configs,
                points=points, pairs=configs * points, gradients=True, spin_ms=spin_s * 1e3,
                server_cpus=cpus[0], client_cpus=cpus[1], keep_warm=keep_warm)
    local, _ = _timed(lambda: engine.min(q, y, gradients=True), queries, warmup=5)
    local_tiny, _ = _timed(lambda: engine.min(q, y[:1]), queries, warmup=5)  # the tiny query's own baseline
    del engine

    rdv = f"tcp/127.0.0.1:{free_port()}"
    logs = tempfile.TemporaryDirectory(prefix="idf-bench-e2e-")
    proc = ServiceProcess("idf-server", idf_server_argv("--log-level", "WARNING", "--spin-ms", spin_s * 1e3,
                          "--cpus", cpus[0], *(["--keep-warm"] if keep_warm else []), model=weights_path, device=device),
                          Path(logs.name), env={"IDF_ZENOH_RENDEZVOUS": rdv})  # fmt: skip
    try:
        with pinned(cpus[1], keep_warm), open_session(ZenohOptions(rendezvous=rdv)) as session:
            client = IdfClient(session, spin_s=spin_s)
            client.wait_for_server(timeout=600)
            remote, compute = _timed(lambda: client.query(q, y, mode="min", gradients=True, timeout=30), queries, 10)
            tiny, tiny_compute = _timed(lambda: client.query(q, y[:1], mode="min", timeout=30), queries, 10)
            rust = [] if rust_client is None else _rust_rows(rust_client, rdv, q, y, queries, Path(logs.name))
    finally:
        proc.stop(grace_s=20)
        logs.cleanup()
    lp, rp, tp = latency_percentiles(local), latency_percentiles(remote), latency_percentiles(tiny)
    ltp = latency_percentiles(local_tiny)
    return [
        {**base, "impl": "warp-inprocess", **lp, "pairs_per_s": configs * points / np.median(local), "x_baseline": 1.0},
        {**base, "impl": "warp-zenoh", **rp, "pairs_per_s": configs * points / np.median(remote),
         "server_compute_p50_ms": float(np.median(compute) * 1e3), "x_baseline": rp["p50_ms"] / lp["p50_ms"]},
        {**base, "impl": "warp-zenoh-tiny", "points": 1, "pairs": configs, "gradients": False, **tp,
         "pairs_per_s": configs / np.median(tiny), "server_compute_p50_ms": float(np.median(tiny_compute) * 1e3),
         "x_baseline": tp["p50_ms"] / ltp["p50_ms"], "baseline_p50_ms": ltp["p50_ms"]},
    ] + [{**base, **r, "x_baseline": r["p50_ms"] / (ltp if r["impl"].endswith("-tiny") else lp)["p50_ms"]} for r in rust]


def _rust_rows(binary: Path, rdv: str, q: np.ndarray, y: np.ndarray, queries: int, tmp: Path) -> list[dict]:
    """The Rust client (its process inherits this one's CPU affinity) timing the 1 × P min+grad
    query and the 1-point one: its JSON rows, as ``rust-zenoh`` and ``rust-zenoh-tiny``."""
    rows = []
    for impl, pts, grad in (("rust-zenoh", y, True), ("rust-zenoh-tiny", y[:1], False)):
        spec = tmp / f"{impl}.json"
        spec.write_text(json.dumps(dict(mode="min", q=q.tolist(), points=pts.tolist(), gradients=grad)))
        out = subprocess.run([str(binary), "--input", str(spec), "--repeat", str(queries), "--warmup", "10",
                              "--timeout", "30"], capture_output=True, text=True, timeout=600,
                             env=dict(os.environ, IDF_ZENOH_RENDEZVOUS=rdv))  # fmt: skip
        if out.returncode != 0:
            raise RuntimeError(f"{binary}: exit {out.returncode}: {out.stderr[-500:]}")
        r = json.loads(out.stdout)
        rows.append(dict(impl=impl, points=len(pts), pairs=len(q) * len(pts), gradients=grad,
                         p50_ms=r["p50_ms"], p99_ms=r["p99_ms"], mean_ms=r["mean_ms"],
                         pairs_per_s=len(q) * len(pts) / (r["p50_ms"] * 1e-3),
                         server_compute_p50_ms=r["server_compute_p50_ms"]))  # fmt: skip
    return rows


def rust_client_path(arg: str) -> Path | None:
    """``--rust-client``: "auto" (the release build of clients/rust if there is one), "none", or a path."""
    if arg == "none":
        return None
    if arg == "auto":
        built = ROOT / "clients/rust/target/release/idf-query"
        return built if built.exists() else None
    path = Path(arg)
    if not path.exists():
        raise SystemExit(f"--rust-client: {path} does not exist (build it: make rust-client)")
    return path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--model", default=str(ROOT / "services/idf_server/models/panda.npz"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--precisions", default=None, help="comma list (default: fp32 on CPU, all on CUDA)")
    p.add_argument("--queries", type=int, default=300, help="end-to-end round trips")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--no-e2e", action="store_false", dest="e2e", help="kernel rows only")
    p.add_argument("--spin-ms", type=float, default=0.0,
                   help="also end to end with the server and the client polling this long (ms) before blocking")
    p.add_argument("--e2e-only", action="store_true", help="no kernel rows")
    p.add_argument("--e2e-cpus", default="", metavar="SERVER/CLIENT",
                   help="also end to end with the server pinned to SERVER CPUs and the client to CLIENT CPUs "
                        "(e.g. 2/2: one core for both; idf/cpus.py)")
    p.add_argument("--keep-warm", action="store_true", help="with --e2e-cpus: also rows with idle-priority spinners "
                   "keeping those CPUs from halting (idf/cpus.py KeepWarm)")
    p.add_argument("--rust-client", default="auto", metavar="auto|none|PATH",
                   help="also time the Rust client (clients/rust idf-query) against the same server; "
                        "auto: its release build if present (make rust-client)")
    args = p.parse_args()
    rust = rust_client_path(args.rust_client)

    import torch
    import warp as wp

    from idf.model.weights import load_weights

    wp.config.quiet = True
    if not args.device.startswith("cuda"):
        from services.idf_server.selection import EngineConfig

        # like with like: torch on as many threads as the engine splits its CPU launches over
        torch.set_num_threads(EngineConfig.from_env().resolved_cpu_threads())
    weights = load_weights(args.model)
    precisions = tuple(args.precisions.split(",")) if args.precisions else None
    rows = [] if args.e2e_only else run_kernel_benchmarks(weights, args.device, args.quick, precisions)
    device_name = rows[0]["device"] if rows else args.device
    out = args.out or RESULTS / f"server-{'gpu' if args.device.startswith('cuda') else 'cpu'}.jsonl"
    out.parent.mkdir(parents=True, exist_ok=True)
    stamp = dict(model=weights.model_id, host=platform.node(), date=time.strftime("%Y-%m-%d"),
                 torch_threads=torch.get_num_threads(), quick=args.quick)
    with open(out, "w") as f:  # the kernel rows first: a run cut short still leaves them
        for r in rows:
            f.write(json.dumps({**r, **stamp}) + "\n")
    print_table(rows)
    if rows:
        plot(rows, out.with_suffix(".png"))
    if not args.e2e:
        print(f"wrote {out}")
        return 0
    n = 50 if args.quick else args.queries
    e2e = end_to_end(args.model, args.device, device_name, n, rust_client=rust)
    server_cpus, _, client_cpus = args.e2e_cpus.partition("/")
    extra = [("-spin", dict(spin_s=args.spin_ms / 1e3), args.spin_ms > 0),
             ("-pinned", dict(cpus=(server_cpus, client_cpus)), bool(args.e2e_cpus)),
             ("-pinned-warm", dict(cpus=(server_cpus, client_cpus), keep_warm=True), bool(args.e2e_cpus and args.keep_warm))]
    for suffix, kwargs, wanted in extra:
        if wanted:  # (each run repeats the in-process row: kept from the first only)
            e2e += [{**r, "impl": r["impl"] + suffix} for r in end_to_end(args.model, args.device, device_name, n,
                                                                          rust_client=rust, **kwargs)
                    if r["impl"] != "warp-inprocess"]
    with open(out, "a") as f:
        for r in e2e:
            f.write(json.dumps({**r, **stamp}) + "\n")
    print("\nend to end (1 × 1k min + gradients; tiny: 1 × 1 point, no gradients):")
    for r in e2e:
        extra = f"  server compute p50 {r['server_compute_p50_ms']:.3f} ms" if "server_compute_p50_ms" in r else ""
        print(f"  {r['impl']:21s} p50 {r['p50_ms']:8.3f} ms  p99 {r['p99_ms']:8.3f} ms  × baseline {r['x_baseline']:.2f}{extra}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
