"""In-process CPU pilot: MPPI with and without the eq. (4) gradient-reprojection heuristic on fig2.

No Zenoh: the controller core (:class:`idf.control.mppi.Mppi`) runs in lockstep with the simulator
(:class:`idf.sim.Simulator`) in one process, like ``services/controller/experiments.py`` does over
the bus: one MPPI step per control period, its first mean acceleration held as an ``acceleration``
command for that period, the policy shifted by the period between steps. Distances come from the
real learned model (``TorchProvider`` on ``services/idf_server/models/panda.npz``); collisions and
clearance from the simulator's exact (coal) ground truth. ``iterations`` = sim time to goal ÷
control period (as in experiments.py).

Variants (``--variants``): ``off``, ``on``, or ``on:field=value,...`` with HeuristicConfig fields,
e.g. ``on:activation_distance=0.3,max_correction=0.5``, each optionally followed by ``|field=value,...``
with MppiConfig fields for that variant alone (``off|obstacle_prediction=0.3``; ``--mppi`` sets them
for all). Trials run on seeds 0..T-1 of the
scenario's randomization, the same seeds for every variant. Per trial the end effector's path
(every 5th period) and its detour from the start (max/min Δx, Δz) are kept, and the PNG shows
the paths from the side (y–z) next to the iterations and clearances.

Results: bench/results/mppi-pilot-cpu.json (fig2), mppi-pilot-cpu-<scenario>.json otherwise
(fig2-slow: spheres that block the path and barely move; headon: one sphere met mid-reach at
speed; see idf/control/reprojection.py).

    .venv/bin/python bench/mppi_pilot.py --trials 8 --particles 100 --horizon 20 --jobs 2
    .venv/bin/python bench/mppi_pilot.py --scenario fig2-slow --trials 24 --max-sim 10 --jobs 2
    .venv/bin/python bench/mppi_pilot.py --trials 24 --variants off "off|obstacle_prediction=0.3" \
        "on|obstacle_prediction=0.3" --out bench/results/mppi-pilot-cpu-fig2-prediction.json

Long runs can be sharded by seed (``--first-seed``, ``--trials``, one ``--out`` each) and merged,
their configurations checked equal, into one result: ``--merge a.json b.json --out all.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

MODEL = ROOT / "services/idf_server/models/panda.npz"


def parse_variant(spec: str) -> tuple[str, dict]:
    """'off' | 'on' | 'on:k=v,...' → (label, HeuristicConfig kwargs); a '|k=v,...' tail (MppiConfig
    overrides of this variant, read by main) is kept in the label and left out here."""
    head, _, rest = spec.partition("|")[0].partition(":")
    if head not in ("on", "off"):
        raise SystemExit(f"variant {spec!r}: expected on|off[:field=value,...]")
    kw: dict = {"enabled": head == "on"}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        try:
            val: object = float(v) if k not in ("mode", "evaluation") else v
        except ValueError:
            val = v
        if k == "steps":
            val = None if v in ("none", "None", "") else int(float(v))
        kw[k] = val
    return spec, kw


def _obstacle_arrays(obs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (P, 3) m, radii (P,) m and velocities (P, 3) m/s: the spheres, then the cloud points."""
    pts = [np.asarray(obs.sphere_centers, np.float64).reshape(-1, 3)]
    rad = [np.asarray(obs.sphere_radii, np.float64).reshape(-1)]
    vel = [np.asarray(obs.sphere_velocities, np.float64).reshape(-1, 3)]
    for c in obs.clouds:
        p = np.asarray(c.points, np.float64).reshape(-1, 3)
        pts.append(p)
        rad.append(np.zeros(len(p)))
        vel.append(np.zeros_like(p))
    return np.concatenate(pts), np.concatenate(rad), np.concatenate(vel)


_CACHE: dict = {}


