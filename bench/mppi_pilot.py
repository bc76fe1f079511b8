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
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from idf.errors import ConfigError, IdfError  # noqa: E402 - after the path set-up

MODEL = ROOT / "services/idf_server/models/panda.npz"


def parse_variant(spec: str) -> tuple[str, dict]:
    """'off' | 'on' | 'on:k=v,...' → (label, HeuristicConfig kwargs); a '|k=v,...' tail (MppiConfig
    overrides of this variant, read by main) is kept in the label and left out here. Unknown fields
    and values that are not numbers raise ConfigError (the values' ranges: HeuristicConfig's own)."""
    from dataclasses import fields

    from idf.control.reprojection import HeuristicConfig

    head, _, rest = spec.partition("|")[0].partition(":")
    if head not in ("on", "off"):
        raise ConfigError(f"--variants: {spec!r}, expected on|off[:field=value,...][|mppi_field=value,...]")
    names = sorted(f.name for f in fields(HeuristicConfig) if f.name != "enabled")
    kw: dict = {"enabled": head == "on"}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        if k not in names:
            raise ConfigError(f"--variants {spec!r}: {item!r}, expected field=value with field one of {names}")
        try:
            if k in ("mode", "evaluation"):
                val: object = v
            elif k == "steps":
                val = None if v in ("none", "None", "") else int(float(v))
            else:
                val = float(v)
        except (ValueError, OverflowError):
            raise ConfigError(f"--variants {spec!r}: {item!r}, expected a number") from None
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


@dataclass(frozen=True)
class PilotConfig:
    """One pilot run (or, with ``merge``, a merge of earlier runs), checked whole in the parent
    before any trial starts or anything is written (the workers only ever see a checked config);
    messages name the flag, its value and what was expected. Times: sim s."""

    trials: int = 8
    first_seed: int = 0
    particles: int = 100
    horizon: int = 20
    control_period: float = 0.01
    max_sim: float = 8.0
    hold: float = 0.0
    variants: tuple[str, ...] = ("off", "on")
    scenario: str = "fig2"
    jobs: int = 2
    mppi: str = ""  # MppiConfig overrides for every variant
    out: str | None = None  # default bench/results/mppi-pilot-cpu[-<scenario>].json
    png: str | None = None  # default: out with .png
    merge: tuple[str, ...] = ()  # run nothing: merge these results into out
    # derived by __post_init__: label → HeuristicConfig kwargs, --mppi's and each variant's
    # MppiConfig overrides, and the output paths
    heuristics: dict = field(init=False, repr=False)
    mppi_kw: dict = field(init=False, repr=False)
    per_variant: dict = field(init=False, repr=False)
    out_path: Path = field(init=False, repr=False)
    png_path: Path = field(init=False, repr=False)

    def __post_init__(self) -> None:
        from idf.control.reprojection import HeuristicConfig
        from idf.sim.scenario import load_scenario
        from idf.validate import output_path

        for flag, v, lo, what in (("--trials", self.trials, 1, "a positive integer"),
                                  ("--first-seed", self.first_seed, 0, "an integer ≥ 0"),
                                  ("--particles", self.particles, 2, "an integer ≥ 2"),
                                  ("--horizon", self.horizon, 1, "a positive integer"),
                                  ("--jobs", self.jobs, 1, "a positive integer (worker processes)")):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"{flag}: expected {what}, got {v!r}")
        for flag, v in (("--control-period", self.control_period), ("--max-sim", self.max_sim), ("--hold", self.hold)):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{flag}: expected a time in s, got {v!r}")
        for flag, v in (("--control-period", self.control_period), ("--max-sim", self.max_sim)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{flag}: expected a positive, finite time in s, got {v!r}")
        if self.max_sim < self.control_period:
            raise ConfigError(f"--max-sim: {self.max_sim:g} s is shorter than one --control-period "
                              f"({self.control_period:g} s); expected at least one period")
        if not (math.isfinite(self.hold) and self.hold >= 0):
            raise ConfigError(f"--hold: expected a time ≥ 0 s, got {self.hold!r}")
        if self.hold >= self.max_sim:
            raise ConfigError(f"--hold: {self.hold:g} s, expected less than --max-sim {self.max_sim:g} s "
                              f"(no trial could hold the goal that long)")
        if not self.variants:
            raise ConfigError("--variants: none given, expected at least one (the first is the paired baseline)")
        heuristics: dict = {}
        for spec in self.variants:
            if spec in heuristics:
                raise ConfigError(f"--variants: {spec!r} is given twice, expected distinct variants")
            label, kw = parse_variant(spec)
            try:
                HeuristicConfig(**kw)
            except ConfigError as exc:
                raise ConfigError(f"--variants {spec!r}: {exc}") from None
            heuristics[label] = kw
        # --mppi for all, then each variant's overrides after a "|" (off|obstacle_prediction=0.3),
        # each whole MppiConfig built once here: its own checks, before any trial runs
        mppi_kw = parse_mppi(self.mppi, "--mppi")
        per_variant = {}
        for label, heur in heuristics.items():
            own = parse_mppi(label.partition("|")[2], f"--variants {label!r}")
            kw = {**mppi_kw, **own, "cost": {**mppi_kw.get("cost", {}), **own.get("cost", {})}}
            try:
                mppi_config(dict(kw, particles=self.particles, horizon=self.horizon, control_dt=self.control_period,
                                 overlap_query=False, seed=self.first_seed + self.trials - 1,
                                 heuristic=HeuristicConfig(**heur)))
            except ConfigError as exc:
                where = f"--variants {label!r}" + (f" with --mppi {self.mppi!r}" if self.mppi else "")
                raise ConfigError(f"{where}: {exc}") from None
            per_variant[label] = kw
        try:
            load_scenario(self.scenario)
        except IdfError as exc:
            raise ConfigError(f"--scenario: {exc}") from None
        if self.merge and not self.out:
            raise ConfigError("--merge: needs --out (the merged result's path)")
        stem = "mppi-pilot-cpu" if self.scenario == "fig2" else f"mppi-pilot-cpu-{Path(self.scenario).stem}"
        out = Path(self.out) if self.out else ROOT / f"bench/results/{stem}.json"
        png = Path(self.png) if self.png else out.with_suffix(".png")
        output_path(out, "--out", (".json",), make_folder=True)  # before the run, not after it
        output_path(png, "--png", (".png",), make_folder=True)
        for name, value in (("heuristics", heuristics), ("mppi_kw", mppi_kw), ("per_variant", per_variant),
                            ("out_path", out), ("png_path", png)):
            object.__setattr__(self, name, value)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.trials))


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
        "self_collisions": int(m.self_collisions), "min_self_clearance_m": float(m.min_self_clearance),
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


