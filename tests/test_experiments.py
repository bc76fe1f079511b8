"""The experiment harness (``make exp-qpik`` / ``make exp-mppi``).

End to end over the real services with tiny settings: two trials per arm, a fraction of a
second of sim time each, MPPI with a handful of particles on the CPU. Checked: the documented
JSON layout, one record per trial with the seeds ``seed + i``, the simulator advanced in lockstep
under each arm's controller, the ablation really runs without distance queries, the Markdown
and PNG next to the JSON. The statistics (success, iterations, time, frequency) are checked on
hand-made trials against their definitions.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from idf.errors import ConfigError
from services.controller import checkpoint as ckpt_mod
from services.controller.experiment_report import (
    PAPER_TABLE_I,
    iteration_time_ms,
    mppi_markdown,
    paired_iterations,
    plot_results,
    summarize_mppi_arm,
    summarize_qpik_arm,
    summarize_trials,
)
from services.controller.experiments import (
    Arm,
    ArmResult,
    Checkpoint,
    ExperimentConfig,
    TrialQueue,
    arms_for,
    merge_reports,
    open_checkpoint,
)
from services.orchestrate import EpisodeResult, EpisodeRunner

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(240)
ARM_KEYS_QPIK = {"success_rate", "collisions", "mean_time_to_goal_s", "min_clearance_m"}
ARM_KEYS_MPPI = {"success_rate", "iterations", "time_s", "freq_hz", "collisions"}


def _harness(*args: str) -> tuple[dict, str]:
    out = subprocess.run([sys.executable, "-m", "services.controller.experiments", *args],
                         cwd=ROOT, capture_output=True, text=True, timeout=230)
    assert out.returncode == 0, out.stderr[-4000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


# The harness's EpisodeRunner reads the metrics every POLL_S wall seconds (plus a round trip) and
# ends a trial at the first reading at or past the limit.
POLL_S = inspect.signature(EpisodeRunner).parameters["poll_s"].default


def _check_trials(arm: dict, seeds: list[int], max_sim_s: float, period_s: float) -> None:
    per = arm["per_trial"]
    assert [t["seed"] for t in per] == seeds
    for t in per:
        # lockstep: the sim advances whole control periods, one per command, and a metrics read is
        # served between two of them, so sim time is exactly periods · period (free-running at
        # 1 kHz physics it would be off a period boundary at 4 readings in 5 (qp-ik), 9 in 10 (mppi))
        assert t["sim_time_s"] == pytest.approx(t["periods"] * period_s, abs=1e-9), t
        assert t["end"] == "duration" and t["sim_time_s"] >= max_sim_s - 1e-9, t
        # ended at the first reading past the limit: what the sim ran on within one poll interval
        # (POLL_S plus a metrics round trip); lockstep on the 2-core CI VM runs at 0.3-0.7 sim s
        # per wall s (qp-ik, mppi), so 4·POLL_S leaves room for a machine ~3× faster
        assert t["sim_time_s"] <= max_sim_s + 4 * POLL_S + 1e-9, t
        assert t["min_clearance_m"] is not None and t["wall_s"] > 0


def _final_json(path: Path, event: str) -> dict:
    """The last ``{"event": event, …}`` line a service printed to its stdout log."""
    recs = [json.loads(ln) for ln in path.read_text().splitlines() if ln.startswith("{")]
    recs = [r for r in recs if r.get("event") == event]
    assert recs, f"no {event!r} line in {path}"
    return recs[-1]


def _check_lockstep(trials: list[dict], outs: list[Path]) -> dict:
    """Every control period of ``trials`` took a command of this arm's controller(s) (their final
    reports, one per stack that ran the arm): the sim never advanced on its own."""
    reports = [_final_json(p, "final") for p in outs]
    commands = sum(r["commands"] for r in reports)
    assert 0 < sum(t["periods"] for t in trials) <= commands, (commands, trials)
    return {"commands": commands, "idf_queries": sum(r["counts"].get("idf_queries", 0) for r in reports)}


def test_qpik_harness_runs_both_arms_over_the_real_services_and_resumes(tmp_path):
    out = tmp_path / "exp-qpik.json"
    common = ("qp-ik", "--seed", "5", "--device", "cpu", "--max-sim-time", "0.3", "--hold", "0", "--out", str(out))
    # one trial per arm, then the second trial only: --resume skips what the checkpoint holds
    _harness(*common, "--trials", "1", "--log-dir", str(tmp_path / "logs1"))
    assert not out.with_suffix(".trials.jsonl").exists()  # complete: removed
    first = json.loads(out.read_text())
    ckpt = out.with_suffix(".trials.jsonl")
    ckpt.write_text("\n".join(json.dumps(r) for r in _as_checkpoint(first)) + "\n")
    summary, err = _harness(*common, "--trials", "2", "--resume", "--log-dir", str(tmp_path / "logs2"))
    doc = json.loads(out.read_text())
    assert doc["trials"] == 2 and doc["seed"] == 5 and summary["trials"] == 2 and doc["complete"]
    for name in ("with_idf", "without_idf"):
        assert ARM_KEYS_QPIK <= set(doc[name])
        _check_trials(doc[name], [5, 6], 0.3, 0.005)
        assert doc[name]["per_trial"][0] == first[name]["per_trial"][0]  # kept, not rerun
        assert doc[name]["success_rate"] == 0.0  # 0.3 s is too short to reach the goal
    assert doc["with_idf"]["idf_query_p50_ms"] > 0
    assert doc["without_idf"]["idf_query_p50_ms"] is None  # the ablation asks the server nothing
    for logs, seed in (("logs1", 5), ("logs2", 6)):  # each run: one stack, both arms on its one server
        logs = tmp_path / logs
        with_idf, without_idf = (
            _check_lockstep([t for t in doc[name]["per_trial"] if t["seed"] == seed],
                            [logs / f"qp-ik-{name.replace('_', '-')}.out"]) for name in ("with_idf", "without_idf"))
        served = _final_json(logs / "idf-server.out", "stopped")
        # every distance query the server answered (fig2: spheres only, one GRID query per tick)
        # was one of the with_idf arm's; the ablation's controller sent none
        assert without_idf["idf_queries"] == 0 and with_idf["idf_queries"] > 0
        assert served["requests_ok"] + served["requests_invalid"] + served["requests_failed"] == with_idf["idf_queries"]
    assert "--no-collision-avoidance" in doc["arms"]["without_idf"]
    assert out.with_suffix(".png").stat().st_size > 10_000
    assert "qp-ik with_idf" in err and "100%" in err  # the progress bars
    assert not ckpt.exists()


def _as_checkpoint(doc: dict) -> list[dict]:
    """The checkpoint a run that stopped after ``doc``'s trials would have left."""
    cfg = ExperimentConfig("qp-ik", seed=5, device="cpu", max_sim_s=0.3, hold_s=0.0)
    recs = [{"type": "header", "identity": cfg.identity()}]
    for arm in ("with_idf", "without_idf"):
        recs += [ckpt_mod.trial_record(arm, ckpt_mod.trial_from_record(t)) for t in doc[arm]["per_trial"]]
    return recs