def _setup():
    if not _CACHE:
        import torch

        torch.set_num_threads(1)
        from idf.control.provider import TorchProvider
        from idf.model.weights import load_weights
        from idf.robot import load_robot
        from idf.sim.scenario import load_scenario

        _CACHE["robot"] = load_robot()
        _CACHE["provider"] = TorchProvider(load_weights(MODEL))
        _CACHE["scenario"] = load_scenario(os.environ.get("IDF_PILOT_SCENARIO", "fig2"))
    return _CACHE


def parse_mppi(text: str, what: str) -> dict:
    """MppiConfig overrides ``field=value,...``; ``cost.field=value`` items go to its CostConfig
    (as a dict under "cost", so the trial arguments stay JSON)."""
    from idf.control.mppi import CostConfig, MppiConfig
    from idf.overrides import parse_fields

    main, cost = [], []
    for item in filter(None, (t.strip() for t in text.split(","))):
        (cost if item.startswith("cost.") else main).append(item.removeprefix("cost."))
    kw = parse_fields(MppiConfig, ",".join(main), what)
    if cost:
        kw["cost"] = parse_fields(CostConfig, ",".join(cost), what)
    return kw


def mppi_config(kw: dict):
    """MppiConfig from :func:`parse_mppi`'s keywords (the "cost" dict made a CostConfig)."""
    from idf.control.mppi import CostConfig, MppiConfig

    kw = dict(kw)
    kw["cost"] = CostConfig(**kw.get("cost", {}))
    return MppiConfig(**kw)