# what a merged result must hold: its config's keys and each trial's (what summarize, paired,
# plot and report read), by JSON type
_NUMBER, _OPTIONAL = "a number", "a number or null"
RESULT_CONFIG_KEYS = {"scenario": "a string", "particles": "an integer", "horizon": "an integer",
                      "control_period_s": _NUMBER, "max_sim_s": _NUMBER}
RESULT_TRIAL_KEYS = {"variant": "a string", "seed": "an integer", "reached": "a boolean", "collisions": "an integer",
                     "iterations": _OPTIONAL, "min_clearance_m": _NUMBER, "mean_step_ms": _NUMBER,
                     "heuristic_active_fraction": _NUMBER, "hesitation_s": _NUMBER, "near_obstacle_s": _NUMBER,
                     "settle_s": _OPTIONAL}


def _json_is(value: object, kind: str) -> bool:
    if kind == "a string":
        return isinstance(value, str)
    if kind == "a boolean":
        return isinstance(value, bool)
    if value is None:
        return kind == _OPTIONAL
    if isinstance(value, bool):
        return False
    return isinstance(value, int) if kind == "an integer" else isinstance(value, (int, float))


def read_result(path: Path | str) -> dict:
    """A pilot result file, checked for what :func:`merge` reads (ConfigError naming ``--merge``,
    the file and what was expected): an object with config, trials and wall_s; the config's
    variants and seeds; one trial of the expected fields for each (variant, seed)."""
    p = Path(path)
    where = f"--merge: {p}"
    if not p.exists():
        raise ConfigError(f"{where}: does not exist")
    if not p.is_file():
        raise ConfigError(f"{where}: is not a file, expected a pilot result JSON")
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: cannot be read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{where}: is not JSON ({exc}), expected a pilot result") from None
    shape = "expected a pilot result (an object with config, trials, wall_s)"
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: {shape}, got a {type(doc).__name__}")
    for key, kind in (("config", dict), ("trials", list), ("wall_s", (int, float))):
        if not isinstance(doc.get(key), kind) or isinstance(doc.get(key), bool):
            raise ConfigError(f"{where}: {key!r} missing or of another type ({type(doc.get(key)).__name__}); {shape}")
    config = doc["config"]
    for key, kind in RESULT_CONFIG_KEYS.items():
        if not _json_is(config.get(key), kind):
            raise ConfigError(f"{where}: config.{key}: {config.get(key)!r}, expected {kind}")
    for key in ("control_period_s", "max_sim_s"):
        if not (math.isfinite(config[key]) and config[key] > 0):
            raise ConfigError(f"{where}: config.{key}: {config[key]!r}, expected a positive time in s")
    variants, seeds = config.get("variants"), config.get("seeds")
    if not isinstance(variants, dict) or not variants:
        raise ConfigError(f"{where}: config.variants: {variants!r}, expected a non-empty object")
    if (not isinstance(seeds, list) or not seeds or not all(_json_is(s, "an integer") for s in seeds)
            or len(set(seeds)) != len(seeds)):
        raise ConfigError(f"{where}: config.seeds: expected a non-empty list of distinct integers, got {seeds!r}")
    if not isinstance(config.get("mppi", {}), dict):
        raise ConfigError(f"{where}: config.mppi: {config['mppi']!r}, expected an object of MppiConfig overrides")
    seen: set = set()
    for i, t in enumerate(doc["trials"]):
        if not isinstance(t, dict):
            raise ConfigError(f"{where}: trial {i}: expected an object, got a {type(t).__name__}")
        for key, kind in RESULT_TRIAL_KEYS.items():
            if key not in t:
                raise ConfigError(f"{where}: trial {i}: {key!r} missing, expected {kind}")
            if not _json_is(t[key], kind):
                raise ConfigError(f"{where}: trial {i}: {key} {t[key]!r}, expected {kind}")
        if t["variant"] not in variants:
            raise ConfigError(f"{where}: trial {i}: variant {t['variant']!r} is not one of its config's {list(variants)}")
        if t["seed"] not in seeds:
            raise ConfigError(f"{where}: trial {i}: seed {t['seed']} is not one of its config's seeds")
        if (t["variant"], t["seed"]) in seen:
            raise ConfigError(f"{where}: trial {i}: ({t['variant']!r}, {t['seed']}) appears twice, expected once")
        seen.add((t["variant"], t["seed"]))
    missing = [(v, s) for v in variants for s in seeds if (v, s) not in seen]
    if missing:
        raise ConfigError(f"{where}: expected a trial for every variant and seed of its config, missing {missing}")
    return doc


