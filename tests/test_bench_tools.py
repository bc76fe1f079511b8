"""The latency tracer the closing notes rely on (bench/e2e_trace.py), run for real: a zero-compute
server process and a client over loopback Zenoh, unpinned and kept warm on one CPU. Its hops must
be causally ordered (every segment ≥ 0 but the single-core overlap of the get call) and account
for the round trip."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from idf.cpus import available_cpus

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.timeout(300), pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux")]


def test_e2e_trace_segments_are_ordered_and_add_up(tmp_path):
    cpu = max(available_cpus())
    out = tmp_path / "trace.json"
    proc = subprocess.run([sys.executable, "-m", "bench.e2e_trace", "--zeros", "--queries", "60", "--points", "100",
                           "--variants", f"blocking,warm@{cpu}/{cpu}", "--out", str(out)],
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert [r["variant"] for r in doc["rows"]] == ["blocking", f"warm@{cpu}/{cpu}"]
    for row in doc["rows"]:
        seg = row["traced_median_ms"]
        for name in ("client_build_encode", "to_server", "hand_over", "decode", "handler", "encode",
                     "to_client", "client_wake", "client_decode"):
            assert seg[name] >= 0, (row["variant"], name, seg[name])
        chain = sum(seg[k] for k in ("client_build_encode", "to_server", "hand_over", "decode", "handler",
                                     "encode", "to_client", "client_wake", "client_decode"))
        assert 0.5 * seg["total"] < chain < 1.5 * seg["total"]  # medians of a per-query identity
        assert row["plain"]["p50_ms"] > 0 and row["raw"]["p50_ms"] > 0
        assert row["request_bytes"] > 100 * 12 and row["reply_bytes"] > 0


def test_e2e_trace_rollout_case_sends_mppis_query(tmp_path):
    """--case rollout: float32 states × 2 spheres, distances only (no arg-mins) — the bytes say so."""
    out = tmp_path / "trace.json"
    proc = subprocess.run([sys.executable, "-m", "bench.e2e_trace", "--zeros", "--queries", "30", "--case", "rollout",
                           "--configs", "2000", "--variants", "blocking", "--out", str(out)],
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert (doc["case"], doc["configs"], doc["points"]) == ("rollout", 2000, 2)
    row = doc["rows"][0]
    assert 2000 * 7 * 4 <= row["request_bytes"] < 2000 * 7 * 4 + 512  # float32 q, a few bytes of header
    assert 2000 * 9 * 4 <= row["reply_bytes"] < 2000 * 9 * 4 + 512  # float32 distances, no arg-mins
    assert row["traced_median_ms"]["total"] > 0


def test_gpu_probes_import_without_pinocchio():
    """The GPU probes run on the device machine from the lite pack (Warp, Zenoh, no pinocchio or
    coal): importing them and the torch distance provider must not pull pinocchio in, while
    ``idf.control``'s names still resolve on use."""
    code = (
        "import sys, bench.simt_probe, bench.mma_probe, bench.check_gpu, bench.kernels, idf.control.provider\n"
        "import idf.model.torch_model, services.idf_server.engine\n"
        "assert 'pinocchio' not in sys.modules and 'coal' not in sys.modules, sorted(sys.modules)\n"
        "import idf.control\n"
        "assert idf.control.TorchProvider is idf.control.provider.TorchProvider\n"
        "assert 'pinocchio' not in sys.modules\n"
        "idf.control.QpIkConfig\n"
        "assert 'pinocchio' in sys.modules\n"
        "try:\n    idf.control.nope\nexcept AttributeError as e:\n    assert 'nope' in str(e)\nelse:\n    raise SystemExit('no error')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]


def test_mppi_trace_records_every_period_and_plots(tmp_path):
    """bench/mppi_trace.py: one row per 10 ms period, sim time increasing, the arm heading for the
    goal (its distance falls from the start), clearances and σ finite; the PNG is written."""
    import numpy as np

    from bench.mppi_trace import plot, trace

    doc = trace(seed=0, sim_s=0.5, overrides="", scenario="fig2", heuristic=False, particles=40, horizon=10)
    rows = doc["rows"]
    assert len(rows) == 50
    t = np.array([r["t"] for r in rows])
    assert np.all(np.diff(t) > 0)
    assert rows[-1]["goal_distance_m"] < rows[0]["goal_distance_m"] - 0.01
    assert all(np.isfinite(r["learned_clearance_m"]) and r["std_min"] > 0 for r in rows)
    assert doc["collisions"] == 0 and doc["min_clearance_m"] > 0 and doc["periods_run"] == 50
    plot(doc, tmp_path / "trace.png")
    assert (tmp_path / "trace.png").stat().st_size > 10_000


def test_mppi_pilot_variant_and_override_parsing():
    """bench/mppi_pilot.py: a variant's heuristic fields are typed, its '|' tail stays in the label
    for the MppiConfig overrides, 'cost.' items go to the CostConfig, and a bad field is refused."""
    from bench.mppi_pilot import mppi_config, parse_mppi, parse_variant
    from idf.errors import ConfigError

    label, kw = parse_variant("on:activation_distance=0.3,steps=4|obstacle_prediction=0.3")
    assert label == "on:activation_distance=0.3,steps=4|obstacle_prediction=0.3"
    assert kw == {"enabled": True, "activation_distance": 0.3, "steps": 4}
    assert parse_variant("off") == ("off", {"enabled": False})
    with pytest.raises(ConfigError, match=r"--variants: 'maybe', expected on\|off"):
        parse_variant("maybe")
    with pytest.raises(ConfigError, match="no_such_field"):
        parse_variant("on:no_such_field=1")
    with pytest.raises(ConfigError, match="activation_distance=far.*expected a number"):
        parse_variant("on:activation_distance=far")
    over = parse_mppi("obstacle_prediction=0.3,cost.collision_margin=0.04", "--mppi")
    cfg = mppi_config(over)
    assert cfg.obstacle_prediction == 0.3 and cfg.cost.collision_margin == 0.04
    with pytest.raises(ConfigError):
        parse_mppi("no_such_field=1", "--mppi")


def test_mppi_pilot_paired_statistics_match_hand_computation():
    """paired(): unreached trials count at the cap, the mean difference and its t interval, the
    ratio of means, wins and losses, over the seeds both variants ran — checked by hand."""
    import numpy as np
    from scipy import stats

    from bench.mppi_pilot import paired

    def trial(seed, it):
        return {"seed": seed, "iterations": it, "reached": it is not None}

    base = [trial(0, 100.0), trial(1, 200.0), trial(2, 300.0), trial(3, 50.0)]
    other = [trial(0, 110.0), trial(1, 190.0), trial(2, None)]  # seed 2 unreached → cap; seed 3 not run
    st = paired(base, other, cap=1500.0)
    diff = [10.0, -10.0, 1200.0]
    m, sd = sum(diff) / 3, float(np.std(diff, ddof=1))
    half = stats.t.ppf(0.975, 2) * sd / 3 ** 0.5
    assert st["seeds"] == 3 and st["wins"] == 1 and st["losses"] == 2
    assert st["mean_diff_iterations"] == pytest.approx(m)
    assert st["diff_ci95"] == pytest.approx([m - half, m + half])
    assert st["speedup"] == pytest.approx(600.0 / 1800.0)
    lo, hi = st["speedup_ci95"]
    assert lo <= st["speedup"] <= hi


def test_mppi_pilot_seed_ticks_label_every_seed_or_a_regular_subset():
    """seed_ticks(): all seeds up to the limit; beyond it a regular stride from the first seed that
    keeps to the limit, each label the seed at its bar."""
    from bench.mppi_pilot import seed_ticks

    assert seed_ticks([3, 5, 9]) == ([0, 1, 2], ["3", "5", "9"])
    seeds = list(range(0, 10)) + list(range(40, 60)) + list(range(80, 100))  # 50 merged seeds
    pos, labels = seed_ticks(seeds)
    assert len(pos) <= 32 and pos[0] == 0 and len(set(pos[i + 1] - pos[i] for i in range(len(pos) - 1))) == 1
    assert labels == [str(seeds[i]) for i in pos] and pos[1] - pos[0] == 2
    pos, _ = seed_ticks(list(range(100)))
    assert len(pos) == 25 and pos[-1] == 96
    pos, _ = seed_ticks(list(range(33)), most=32)
    assert pos == list(range(0, 33, 2))


def test_mppi_pilot_shards_merge_into_the_whole_run(tmp_path):
    """bench/mppi_pilot.py --merge: a real two-seed pilot split into one-seed shards merges back
    into the same summary and paired statistics; shards of different configurations, or sharing a
    seed, are refused with a message."""
    from bench.mppi_pilot import merge
    from idf.errors import ConfigError

    whole = tmp_path / "whole.json"
    out = subprocess.run(
        [sys.executable, "bench/mppi_pilot.py", "--trials", "2", "--particles", "30", "--horizon", "8",
         "--max-sim", "0.2", "--jobs", "1", "--out", str(whole)],
        capture_output=True, text=True, cwd=ROOT, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    doc = json.loads(whole.read_text())
    assert [(t["variant"], t["seed"]) for t in doc["trials"]] == [("off", 0), ("off", 1), ("on", 0), ("on", 1)]
    shards = []
    for seed in (1, 0):  # out of order on purpose
        part = {**doc, "config": {**doc["config"], "seeds": [seed]},
                "trials": [t for t in doc["trials"] if t["seed"] == seed]}
        shards.append(tmp_path / f"s{seed}.json")
        shards[-1].write_text(json.dumps(part))
    merged = merge(shards)
    assert merged["config"]["seeds"] == [0, 1]
    assert [(t["variant"], t["seed"]) for t in merged["trials"]] == [(t["variant"], t["seed"]) for t in doc["trials"]]
    assert merged["summary"] == doc["summary"] and merged["paired"] == doc["paired"]
    again = tmp_path / "merged.json"  # a merged result can be merged again
    again.write_text(json.dumps(merged))
    assert merge([again])["summary"] == doc["summary"]
    other = json.loads(shards[0].read_text())
    other["config"]["particles"] = 31
    shards[0].write_text(json.dumps(other))
    with pytest.raises(ConfigError, match="particles"):
        merge(shards)
    with pytest.raises(ConfigError, match="earlier file"):
        merge([shards[1], shards[1]])


def _pilot_main(monkeypatch, capsys, *argv) -> tuple[object, str]:
    """bench/mppi_pilot.py's main in-process on ``argv``: (exit code, stderr)."""
    from bench import mppi_pilot

    monkeypatch.setattr(sys, "argv", ["mppi_pilot.py", *argv])
    monkeypatch.setenv("IDF_PILOT_SCENARIO", "fig2")  # main sets it for its workers: restored after
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
    try:
        rc = mppi_pilot.main()
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(
    "bad, match",
    [
        (["--jobs", "0"], "--jobs: expected a positive integer (worker processes), got 0"),
        (["--trials", "0"], "--trials: expected a positive integer, got 0"),
        (["--first-seed", "-1"], "--first-seed: expected an integer ≥ 0, got -1"),
        (["--particles", "1"], "--particles: expected an integer ≥ 2, got 1"),
        (["--horizon", "0"], "--horizon: expected a positive integer, got 0"),
        (["--control-period", "0"], "--control-period: expected a positive, finite time in s, got 0.0"),
        (["--max-sim", "nan"], "--max-sim: expected a positive, finite time in s, got nan"),
        (["--max-sim", "0.001"], "--max-sim: 0.001 s is shorter than one --control-period"),
        (["--hold", "-1"], "--hold: expected a time ≥ 0 s, got -1.0"),
        (["--hold", "5"], "--hold: 5 s, expected less than --max-sim"),
        (["--variants", "off", "off"], "--variants: 'off' is given twice"),
        (["--variants", "on:max_correction=2"],
         "--variants 'on:max_correction=2': heuristic.max_correction: 2.0, expected in [0, 1]"),
        (["--variants", "off|nope=1"], "--variants 'off|nope=1' 'nope=1': expected name=value"),
        (["--mppi", "init_std=-1"], "--variants 'off' with --mppi 'init_std=-1': min_std/init_std/max_std"),
        (["--scenario", "nope"], "--scenario: scenario 'nope': unknown"),
        (["--out", "{tmp}/d.json"], "--out: '{tmp}/d.json' is a directory, expected a file path"),
        (["--out", "{tmp}/r.txt"], "--out: '{tmp}/r.txt' should end in one of ['.json']"),
        (["--png", "{tmp}/r.jpg"], "--png: '{tmp}/r.jpg' should end in one of ['.png']"),
        (["--out", "/proc/pilot/r.json"], "--out: "),
    ],
)
def test_mppi_pilot_refuses_bad_flags_before_any_work(tmp_path, monkeypatch, capsys, bad, match):
    """Every flag is checked in the parent before a trial runs (they were checked, if at all, in
    the workers: --jobs 0 ran, --trials 0 crashed in the plot, a bad --out lost the run): exit 2,
    `error: ` and the flag, its value and what was expected; nothing written."""
    small = ["--trials", "1", "--particles", "10", "--horizon", "2", "--max-sim", "0.02", "--jobs", "1",
             "--variants", "off", "--out", str(tmp_path / "r.json")]
    bad = [b.replace("{tmp}", str(tmp_path)) for b in bad]
    if bad[-1].endswith("d.json"):
        (tmp_path / "d.json").mkdir()
    before = sorted(tmp_path.iterdir())
    if bad[0] == "--hold":  # a sim-time cap the hold fits in when it is valid
        small[small.index("--max-sim") + 1] = "1.0"
    rc, err = _pilot_main(monkeypatch, capsys, *small, *bad)
    assert rc == 2 and f"error: {match.replace('{tmp}', str(tmp_path))}" in err, (rc, err)
    assert sorted(tmp_path.iterdir()) == before


def _fake_doc(seeds=(0, 1), variants=("off", "on")) -> dict:
    """A pilot result as bench/mppi_pilot.py writes it, from made-up trials (no run)."""
    from bench.mppi_pilot import assemble

    trials = [{"variant": v, "seed": s, "reached": True, "held": None, "hold_complete": None, "iterations": 100.0 + s,
               "collisions": 0, "min_clearance_m": 0.1, "mean_step_ms": 5.0, "heuristic_active_fraction": 0.0,
               "hesitation_s": 0.0, "near_obstacle_s": 0.0, "settle_s": 0.1, "goal_departures": 0,
               "goal_departures_dodging": 0, "ee_path": [[0.3, 0.0, 0.5], [0.3, 0.1, 0.4]]}
              for v in variants for s in seeds]
    config = {"scenario": "fig2", "particles": 10, "horizon": 2, "control_period_s": 0.01, "max_sim_s": 1.0,
              "hold_s": 0.0, "seeds": list(seeds), "variants": {v: {"enabled": v == "on"} for v in variants},
              "device": "cpu", "torch_threads": 1, "mppi": {}, "jobs": 1, "model": "m.npz", "overlap_query": False}
    return assemble(config, trials, 1.0)


def test_mppi_pilot_merge_refuses_bad_inputs(tmp_path, monkeypatch, capsys):
    """--merge: a missing file, one that is not JSON, JSON of another shape, trials that do not
    match their configuration, and results of different configurations are refused naming the
    file and what was expected (they were tracebacks); the CLI exits 2 with `error: ` and writes
    nothing. Good shards still merge."""
    from bench.mppi_pilot import merge
    from idf.errors import ConfigError

    def put(name, doc):
        path = tmp_path / name
        path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
        return path

    good = put("good.json", _fake_doc())
    assert merge([good, put("more.json", _fake_doc(seeds=(2,)))])["config"]["seeds"] == [0, 1, 2]
    missing_trial = _fake_doc()
    missing_trial["trials"].pop()
    no_key = _fake_doc()
    del no_key["trials"][0]["reached"]
    bad_type = _fake_doc()
    bad_type["trials"][1]["collisions"] = "none"
    stray = _fake_doc()
    stray["trials"][0]["variant"] = "maybe"
    no_seeds = _fake_doc()
    no_seeds["config"]["seeds"] = []
    other = _fake_doc(seeds=(5,))
    other["config"]["horizon"] = 3
    cases = [
        (tmp_path / "nope.json", "does not exist"),
        (tmp_path, "is not a file"),
        (put("text.json", "not json"), "is not JSON"),
        (put("list.json", [1, 2]), "expected a pilot result (an object with config, trials, wall_s), got a list"),
        (put("notrials.json", {"config": {}, "wall_s": 1.0}), "'trials'"),
        (put("noseeds.json", no_seeds), "config.seeds: expected a non-empty list of distinct integers"),
        (put("missing.json", missing_trial), "missing [('on', 1)]"),
        (put("nokey.json", no_key), "trial 0: 'reached' missing"),
        (put("badtype.json", bad_type), "trial 1: collisions 'none'"),
        (put("stray.json", stray), "trial 0: variant 'maybe' is not one of its config's"),
    ]
    for path, match in cases:
        with pytest.raises(ConfigError, match=re.escape(f"--merge: {path}")) as info:
            merge([good, path])
        assert match in str(info.value), (path, str(info.value))
    with pytest.raises(ConfigError, match=re.escape("its configuration differs from") + ".*horizon"):
        merge([good, put("other.json", other)])

    out = tmp_path / "out" / "m.json"
    for argv, match in [
        (["--merge", str(tmp_path / "nope.json"), "--out", str(out)], "does not exist"),
        (["--merge", str(tmp_path / "text.json"), "--out", str(out)], "is not JSON"),
        (["--merge", str(good)], "--merge: needs --out"),
        (["--merge", str(good), "--out", str(tmp_path / "m.txt")], "--out: "),
    ]:
        rc, err = _pilot_main(monkeypatch, capsys, *argv)
        assert rc == 2 and "error: " in err and match in err, (argv, rc, err)
        assert not out.exists() and not (tmp_path / "m.txt").exists()
    rc, _ = _pilot_main(monkeypatch, capsys, "--merge", str(good), "--out", str(out))  # a folder it makes
    assert rc == 0 and json.loads(out.read_text())["config"]["seeds"] == [0, 1] and out.with_suffix(".png").exists()


def test_head_of_line_bench_runs_both_settings_and_writes_json_and_png(tmp_path):
    """bench.head_of_line for real (two CPU servers, short): both settings measured in one run, the
    probe answered and the loader's long queries completed in each, ratios and plot written."""
    out = tmp_path / "hol.json"
    proc = subprocess.run([sys.executable, "-m", "bench.head_of_line", "--seconds", "2", "--long", "64", "256",
                           "--period-ms", "20", "--out", str(out)],
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert [r["slice_evaluations"] for r in doc["runs"]] == ["default", 0]
    for run in doc["runs"]:
        assert run["probe"]["count"] >= 1 and run["long_queries"] >= 1, run
        assert 0 < run["probe"]["p50_ms"] <= run["probe"]["p99_ms"] <= run["probe"]["max_ms"]
    assert set(doc["ratios_unsliced_over_sliced"]) == {"p50_ms", "p90_ms", "p99_ms", "max_ms"}
    assert out.with_suffix(".png").stat().st_size > 0
    bad = subprocess.run([sys.executable, "-m", "bench.head_of_line", "--seconds", "0", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--seconds" in bad.stderr


def test_cancel_bench_runs_both_settings_and_accounts_for_every_query(tmp_path):
    """bench.cancel for real (two CPU servers, short): with cancelling every abandoned query is
    cancelled on the server (or had just been answered), without it none is, and the JSON's
    counts add up; bad arguments are refused."""
    out = tmp_path / "cancel.json"
    proc = subprocess.run([sys.executable, "-m", "bench.cancel", "--seconds", "3", "--replan-ms", "200",
                           "--out", str(out)],
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    yes, no = doc["runs"]
    assert yes["cancel"] is True and no["cancel"] is False and yes["rows"] == no["rows"]
    for run in (yes, no):
        assert run["answered"] + run["abandoned"] >= 2, run
        assert run["server"]["ok"] == run["answered"] + run["server"]["computed_for_nobody"]
    assert yes["server"]["cancelled"] + yes["server"]["computed_for_nobody"] == yes["abandoned"]
    assert no["server"]["cancelled"] == 0
    assert no["server"]["computed_for_nobody"] + no["server"]["expired"] == no["abandoned"]
    assert out.with_suffix(".png").stat().st_size > 0
    bad = subprocess.run([sys.executable, "-m", "bench.cancel", "--replan-ms", "0", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--replan-ms" in bad.stderr


def test_self_collision_bench_measures_both_ratios_and_agrees_with_every_step(tmp_path):
    out = tmp_path / "self.json"
    proc = subprocess.run([sys.executable, "-m", "bench.self_collision", "--configs", "100", "--out", str(out)],
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["pairs"] == 44 and doc["configs"] == 100
    r = doc["random"]
    assert 0 < r["pruned_ms"] and 0 < r["brute_force_ms"] and 0 < r["mean_pairs_evaluated"] <= 44
    s = doc["sweep_into_contact"]
    assert s["same_result"] and s["fixed"]["self_collisions"] >= 1 and s["fixed"]["self_evaluations"] == 1600
    assert doc["fig2_3s_at_rest"]["off"]["self_evaluations"] == 0 < doc["fig2_3s_at_rest"]["on"]["self_evaluations"]
    m = doc["mppi_sphere_term"]  # MPPI's sphere bound: valid against coal, batched, a plot
    assert m["bound_violations"] == 0 and m["balls"] == {"coarse": 38, "fine": 204} and m["link_pairs"] == 13
    assert all(u > 0 for u in m["us_per_state"].values()) and 0 < m["exact_us_per_state"]
    assert 0 < m["refined_fraction_at_margin"] < 1
    for key, bulge in (("coarse", 0.04), ("refined", 0.015)):  # each within its two bulges of coal
        g = m["gaps"][key]["gaps_m"]
        assert len(g) > 0 and 0 <= min(g) and max(g) <= 2 * bulge + 1e-6
    assert m["gaps"]["refined"]["median_m"] < m["gaps"]["coarse"]["median_m"]
    assert out.with_suffix(".png").stat().st_size > 10_000


def test_self_distance_bench_times_every_mode_and_the_mppi_step_and_renders(tmp_path):
    out = tmp_path / "sd.json"
    proc = subprocess.run([sys.executable, "-m", "bench.self_distance", "--states", "600", "--reps", "1",
                           "--mppi-steps", "1", "--out", str(out)],
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["device"] == "cpu" and doc["states"] == 600 and doc["balls"] == {"coarse": 38, "fine": 204}
    assert set(doc["us_per_state"]) == {"coarse", "refined_at_margin", "refined"}
    assert all(v > 0 for v in doc["us_per_state"].values()) and doc["ratio_to_coarse"]["coarse"] == 1.0
    assert doc["default"] == "groups" and set(doc["methods"]) == {"groups", "warp"}  # the CPU's evaluations
    assert doc["methods"]["groups"] == doc["us_per_state"] and doc["ratio_to_default"]["groups"]["coarse"] == 1.0
    assert doc["max_abs_diff_between_methods_m"] < 1e-5  # warp = torch on the same states
    assert 0 < doc["refined_fraction_at_margin"] < 1
    m = doc["mppi"]
    assert (m["particles"], m["horizon"]) == (500, 30)
    for key in ("on", "off"):  # the stages add up to the step
        st = m["stages_ms"][key]
        assert abs(sum(v for s, v in st.items() if s != "total") - st["total"]) <= 0.05 * st["total"]
    assert m["step_ratio"] == m["step_on_ms"] / m["step_off_ms"] and m["term_ms"] > 0
    png = out.with_suffix(".png")
    assert png.stat().st_size > 10_000
    png.unlink()
    again = subprocess.run([sys.executable, "-m", "bench.self_distance", "--render", str(out)],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and png.stat().st_size > 10_000, again.stderr[-2000:]
    for bad in (["--states", "0"], ["--device", "tpu"], ["--render", str(tmp_path / "missing.json")]):
        proc = subprocess.run([sys.executable, "-m", "bench.self_distance", *bad, "--out", str(tmp_path / "x.json")],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "error" in proc.stderr, (bad, proc.stderr[-500:])