def run_trial(args: dict) -> dict:
    """One (variant, seed) episode; returns its record. ``args["trace"]``: also one row per period
    (``rows``) and no stop at the goal; ``args["scenario"]``: a scenario of its own."""
    from idf.control.mppi import Mppi
    from idf.control.reprojection import HeuristicConfig
    from idf.control.tasks import PoseGoal
    from idf.sim.simulator import SimConfig, Simulator
    from services.orchestrate import GoalHold

    c = _setup()
    robot, provider = c["robot"], c["provider"]
    period = args["period"]
    heur = HeuristicConfig(**args["heuristic"])
    cfg = mppi_config(dict(args.get("mppi", {}), particles=args["particles"], horizon=args["horizon"],
                           control_dt=period, overlap_query=False, seed=args["seed"], heuristic=heur))
    mppi = Mppi(robot, provider, cfg, device="cpu")
    if "scenario" in args:  # a caller's own scenario (bench/mppi_trace.py); else the run's
        from idf.sim.scenario import load_scenario

        scenario = load_scenario(args["scenario"])
    else:
        scenario = c["scenario"]
    sim = Simulator(robot, scenario, SimConfig(control_period=period), seed=args["seed"])
    rows = [] if args.get("trace") else None  # per-period record; a traced trial runs all of max_sim_s
    g = sim.scenario.goal
    goal = PoseGoal(np.asarray(g.position, np.float64), g.rotation())
    state = sim.reset()
    max_periods = int(round(args["max_sim_s"] / period))
    step_s, fc_active, min_pred = [], 0, float("inf")
    elapsed = None
    slow_far = near_s = 0.0
    first_close = None
    prev_ee = robot.ee_pose(state.q)[:3, 3]
    path = [prev_ee.copy()]
    t0 = time.perf_counter()
    k = 0
    held_at, held_first = None, False
    hold_s = float(args.get("hold_s", 0.0))
    hold = GoalHold(hold_s)  # the experiments' rule: a departure restarts the hold
    was_inside, departures, dodging, last_collision_k = False, 0, 0, -10**9
    periods = range(1, max_periods + 1)
    if rows is not None:  # a traced trial runs alone and long: show its progress
        from tqdm import tqdm

        periods = tqdm(periods, desc=f"trace seed {args['seed']}", unit="period")
    for k in periods:
        pts, radii, vel = _obstacle_arrays(sim.obstacles())
        ts = time.perf_counter()
        step = mppi.step(state.q, state.qd, goal, pts, radii, elapsed=elapsed, velocities=vel)
        step_s.append(time.perf_counter() - ts)
        if step.fc_mean > 0.01:
            fc_active += 1
        if step.closest is not None:
            min_pred = min(min_pred, float(step.closest.distance))
        if step.best_terms.get("collision", 0.0) > 0:
            last_collision_k = k  # the chosen plan pays collision cost: avoiding an obstacle
        p_ee = robot.ee_pose(state.q)[:3, 3]
        gd = float(np.linalg.norm(p_ee - g.position))
        near = float(provider.min_distances(state.q[None].astype(np.float32), pts, radii,
                                            gradients=False).distances.min())
        if gd > 0.05 and np.linalg.norm(p_ee - prev_ee) / period < 0.05:
            slow_far += period  # hesitating: far from the goal, end effector < 5 cm/s
        if near < 0.10:
            near_s += period  # some link within 10 cm of a sphere
        if gd < 0.03 and first_close is None:
            first_close = sim.t
        if rows is not None:
            rows.append({"t": sim.t, "goal_distance_m": gd, "learned_clearance_m": near,
                         "plan_collision_cost": float(step.best_terms.get("collision", 0.0)),
                         "std_min": float(mppi.std.min())})
        prev_ee = p_ee
        path.append(p_ee.copy())
        sim.command("acceleration", step.action)
        state = sim.advance_period(1)
        elapsed = period
        m = sim.metrics()
        inside = m.at_goal_since is not None  # (the metric's reached is sticky)
        if was_inside and not inside:
            departures += 1
            dodging += k - last_collision_k <= int(round(0.2 / period))  # within 0.2 s of avoiding
        was_inside = inside
        if held_at is None and (m.reached if hold_s == 0 else hold.update(m.sim_time, m.at_goal_since)):
            held_at, held_first = m.sim_time, hold.since == m.time_to_goal  # never left since the first entry
            if rows is None:  # hold 0: the first reach
                break
    wall = time.perf_counter() - t0
    mppi.close()
    m = sim.metrics()
    path = np.array(path)
    dev = path - path[0]
    return {
        "variant": args["variant"], "seed": args["seed"], "reached": bool(m.reached),
        # held the goal for hold_s from its first entry, never leaving its tolerances (None: no hold
        # asked for, or the goal never reached)
        "held": (None if hold_s == 0 or not m.reached else held_first),
        # the experiments' success rule (services.orchestrate.GoalHold): held hold_s at some point
        # within max_sim_s, a departure restarting the hold; None: no hold asked for
        "hold_complete": None if hold_s == 0 else held_at is not None,
        "hold_complete_s": held_at if hold_s > 0 else None,
        # exits from the goal after the first entry, and those within 0.2 s of a period whose best
        # plan paid collision cost (the arm left the goal to keep clear of an obstacle)
        "goal_departures": departures, "goal_departures_dodging": dodging,
        "time_to_goal_s": m.time_to_goal,
        "iterations": (m.time_to_goal / period) if m.time_to_goal is not None else None,
        "periods_run": k, "sim_time_s": m.sim_time,
        "collisions": int(m.collisions), "collision_time_s": float(m.collision_time),
        "min_clearance_m": float(m.min_clearance),
        "min_predicted_clearance_m": min_pred,
        "final_position_error_m": float(m.position_error),
        "final_orientation_error_rad": float(m.orientation_error),
        "heuristic_active_fraction": fc_active / max(k, 1),
        "hesitation_s": slow_far,  # far (> 5 cm) from the goal and the end effector slower than 5 cm/s
        "near_obstacle_s": near_s,  # min Γ − r < 10 cm (model)
        "settle_s": (m.time_to_goal - first_close) if (m.reached and first_close is not None) else None,
        # the end effector's detour from the straight reach (base frame, m, relative to the start)
        "ee_max_dz_m": float(dev[:, 2].max()), "ee_min_dz_m": float(dev[:, 2].min()),
        "ee_max_dx_m": float(dev[:, 0].max()), "ee_min_dx_m": float(dev[:, 0].min()),
        "ee_path_length_m": float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()),
        "ee_path": path[::5].round(4).tolist(),  # every 5th control period
        "mean_step_ms": 1e3 * float(np.mean(step_s[1:] if len(step_s) > 1 else step_s)),
        "wall_s": wall,
    } | ({"rows": rows} if rows is not None else {})


