"""Per-period trace of one in-process MPPI episode on a scenario (no Zenoh; the pilot's setup):
goal distance, the learned minimum clearance and the chosen plan's collision cost, as JSON and a
plot. Made to see why a trial ends short of the goal (session 17: the mean creeping 1–2 cm short
between a sphere's passes on fig2 seed 80).

    .venv/bin/python bench/mppi_trace.py --seed 80 --sim 6 --out /tmp/trace-80.json
    .venv/bin/python bench/mppi_trace.py --seed 80 --mppi precision_std=0.1 --out /tmp/trace-80-off.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def trace(seed: int, sim_s: float, overrides: str, scenario: str, heuristic: bool, particles: int, horizon: int) -> dict:
    """The pilot's trial (:func:`bench.mppi_pilot.run_trial`) run for ``sim_s`` with its per-period rows."""
    from bench.mppi_pilot import parse_mppi, parse_variant, run_trial

    variant = "on" if heuristic else "off"
    record = run_trial({"variant": variant, "seed": seed, "period": 0.01, "heuristic": parse_variant(variant)[1],
                        "mppi": parse_mppi(overrides, "--mppi"), "particles": particles, "horizon": horizon,
                        "max_sim_s": sim_s, "scenario": scenario, "trace": True})
    return record | {"scenario": scenario, "mppi": overrides, "particles": particles, "horizon": horizon}


def plot(doc: dict, path: Path, tolerance_m: float = 0.01) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["t"] for r in doc["rows"]])
    fig, ax = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    ax[0].semilogy(t, [r["goal_distance_m"] * 100 for r in doc["rows"]])
    ax[0].axhline(tolerance_m * 100, color="k", lw=0.8, ls="--", label="tolerance")
    ax[0].set(ylabel="goal distance [cm]")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, [r["learned_clearance_m"] * 100 for r in doc["rows"]], label="learned min clearance")
    ax[1].set(ylabel="clearance [cm]")
    ax[1].legend(fontsize=8)
    ax[2].plot(t, [r["std_min"] for r in doc["rows"]], label="min σ")
    ax[2].set(xlabel="sim time [s]", ylabel="σ [rad/s²]")
    ax[2].legend(fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(f"MPPI trace, {doc['scenario']} seed {doc['seed']} ({doc['mppi'] or 'defaults'})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--sim", type=float, default=6.0, help="sim s to run")
    p.add_argument("--scenario", default="fig2")
    p.add_argument("--mppi", default="", help="MppiConfig overrides field=value,... (cost.field=value too)")
    p.add_argument("--heuristic", action="store_true", help="eq. (4) on")
    p.add_argument("--particles", type=int, default=500)
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--out", required=True, help="JSON; the PNG goes beside it")
    a = p.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    doc = trace(a.seed, a.sim, a.mppi, a.scenario, a.heuristic, a.particles, a.horizon)
    out = Path(a.out)
    out.write_text(json.dumps(doc) + "\n")
    plot(doc, out.with_suffix(".png"))
    print(f"reached {doc['reached']} (time to goal {doc['time_to_goal_s']}), true min clearance "
          f"{doc['min_clearance_m'] * 100:.1f} cm → {out}, {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