def test_mppi_harness_tiny_on_cpu_with_two_parallel_stacks(tmp_path):
    out = tmp_path / "exp-mppi.json"
    _, err = _harness("mppi", "--jobs", "2", "--trials", "2", "--particles", "16", "--horizon", "6",
                      "--device", "cpu", "--max-sim-time", "0.05", "--hold", "0", "--out", str(out),
                      "--log-dir", str(tmp_path / "logs"))
    doc = json.loads(out.read_text())
    assert (doc["trials"], doc["particles"], doc["horizon"], doc["device"], doc["jobs"]) == (2, 16, 6, "cpu", 2)
    assert doc["complete"] and not out.with_suffix(".trials.jsonl").exists()
    for name in ("original", "modified"):
        arm = doc[name]
        assert ARM_KEYS_MPPI <= set(arm)
        _check_trials(arm, [0, 1], 0.05, 0.01)  # merged from both stacks, in seed order
        _check_lockstep(arm["per_trial"], list((tmp_path / "logs").glob(f"job*/mppi-{name}.out")))
        assert arm["freq_hz"] > 0 and "mppi.total" in arm["timing_ms"] and "idf_query" in arm["timing_ms"]
    assert "--heuristic" in doc["arms"]["modified"] and doc["arms"]["modified"][-1] == "on"
    assert doc["paired_iterations"]["seeds"] == 0  # 0.05 s of sim time: no trial succeeds
    json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the results JSON"))
    # two stacks, each on its own rendezvous with its own services and logs
    # (progress bars share lines with the messages: search the whole stream)
    endpoints = set(re.findall(r"zenoh rendezvous (tcp/[0-9.]+:[0-9]+)", err))
    assert len(endpoints) == 2
    assert (tmp_path / "logs/job0/idf-server.err").exists() and (tmp_path / "logs/job1/idf-sim.err").exists()
    md = out.with_suffix(".md").read_text()
    assert "| Modified (heuristic on) |" in md and "| Paper, original (2080 Ti) | 0.96 | 663 |" in md
    assert "2 concurrent stacks" in md
    assert out.with_suffix(".png").stat().st_size > 10_000


def test_trial_queue_hands_out_each_missing_trial_once_keeping_a_stack_on_its_arm():
    arms = [Arm("original", "mppi", ()), Arm("modified", "mppi", ())]
    q = TrialQueue(arms, [0, 1, 2], {"original": [TRIALS[1]]})  # original seed 1 already done (resume)
    assert q.remaining() == 5 and q.remaining("original") == 2
    assert q.next("modified") == (arms[1], 0)  # lowest seed first, the stack's own arm
    assert q.next("original") == (arms[0], 0)
    assert q.next("original") == (arms[0], 2)
    assert q.next("original") == (arms[1], 1)  # its arm is done: helps with the other
    assert q.next(None) == (arms[1], 2)
    assert q.next("modified") is None and q.remaining() == 0