def summarize(trials: list[dict]) -> dict:
    n = len(trials)
    ok = [t for t in trials if t["reached"]]
    succ = [t for t in ok if t["collisions"] == 0]
    mean = lambda xs: float(np.mean(xs)) if xs else None  # noqa: E731
    holds = [t["held"] for t in ok if t.get("held") is not None]
    return {
        "trials": n,
        "held_rate": (sum(holds) / n if n else 0.0) if holds else None,  # held from the first entry, of all trials
        # the experiments' success: held at some point (a departure restarts the hold), no collision
        "hold_success_rate": (sum(bool(t.get("hold_complete")) and t["collisions"] == 0 for t in trials) / n
                              if n and any(t.get("hold_complete") is not None for t in trials) else None),
        "reached_rate": len(ok) / n if n else 0.0,
        "success_rate": len(succ) / n if n else 0.0,  # reached and collision-free
        "mean_iterations_reached": mean([t["iterations"] for t in ok]),
        "median_iterations_reached": float(np.median([t["iterations"] for t in ok])) if ok else None,
        "collision_events": sum(t["collisions"] for t in trials),
        "trials_with_collision": sum(t["collisions"] > 0 for t in trials),
        "mean_min_clearance_m": mean([t["min_clearance_m"] for t in trials]),
        "min_min_clearance_m": min(t["min_clearance_m"] for t in trials) if trials else None,
        "mean_step_ms": mean([t["mean_step_ms"] for t in trials]),
        "mean_heuristic_active_fraction": mean([t["heuristic_active_fraction"] for t in trials]),
        "mean_hesitation_s": mean([t["hesitation_s"] for t in trials]),
        "mean_near_obstacle_s": mean([t["near_obstacle_s"] for t in trials]),
        "mean_settle_s": mean([t["settle_s"] for t in ok if t["settle_s"] is not None]),
        "goal_departures": sum(t.get("goal_departures", 0) for t in trials),
        "goal_departures_dodging": sum(t.get("goal_departures_dodging", 0) for t in trials),
    }


def paired(base: list[dict], other: list[dict], cap: float, seed: int = 0) -> dict:
    """Paired comparison over the seeds both ran: iterations (unreached counted at the cap),
    mean difference other − base with a 95 % t interval, the ratio of mean iterations base / other
    with a 95 % bootstrap interval (10 000 resamples of the seeds), and wins/losses."""
    from idf.stats import paired_ratio

    st = paired_ratio({t["seed"]: (t["iterations"] if t["reached"] else cap) for t in base},
                      {t["seed"]: (t["iterations"] if t["reached"] else cap) for t in other}, seed=seed)
    st["mean_diff_iterations"] = st.pop("mean_diff")
    return st


def assemble(config: dict, results: list[dict], wall_s: float) -> dict:
    """The result document: trials sorted by (variant in config order, seed), a summary per variant
    and each variant paired against the first."""
    labels = list(config["variants"])
    results = sorted(results, key=lambda r: (labels.index(r["variant"]), r["seed"]))
    by = {label: [r for r in results if r["variant"] == label] for label in labels}
    cap = config["max_sim_s"] / config["control_period_s"]
    return {
        "config": config,
        "wall_s": wall_s,
        "summary": {label: summarize(by[label]) for label in labels},
        "paired_vs": labels[0],
        "paired": {label: paired(by[labels[0]], by[label], cap) for label in labels[1:]},
        "trials": results,
    }


