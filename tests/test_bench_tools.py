"""The latency tracer the closing notes rely on (bench/e2e_trace.py), run for real: a zero-compute
server process and a client over loopback Zenoh, unpinned and kept warm on one CPU. Its hops must
be causally ordered (every segment ≥ 0 but the single-core overlap of the get call) and account
for the round trip."""

from __future__ import annotations

import json
import os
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
    with pytest.raises(SystemExit, match="expected on|off"):
        parse_variant("maybe")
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
    with pytest.raises(SystemExit, match="particles"):
        merge(shards)
    with pytest.raises(SystemExit, match="earlier file"):
        merge([shards[1], shards[1]])