# ------------------------------------------------------------------------------- statistics
def _trial(seed, reached, ttg, clearance, collisions, periods=400, wall_s=4.0):
    return EpisodeResult(seed=seed, reached=reached, time_to_goal_s=ttg, min_clearance_m=clearance,
                         collisions=collisions, sim_time_s=periods * 0.005, periods=periods, wall_s=wall_s,
                         final_position_error_m=0.0 if reached else 0.3, final_orientation_error_rad=0.0,
                         end="reached" if reached else "duration", held_since_s=ttg if reached else None)


TRIALS = [_trial(0, True, 2.0, 0.010, 0), _trial(1, True, 3.0, -0.02, 2), _trial(2, False, None, 0.05, 0),
          _trial(3, True, 1.0, 0.004, 0)]


def test_summary_statistics_follow_their_definitions():
    s = summarize_trials(TRIALS)
    assert s["success_rate"] == 0.5 and s["reached_rate"] == 0.75  # trial 1 reached but collided
    assert s["collisions"] == 2 and s["collided_trials"] == 1
    assert s["held_after_leaving"] == 0
    back = dataclasses.replace(TRIALS[0], held_since_s=2.5)  # left after 2.0 s, held from 2.5 s
    assert summarize_trials([back, TRIALS[1]])["held_after_leaving"] == 1  # (trial 1 collided: no success)
    assert s["mean_time_to_goal_s"] == pytest.approx(2.0)  # over the reached trials
    assert s["min_clearance_m"] == -0.02 and len(s["per_trial"]) == 4
    assert s["per_trial"][1]["success"] is False
    empty = summarize_trials([_trial(0, False, None, None, 0)])
    assert empty["mean_time_to_goal_s"] is None and empty["min_clearance_m"] is None
    q = summarize_qpik_arm(ArmResult(Arm("with_idf", "qp-ik", ()), TRIALS,
                                     [{"control_rate_hz": 80.0, "stages": {"idf": {"p50_ms": 5, "p99_ms": 9, "mean_ms": 5.5}}}]))
    assert q["idf_query_p99_ms"] == 9 and q["timing_ms"] == {"idf": 5.5}


def test_mppi_columns_iterations_time_and_frequency():
    # 10 ms per iteration of compute (tick 14 ms − 4 ms waiting for the state) → 100 Hz
    report = {"stages": {"tick": {"mean_ms": 14.0}, "state": {"mean_ms": 4.0}, "mppi.total": {"mean_ms": 9.0}}}
    assert iteration_time_ms(report) == pytest.approx(10.0)
    s = summarize_mppi_arm(ArmResult(Arm("modified", "mppi", ()), TRIALS, [report]), period_s=0.01)
    assert s["success_rate"] == 0.5
    assert s["iterations"] == pytest.approx((200 + 100) / 2)  # successful trials: 2.0 s and 1.0 s at 10 ms
    assert s["freq_hz"] == pytest.approx(100.0) and s["time_s"] == pytest.approx(1.5)
    assert s["loop_hz"] == pytest.approx(100.0)  # 400 periods in 4 s
    assert summarize_mppi_arm(ArmResult(Arm("original", "mppi", ()), TRIALS, []), 0.01)["freq_hz"] is None


def test_markdown_and_plot(tmp_path):
    report = {"stages": {"tick": {"mean_ms": 12.0}, "state": {"mean_ms": 2.0}}}
    doc = {"trials": 4, "seed": 0, "device": "cpu", "particles": 8, "horizon": 3, "scenario": "fig2",
           "control_period_s": 0.01, "server": {"device": "cpu"}, "hold_s": 0.5}
    for name in ("original", "modified"):
        doc[name] = summarize_mppi_arm(ArmResult(Arm(name, "mppi", ()), TRIALS, [report]), 0.01)
    md = mppi_markdown(doc)
    assert "| Original (heuristic off) | 0.50 | 150 | 1.50 | 100 | 2 | 0 | 100 |" in md
    old = {**doc, "original": {k: v for k, v in doc["original"].items() if not k.startswith("self_")}}
    assert "| Original (heuristic off) | 0.50 | 150 | 1.50 | 100 | 2 | – | 100 |" in mppi_markdown(old)  # a 1.4 result
    assert md.count("| Paper,") == len(PAPER_TABLE_I) and "| tick |" in md
    assert "later entry (" in md and "original 0, modified 0." in md
    plot_results(doc, "mppi", tmp_path / "m.png")
    qdoc = {"trials": 4, "seed": 0, "scenario": "fig2"} | {n: summarize_trials(TRIALS) for n in ("with_idf", "without_idf")}
    plot_results(qdoc, "qp-ik", tmp_path / "q.png")
    assert (tmp_path / "m.png").stat().st_size > 10_000 and (tmp_path / "q.png").stat().st_size > 10_000


