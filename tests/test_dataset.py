"""The balanced dataset: balance, exactness, determinism, file format, resume and errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import idf.dataset as dataset_module
from idf.cli.data import main as idf_data
from idf.dataset import (
    Dataset,
    DatasetConfig,
    generate_dataset,
    load_dataset,
    summarize_dataset,
    write_dataset,
)
from idf.distances import ExactDistance
from idf.errors import ConfigError, ValidationError
from idf.robot import load_robot
from tests.conftest_ground_truth import brute_force_distances

N = 1800
CONFIG = DatasetConfig(samples=N, seed=7, chunk_size=450)


@pytest.fixture(scope="module")
def ds() -> Dataset:
    return generate_dataset(CONFIG, workers=1)


def test_balance(ds: Dataset) -> None:
    m = ds.d.min(axis=1)
    collided = m < 0.03
    assert abs(collided.mean() - 0.5) <= 0.02
    share = np.bincount(ds.d[collided].argmin(axis=1), minlength=9) / len(ds)
    np.testing.assert_allclose(share, 1 / 18, atol=0.02)
    # The quotas are exact: within one sample of N / 18.
    assert np.all(np.abs(share * len(ds) - N / 18) <= 1)
    # A quarter of the far half lies in the 3-20 cm shell drawn near the surfaces (plus the few
    # box points that land there).
    shell = (m[~collided] < 0.2).mean()
    assert 0.25 <= shell <= 0.35


def test_near_half_covers_inside_and_the_band(ds: Dataset) -> None:
    m = ds.d.min(axis=1)
    near = m[m < 0.03]
    assert 0.2 <= (near < 0).mean() <= 0.6
    assert near.min() < -0.01
    counts, _ = np.histogram(near, bins=np.linspace(0.0, 0.03, 7))  # 5 mm bins over 0-3 cm
    assert np.all(counts >= 0.03 * len(near)), counts


def test_far_points_cover_the_box(ds: Dataset) -> None:
    far = ds.d.min(axis=1) >= 0.03
    lo, hi = ds.y[far].min(axis=0), ds.y[far].max(axis=0)
    assert np.all(hi - lo >= [2.0, 2.0, 1.8])  # box 2.2 x 2.2 x 2.0 m, sampled densely enough
    assert np.all(lo >= np.array(CONFIG.box_lower) - 0.25) and np.all(hi <= np.array(CONFIG.box_upper) + 0.25)


def test_distances_are_exact_and_configurations_within_limits(ds: Dataset) -> None:
    ed = ExactDistance("panda")  # check_limits=True: stored float32 q must be inside the limits
    idx = np.random.default_rng(0).choice(len(ds), 200, replace=False)
    q, y = ds.q[idx].astype(np.float64), ds.y[idx].astype(np.float64)
    np.testing.assert_allclose(ed.pairs(q, y), ds.d[idx], atol=2e-7)  # float32 rounding of d
    # against the independent brute force (point-triangle, analytic boxes): float32 storage only
    for i in idx[:50]:
        bf = brute_force_distances(ds.q[i].astype(np.float64), ds.y[i : i + 1].astype(np.float64))
        np.testing.assert_allclose(ds.d[i], bf[0], atol=1e-6)


def test_deterministic_for_a_seed_and_any_worker_count(ds: Dataset) -> None:
    again = generate_dataset(CONFIG, workers=1)
    parallel = generate_dataset(CONFIG, workers=2)
    for other in (again, parallel):
        np.testing.assert_array_equal(other.q, ds.q)
        np.testing.assert_array_equal(other.y, ds.y)
        np.testing.assert_array_equal(other.d, ds.d)
    different = generate_dataset(DatasetConfig(samples=N, seed=8, chunk_size=450), workers=1)
    assert not np.array_equal(different.q, ds.q)


def test_file_format(tmp_path: Path, ds: Dataset) -> None:
    config = DatasetConfig(samples=300, seed=7, chunk_size=100)
    out = write_dataset(config, tmp_path / "set.npz", workers=1, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set.npz"]  # no temp file, no parts left
    with np.load(out, allow_pickle=False) as f:
        assert sorted(f.files) == ["d", "links", "params", "q", "y"]
        assert f["q"].shape == (300, 7) and f["q"].dtype == np.float32
        assert f["y"].shape == (300, 3) and f["y"].dtype == np.float32
        assert f["d"].shape == (300, 9) and f["d"].dtype == np.float32
        assert f["links"].tolist() == ["link0", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand"]
        params = json.loads(str(f["params"]))
    for key, value in {
        "format": "idf-dataset", "version": 1, "robot": "panda", "seed": 7, "samples": 300,
        "threshold": 0.03, "collided_fraction": 0.5, "box_lower": [-1.1, -1.1, -0.5],
        "box_upper": [1.1, 1.1, 1.5], "near_offset": [-0.015, 0.03], "far_surface_fraction": 0.25,
    }.items():
        assert params[key] == value, key
    loaded = load_dataset(out)
    assert loaded.links == ds.links and loaded.params == params and len(loaded) == 300


def _interrupt_after(monkeypatch: pytest.MonkeyPatch, chunks: int):
    """Make dataset generation stop (KeyboardInterrupt) after ``chunks`` chunks were written;
    returns the real chunk runner."""
    real = dataset_module._run_chunks

    def interrupted(config, todo, labels, workers, robot):
        for n, item in enumerate(real(config, todo, labels, workers, robot)):
            if n == chunks:
                raise KeyboardInterrupt
            yield item

    monkeypatch.setattr(dataset_module, "_run_chunks", interrupted)
    return real


def test_interrupted_run_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = DatasetConfig(samples=400, seed=3, chunk_size=100)
    out = tmp_path / "set.npz"
    real = _interrupt_after(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(config, out, workers=1, progress=False)
    assert not out.exists()
    parts = tmp_path / "set.parts"
    assert sorted(p.name for p in parts.iterdir()) == ["chunk-000000.npz", "chunk-000001.npz", "params.json"]

    computed = []

    def recording(config, todo, labels, workers, robot):
        computed.extend(todo)
        yield from real(config, todo, labels, workers, robot)

    monkeypatch.setattr(dataset_module, "_run_chunks", recording)
    with pytest.raises(ConfigError, match="other parameters"):
        write_dataset(DatasetConfig(samples=400, seed=4, chunk_size=100), out, workers=1, progress=False)
    write_dataset(config, out, workers=1, progress=False)
    assert computed == [2, 3] and not parts.exists()
    fresh = generate_dataset(config, workers=1)
    np.testing.assert_array_equal(load_dataset(out).d, fresh.d)
    np.testing.assert_array_equal(load_dataset(out).q, fresh.q)


def test_summary(ds: Dataset) -> None:
    s = summarize_dataset(ds)
    m = ds.d.astype(np.float64).min(axis=1)
    near = m < 0.03  # the dataset's threshold
    assert s["samples"] == N and s["collided"] == near.sum() and s["far"] == (~near).sum()
    assert s["inside"] == (m < 0).sum() > 0
    assert s["collided_fraction"] == pytest.approx(0.5, abs=0.02)
    per_link = np.bincount(ds.d[near].argmin(axis=1), minlength=9)
    assert list(s["closest_link_collided"].values()) == per_link.tolist()
    hist = s["min_distance"]["near_histogram"]
    e = np.array(hist["edges"])
    assert e[-1] == pytest.approx(0.03) and e[0] <= m.min() and np.allclose(np.diff(e), 0.005)
    assert hist["counts"] == [int(((m >= lo) & (m < hi)).sum()) for lo, hi in zip(e[:-1], e[1:])]
    assert sum(hist["counts"]) == near.sum()
    assert s["min_distance"]["min"] == m.min() and s["min_distance"]["max"] == m.max()
    assert s["q_within_limits"] is True
    json.dumps(s)


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        idf_data(["--help"])
    assert exc.value.code == 0 and "--samples" in capsys.readouterr().out
    out = tmp_path / "tiny.npz"
    assert idf_data(["--samples", "90", "--seed", "1", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["samples"] == 90 and out.exists() and out.with_suffix(".png").stat().st_size > 0
    assert idf_data(["--summary", str(out), "--plot", str(tmp_path / "s.png")]) == 0
    assert json.loads(capsys.readouterr().out)["params"]["seed"] == 1 and (tmp_path / "s.png").exists()
    assert idf_data(["--samples", "-5", "--out", str(out)]) == 2
    assert "samples: expected a positive integer, got -5" in capsys.readouterr().err


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"samples": -5}, "samples: expected a positive integer, got -5"),
        ({"samples": 0}, "samples: expected a positive integer"),
        ({"samples": 2.5}, "samples: expected a positive integer"),
        ({"seed": -1}, "seed: expected a non-negative integer"),
        ({"collided_fraction": 1.5}, r"collided_fraction: expected a value in \[0, 1\], got 1.5"),
        ({"threshold": float("nan")}, "threshold: expected a positive distance"),
        ({"box_lower": (0, 0, 0), "box_upper": (1, -1, 1)}, "expected lower < upper"),
        ({"box_lower": (0, 0)}, r"box_lower: expected shape \(3\)"),
        ({"near_offset": (0.03, -0.01)}, "near_offset: expected \\[low, high\\] with low < high"),
        ({"chunk_size": 0}, "chunk_size: expected a positive integer"),
    ],
)
def test_bad_config(kwargs: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        DatasetConfig(**kwargs)


def test_bad_files_and_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="out: expected a path ending in .npz"):
        write_dataset(CONFIG, tmp_path / "set.h5")
    with pytest.raises(ValidationError, match="workers: expected a positive integer"):
        generate_dataset(CONFIG, workers=0)
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    missing = r"not an idf dataset, missing arrays \['d', 'links', 'params', 'q', 'y'\]"
    with pytest.raises(ValidationError, match=missing):
        load_dataset(tmp_path / "other.npz")
    with pytest.raises(ValidationError, match="cannot read dataset"):
        load_dataset(tmp_path / "missing.npz")


def test_summary_of_a_file_whose_params_are_not_an_object(tmp_path, capsys):
    from idf.cli import data as data_cli

    path = tmp_path / "bad.npz"
    np.savez(path, q=np.zeros((2, 7), np.float32), y=np.zeros((2, 3), np.float32),
             d=np.zeros((2, 9), np.float32), links=np.array(["l"] * 9), params=np.array("[1]"))
    assert data_cli.main(["--summary", str(path)]) == 2
    assert "JSON object" in capsys.readouterr().err


def _resave(path: Path, src: Path, **over) -> Path:
    """A copy of the dataset file ``src`` at ``path`` with some arrays replaced."""
    with np.load(src, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays.update(over)
    np.savez(path, **arrays)
    return path


def test_cli_checks_every_output_path_before_any_work(
    tmp_path: Path, ds: Dataset, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from idf.cli import data as data_cli

    calls = []
    monkeypatch.setattr(data_cli, "write_dataset", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(data_cli, "load_dataset", lambda *a, **k: calls.append(a) or ds)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir.npz").mkdir()
    (tmp_path / "set.parts").write_text("x")  # where set.npz keeps its partial results
    (tmp_path / "plotdir.png").mkdir()  # where plotdir.npz's default overview would go
    base = ["--samples", "90", "--workers", "1", "--quiet"]
    for argv, blame in [
        (["--out", str(tmp_path / "adir.npz")], ("--out: ", "is a directory")),
        (["--out", str(tmp_path / "afile" / "x.npz")], ("--out: ", "is not a directory")),
        (["--out", str(tmp_path / "x.h5")], ("--out: ", "should end in one of ['.npz']")),
        (["--out", str(tmp_path / "set.npz")], ("--out: ", "set.parts", "not a directory")),
        (["--out", str(tmp_path / "ok.npz"), "--plot", str(tmp_path / "p.txt")], ("--plot: ", "['.png']")),
        (["--out", str(tmp_path / "ok.npz"), "--plot", str(tmp_path / "afile" / "p.png")], ("--plot: ",)),
        (["--out", str(tmp_path / "plotdir.npz")], ("--plot: ", "plotdir.png", "is a directory")),
        (["--summary", str(tmp_path / "s.npz"), "--plot", str(tmp_path / "afile" / "s.png")], ("--plot: ",)),
    ]:
        assert idf_data([*base, *argv]) == 2, argv
        err = capsys.readouterr().err
        assert all(b in err for b in blame) and err.startswith("idf-data: error: "), (argv, err)
        assert calls == [], argv  # refused before generating (or loading) anything
    # --no-plot: the overview path is not needed, so not checked
    assert idf_data([*base, "--out", str(tmp_path / "plotdir.npz"), "--no-plot"]) == 0
    assert len(calls) == 2


def _corrupt_files(tmp_path: Path, ds: Dataset) -> dict[str, tuple[Path, str]]:
    good = ds.save(tmp_path / "good.npz")
    raw = good.read_bytes()
    (tmp_path / "text.npz").write_text("hello\n")
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "dir.npz").mkdir()
    np.save(tmp_path / "single.npy", np.zeros(3))
    q50 = ds.q.copy()
    q50[5, 2] = 50.0
    d_nan = ds.d.copy()
    d_nan[3, 4] = np.nan
    r = lambda name, **over: _resave(tmp_path / name, good, **over)  # noqa: E731
    return {
        "text": (tmp_path / "text.npz", "no .npz (zip) signature"),
        "truncated": (tmp_path / "cut.npz", "truncated or corrupt"),
        "empty": (tmp_path / "empty.npz", "the file is empty"),
        "directory": (tmp_path / "dir.npz", "is a directory"),
        "npy": (tmp_path / "single.npy", "single .npy array"),
        "d-nan": (r("dnan.npz", d=d_nan), r"d: expected finite values, got nan at index [3, 4]"),
        "links-scalar": (r("l0.npz", links=np.array("link0")), "links: expected a 1-D array of link names"),
        "links-2d": (r("l2.npz", links=np.array([list(ds.links)])), "links: expected a 1-D array of link names"),
        "links-numbers": (r("ln.npz", links=np.arange(9)), "links: expected a 1-D array of link names"),
        "q-1d": (r("q1.npz", q=ds.q[:, 0].copy()), "q: expected shape (N, N), got (1800,)"),
        "y-columns": (r("y2.npz", y=ds.y[:, :2].copy()), "y: expected shape (1800, 3), got (1800, 2)"),
        "d-float64": (r("d64.npz", d=ds.d.astype(np.float64)), "d: expected dtype float32, got float64"),
        "q-strings": (r("qs.npz", q=np.array("abc")), "q: expected dtype float32, got <U3"),
        "q-outside-limits": (r("q50.npz", q=q50), "q (the limits it was generated with, robot 'panda'): joint 2 "
                                                   "value 50 rad at index [5, 2] is outside its limits [-2.8973, 2.8973] rad"),
        "params-not-json": (r("pj.npz", params=np.array("{oops")), "params: not JSON"),
    }


CORRUPT = ["text", "truncated", "empty", "directory", "npy", "d-nan", "links-scalar", "links-2d", "links-numbers",
           "q-1d", "y-columns", "d-float64", "q-strings", "q-outside-limits", "params-not-json"]


@pytest.mark.parametrize("case", CORRUPT)
def test_summary_of_a_corrupt_file_is_a_clear_error(
    case: str, tmp_path: Path, ds: Dataset, capsys: pytest.CaptureFixture[str]
) -> None:
    path, blame = _corrupt_files(tmp_path, ds)[case]
    with pytest.raises(ValidationError) as exc:
        load_dataset(path)
    assert blame in str(exc.value) and str(path) in str(exc.value) and "pickled" not in str(exc.value)
    assert idf_data(["--summary", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("idf-data: error: ") and blame in captured.err


def test_q_rounded_to_float32_at_a_joint_limit_loads(tmp_path: Path, ds: Dataset) -> None:
    q = ds.q.copy()
    upper = load_robot("panda", shared=True).upper
    q[0] = upper.astype(np.float32)  # float32 rounding may cross a limit by ~1e-7 rad
    assert np.any(q[0] > upper)
    assert len(load_dataset(_resave(tmp_path / "edge.npz", ds.save(tmp_path / "good.npz"), q=q))) == N


def test_resume_regenerates_corrupt_chunks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    config = DatasetConfig(samples=500, seed=5, chunk_size=100)
    out = tmp_path / "set.npz"
    real = _interrupt_after(monkeypatch, 4)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(config, out, workers=1, progress=False)
    parts = tmp_path / "set.parts"
    chunk = [parts / f"chunk-{i:06d}.npz" for i in range(4)]
    raw = chunk[0].read_bytes()
    chunk[0].write_bytes(raw[: len(raw) // 2])  # torn write
    chunk[1].write_text("hello")  # garbage
    with np.load(chunk[2]) as z:
        np.savez(chunk[2], q=z["q"][:50], y=z["y"][:50], d=z["d"][:50])  # wrong shapes
    with np.load(chunk[3]) as z:
        d = z["d"].copy()
        d[7, 1] = np.nan
        np.savez(chunk[3], q=z["q"], y=z["y"], d=d)  # right shapes, a NaN distance

    computed = []

    def recording(config, todo, labels, workers, robot):
        computed.extend(todo)
        yield from real(config, todo, labels, workers, robot)

    monkeypatch.setattr(dataset_module, "_run_chunks", recording)
    with caplog.at_level("WARNING", logger="idf.dataset"):
        write_dataset(config, out, workers=1, progress=False)
    assert computed == [0, 1, 2, 3, 4] and not parts.exists()
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 4
    for f, why in zip(chunk, ("truncated or corrupt", "no .npz (zip) signature", "expected shape (100, 7)",
                              "expected finite values")):
        assert any(str(f) in w and why in w and "regenerat" in w for w in warned), (f, warned)
    fresh = generate_dataset(config, workers=1)  # the regenerated chunks are those of the seed
    for key in ("q", "y", "d"):
        np.testing.assert_array_equal(getattr(load_dataset(out), key), getattr(fresh, key))


@pytest.mark.parametrize("content", ["", '{"seed": 3, "sam', "[]"])
def test_a_torn_parts_record_is_a_clear_error_and_fresh_discards_it(tmp_path: Path, content: str) -> None:
    """The parts folder's params.json torn (a kill mid-write before it was atomic) or foreign:
    resuming says so and how to go on; --fresh (resume=False) starts over regardless."""
    config = DatasetConfig(samples=200, seed=3, chunk_size=100)
    out = tmp_path / "set.npz"
    parts = tmp_path / "set.parts"
    parts.mkdir()
    (parts / "params.json").write_text(content)
    with pytest.raises(ConfigError, match="--fresh"):
        write_dataset(config, out, workers=1, progress=False)
    write_dataset(config, out, workers=1, progress=False, resume=False)
    assert len(load_dataset(out)) == 200
