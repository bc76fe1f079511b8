"""The experiment harness's statistics and outputs: Table I's columns from per-trial records, eq. (4)'s
paired ratio, the Markdown table and the plot (:mod:`services.controller.experiments` runs the trials).

Free of processes and transport: everything here works on :class:`~services.orchestrate.EpisodeResult`
records, controller reports and the results document, so ``--render`` can rebuild a result's
outputs from its JSON alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from idf.stats import paired_ratio
from services.orchestrate import EpisodeResult

if TYPE_CHECKING:
    from services.controller.experiments import ArmResult

PAPER_TABLE_I = {  # RTX 2080 Ti, N = 500, H = 30 (paper, Table I)
    "original": {"success_rate": 0.96, "iterations": 663, "time_s": 5.43, "freq_hz": 121},
    "modified": {"success_rate": 1.00, "iterations": 296, "time_s": 2.78, "freq_hz": 106},
}


# ------------------------------------------------------------------------------- statistics
def _mean(xs: Sequence[float]) -> float | None:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else None


def summarize_trials(trials: Sequence[EpisodeResult]) -> dict:
    """Success rate, collisions with obstacles and between the robot's own links (events, and
    trials with one), mean time to goal (sim s, reached trials), minimum true clearance (m, over
    all trials), and the per-trial records."""
    n = len(trials)
    clearances = [t.min_clearance_m for t in trials if t.min_clearance_m is not None]
    return {
        "success_rate": sum(t.success for t in trials) / n if n else 0.0,
        "reached_rate": sum(t.reached for t in trials) / n if n else 0.0,
        "collisions": int(sum(t.collisions for t in trials)),
        "collided_trials": int(sum(t.collisions > 0 for t in trials)),
        "self_collisions": int(sum(t.self_collisions for t in trials)),
        "self_collided_trials": int(sum(t.self_collisions > 0 for t in trials)),
        "mean_time_to_goal_s": _mean([t.time_to_goal_s for t in trials if t.reached]),
        "min_clearance_m": float(min(clearances)) if clearances else None,
        "median_min_clearance_m": float(np.median(clearances)) if clearances else None,
        "wall_timeouts": int(sum(t.end == "wall_timeout" for t in trials)),
        # successes whose hold ran from a later entry: the end effector left the goal (e.g. making
        # way for an obstacle) and came back
        "held_after_leaving": int(sum(t.success and t.held_since_s is not None and t.held_since_s > t.time_to_goal_s
                                      for t in trials)),
        "per_trial": [t.to_dict() for t in trials],
    }


def controller_timing(report: dict) -> dict[str, float]:
    """Mean ms per controller stage (since it started) from its final report."""
    return {name: float(s["mean_ms"]) for name, s in sorted(report.get("stages", {}).items())}


def iteration_time_ms(report: dict) -> float | None:
    """Mean compute time of one controller iteration (ms): tick minus the wait for the state."""
    t = controller_timing(report)
    if "tick" not in t:
        return None
    return max(t["tick"] - t.get("state", 0.0), 1e-9)


def summarize_mppi_arm(res: ArmResult, period_s: float) -> dict:
    """The Table I columns of one MPPI arm (see the module docstring for the definitions)."""
    base = summarize_trials(res.trials)
    iters = list(iterations_by_seed(base, period_s).values())
    it_ms = iteration_time_ms(res.report)
    freq = 1e3 / it_ms if it_ms else None
    loop = [t.periods / t.wall_s for t in res.trials if t.wall_s > 0 and t.periods > 0]
    out = {
        "success_rate": base["success_rate"],
        "iterations": _mean(iters),
        "time_s": _mean(iters) / freq if iters and freq else None,
        "freq_hz": freq,
        "collisions": base["collisions"],
        "collided_trials": base["collided_trials"],
        "self_collisions": base["self_collisions"],
        "self_collided_trials": base["self_collided_trials"],
        "held_after_leaving": base["held_after_leaving"],
        "loop_hz": _mean(loop),
        "mean_time_to_goal_sim_s": base["mean_time_to_goal_s"],
        "min_clearance_m": base["min_clearance_m"],
        "timing_ms": controller_timing(res.report),
        "heuristic": res.report.get("heuristic"),
        "wall_s": res.wall_s,
    }
    out["per_trial"] = base["per_trial"]
    return out


def add_paired_iterations(doc: dict) -> dict:
    """An mppi results document with both arms gets its ``paired_iterations`` (computed from the
    per-trial records, so a run and ``--render`` derive it alike); ``doc``, changed in place."""
    if "original" in doc and "modified" in doc:
        doc["paired_iterations"] = paired_iterations(doc["original"], doc["modified"], doc["control_period_s"])
    return doc


def paired_iterations(original: dict, modified: dict, period_s: float) -> dict:
    """Eq. (4)'s effect seed by seed: iterations to the goal (first entry) of the two arms over the
    seeds both succeeded on, as :func:`idf.stats.paired_ratio` (``speedup`` = original / modified
    mean iterations, the issue's "fewer iterations" ratio)."""
    return {"base": "original", "other": "modified", "over": "seeds both arms succeeded on",
            **paired_ratio(iterations_by_seed(original, period_s), iterations_by_seed(modified, period_s))}


def iterations_by_seed(arm: dict, period_s: float) -> dict[int, float]:
    """Iterations to the goal (first entry: time to goal / control period) of an arm's successful
    trials, by seed, from its ``per_trial`` records: the one definition of Table I's column."""
    return {t["seed"]: t["time_to_goal_s"] / period_s for t in arm["per_trial"]
            if t["success"] and t["time_to_goal_s"] is not None}


def summarize_qpik_arm(res: ArmResult) -> dict:
    s = summarize_trials(res.trials)
    per_trial = s.pop("per_trial")
    stages = res.report.get("stages", {})
    return s | {
        "control_rate_hz": res.report.get("control_rate_hz"),
        "idf_query_p50_ms": stages.get("idf", {}).get("p50_ms"),
        "idf_query_p99_ms": stages.get("idf", {}).get("p99_ms"),
        "timing_ms": controller_timing(res.report),
        "wall_s": res.wall_s,
        "per_trial": per_trial,
    }


# ------------------------------------------------------------------------------- outputs
def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _fmt(v, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def mppi_markdown(doc: dict) -> str:
    """Table I with our rows and the paper's."""
    lines = [f"MPPI on {doc['scenario']}: {_count(doc['trials'], 'trial')} (seed {doc['seed']}), N = {doc['particles']}, "
             f"H = {doc['horizon']}, device {doc['device']}, server on {doc['server']['device']}, lockstep "
             f"{doc['control_period_s'] * 1e3:g} ms per iteration.", "",
             *([f"Run as {doc['jobs']} concurrent stacks (--jobs; each its own idf-server, idf-sim and "
                "controller) on one machine: iterations and success are those of the lockstep clock, "
                "unaffected; Freq. and Time were measured under that contention (a lower bound on one "
                "stack's rate).", ""] if doc.get("jobs", 1) > 1 else []),
             "| Method | Success rate | Iterations | Time, s | Freq., Hz | Collisions | Self-collisions | Loop, Hz |",
             "|---|---|---|---|---|---|---|---|"]
    for name, label in (("original", "Original (heuristic off)"), ("modified", "Modified (heuristic on)")):
        if name in doc:
            r = doc[name]
            lines.append(f"| {label} | {r['success_rate']:.2f} | {_fmt(r['iterations'], '.0f')} | "
                         f"{_fmt(r['time_s'], '.2f')} | {_fmt(r['freq_hz'], '.0f')} | {r['collisions']} | "
                         f"{r.get('self_collisions', '–')} | {_fmt(r['loop_hz'], '.0f')} |")
    for name, r in PAPER_TABLE_I.items():
        lines.append(f"| Paper, {name} (2080 Ti) | {r['success_rate']:.2f} | {r['iterations']} | {r['time_s']:.2f} | "
                     f"{r['freq_hz']} | – | – | – |")
    pi = doc.get("paired_iterations")
    if pi and pi["speedup"] is not None:
        lo, hi = pi["speedup_ci95"]
        interval = "no interval from one seed" if lo is None else f"[{lo:.2f}, {hi:.2f}] (95 % bootstrap)"
        paper = PAPER_TABLE_I["original"]["iterations"] / PAPER_TABLE_I["modified"]["iterations"]
        lines += ["", f"Eq. (4), paired over the {_count(pi['seeds'], 'seed')} both arms succeeded on: original / modified "
                  f"iterations **{pi['speedup']:.2f}×** {interval}; > 1: eq. (4) needs fewer; "
                  f"{pi['wins']} seeds faster with it, {pi['losses']} slower; the paper's "
                  f"{paper:.2f}×, the issue's target ≥ 1.5×."]
    lines += ["", f"Success: the goal held {doc['hold_s']:g} s (one continuous stay, at every physics step) "
              "within the episode, without a collision; Iterations count to the first entry."]
    left = {n: doc[n].get("held_after_leaving") for n in ("original", "modified") if n in doc}
    if any(v is not None for v in left.values()):
        lines[-1] += (" Successes held from a later entry (the arm left the goal, e.g. for a passing sphere, and came "
                      "back): " + ", ".join(f"{n} {v}" for n, v in left.items()) + ".")
    timing = {n: doc[n].get("timing_ms", {}) for n in ("original", "modified") if n in doc}
    if timing:
        stages = sorted({s for t in timing.values() for s in t})
        lines += ["", "Where the time goes (mean ms per iteration, controller process):", "",
                  "| Stage | " + " | ".join(timing) + " |", "|---|" + "---|" * len(timing)]
        for s in stages:
            lines.append(f"| {s} | " + " | ".join(_fmt(t.get(s), ".3f") for t in timing.values()) + " |")
    return "\n".join(lines) + "\n"


def plot_results(doc: dict, kind: str, path: Path) -> None:
    """Per-trial minimum true clearance and time to goal for each arm (+ MPPI's table columns)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arms = [n for n in (("with_idf", "without_idf") if kind == "qp-ik" else ("original", "modified")) if n in doc]
    colors = {"with_idf": "tab:green", "without_idf": "tab:red", "original": "tab:orange", "modified": "tab:blue"}
    ncols = 3 if kind == "qp-ik" else 5
    fig, ax = plt.subplots(1, ncols, figsize=(4.2 * ncols, 3.8))
    for name in arms:
        per = doc[name]["per_trial"]
        idx = np.arange(len(per))
        c = np.array([np.nan if t["min_clearance_m"] is None else t["min_clearance_m"] for t in per])
        ttg = np.array([np.nan if t["time_to_goal_s"] is None else t["time_to_goal_s"] for t in per])
        ax[0].scatter(idx, c * 100, s=10, color=colors[name], label=name)
        ax[1].scatter(idx, ttg, s=10, color=colors[name], label=name)
    ax[0].axhline(0.0, color="k", lw=0.8)
    flags = doc.get("arms", {}).get("with_idf", [])
    if "--margin" in flags:
        margin = float(flags[flags.index("--margin") + 1])
        ax[0].axhline(margin * 100, color="tab:green", lw=0.8, ls="--", label=f"margin {margin * 100:g} cm")
    ax[0].set(xlabel="trial", ylabel="min true clearance [cm]", title="clearance (coal ground truth)")
    ax[1].set(xlabel="trial", ylabel="time to goal [s, sim]", title="time to goal (reached trials)")
    for a in ax[:2]:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    if kind == "qp-ik":
        rates = [doc[n]["success_rate"] for n in arms]
        coll = [doc[n]["collided_trials"] / max(len(doc[n]["per_trial"]), 1) for n in arms]  # as success_rate
        x = np.arange(len(arms))
        ax[2].bar(x - 0.2, rates, 0.4, label="success rate", color="tab:green")
        ax[2].bar(x + 0.2, coll, 0.4, label="trials with collision", color="tab:red")
        ax[2].set_xticks(x, arms)
        ax[2].set(ylim=(0, 1.05), title=f"{len(doc[arms[0]]['per_trial'])} of {doc['trials']} trials" if arms else "")
        ax[2].legend(fontsize=8)
    else:
        x = np.arange(len(arms))
        for a, key, title in ((ax[2], "iterations", "iterations to goal"), (ax[3], "freq_hz", "controller freq. [Hz]")):
            ours = [np.nan if doc[n][key] is None else doc[n][key] for n in arms]  # none: no bar, not a 0
            paper = [PAPER_TABLE_I[n][key] for n in arms]
            a.bar(x - 0.2, ours, 0.4, label=f"ours ({doc['device']})", color=[colors[n] for n in arms])
            a.bar(x + 0.2, paper, 0.4, label="paper (2080 Ti)", color="lightgray")
            a.set_xticks(x, arms)
            a.set(title=title)
            a.legend(fontsize=8)
        _plot_paired_iterations(ax[4], doc)
    fig.suptitle(f"{kind} on {doc['scenario']}, {doc['trials']} randomized trials (seed {doc['seed']}), lockstep")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_paired_iterations(a, doc: dict) -> None:
    """Seed by seed: the modified arm's iterations against the original's, over the seeds both
    succeeded on, with the lines of no effect, the issue's 1.5× and the paper's ratio."""
    import matplotlib.ticker

    a.set(xlabel="original: iterations to goal", ylabel="modified (eq. 4)", title="per seed (both succeeded)")
    period = doc.get("control_period_s")
    if "original" not in doc or "modified" not in doc or not period:
        return
    o, m = iterations_by_seed(doc["original"], period), iterations_by_seed(doc["modified"], period)
    seeds = sorted(set(o) & set(m))
    if not seeds:
        return
    x, y = np.array([o[k] for k in seeds]), np.array([m[k] for k in seeds])
    lo, top = max(0.9 * min(x.min(), y.min()), 1.0), max(1.05 * max(x.max(), y.max()), 2.0)  # log axes
    paper = PAPER_TABLE_I["original"]["iterations"] / PAPER_TABLE_I["modified"]["iterations"]
    for ratio, style, label in ((1.0, "k-", "no effect"), (1.5, "g--", "1.5× fewer (target)"),
                                (paper, "k:", f"{paper:.2f}× fewer (paper)")):
        a.plot([lo, top], [lo / ratio, top / ratio], style, lw=0.8, label=label)
    a.scatter(x, y, s=10, color="tab:blue")
    pi = doc.get("paired_iterations") or {}
    if pi.get("speedup") is not None:
        a.set_title(f"per seed: {pi['speedup']:.2f}× ({len(seeds)} seeds)")
    a.set(xlim=(lo, top), ylim=(lo, top), xscale="log", yscale="log")
    ticks = [t for t in (1, 2, 5, 10, 20, 50, 100, 150, 200, 300, 500, 700, 1000, 1500, 2000, 3000) if lo <= t <= top]
    if len(ticks) < 2:  # a narrow range: its ends
        ticks = [math.ceil(lo), math.floor(top)]
    for axis in (a.xaxis, a.yaxis):
        axis.set_major_locator(matplotlib.ticker.FixedLocator(ticks))
        axis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    a.set_aspect("equal")
    a.legend(fontsize=7, loc="upper left")
    a.grid(alpha=0.3)