def test_paired_iterations_compare_the_seeds_both_arms_succeeded_on():
    """Eq. (4)'s paired ratio: only seeds both arms succeeded on (seed 1 collided in the original,
    seed 2 never reached, seed 4 only in the modified arm), iterations = time to goal / period."""
    report = {"stages": {"tick": {"mean_ms": 12.0}, "state": {"mean_ms": 2.0}}}
    orig = summarize_mppi_arm(ArmResult(Arm("original", "mppi", ()), TRIALS, [report]), 0.01)
    mod_trials = [_trial(0, True, 1.0, 0.01, 0), _trial(1, True, 1.5, 0.01, 0), _trial(2, False, None, 0.05, 0),
                  _trial(3, True, 2.0, 0.01, 0), _trial(4, True, 0.5, 0.01, 0)]
    mod = summarize_mppi_arm(ArmResult(Arm("modified", "mppi", ()), mod_trials, [report]), 0.01)
    st = paired_iterations(orig, mod, 0.01)
    # seeds 0 and 3: original 200 and 100 iterations, modified 100 and 200
    assert st["seeds"] == 2 and st["wins"] == 1 and st["losses"] == 1
    assert st["speedup"] == pytest.approx(1.0) and st["mean_diff"] == pytest.approx(0.0)
    lo, hi = st["speedup_ci95"]
    assert 0.5 - 1e-12 <= lo < 1.0 < hi <= 2.0 + 1e-12  # resampled means of {200,100} / {100,200}
    doc = {"trials": 4, "seed": 0, "device": "cpu", "particles": 8, "horizon": 3, "scenario": "fig2",
           "control_period_s": 0.01, "server": {"device": "cpu"}, "hold_s": 0.5,
           "original": orig, "modified": mod, "paired_iterations": st}
    md = mppi_markdown(doc)
    assert "paired over the 2 seeds both arms succeeded on" in md and "**1.00×**" in md
    assert "the paper's 2.24×" in md
    one = paired_iterations(summarize_mppi_arm(ArmResult(Arm("original", "mppi", ()), TRIALS[:1], [report]), 0.01),
                            summarize_mppi_arm(ArmResult(Arm("modified", "mppi", ()), mod_trials[:1], [report]), 0.01),
                            0.01)
    assert one["seeds"] == 1 and one["speedup"] == pytest.approx(2.0)  # 200 → 100 iterations
    assert "over the 1 seed both arms succeeded on: original / modified iterations **2.00×** no interval from one seed" \
        in mppi_markdown(doc | {"paired_iterations": one})
    # the plot's per-seed panel shows exactly those pairs (original, modified)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from services.controller.experiment_report import _plot_paired_iterations

    fig, a = plt.subplots()
    _plot_paired_iterations(a, doc)
    assert np.asarray(a.collections[0].get_offsets()).ravel().tolist() == pytest.approx([200.0, 100.0, 100.0, 200.0])
    assert "1.00× (2 seeds)" in a.get_title()
    plt.close(fig)


def test_render_rewrites_a_result_without_running_a_trial(tmp_path, capsys):
    """--render: the derived statistics recomputed from the per-trial records (an older result
    lacks them), the other fields kept, Markdown and PNG beside; unreadable input → exit 2."""
    from services.controller.experiments import main

    report = {"stages": {"tick": {"mean_ms": 12.0}, "state": {"mean_ms": 2.0}}}
    doc = {"trials": 4, "seed": 0, "device": "cpu", "particles": 8, "horizon": 3, "scenario": "fig2",
           "control_period_s": 0.01, "server": {"device": "cpu"}, "hold_s": 0.5, "card": "a note kept"}
    for name in ("original", "modified"):
        doc[name] = summarize_mppi_arm(ArmResult(Arm(name, "mppi", ()), TRIALS, [report]), 0.01)
    out = tmp_path / "old.json"
    out.write_text(json.dumps(doc))
    assert main(["mppi", "--render", "--out", str(out)]) == 0
    new = json.loads(out.read_text())
    assert new["card"] == "a note kept" and new["original"] == doc["original"]
    assert new["paired_iterations"]["seeds"] == 2 and new["paired_iterations"]["speedup"] == pytest.approx(1.0)
    assert "paired over the 2 seeds" in out.with_suffix(".md").read_text()
    assert out.with_suffix(".png").stat().st_size > 10_000
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["mppi", "--render", "--out", str(tmp_path / "bad.json")]) == 2
    (tmp_path / "qp.json").write_text(json.dumps({"trials": 1}))
    assert main(["mppi", "--render", "--out", str(tmp_path / "qp.json")]) == 2
    assert "not an mppi result" in capsys.readouterr().err
    del doc["control_period_s"]
    (tmp_path / "old2.json").write_text(json.dumps(doc))
    assert main(["mppi", "--render", "--out", str(tmp_path / "old2.json")]) == 2
    assert "malformed mppi result" in capsys.readouterr().err