def merge(paths: list[Path]) -> dict:
    """One document from pilot runs that differ only in their seeds (shards run apart); refuses
    runs whose configurations differ otherwise, or that share a seed."""
    docs = [json.loads(Path(p).read_text()) for p in paths]
    def strip(c: dict) -> dict:  # what may differ between shards (an earlier merge's sources too)
        return {k: v for k, v in c.items() if k not in ("seeds", "jobs", "merged_from")}

    ref = strip(docs[0]["config"])
    seeds: list[int] = []
    for p, d in zip(paths, docs):
        own = strip(d["config"])
        if own != ref:
            diff = sorted(k for k in set(ref) | set(own) if ref.get(k) != own.get(k))
            raise SystemExit(f"{p}: its configuration differs from {paths[0]}'s in {diff}")
        dup = set(seeds) & set(d["config"]["seeds"])
        if dup:
            raise SystemExit(f"{p}: seeds {sorted(dup)} are in an earlier file too")
        seeds += d["config"]["seeds"]
    config = {**docs[0]["config"], "seeds": sorted(seeds), "merged_from": [Path(p).name for p in paths]}
    return assemble(config, [t for d in docs for t in d["trials"]], sum(d["wall_s"] for d in docs))


def iterations_text(trial: dict) -> str:
    """A trial's iterations to the goal, whole, or — when it never reached it."""
    return "—" if trial["iterations"] is None else f"{trial['iterations']:.0f}"