def merge(paths: list[Path]) -> dict:
    """One document from pilot runs that differ only in their seeds (shards run apart); refuses
    (ConfigError) files that are not pilot results (:func:`read_result`), runs whose
    configurations differ otherwise, or that share a seed."""
    docs = [read_result(p) for p in paths]
    def strip(c: dict) -> dict:  # what may differ between shards (an earlier merge's sources too)
        return {k: v for k, v in c.items() if k not in ("seeds", "jobs", "merged_from")}

    ref = strip(docs[0]["config"])
    seeds: list[int] = []
    for p, d in zip(paths, docs):
        own = strip(d["config"])
        if own != ref:
            diff = sorted(k for k in set(ref) | set(own) if ref.get(k) != own.get(k))
            raise ConfigError(f"--merge: {p}: its configuration differs from {paths[0]}'s in {diff}, "
                              f"expected runs that differ only in their seeds")
        dup = set(seeds) & set(d["config"]["seeds"])
        if dup:
            raise ConfigError(f"--merge: {p}: seeds {sorted(dup)} are in an earlier file too, expected disjoint seeds")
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
    try:  # every flag (and, merging, every input) before any work
        cfg = PilotConfig(trials=a.trials, first_seed=a.first_seed, particles=a.particles, horizon=a.horizon,
                          control_period=a.control_period, max_sim=a.max_sim, hold=a.hold,
                          variants=tuple(a.variants), scenario=a.scenario, jobs=a.jobs, mppi=a.mppi, out=a.out,
                          png=a.png, merge=tuple(str(m) for m in a.merge or ()))
        if cfg.merge:
            doc = merge(list(cfg.merge))
    except IdfError as exc:
        print(f"mppi_pilot.py: error: {exc}", file=sys.stderr)
        return 2
    if cfg.merge:
        write(doc, cfg.out_path, cfg.png_path)
        report(doc)
        return 0
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ["IDF_PILOT_SCENARIO"] = cfg.scenario  # read by the worker processes
    from tqdm import tqdm

    jobs = [{"variant": label, "heuristic": kw, "seed": s, "particles": cfg.particles, "horizon": cfg.horizon,
             "period": cfg.control_period, "max_sim_s": cfg.max_sim, "mppi": cfg.per_variant[label],
             "hold_s": cfg.hold}
            for s in cfg.seeds for label, kw in cfg.heuristics.items()]
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(jobs), desc="trials", unit="trial")
    try:
        if cfg.jobs <= 1:
            for j in jobs:
                results.append(run_trial(j))
                bar.update()
                bar.set_postfix_str(f"{j['variant']} s{j['seed']}")
        else:
            with ProcessPoolExecutor(cfg.jobs) as ex:
                futs = [ex.submit(run_trial, j) for j in jobs]
                try:
                    for f in as_completed(futs):
                        r = f.result()
                        results.append(r)
                        bar.update()
                        bar.set_postfix_str(f"{r['variant']} s{r['seed']} it={iterations_text(r)}")
                except BaseException:  # a failed trial (or ^C): do not run the queued ones first
                    ex.shutdown(wait=True, cancel_futures=True)
                    raise
    except IdfError as exc:
        bar.close()
        print(f"mppi_pilot.py: error: a trial failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    bar.close()
    wall = time.perf_counter() - t0
    config = {"scenario": cfg.scenario, "particles": cfg.particles, "horizon": cfg.horizon,
              "control_period_s": cfg.control_period, "max_sim_s": cfg.max_sim, "hold_s": cfg.hold,
              "seeds": cfg.seeds, "variants": cfg.heuristics, "device": "cpu", "torch_threads": 1,
              "mppi": cfg.mppi_kw, "jobs": cfg.jobs, "model": str(MODEL.relative_to(ROOT)), "overlap_query": False}
    doc = assemble(config, results, wall)
    write(doc, cfg.out_path, cfg.png_path)
    report(doc)
    return 0


def write(doc: dict, out: Path, png: Path | None = None) -> None:
    """The JSON at ``out`` and the PNG at ``png`` (default: ``out`` with .png)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    png = png or out.with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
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
