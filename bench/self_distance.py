"""What MPPI's self-collision term costs on a device (idf/control/self_distance.py).

    python -m bench.self_distance [--device cuda] [--states 15000] [--out bench/results/self-distance-cuda.json]
    python -m bench.self_distance --render bench/results/self-distance-cuda.json   # its PNG again

The sphere bound of every link pair at N·H rollout states spread around the ready pose, timed on
``--device`` for the three ways MPPI can ask for it — the coarse model alone, refined by the fine
one where the coarse bound is inside MPPI's margin (what MPPI runs), refined everywhere — with
each evaluation (:data:`SelfDistance` methods: "warp", one Warp launch; "gather", torch's padded
gather, on CUDA only; "groups", torch per link pair), as ratios against the default of that device ("auto":
warp on CUDA, groups on the CPU) in the same run; on a GPU also the CPU's default, and the
largest difference between the device's bounds and the CPU's. Then one MPPI step (N = 500,
H = 30, no obstacles, stage times synchronized) without the term, with it, and on a GPU with it
by the torch gather, alternated, the best of two rounds each, and where the step's time goes
("cost" holds the term). Without matplotlib (a GPU machine's bundle) the JSON is written alone;
``--render`` draws its PNG elsewhere. ``bench.self_collision`` measures the bound's tightness
against coal (CPU only).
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


def mppi_steps(robot, device: str, rounds: int = 2, steps: int = 10, impls: tuple[str, ...] = ()) -> dict:
    """One MPPI step (N = 500, H = 30, no obstacles) without the self-collision term ("off"), with
    it ("on", the default evaluation) and with it by each of ``impls`` ("on_<impl>"): ms a stage."""
    from idf.control.mppi import CostConfig, Mppi, MppiConfig

    goal = robot.ee_pose(READY)[:3, 3] + np.array([0.2, 0.1, -0.1])
    variants = {"off": MppiConfig(cost=CostConfig(self_collision=0.0)), "on": MppiConfig()}
    variants |= {f"on_{impl}": MppiConfig(self_distance_impl=impl) for impl in impls}
    best: dict[str, dict] = {}
    for _ in range(rounds):
        for key, cfg in variants.items():
            m = Mppi(robot, None, cfg, device=device)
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

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    keys = [k for k, _ in MODES]
    x = np.arange(len(keys))
    sides = [(f"{doc['device']} {m}", t) for m, t in doc["methods"].items()]
    if "cpu_us_per_state" in doc:
        sides.append(("cpu groups", doc["cpu_us_per_state"]))
    width = 0.8 / len(sides)
    for i, (name, t) in enumerate(sides):
        a.bar(x + width * i, [t[k] for k in keys], width=width, label=name)
    a.set(xticks=x + width * (len(sides) - 1) / 2, xticklabels=["coarse", "refined at margin", "refined everywhere"],
          yscale="log", ylabel="µs per rollout state",
          title=f"sphere bound, {doc['states']} states ({doc['balls']['coarse']} coarse / {doc['balls']['fine']} fine balls)")
    a.legend(fontsize=8)
    st = doc["mppi"]["stages_ms"]
    names = list(st)
    stages = [s for s in st["off"] if s != "total"]
    bottom = np.zeros(len(names))
    for s in stages:
        v = np.array([st[n][s] for n in names])
        b.bar(names, v, bottom=bottom, label=s)
        bottom += v
    b.set(ylabel="ms per MPPI step", title=f"MPPI step on {doc['device']} (N={doc['mppi']['particles']}, "
          f"H={doc['mppi']['horizon']}, no obstacles): term on ×{doc['mppi']['step_ratio']:.2f}")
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
    from idf.control.self_distance import METHODS, SelfDistance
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
    q = q_cpu.to(device)
    default = SelfDistance(robot).evaluation(device, torch.float32)  # what "auto" picks here
    # the padded gather is a GPU path (~100× groups on the CPU): timed on CUDA only
    methods = [default] + [m for m in METHODS if m not in ("auto", default) and (m != "gather" or device.type == "cuda")]
    sds = {m: SelfDistance(robot, method=m) for m in methods}  # constants follow the device of q
    sd = sds[default]
    doc = {"bench": "self-distance", "date": date.today().isoformat(), "host": platform.node(),
           "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "device": str(device), "card": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
           "torch": torch.__version__, "states": args.states, "margin_m": margin,
           "balls": {"coarse": sd.levels[0].spheres.count, "fine": sd.levels[1].spheres.count},
           "link_pairs": len(sd.link_pairs), "default": default}
    coarse = sd.link_pair_distances(q, refine_below=-np.inf)
    doc["refined_fraction_at_margin"] = float((coarse < margin).float().mean())
    at_margin = sd.link_pair_distances(q, refine_below=margin)
    doc["max_abs_diff_between_methods_m"] = max(
        float((s_.link_pair_distances(q, refine_below=margin) - at_margin).abs().max()) for s_ in sds.values())
    # the CPU's Warp kernel runs one thread: its "refined everywhere" is timed once
    doc["methods"] = {m: per_state_us(s_, q, margin, args.reps if m != "warp" or device.type == "cuda" else 1)
                      for m, s_ in sds.items()}
    doc["us_per_state"] = t = doc["methods"][default]
    doc["ratio_to_default"] = {m: {k: v / t[k] for k, v in ts.items()} for m, ts in doc["methods"].items()}
    doc["ratio_to_coarse"] = {k: v / t["coarse"] for k, v in t.items()}
    if device.type == "cuda":
        sd_cpu = SelfDistance(robot)
        doc["cpu_us_per_state"] = c = per_state_us(sd_cpu, q_cpu, margin, args.reps)
        doc["cpu_over_device"] = {k: c[k] / t[k] for k in t}
        diff = at_margin.cpu() - sd_cpu.link_pair_distances(q_cpu, refine_below=margin)
        doc["max_abs_diff_to_cpu_m"] = float(diff.abs().max())
    if args.mppi_steps:
        doc["mppi"] = mppi_steps(robot, str(device), steps=args.mppi_steps,
                                 impls=("gather",) if device.type == "cuda" else ())
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("no matplotlib here: JSON only (draw it elsewhere with --render)")
        plot = None
    else:
        plot = _plot if args.mppi_steps else None
    write_result(out, doc, plot)
    print(f"{device} ({default}): " + ", ".join(f"{k} {v:.3f} µs/state" for k, v in t.items())
          + (f"; MPPI step {doc['mppi']['step_on_ms']:.2f} vs {doc['mppi']['step_off_ms']:.2f} ms "
             f"(×{doc['mppi']['step_ratio']:.2f})" if args.mppi_steps else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