def seed_ticks(seeds: list[int], most: int = 32) -> tuple[list[int], list[str]]:
    """Bar positions and labels for a seed axis: every seed when there are at most ``most``,
    else every k-th (k the smallest stride that keeps to ``most``), starting at the first."""
    k = max(1, -(-len(seeds) // most))
    pos = list(range(0, len(seeds), k))
    return pos, [str(seeds[i]) for i in pos]


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(doc["summary"])
    seeds = sorted({t["seed"] for t in doc["trials"]})
    cap = doc["config"]["max_sim_s"] / doc["config"]["control_period_s"]
    fig, ax = plt.subplots(1, 3, figsize=(17, 4.4))
    w = 0.8 / max(len(variants), 1)
    for i, v in enumerate(variants):
        by = {t["seed"]: t for t in doc["trials"] if t["variant"] == v}
        its = [by[s]["iterations"] if by[s]["reached"] else cap for s in seeds]
        x = np.arange(len(seeds)) + (i - (len(variants) - 1) / 2) * w
        bars = ax[0].bar(x, its, w, label=v)
        for xi, s in zip(x, seeds):
            if not by[s]["reached"]:
                ax[0].text(xi, cap, "×", ha="center", va="bottom", fontsize=9)
            if by[s]["collisions"]:
                ax[0].text(xi, its[seeds.index(s)] * 0.5, "C", ha="center", color="white", fontsize=8)
        ax[1].bar(x, [by[s]["min_clearance_m"] for s in seeds], w, label=v, color=bars.patches[0].get_facecolor())
    ax[0].axhline(cap, color="k", lw=0.6, ls="--")
    ax[0].set(xlabel="seed", ylabel="iterations to goal",
              title=f"iterations to goal (× = not reached by {doc['config']['max_sim_s']:g} s, C = collision)")
    ax[1].axhline(0, color="k", lw=0.6)
    ax[1].set(xlabel="seed", ylabel="min true clearance [m]",
              title="minimum ground-truth clearance")
    ax[0].legend(fontsize=8)
    pos, labels = seed_ticks(seeds)
    for a_ in ax[:2]:
        a_.set_xticks(pos, labels)
        if len(seeds) > 16:  # many seeds (merged shards): small upright labels
            a_.tick_params(axis="x", labelsize=6, labelrotation=90)
    for i, v in enumerate(variants):  # end-effector paths, side view (y–z, base frame)
        color = f"C{i}"
        for t in doc["trials"]:
            if t["variant"] == v and t.get("ee_path"):
                pth = np.asarray(t["ee_path"])
                ax[2].plot(pth[:, 1], pth[:, 2], color=color, lw=0.7, alpha=0.6,
                           label=v if t["seed"] == seeds[0] else None)
    ax[2].set(xlabel="y [m]", ylabel="z [m]", aspect="equal",
              title="end-effector paths, side view (y–z)")
    ax[2].legend(fontsize=8)
    c = doc["config"]
    extra = ", ".join(f"{k}={v}" for k, v in c.get("mppi", {}).items())
    fig.suptitle(f"MPPI pilot on {c['scenario']}, CPU, N={c['particles']} H={c['horizon']}, period "
                 f"{c['control_period_s']*1e3:g} ms" + (f" ({extra})" if extra else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=8)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--particles", type=int, default=100)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--control-period", type=float, default=0.01, help="sim s per MPPI step (experiments.py: 0.01)")
    p.add_argument("--max-sim", type=float, default=8.0, help="sim-time cap per trial, s")
    p.add_argument("--hold", type=float, default=0.0,
                   help="s the goal must be held (one continuous stay, the simulator's at_goal_since, as in "
                        "services/controller/experiments.py); a trial runs until then or --max-sim. 'held': from "
                        "the first entry; 'hold_complete': at some point (the experiments' success). 0: stop at "
                        "the first reach")
    p.add_argument("--variants", nargs="+", default=["off", "on"], help="the first is the paired baseline")
    p.add_argument("--scenario", default="fig2", help="scenario name or TOML path")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (each torch single-threaded)")
    p.add_argument("--mppi", default="", help="MppiConfig overrides for every variant: field=value,... "
                   "(e.g. fixed_samples=1,init_std=0.1)")
    p.add_argument("--out", default=None,
                   help="default bench/results/mppi-pilot-cpu.json (fig2), else mppi-pilot-cpu-<scenario>.json")
    p.add_argument("--png", default=None, help="default: --out with .png")
    p.add_argument("--merge", nargs="+", type=Path, default=None, metavar="JSON",
                   help="run nothing: merge these pilot results (the same configuration, disjoint seeds) "
                        "into --out and its PNG, and print the report")
    a = p.parse_args()
    if a.merge:
        if not a.out:
            raise SystemExit("--merge needs --out")
        doc = merge(a.merge)
        write(doc, Path(a.out), Path(a.png) if a.png else None)
        report(doc)
        return 0
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ["IDF_PILOT_SCENARIO"] = a.scenario  # read by the worker processes
    from tqdm import tqdm

    variants = [parse_variant(v) for v in a.variants]
    from idf.errors import ConfigError

    try:  # --mppi for all, then each variant's overrides after a "|" (off|obstacle_prediction=0.3)
        mppi_kw = parse_mppi(a.mppi, "--mppi")
        per_variant = {}
        for label, _ in variants:
            own = parse_mppi(label.partition("|")[2], label)
            per_variant[label] = {**mppi_kw, **own, "cost": {**mppi_kw.get("cost", {}), **own.get("cost", {})}}
        for kw in per_variant.values():
            mppi_config(kw)  # its own checks, before any trial runs
    except ConfigError as exc:
        raise SystemExit(str(exc)) from None
    jobs = [{"variant": label, "heuristic": kw, "seed": s, "particles": a.particles, "horizon": a.horizon,
             "period": a.control_period, "max_sim_s": a.max_sim, "mppi": per_variant[label], "hold_s": a.hold}
            for s in range(a.first_seed, a.first_seed + a.trials) for label, kw in variants]
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(jobs), desc="trials", unit="trial")
    if a.jobs <= 1:
        for j in jobs:
            results.append(run_trial(j))
            bar.update()
            bar.set_postfix_str(f"{j['variant']} s{j['seed']}")
    else:
        with ProcessPoolExecutor(a.jobs) as ex:
            futs = [ex.submit(run_trial, j) for j in jobs]
            for f in as_completed(futs):
                r = f.result()
                results.append(r)
                bar.update()
                bar.set_postfix_str(f"{r['variant']} s{r['seed']} it={iterations_text(r)}")
    bar.close()
    wall = time.perf_counter() - t0
    config = {"scenario": a.scenario, "particles": a.particles, "horizon": a.horizon,
              "control_period_s": a.control_period, "max_sim_s": a.max_sim, "hold_s": a.hold,
              "seeds": list(range(a.first_seed, a.first_seed + a.trials)),
              "variants": {label: kw for label, kw in variants}, "device": "cpu", "torch_threads": 1,
              "mppi": mppi_kw, "jobs": a.jobs, "model": str(MODEL.relative_to(ROOT)), "overlap_query": False}
    doc = assemble(config, results, wall)
    stem = "mppi-pilot-cpu" if a.scenario == "fig2" else f"mppi-pilot-cpu-{Path(a.scenario).stem}"
    write(doc, Path(a.out or ROOT / f"bench/results/{stem}.json"), Path(a.png) if a.png else None)
    report(doc)
    return 0


def write(doc: dict, out: Path, png: Path | None = None) -> None:
    """The JSON at ``out`` and the PNG at ``png`` (default: ``out`` with .png)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    png = png or out.with_suffix(".png")
    plot(doc, png)
    print(f"wall {doc['wall_s']:.1f} s → {out}, {png}")


def report(doc: dict) -> None:
    """The summary table, the paired comparison and the per-seed iterations, on stdout."""
    base = doc["paired_vs"]
    hdr = f"{'variant':<44} {'reach':>5} {'succ':>5} {'iters(mean)':>11} {'coll':>4} {'minclr':>7} {'ms/step':>7}"
    print(hdr)
    for label, s in doc["summary"].items():
        it = "-" if s["mean_iterations_reached"] is None else f"{s['mean_iterations_reached']:.0f}"
        print(f"{label:<44} {s['reached_rate']:5.2f} {s['success_rate']:5.2f} {it:>11} "
              f"{s['collision_events']:4d} {s['min_min_clearance_m']:7.3f} {s['mean_step_ms']:7.1f}")
    def num(v, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    for label, st in doc["paired"].items():
        (slo, shi), (dlo, dhi) = st["speedup_ci95"], st["diff_ci95"]
        print(f"paired {label} vs {base} over {st['seeds']} seeds: speedup {num(st['speedup'], '.2f')} "
              f"[{num(slo, '.2f')}, {num(shi, '.2f')}], diff {num(st['mean_diff_iterations'], '+.0f')} "
              f"[{num(dlo, '+.0f')}, {num(dhi, '+.0f')}] it, wins/losses {st['wins']}/{st['losses']}")
    for label, st in doc["summary"].items():
        print(f"  {label:<42} hesitation {st['mean_hesitation_s']:.2f} s, near obstacle "
              f"{st['mean_near_obstacle_s']:.2f} s, settle {st['mean_settle_s'] or float('nan'):.2f} s")
        if st["held_rate"] is not None:
            print(f"  {'':<42} held from the first entry {st['held_rate']:.2f}, held at some point (the "
                  f"experiments' success) {st['hold_success_rate']:.2f}; goal departures "
                  f"{st['goal_departures']} ({st['goal_departures_dodging']} while avoiding an obstacle)")
    print("per seed iterations (— = not reached):")
    for label in doc["summary"]:
        row = [iterations_text(r) + ("C" if r["collisions"] else "")
               for r in doc["trials"] if r["variant"] == label]
        print(f"  {label:<42} " + " ".join(f"{x:>5}" for x in row))


if __name__ == "__main__":
    raise SystemExit(main())
