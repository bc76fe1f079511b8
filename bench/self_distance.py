"""What MPPI's self-collision term costs on a device (idf/control/self_distance.py).

    python -m bench.self_distance [--device cuda] [--states 15000] [--out bench/results/self-distance-cuda.json]
    python -m bench.self_distance --render bench/results/self-distance-cuda.json   # its PNG again

The sphere bound of every link pair at N·H rollout states spread around the ready pose, timed on
``--device`` for the three ways MPPI can ask for it — the coarse model alone, refined by the fine
one where the coarse bound is inside MPPI's margin (what MPPI runs), refined everywhere — each as a
ratio against the coarse pass in the same run; on a GPU also the same three on the CPU (torch,
this process's threads) and the largest difference between the device's bounds and the CPU's.
Then one MPPI step (N = 500, H = 30, no obstacles, stage times synchronized) with the term against
without, alternated, the best of two rounds each, and where the step's time goes ("cost" holds
the term). Without matplotlib (a GPU machine's bundle) the JSON is written alone; ``--render``
draws its PNG elsewhere. ``bench.self_collision`` measures the bound's tightness against coal (CPU only).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from bench.results_io import checked_out, write_result

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
MODES = (("coarse", -np.inf), ("refined_at_margin", None), ("refined", np.inf))


def rollout_like_states(n: int, dof: int) -> np.ndarray:
    """(n, dof) rad: configurations spread around the ready pose (σ 0.4 rad), like rollouts."""
    return READY + 0.4 * np.random.default_rng(1).standard_normal((n, dof))


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def per_state_us(sd, q, margin: float, reps: int) -> dict[str, float]:
    """µs a state of each mode (after a warm-up call), the device synchronized around each batch."""
    out = {}
    for key, below in MODES:
        below = margin if below is None else below
        sd.link_pair_distances(q, refine_below=below)
        _sync(q.device)
        n = max(1, reps // 3) if key == "refined" else reps
        t0 = time.perf_counter()
        for _ in range(n):
            sd.link_pair_distances(q, refine_below=below)
        _sync(q.device)
        out[key] = (time.perf_counter() - t0) / n / len(q) * 1e6
    return out


def mppi_steps(robot, device: str, rounds: int = 2, steps: int = 10) -> dict:
    from idf.control.mppi import CostConfig, Mppi, MppiConfig

    goal = robot.ee_pose(READY)[:3, 3] + np.array([0.2, 0.1, -0.1])
    best: dict[str, dict] = {}
    for _ in range(rounds):
        for key, w in (("off", 0.0), ("on", CostConfig().self_collision)):
            m = Mppi(robot, None, MppiConfig(cost=CostConfig(self_collision=w)), device=device)
            for _ in range(3):
                m.step(READY, np.zeros(robot.dof), goal)
            stages: dict[str, float] = {}
            for _ in range(steps):
                for k, v in m.step(READY, np.zeros(robot.dof), goal).timing.items():
                    stages[k] = stages.get(k, 0.0) + v / steps
            if key not in best or stages["total"] < best[key]["total"]:
                best[key] = stages
    ms = {k: {s: v * 1e3 for s, v in t.items()} for k, t in best.items()}
    return {"particles": MppiConfig().particles, "horizon": MppiConfig().horizon, "stages_ms": ms,
            "step_on_ms": ms["on"]["total"], "step_off_ms": ms["off"]["total"],
            "step_ratio": ms["on"]["total"] / ms["off"]["total"],
            "term_ms": ms["on"]["cost"] - ms["off"]["cost"]}


def _plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    keys = [k for k, _ in MODES]
    x = np.arange(len(keys))
    sides = [(doc["device"], doc["us_per_state"])] + ([("cpu", doc["cpu_us_per_state"])] if "cpu_us_per_state" in doc else [])
    for i, (name, t) in enumerate(sides):
        a.bar(x + 0.4 * i, [t[k] for k in keys], width=0.4, label=name)
    a.set(xticks=x + 0.2 * (len(sides) - 1), xticklabels=["coarse", "refined at margin", "refined everywhere"],
          yscale="log", ylabel="µs per rollout state", title=f"sphere bound, {doc['states']} states ({doc['balls']['coarse']} coarse / "
          f"{doc['balls']['fine']} fine balls)")
    a.legend()
    st = doc["mppi"]["stages_ms"]
    stages = [s for s in st["on"] if s != "total"]
    bottom = np.zeros(2)
    for s in stages:
        v = np.array([st["off"][s], st["on"][s]])
        b.bar(["term off", "term on"], v, bottom=bottom, label=s)
        bottom += v
    b.set(ylabel="ms per MPPI step", title=f"MPPI step on {doc['device']} (N={doc['mppi']['particles']}, "
          f"H={doc['mppi']['horizon']}, no obstacles): ×{doc['mppi']['step_ratio']:.2f}")
    b.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help='"cpu", "cuda[:i]" or "auto"')
    ap.add_argument("--states", type=int, default=15000, help="rollout states a batch (MPPI: N·H)")
    ap.add_argument("--reps", type=int, default=5, help="timed batches a mode (refined everywhere: a third)")
    ap.add_argument("--mppi-steps", type=int, default=10, help="timed MPPI steps a round (0: skip the step)")
    ap.add_argument("--out", type=Path, default=None, help="default bench/results/self-distance-<device>.json")
    ap.add_argument("--render", type=Path, metavar="JSON", help="draw the PNG of an earlier result and stop")
    args = ap.parse_args(argv)
    if args.render is not None:
        import json

        try:
            doc = json.loads(args.render.read_text())
            _plot(doc, args.render.with_suffix(".png"))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            ap.error(f"--render {args.render}: not a readable self-distance result with an MPPI step ({exc})")
        print(f"wrote {args.render.with_suffix('.png')}")
        return 0
    if args.states < 1 or args.reps < 1 or args.mppi_steps < 0:
        ap.error("--states and --reps: expected ≥ 1; --mppi-steps: ≥ 0")
    import torch

    from idf.control.mppi import CostConfig, resolve_device
    from idf.control.self_distance import SelfDistance
    from idf.errors import IdfError
    from idf.robot import load_robot

    try:
        device = resolve_device(args.device)
    except IdfError as exc:
        ap.error(str(exc))
    out = checked_out(ap, args.out or Path(f"bench/results/self-distance-{device.type}.json"))
    robot = load_robot("panda")
    margin = CostConfig().self_collision_margin
    states = rollout_like_states(args.states, robot.dof)
    q_cpu = torch.tensor(states, dtype=torch.float32)
    sd = SelfDistance(robot)  # constants follow the device of q
    q = q_cpu.to(device)
    doc = {"bench": "self-distance", "date": date.today().isoformat(), "host": platform.node(),
           "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "device": str(device), "card": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
           "torch": torch.__version__, "states": args.states, "margin_m": margin,
           "balls": {"coarse": sd.levels[0].spheres.count, "fine": sd.levels[1].spheres.count},
           "link_pairs": len(sd.link_pairs)}
    coarse = sd.link_pair_distances(q, refine_below=-np.inf)
    doc["refined_fraction_at_margin"] = float((coarse < margin).float().mean())
    doc["us_per_state"] = t = per_state_us(sd, q, margin, args.reps)
    doc["ratio_to_coarse"] = {k: v / t["coarse"] for k, v in t.items()}
    if device.type == "cuda":
        sd_cpu = SelfDistance(robot)
        doc["cpu_us_per_state"] = c = per_state_us(sd_cpu, q_cpu, margin, args.reps)
        doc["cpu_over_device"] = {k: c[k] / t[k] for k in t}
        diff = (sd.link_pair_distances(q, refine_below=margin).cpu() - sd_cpu.link_pair_distances(q_cpu, refine_below=margin))
        doc["max_abs_diff_to_cpu_m"] = float(diff.abs().max())
    if args.mppi_steps:
        doc["mppi"] = mppi_steps(robot, str(device), steps=args.mppi_steps)
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("no matplotlib here: JSON only (draw it elsewhere with --render)")
        plot = None
    else:
        plot = _plot if args.mppi_steps else None
    write_result(out, doc, plot)
    print(f"{device}: " + ", ".join(f"{k} {v:.3f} µs/state" for k, v in t.items())
          + (f"; MPPI step {doc['mppi']['step_on_ms']:.2f} vs {doc['mppi']['step_off_ms']:.2f} ms "
             f"(×{doc['mppi']['step_ratio']:.2f})" if args.mppi_steps else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