def test_arms_and_config_validation():
    qp = arms_for(ExperimentConfig("qp-ik"))
    assert [a.name for a in qp] == ["with_idf", "without_idf"]
    assert "--no-collision-avoidance" not in qp[0].flags and qp[1].flags[-1] == "--no-collision-avoidance"
    assert qp[0].flags[qp[0].flags.index("--dt") + 1] == "0.005"
    mp = arms_for(ExperimentConfig("mppi", particles=64, horizon=10, device="cpu"))
    assert [a.flags[-1] for a in mp] == ["off", "on"] and "64" in mp[0].flags
    assert ExperimentConfig("mppi").period_s == 0.01
    # stacks side by side, unpinned: each CPU server splits over its share of the CPUs
    from idf.cpus import available_cpus
    from services.idf_server.selection import EngineConfig

    share = max(1, len(available_cpus()) // 2)
    env = ExperimentConfig("mppi", jobs=2).server_env({"IDF_ENGINE": "rows_cpu=32"})
    assert env == {"IDF_ENGINE": f"rows_cpu=32,cpu_threads={share}"}
    assert EngineConfig.parse(env["IDF_ENGINE"]).resolved_cpu_threads() == share
    assert ExperimentConfig("mppi", jobs=2).server_env({}) == {"IDF_ENGINE": f"cpu_threads={share}"}
    assert ExperimentConfig("mppi").server_env({}) == {}  # one stack: the whole machine
    assert ExperimentConfig("mppi", jobs=2).server_env({"IDF_ENGINE": "cpu_threads=1"}) == {}  # the user's
    for kwargs, match in (({"kind": "lqr"}, "kind: 'lqr' unknown"),
                          ({"kind": "mppi", "trials": 0}, "trials: expected a positive integer, got 0"),
                          ({"kind": "qp-ik", "arms": ("modified",)}, r"arms: unknown \['modified'\]"),
                          ({"kind": "mppi", "particles": 1}, "particles/horizon"),
                          ({"kind": "mppi", "jobs": 0}, "jobs: expected a positive integer"),
                          ({"kind": "qp-ik", "max_sim_s": 0.0}, "max_sim_s: expected a positive time")):
        with pytest.raises(ConfigError, match=match):
            ExperimentConfig(**kwargs)


def test_checkpoint_resume_and_report_merge(tmp_path):
    cfg = ExperimentConfig("qp-ik", out=str(tmp_path / "r.json"))
    ck = open_checkpoint(cfg)
    ck.add_trial("with_idf", TRIALS[0])
    ck.add_report("with_idf", {"counts": {"ticks": 10}, "uptime_s": 1.0,
                               "stages": {"tick": {"count": 10, "mean_ms": 2.0, "p50_ms": 2.0}}})
    again = open_checkpoint(dataclasses.replace(cfg, resume=True))
    assert again.trials == {"with_idf": [TRIALS[0]]} and len(again.reports["with_idf"]) == 1
    with pytest.raises(ConfigError, match="resume: .* was made with"):
        open_checkpoint(dataclasses.replace(cfg, resume=True, seed=1))
    fresh = open_checkpoint(cfg)  # without --resume: starts over
    assert fresh.trials == {} and len(cfg.checkpoint_path.read_text().splitlines()) == 1
    merged = merge_reports([
        {"counts": {"ticks": 10}, "uptime_s": 1.0, "stages": {"tick": {"count": 10, "mean_ms": 2.0, "p50_ms": 2.0}}},
        {"counts": {"ticks": 30}, "uptime_s": 1.0, "stages": {"tick": {"count": 30, "mean_ms": 4.0, "p50_ms": 3.5}}},
    ])
    assert merged["stages"]["tick"] == {"count": 40, "mean_ms": 3.5, "p50_ms": 3.5}
    assert merged["control_rate_hz"] == 20.0


def test_goal_must_be_held_not_just_touched():
    """The simulator's ``reached`` is sticky: a trial succeeds only once the end effector has
    stayed at the goal for the hold, read from the simulator's latest entry (at_goal_since)."""
    from services.orchestrate import GoalHold

    h = GoalHold(0.5)
    assert not h.update(0.9, None)
    assert not h.update(1.1, 1.0) and not h.update(1.3, 1.0)
    assert h.update(1.5, 1.0) and h.since == 1.0  # held from the first entry at 1.0 s
    h = GoalHold(0.5)
    assert not h.update(1.2, 1.0) and not h.update(1.4, None)  # touched, then left
    assert not h.update(1.6, 1.6) and not h.update(2.0, 1.6)  # back at 1.6 s: held from there
    assert h.update(2.1, 1.6)
    # left and came back between two readings: the hold runs from the return, not the first entry
    h = GoalHold(0.5)
    assert not h.update(1.2, 1.0) and not h.update(1.6, 1.45) and h.update(1.95, 1.45)
    with pytest.raises(ConfigError, match="hold_s"):
        GoalHold(float("nan"))
    # an episode that ends without holding the goal is not a success, though it touched it
    left = dataclasses.replace(TRIALS[0], end="duration", final_position_error_m=0.2)
    assert left.reached and not left.success and TRIALS[0].success


def test_plot_rates_use_the_completed_trials(tmp_path, monkeypatch):
    import numpy as np
    from matplotlib.axes import Axes

    heights = {}
    orig = Axes.bar
    monkeypatch.setattr(Axes, "bar", lambda self, x, h, *a, **k: heights.setdefault(k.get("label"), list(h)) and orig(self, x, h, *a, **k))
    doc = {"trials": 100, "seed": 0, "scenario": "fig2"} | {n: summarize_trials(TRIALS) for n in ("with_idf", "without_idf")}
    plot_results(doc, "qp-ik", tmp_path / "q.png")  # an incomplete run: 4 of 100 done, 1 collided
    assert heights["trials with collision"] == [0.25, 0.25]
    heights.clear()
    nothing = [t for t in TRIALS if not t.success]
    d = {"trials": 2, "seed": 0, "scenario": "fig2", "device": "cpu",
         "original": summarize_mppi_arm(ArmResult(Arm("original", "mppi", ()), nothing, []), 0.01),
         "modified": summarize_mppi_arm(ArmResult(Arm("modified", "mppi", ()), TRIALS, []), 0.01)}
    plot_results(d, "mppi", tmp_path / "m.png")
    assert np.isnan(heights["ours (cpu)"][0])  # no successful trial: no bar, not "0 iterations"


def test_resume_identity_includes_the_server_device():
    assert ExperimentConfig("qp-ik", device="cpu").identity() != ExperimentConfig("qp-ik", device="cuda").identity()


def test_an_incomplete_run_compares_the_arms_on_the_seeds_both_ran():
    from services.controller.experiments import keep_paired_seeds

    a = ArmResult(Arm("original", "mppi", ()), [dataclasses.replace(TRIALS[0], seed=s) for s in range(3)], [])
    b = ArmResult(Arm("modified", "mppi", ()), [dataclasses.replace(TRIALS[0], seed=s) for s in (1, 2, 3, 4)], [])
    assert keep_paired_seeds([a, b]) == 2
    assert [t.seed for t in a.trials] == [1, 2] and [t.seed for t in b.trials] == [1, 2]


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("orig,mod", [([0.0, 2.5], [2.4, 2.6]), ([2.5, 2.6], [2.55, 2.58])])
def test_per_seed_panel_handles_a_zero_and_a_narrow_range(orig, mod):
    """The log-axes panel: a goal reached at once (0 iterations) and a range narrower than the
    fixed ticks both draw without warnings, with at least two ticks inside the limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from services.controller.experiment_report import _plot_paired_iterations

    def arm(times):
        return {"per_trial": [{"seed": i, "success": True, "time_to_goal_s": t} for i, t in enumerate(times)]}

    fig, a = plt.subplots()
    _plot_paired_iterations(a, {"control_period_s": 0.01, "original": arm(orig), "modified": arm(mod)})
    fig.canvas.draw()
    lo, hi = a.get_xlim()
    assert lo >= 1.0 and len([t for t in a.get_xticks() if lo <= t <= hi]) >= 2
    plt.close(fig)


# ------------------------------------------------------------ bad paths, damaged checkpoints
def _no_trial(*_a, **_k):
    raise AssertionError("a trial ran although the arguments were bad")


@pytest.mark.parametrize("value", ["0", "-1", "inf", "nan"])
def test_trial_timeout_must_be_positive_and_finite(value, tmp_path, capsys, monkeypatch):
    import services.controller.experiments as exp

    with pytest.raises(ConfigError, match="trial_timeout_s: expected a positive"):
        ExperimentConfig("qp-ik", trial_timeout_s=float(value))
    monkeypatch.setattr(exp, "run_experiment", _no_trial)
    assert exp.main(["qp-ik", "--trial-timeout", value, "--out", str(tmp_path / "r.json")]) == 2
    assert "bad arguments: trial_timeout_s" in capsys.readouterr().err


def test_unwritable_out_or_log_dir_fails_before_any_trial(tmp_path, capsys, monkeypatch):
    """--out a directory, in an unwritable place or under a file, --log-dir a file: exit 2 before
    a service starts (the trials would otherwise be lost at the end)."""
    import services.controller.experiments as exp

    monkeypatch.setattr(exp, "run_experiment", _no_trial)
    (tmp_path / "x.npz").mkdir()
    (tmp_path / "file").write_text("")
    for args, match in (
        (["--out", str(tmp_path / "x.npz")], "is a directory"),
        (["--out", str(tmp_path)], "is a directory"),
        (["--out", "/proc/e.json"], "not writable"),
        (["--out", str(tmp_path / "file" / "r.json")], "is not a directory"),
        (["--out", str(tmp_path / "r.json"), "--log-dir", str(tmp_path / "file")], "log_dir: .* not a directory"),
        (["--out", str(tmp_path / "r.json"), "--log-dir", str(tmp_path / "file" / "logs")], "log_dir: .* not a directory"),
    ):
        assert exp.main(["qp-ik", "--trials", "1", *args]) == 2, args
        err = capsys.readouterr().err
        assert "bad arguments:" in err and re.search(match, err) and "Traceback" not in err, (args, err)
    # a results folder still to be made, a log folder still to be made: fine
    ExperimentConfig("qp-ik", out=str(tmp_path / "new" / "deep" / "r.json"),
                     log_dir=str(tmp_path / "logs" / "a")).check_paths()
    assert not (tmp_path / "new").exists() and not list(tmp_path.glob(".idf-probe-*"))


def test_checkpoint_is_removed_only_after_the_outputs_are_written(tmp_path, capsys, monkeypatch):
    import services.controller.experiments as exp

    out = tmp_path / "r.json"
    cfg = ExperimentConfig("qp-ik", out=str(out))

    def fake_run(cfg, progress):
        open_checkpoint(cfg).add_trial("with_idf", TRIALS[0])
        return {"complete": True, "trials": 1}

    def failing_write(doc, cfg):
        raise PermissionError(13, "Permission denied", cfg.out)

    monkeypatch.setattr(exp, "run_experiment", fake_run)
    monkeypatch.setattr(exp, "write_outputs", failing_write)
    assert exp.main(["qp-ik", "--trials", "1", "--out", str(out)]) == 2
    assert "kept in" in capsys.readouterr().err
    assert len(cfg.checkpoint_path.read_text().splitlines()) == 2  # the trial survives
    monkeypatch.setattr(exp, "write_outputs", lambda doc, cfg: [Path(cfg.out)])
    assert exp.main(["qp-ik", "--trials", "1", "--out", str(out)]) == 0
    assert not cfg.checkpoint_path.exists()


def test_resume_drops_a_truncated_last_line_and_rejects_other_damage(tmp_path, capsys, monkeypatch):
    cfg = ExperimentConfig("qp-ik", out=str(tmp_path / "r.json"))
    ck = open_checkpoint(cfg)
    ck.add_trial("with_idf", TRIALS[0])
    ck.add_trial("with_idf", TRIALS[1])
    path = cfg.checkpoint_path
    good = path.read_text()
    path.write_text(good[:-25])  # killed mid-write: the last record cut short
    again = open_checkpoint(dataclasses.replace(cfg, resume=True))
    assert again.trials == {"with_idf": [TRIALS[0]]}
    assert "truncated last line" in capsys.readouterr().err
    again.add_trial("with_idf", TRIALS[1])  # the dropped trial ran again: the file is whole
    assert open_checkpoint(dataclasses.replace(cfg, resume=True)).trials == {"with_idf": TRIALS[:2]}

    lines = good.splitlines()
    header_only = json.dumps({"type": "header"})
    for text, match in (
        ("\n".join([lines[0], lines[1][:-20], lines[2]]) + "\n", "line 2 is not JSON"),
        (good[:-1] + "garbage\n", "line 3 is not JSON"),  # a bad last line that is not a cut-short write
        ("\n".join([header_only, lines[1]]) + "\n", "header has no identity"),
        (lines[0][:-10], "no header line|line 1 is not JSON"),
        ("\n".join([lines[0], json.dumps({"type": "trial", "arm": "with_idf", "trial": {"seed": 0}})]) + "\n",
         "line 2 is not a checkpoint record"),
        ("\n".join([lines[0], json.dumps({"type": "trial"})]) + "\n", "line 2 is not a checkpoint record"),
        ("[1, 2]\n", "no header line"),
    ):
        path.write_text(text)
        with pytest.raises(ConfigError, match=match):
            open_checkpoint(dataclasses.replace(cfg, resume=True))
        assert path.read_text() == text  # left as it was

    # through the CLI: exit 2, no traceback, before any service starts
    import services.controller.experiments as exp

    path.write_text("\n".join([header_only, lines[1]]) + "\n")
    monkeypatch.setattr(exp, "run_stacks", _no_trial)
    assert exp.main(["qp-ik", "--resume", "--out", cfg.out]) == 2
    err = capsys.readouterr().err
    assert "header has no identity" in err and "Traceback" not in err


# ------------------------------------------------- the checkpoint module on its own (no config, no services)
IDENTITY = {"kind": "qp-ik", "seed": 5, "arms": {"with_idf": ["--dt", "0.005"]}}


def _ckpt(path: Path, identity: dict = IDENTITY, **kw) -> ckpt_mod.Checkpoint:
    return ckpt_mod.Checkpoint(path, identity, **kw)


def _written(path: Path) -> Path:
    """A checkpoint with two trials and a report of ``with_idf``, as a run leaves it."""
    ck = _ckpt(path)
    ck.add_trial("with_idf", TRIALS[0])
    ck.add_report("with_idf", {"counts": {"ticks": 10}})
    ck.add_trial("with_idf", TRIALS[1])
    return path


def test_checkpoint_module_writes_header_then_one_record_per_line_and_resumes(tmp_path):
    assert Checkpoint is ckpt_mod.Checkpoint  # still importable from the harness
    path = _written(tmp_path / "deep" / "r.trials.jsonl")  # its folder made
    recs = [json.loads(ln) for ln in path.read_text().splitlines()]
    assert recs[0] == {"type": "header", "identity": IDENTITY}
    assert [(r["type"], r["arm"]) for r in recs[1:]] == [("trial", "with_idf"), ("report", "with_idf"),
                                                         ("trial", "with_idf")]
    assert recs[1]["trial"] == TRIALS[0].to_dict() and recs[1]["trial"]["success"] is True
    again = _ckpt(path, resume=True)
    assert again.trials == {"with_idf": TRIALS[:2]} and again.reports == {"with_idf": [{"counts": {"ticks": 10}}]}
    again.add_trial("with_idf", TRIALS[2])  # resumed: appended to, not started over
    assert _ckpt(path, resume=True).trials == {"with_idf": TRIALS[:3]}
    fresh = _ckpt(path)  # without resume: the file starts over
    assert fresh.trials == {} and path.read_text() == json.dumps({"type": "header", "identity": IDENTITY}) + "\n"


def test_checkpoint_module_resume_without_a_file_starts_fresh(tmp_path):
    path = tmp_path / "none.trials.jsonl"
    ck = _ckpt(path, resume=True)
    assert ck.trials == {} and ck.reports == {}
    assert [json.loads(ln) for ln in path.read_text().splitlines()] == [{"type": "header", "identity": IDENTITY}]


def test_checkpoint_module_drops_a_truncated_last_line_and_rewrites_the_file(tmp_path):
    path = _written(tmp_path / "c.jsonl")
    good = path.read_text()
    path.write_text(good[:-25])  # killed mid-write of the second trial
    warnings: list[str] = []
    ck = _ckpt(path, resume=True, warn=warnings.append)
    assert ck.trials == {"with_idf": TRIALS[:1]} and len(ck.reports["with_idf"]) == 1
    assert len(warnings) == 1 and "truncated last line" in warnings[0] and str(path) in warnings[0]
    assert path.read_text() == "".join(ln + "\n" for ln in good.splitlines()[:-1])  # rewritten without it
    ck.add_trial("with_idf", TRIALS[1])  # the trial ran again: on a line of its own
    assert path.read_text() == good


def test_checkpoint_module_refuses_another_runs_identity(tmp_path):
    path = _written(tmp_path / "c.jsonl")
    good = path.read_text()
    for other in ({**IDENTITY, "seed": 6}, {k: v for k, v in IDENTITY.items() if k != "arms"},
                  {**IDENTITY, "arms": {"with_idf": ["--dt", "0.01"]}}):
        with pytest.raises(ConfigError, match="resume: .* was made with .* this run has"):
            _ckpt(path, other, resume=True)
        assert path.read_text() == good  # left as it was


@pytest.mark.parametrize("bad, match", [
    ({"type": "trial", "arm": "with_idf", "trial": {"seed": 0}}, "line 3 is not a checkpoint record"),  # fields missing
    ({"type": "trial", "arm": "with_idf"}, "line 3 is not a checkpoint record"),
    ({"type": "trial", "arm": "with_idf", "trial": [1]}, "line 3 is not a checkpoint record"),
    ({"type": "report", "arm": "with_idf", "report": [1]}, "line 3 is not a checkpoint record"),
    ({"type": "report", "report": {}}, "line 3 is not a checkpoint record"),  # no arm
    ({"type": "metrics", "arm": "with_idf"}, r"line 3 is not a checkpoint record \(ValueError: unknown record type"),
    ({"arm": "with_idf"}, "line 3 is not a checkpoint record"),
    ([1, 2], "line 3 is not a checkpoint record"),
    ("trial", "line 3 is not a checkpoint record"),
    ({"type": "header", "identity": IDENTITY}, "line 3 is not a checkpoint record"),  # a second header
])
def test_checkpoint_module_refuses_lines_that_are_not_records(tmp_path, bad, match):
    path = _written(tmp_path / "c.jsonl")
    lines = path.read_text().splitlines()
    text = "\n".join([*lines[:2], json.dumps(bad), *lines[2:]]) + "\n"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        _ckpt(path, resume=True)
    assert path.read_text() == text


def test_checkpoint_module_refuses_other_damage(tmp_path):
    path = _written(tmp_path / "c.jsonl")
    good = path.read_text()
    lines = good.splitlines()
    warnings: list[str] = []
    for text, match in (
        ("\n".join([lines[0], lines[1][:-20], *lines[2:]]) + "\n", "line 2 is not JSON"),  # not the last line
        (good[:-1] + "garbage\n", "line 4 is not JSON"),  # a bad last line ended by a newline: no cut-short write
        (lines[0][:-10], "line 1 is not JSON"),  # the header itself cut short: nothing to resume from
        ("", "no header line"),
        ("\n\n", "no header line"),
        ("\n".join(lines[1:]) + "\n", "no header line"),
        (json.dumps({"type": "header"}) + "\n", "header has no identity"),
        (json.dumps({"type": "header", "identity": [1]}) + "\n", "header has no identity"),
    ):
        path.write_text(text)
        with pytest.raises(ConfigError, match=match):
            _ckpt(path, resume=True, warn=warnings.append)
        assert path.read_text() == text, match  # left as it was
    assert warnings == []
    path.write_bytes(b"\xff\xfe\n")
    with pytest.raises(ConfigError, match="cannot read checkpoint"):
        _ckpt(path, resume=True)


def test_checkpoint_module_does_not_import_the_harness():
    code = ("import sys, services.controller.checkpoint; "
            "assert 'services.controller.experiments' not in sys.modules, 'imports the harness'")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)
