"""Training, export and evaluation of the IDF MLP (idf.model.{data,train,evaluate}, idf-train, idf-eval).

Synthetic data: 9 spheres (radius 6 cm) whose centres move with q, signed distances to y; the
files have the dataset format (q, y, d, links, params), half of the points near a sphere surface.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import warnings
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from idf.errors import ConfigError, ModelFormatError, ValidationError
from idf.model.data import load_dataset, split_indices
from idf.model.evaluate import distance_metrics, plot_errors, predict, sign_accuracy
from idf.model.torch_model import IdfMLP, distances_and_jacobian_autograd, distances_and_jacobian_func, reference
from idf.model.train import (NormalizedIdf, RunLimits, TrainConfig, fit, load_checkpoint, validation_metrics,
                             weighted_loss_sums)
from idf.model.weights import Architecture, load_weights, save_weights
from idf.robot import ROBOTS_DIR, load_robot
from services.idf_server.server import DEFAULT_MODEL

ROBOT = load_robot("panda", shared=True)
LINKS = ROBOT.link_names
BIN = Path(sys.executable).parent
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA"))]
TINY = dict(hidden=(32, 32, 32), skip_layer=1, batch_size=128, lr=3e-3, warmup_epochs=0.5, patience=0)


def synthetic(n: int, seed: int, links=LINKS) -> dict:
    rng = np.random.default_rng(seed)
    q = rng.uniform(ROBOT.lower, ROBOT.upper, size=(n, 7))
    k = np.arange(9)
    j = k % 7
    c = np.stack([0.3 * np.cos(q[:, j]), 0.3 * np.sin(q[:, j]), np.broadcast_to(0.1 * k, (n, 9))], -1)
    y = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0], size=(n, 3))
    near = rng.random(n) < 0.5
    kk = rng.integers(0, 9, n)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    y[near] = c[near, kk[near]] + u[near] * (0.06 + rng.uniform(-0.03, 0.05, near.sum()))[:, None]
    d = np.linalg.norm(y[:, None, :] - c, axis=-1) - 0.06
    return dict(q=q.astype(np.float32), y=y.astype(np.float32), d=d.astype(np.float32),
                links=np.array(links), params=np.array(json.dumps({"robot": "panda", "seed": seed})))


def write(path: Path, n: int, seed: int, **over) -> Path:
    arrays = synthetic(n, seed)
    arrays.update(over)
    np.savez(path, **arrays)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("data")
    return {"a": write(tmp / "a.npz", 1500, 0), "b": write(tmp / "b.npz", 500, 1),
            "test": write(tmp / "test.npz", 600, 2), "dir": tmp}


@pytest.fixture(scope="module")
def data(files):
    return load_dataset([files["a"], files["b"]])


def quiet(device: str = "cpu", **kw) -> RunLimits:
    return RunLimits(device=device, progress=False, **kw)


# --------------------------------------------------------------------------------- metrics
def test_metrics_on_a_hand_made_case():
    true = np.array([[0.005, 0.30, 0.2], [0.02, 0.04, 0.2], [0.5, 0.03, 0.2]])
    err = np.array([[0.01, -0.02, 0.0], [-0.005, 0.0, 0.0], [0.03, -0.015, 0.0]])
    m = distance_metrics(true + err, true, ["a", "b", "far"])
    e_cm = np.array([1, -2, -0.5, 0, 3, -1.5, 0, 0, 0])
    assert m["rmse_cm"] == pytest.approx(math.sqrt(np.mean(e_cm**2)))
    assert m["mae_cm"] == pytest.approx(np.mean(np.abs(e_cm)))
    assert m["std_cm"] == pytest.approx(np.std(e_cm))
    assert m["bias_cm"] == pytest.approx(np.mean(e_cm))
    assert m["max_abs_cm"] == pytest.approx(3.0)
    # link a: near = d 0.5 cm (pred 1.5 cm: sign wrong) and 2 cm (right) → 0.5; link b: 4, 3 cm → 1.0
    assert m["per_link"]["a"]["acc_5cm"] == pytest.approx(0.5)
    assert m["per_link"]["b"]["acc_5cm"] == pytest.approx(1.0)
    assert m["per_link"]["far"]["acc_5cm"] is None and m["per_link"]["far"]["n_near"] == 0
    assert m["acc_5cm"] == pytest.approx(0.75)  # averaged over the links that have near entries
    assert m["per_link"]["a"]["rmse_cm"] == pytest.approx(math.sqrt((1 + 0.25 + 9) / 3))
    assert m["n_near"] == 4 and m["near_rmse_cm"] == pytest.approx(math.sqrt((1 + 0.25 + 0 + 1.5**2) / 4))
    json.dumps(m)  # JSON-ready (no NaN)


def test_sign_accuracy_threshold_is_one_centimetre():
    true = np.array([[0.009], [0.011], [-0.02], [0.049], [0.051]])
    pred = np.array([[0.011], [0.011], [0.009], [0.0], [-1.0]])
    acc, count = sign_accuracy(pred, true)
    assert count.tolist() == [4]  # 5.1 cm is not near
    assert acc[0] == pytest.approx(2 / 4)  # right: 1.1→1.1, −2→0.9; wrong: 0.9→1.1, 4.9→0


def test_metrics_reject_bad_input():
    with pytest.raises(ValidationError, match="pred"):
        distance_metrics(np.zeros((3, 2)), np.zeros((3, 3)), ["a", "b", "c"])
    with pytest.raises(ValidationError, match="link_names"):
        distance_metrics(np.zeros((3, 2)), np.zeros((3, 2)), ["a"])
    with pytest.raises(ValidationError, match="finite"):
        distance_metrics(np.full((1, 1), np.nan), np.zeros((1, 1)), ["a"])


def test_weighted_loss_counts_near_entries_double():
    d = torch.tensor([[0.01, 0.5]])
    pred = d + torch.tensor([[0.01, 0.02]])  # errors 1 cm (near) and 2 cm (far)
    num, den = weighted_loss_sums(pred, d, TrainConfig())
    assert float(num / den) == pytest.approx((2 * 1 + 1 * 4) / 3, rel=1e-5)
    num, den = weighted_loss_sums(pred, d, TrainConfig(loss="huber", huber_delta_cm=1.0, near_weight=0.0))
    assert float(num / den) == pytest.approx((0.5 + 1.5) / 2, rel=1e-5)


# ------------------------------------------------------------------------------------ data
def test_dataset_parts_concatenate_in_order(files, data):
    a, b = load_dataset(files["a"]), load_dataset(files["b"])
    assert len(data) == len(a) + len(b) and data.links == LINKS and data.dof == 7
    np.testing.assert_array_equal(data.d, np.concatenate([a.d, b.d]))
    assert [s.sha256 for s in data.sources] == [a.sources[0].sha256, b.sources[0].sha256]
    assert load_dataset([files["b"], files["a"]]).sha256 != data.sha256
    tr, va = split_indices(len(data), 0.1, seed=3)
    assert len(va) == 200 and len(np.intersect1d(tr, va)) == 0 and len(tr) + len(va) == len(data)
    np.testing.assert_array_equal(split_indices(len(data), 0.1, seed=3)[1], va)


def test_dataset_errors_name_the_problem(files):
    tmp = files["dir"]
    with pytest.raises(ValidationError, match="links"):
        load_dataset([files["a"], write(tmp / "other.npz", 10, 0, links=np.array([f"x{i}" for i in range(9)]))])
    bad = synthetic(10, 0)
    del bad["d"]
    np.savez(tmp / "nod.npz", **bad)
    with pytest.raises(ValidationError, match=r"missing arrays \['d'\]"):
        load_dataset(tmp / "nod.npz")
    nan = synthetic(10, 0)
    nan["y"][3, 1] = np.nan
    np.savez(tmp / "nan.npz", **nan)
    with pytest.raises(ValidationError, match="finite"):
        load_dataset(tmp / "nan.npz")
    (tmp / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValidationError, match="not a readable"):
        load_dataset(tmp / "junk.npz")
    with pytest.raises(ValidationError, match="does not exist"):
        load_dataset(tmp / "missing.npz")
    with pytest.raises(ValidationError, match="expected"):
        load_dataset(files["a"], expect_links=LINKS[:-1])


def test_config_errors_list_the_choices():
    with pytest.raises(ConfigError, match="schedule: 'step' unknown; expected one of"):
        TrainConfig(schedule="step")
    with pytest.raises(ConfigError, match="skip_layer"):
        TrainConfig(hidden=(8, 8), skip_layer=2)
    with pytest.raises(ConfigError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)
    with pytest.raises(ConfigError, match="unknown keys"):
        TrainConfig.from_json({"epochs": 3, "momentum": 0.9})
    for bad in (-1, 2**32, 1.5, True):  # (-1 was a numpy traceback from the split)
        with pytest.raises(ConfigError, match=r"seed: expected an integer in \[0, 2\^32\)"):
            TrainConfig(seed=bad)
    with pytest.raises(ConfigError, match="lr: expected finite"):
        TrainConfig(lr=float("inf"))


# ------------------------------------------------------------------------ model and export
def normalized_model(arch: Architecture, seed: int = 0) -> NormalizedIdf:
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    return NormalizedIdf(arch, rng.normal(0, 0.5, arch.n_features), rng.uniform(0.2, 2.0, arch.n_features),
                         rng.uniform(0.1, 0.6, arch.outputs), 0.01)


def test_export_folds_normalization_and_roundtrips_exactly(tmp_path, data):
    model = normalized_model(Architecture()).eval()
    weights = model.to_weights({"robot": "panda", "link_names": list(LINKS)})
    q, y = data.q[:256], data.y[:256]
    with torch.no_grad():
        want = model.double()(torch.from_numpy(q).double(), torch.from_numpy(y).double()).numpy()
    np.testing.assert_allclose(weights.forward(q, y), want, atol=2e-6)  # the fold is exact up to float32
    save_weights(tmp_path / "m.npz", weights)
    loaded = load_weights(tmp_path / "m.npz", expect_links=LINKS)
    assert loaded.model_id == weights.model_id and loaded.meta["link_names"] == list(LINKS)
    for a, b in zip(weights.weights + weights.biases, loaded.weights + loaded.biases):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(loaded.forward(q, y), weights.forward(q, y))
    np.testing.assert_allclose(predict(loaded, q, y), weights.forward(q, y), atol=1e-5)  # torch float32


def test_jacobian_matches_central_differences(data):
    weights = normalized_model(Architecture(), seed=1).to_weights()
    q = data.q[:6].astype(np.float64)
    y = data.y[:6].astype(np.float64)
    d, jac = reference(weights, q, y)
    net = IdfMLP.from_weights(weights).double()
    d2, jac2 = distances_and_jacobian_func(net, torch.from_numpy(q), torch.from_numpy(y))
    _, jac3 = distances_and_jacobian_autograd(net, torch.from_numpy(q), torch.from_numpy(y))
    h = 1e-6
    fd = np.empty_like(jac)
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        fd[:, :, i] = (weights.forward(q + dq, y) - weights.forward(q - dq, y)) / (2 * h)
    np.testing.assert_allclose(jac, fd, atol=1e-6, rtol=1e-5)
    np.testing.assert_allclose(jac2.detach().numpy(), fd, atol=1e-6, rtol=1e-5)
    np.testing.assert_allclose(jac3.numpy(), jac, atol=1e-12)
    np.testing.assert_allclose(d2.detach().numpy(), d, atol=1e-12)


def test_mismatched_or_corrupted_files_fail_clearly(tmp_path, data):
    weights = normalized_model(Architecture(hidden=(16, 16, 16), skip_layer=1)).to_weights(
        {"robot": "panda", "link_names": list(LINKS)})
    path = tmp_path / "m.npz"
    save_weights(path, weights)
    with pytest.raises(ModelFormatError, match="link_names"):
        load_weights(path, expect_links=[*LINKS[:-1], "gripper"])
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta["architecture"]["hidden"] = [16, 16, 32]
    np.savez(tmp_path / "arch.npz", **{**arrays, "meta": np.array(json.dumps(meta))})
    with pytest.raises(ModelFormatError, match="layer"):
        load_weights(tmp_path / "arch.npz")
    tampered = dict(arrays, W1=arrays["W1"] + 1e-3)
    np.savez(tmp_path / "tampered.npz", **tampered)
    with pytest.raises(ModelFormatError, match="model_id"):
        load_weights(tmp_path / "tampered.npz")
    raw = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ModelFormatError):
        load_weights(tmp_path / "cut.npz")
    (tmp_path / "ckpt.pt").write_bytes(raw[:100])
    with pytest.raises(ModelFormatError, match="checkpoint"):
        load_checkpoint(tmp_path / "ckpt.pt")


# -------------------------------------------------------------------------------- training
@pytest.mark.parametrize("device", DEVICES)
def test_tiny_model_lowers_its_loss(data, device):
    result = fit(TrainConfig(epochs=5, **{**TINY, "batch_size": 64, "lr": 1e-2}), data, quiet(device))
    losses = [h["val_loss"] for h in result.history]
    assert result.status == "completed" and result.epochs_run == 5 and len(losses) == 6
    assert losses[-1] < 0.5 * losses[0], losses
    assert result.history[-1]["train_loss"] < result.history[1]["train_loss"]
    assert result.best_epoch == int(np.argmin(losses[1:])) + 1


@pytest.mark.parametrize("device", DEVICES)
def test_epoch_validation_mirrors_the_numpy_metrics(data, device):
    result = fit(TrainConfig(epochs=1, **TINY), data, quiet(device))
    idx = result.val_index
    q, y, d = (torch.from_numpy(a).to(device) for a in (data.q, data.y, data.d))
    fast = validation_metrics(result.model.to(device), q, y, d, torch.from_numpy(idx).to(device), result.config,
                              batch=37)
    result.model.cpu()
    ref = distance_metrics(predict(result.model.to_weights(), data.q[idx], data.y[idx]), data.d[idx], LINKS)
    assert fast["rmse_cm"] == pytest.approx(ref["rmse_cm"], rel=1e-4)
    assert fast["acc_5cm"] == pytest.approx(ref["acc_5cm"], abs=2e-3)  # float32 fold may flip a tie
    assert fast["loss"] == pytest.approx(result.history[-1]["val_loss"], rel=1e-6)  # other batching


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("schedule", ["cosine", "onecycle", "plateau"])
def test_resume_continues_exactly(tmp_path, data, schedule, device):
    config = TrainConfig(epochs=2, schedule=schedule, **{**TINY, "batch_size": 256})
    full = fit(config, data, quiet(device))
    ckpt = tmp_path / "c.pt"
    first = fit(config, data, quiet(device, max_steps=10), checkpoint=ckpt)  # 7 steps/epoch: stops in epoch 2
    assert first.status == "step_limit" and not first.finished and first.global_step == 10
    state = load_checkpoint(ckpt)
    assert (state["epoch"], state["step_in_epoch"]) == (1, 3)
    second = fit(config, data, quiet(device), checkpoint=ckpt, resume=state)
    assert second.status == "completed" and second.global_step == full.global_step == 14
    for k, v in full.model.state_dict().items():
        torch.testing.assert_close(second.model.state_dict()[k], v, rtol=0, atol=0)
    assert [h["val_loss"] for h in second.history] == [h["val_loss"] for h in full.history]
    with pytest.raises(ConfigError, match="config differs"):
        fit(TrainConfig(epochs=3, schedule=schedule, **{**TINY, "batch_size": 256}), data, quiet(), resume=state)


def test_time_budget_stops_cleanly(tmp_path, data):
    result = fit(TrainConfig(epochs=5, **TINY), data, quiet(max_minutes=0.01), checkpoint=tmp_path / "c.pt")
    assert result.status == "time_limit" and result.epochs_run == 0
    assert load_checkpoint(tmp_path / "c.pt")["status"] == "time_limit"


# ------------------------------------------------------------------------------------- CLIs
def test_cli_help():
    for name in ("idf-train", "idf-eval"):
        out = subprocess.run([str(BIN / name), "--help"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "--data" in out.stdout, out.stderr


def test_train_export_resume_and_eval_cli(files, tmp_path, capsys):
    from idf.cli import evaluate as eval_cli
    from idf.cli import train as train_cli

    out = tmp_path / "m.npz"
    argv = ["--data", str(files["a"]), str(files["b"]), "--test-data", str(files["test"]), "--out", str(out),
            "--epochs", "2", "--hidden", "32", "32", "32", "--skip-layer", "1", "--batch-size", "256",
            "--warmup-epochs", "0.5", "--device", "cpu", "--no-progress", "--resume", "auto"]
    assert train_cli.main([*argv, "--max-steps", "4", "--no-plot"]) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["status"] == "step_limit" and not first["finished"] and out.exists()
    assert train_cli.main([*argv, "--lr", "0.1"]) == 2  # a training option cannot change on resume
    assert "--resume" in capsys.readouterr().err
    assert train_cli.main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["status"] == "completed" and summary["global_step"] == 14
    for png in ("m.loss.png", "m.errors.png"):
        assert (tmp_path / png).stat().st_size > 10_000

    model = load_weights(out, expect_links=LINKS, expect_joints=ROBOT.joint_names)
    meta, tr = model.meta, model.meta["training"]
    assert meta["units"]["output"] == "m" and meta["lower"] == pytest.approx(ROBOT.lower.tolist())
    assert len(tr["commands"]) == 2 and tr["commands"][0].startswith("idf-train --data")
    assert [d["sha256"] for d in tr["data"]] == [s.sha256 for s in load_dataset([files["a"], files["b"]]).sources]
    assert tr["config"]["epochs"] == 2 and tr["seed"] == 0 and tr["torch_version"] == torch.__version__
    assert tr["complete"] is True and meta["metrics"]["split"] == "test"
    assert set(meta["metrics"]["validation"]["per_link"]) == set(LINKS)

    # idf-eval as a real process: the last stdout line is the JSON, equal to the exported test metrics
    plot = tmp_path / "eval.png"
    proc = subprocess.run([str(BIN / "idf-eval"), "--model", str(out), "--data", str(files["test"]),
                           "--device", "cpu", "--plot", str(plot)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("rmse_cm", "std_cm", "mae_cm", "acc_5cm"):
        assert res[key] == pytest.approx(meta["metrics"]["test"][key], rel=1e-6)
        assert set(res["per_link"]["hand"]) >= {key}
    assert res["model_id"] == model.model_id and plot.stat().st_size > 10_000

    renamed = write(tmp_path / "renamed.npz", 50, 5, links=np.array([*LINKS[:-1], "gripper"]))
    assert eval_cli.main(["--model", str(out), "--data", str(renamed), "--plot", "none"]) == 2
    assert "link_names" in capsys.readouterr().err


def test_plot_errors_writes_a_png(tmp_path):
    true = np.random.default_rng(0).uniform(-0.03, 0.5, size=(500, 9))
    path = plot_errors(true + 0.005, true, LINKS, tmp_path / "e.png")
    assert path.stat().st_size > 10_000


def _shipped_arrays():
    with np.load(DEFAULT_MODEL, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(str(arrays["meta"]))


def test_weights_that_overflow_float32_are_refused(tmp_path):
    arrays, meta = _shipped_arrays()
    meta.pop("model_id")
    w2 = arrays["W2"].astype(np.float64)
    w2[0, 0] = 1e39  # finite in the file, inf once cast to the engine's float32
    arrays.update(W2=w2, meta=np.array(json.dumps(meta)))
    np.savez(tmp_path / "m.npz", **arrays)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "overflow encountered in cast" either
        with pytest.raises(ModelFormatError, match="not finite"):
            load_weights(tmp_path / "m.npz")


@pytest.mark.parametrize("bad_meta", [
    [1, 2],
    {"architecture": ["abc"]},
    {"architecture": {"dof": "7"}},
], ids=["meta-list", "arch-list", "dof-string"])
def test_malformed_metadata_is_a_model_format_error(tmp_path, bad_meta, request):
    arrays, meta = _shipped_arrays()
    if isinstance(bad_meta, dict):
        if isinstance(bad_meta["architecture"], dict):
            bad_meta = {**meta, "architecture": {**meta["architecture"], **bad_meta["architecture"]}}
        else:
            bad_meta = {**meta, **bad_meta}
    arrays["meta"] = np.array(json.dumps(bad_meta))
    np.savez(tmp_path / "m.npz", **arrays)
    blame = {"meta-list": "meta is a JSON list, expected an object",
             "arch-list": r"bad architecture metadata \(architecture: expected an object, got list\)",
             "dof-string": r"bad architecture metadata \(architecture: dof '7'.*expected positive integers"}
    with pytest.raises(ModelFormatError, match=blame[request.node.callspec.id]):
        load_weights(tmp_path / "m.npz")


def test_a_part_given_twice_is_refused(files):
    from idf.model.data import load_dataset

    with pytest.raises(ValidationError, match="same samples"):
        load_dataset([files["a"], files["a"]])


def test_test_data_equal_to_training_data_is_refused(files, tmp_path, capsys):
    from idf.cli import train as train_cli

    argv = ["--data", str(files["a"]), "--test-data", str(files["a"]), "--out", str(tmp_path / "m.npz"),
            "--epochs", "1", "--warmup-epochs", "0", "--hidden", "8", "8", "--skip-layer", "1",
            "--device", "cpu", "--no-progress", "--no-plot"]
    assert train_cli.main(argv) == 2
    assert "must not be trained on" in capsys.readouterr().err


def test_data_made_with_a_robot_config_path_trains(files, tmp_path):
    from idf.cli import train as train_cli

    part = write(tmp_path / "p.npz", 300, 3,
                 params=np.array(json.dumps({"robot": str(ROBOTS_DIR / "panda.toml")})))
    argv = ["--data", str(part), "--out", str(tmp_path / "m.npz"), "--epochs", "1", "--warmup-epochs", "0",
            "--hidden", "8", "8", "--skip-layer", "1", "--device", "cpu", "--no-progress", "--no-plot"]
    assert train_cli.main(argv) == 0


def test_cli_output_folders_are_checked_before_work(files, tmp_path, capsys):
    from idf.cli import evaluate as eval_cli
    from idf.cli import train as train_cli

    base = ["--data", str(files["a"]), "--out", str(tmp_path / "m.npz"), "--epochs", "1", "--warmup-epochs", "0",
            "--hidden", "8", "8", "--skip-layer", "1", "--device", "cpu", "--no-progress", "--no-plot"]
    assert train_cli.main([*base, "--checkpoint", str(tmp_path / "missing" / "c.pt")]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    assert train_cli.main(base) == 0
    capsys.readouterr()
    assert eval_cli.main(["--model", str(tmp_path / "m.npz"), "--data", str(files["a"]), "--device", "cpu",
                          "--plot", str(tmp_path / "missing" / "e.png")]) == 2
    assert "--plot" in capsys.readouterr().err
    # a directory where the file should go, or a plot format matplotlib cannot write: refused at
    # start (they were tracebacks after the training / evaluation, the result lost)
    (tmp_path / "adir.npz").mkdir()
    assert train_cli.main([*base[:2], "--out", str(tmp_path / "adir.npz"), *base[4:]]) == 2
    assert "--out: " in (err := capsys.readouterr().err) and "is a directory" in err
    assert eval_cli.main(["--model", str(tmp_path / "m.npz"), "--data", str(files["a"]), "--device", "cpu",
                          "--plot", str(tmp_path / "e.txt")]) == 2
    assert "--plot: " in (err := capsys.readouterr().err) and "should end in one of ['.png']" in err


def test_eval_refuses_configurations_outside_the_joint_limits(files, tmp_path, capsys):
    from idf.cli import evaluate as eval_cli
    from idf.model.weights import IdfWeights

    model = tmp_path / "m.npz"
    save_weights(model, IdfWeights.random(Architecture(hidden=(8, 8), skip_layer=1),
                                          meta={"robot": "panda", "link_names": list(LINKS)}))
    arrays = synthetic(50, 6)
    arrays["q"][7, 0] = 50.0
    np.savez(tmp_path / "q50.npz", **arrays)
    blame = ("q (robot 'panda'): joint 0 value 50 rad at index [7, 0] is outside its limits "
             "[-2.8973, 2.8973] rad")
    with pytest.raises(ValidationError, match=re.escape(blame)):
        load_dataset(tmp_path / "q50.npz")
    assert eval_cli.main(["--model", str(model), "--data", str(tmp_path / "q50.npz"), "--device", "cpu",
                          "--plot", "none"]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("idf-eval: error: --data[0]") and blame in captured.err and captured.out == ""
    # float32 rounding of a configuration at a limit is tolerated
    arrays = synthetic(50, 6)
    arrays["q"][:] = ROBOT.upper.astype(np.float32)
    np.savez(tmp_path / "edge.npz", **arrays)
    assert eval_cli.main(["--model", str(model), "--data", str(tmp_path / "edge.npz"), "--device", "cpu",
                          "--plot", "none"]) == 0
    capsys.readouterr()


def test_limits_come_from_the_caller_then_the_file_then_its_robot(tmp_path, caplog):
    """A dataset made for a robot .toml of another machine still loads: checked against the limits
    it was generated with (params joint_lower/upper), or, without those, warned and unchecked; a
    caller's limits (idf-train's robot) take precedence over what the file says."""
    arrays = synthetic(40, 8)
    mid, half = (ROBOT.lower + ROBOT.upper) / 2, (ROBOT.upper - ROBOT.lower) / 2
    narrow = (mid - half / 2).tolist(), (mid + half / 2).tolist()
    params = {"robot": "/elsewhere/robots/myarm.toml", "joint_lower": narrow[0], "joint_upper": narrow[1]}
    arrays["params"] = np.array(json.dumps(params))
    arrays["q"][:] = mid.astype(np.float32)
    np.savez(tmp_path / "made-elsewhere.npz", **arrays)
    assert len(load_dataset(tmp_path / "made-elsewhere.npz")) == 40
    arrays["q"][3, 1] = np.float32(mid[1] + 0.75 * half[1])  # within the Panda's, beyond the file's own
    np.savez(tmp_path / "beyond.npz", **arrays)
    with pytest.raises(ValidationError, match="limits it was generated with"):
        load_dataset(tmp_path / "beyond.npz")
    assert len(load_dataset(tmp_path / "beyond.npz", limits=(ROBOT.lower, ROBOT.upper))) == 40
    arrays["params"] = np.array(json.dumps({"robot": "/elsewhere/robots/myarm.toml"}))
    np.savez(tmp_path / "no-limits.npz", **arrays)
    with caplog.at_level("WARNING", logger="idf.data"):
        assert len(load_dataset(tmp_path / "no-limits.npz")) == 40
    assert "not checked against joint limits" in caplog.text
    arrays["params"] = np.array(json.dumps({"joint_lower": [0.0] * 7, "joint_upper": [-1.0] * 7}))
    np.savez(tmp_path / "inverted.npz", **arrays)
    with pytest.raises(ValidationError, match="lower ≤ upper"):
        load_dataset(tmp_path / "inverted.npz")


@pytest.mark.parametrize("case", ["text", "truncated", "empty", "directory", "missing", "npy"])
def test_a_file_that_is_not_an_npz_is_a_clear_weights_error(tmp_path, case):
    good = tmp_path / "good.npz"
    save_weights(good, _tiny_weights())
    raw = good.read_bytes()
    path = tmp_path / "m.npz"
    why = {"text": "no .npz (zip) signature", "truncated": "truncated or corrupt", "empty": "the file is empty",
           "directory": "is a directory", "missing": "no such file", "npy": "single .npy array"}[case]
    if case == "text":
        path.write_text("hello")
    elif case == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "directory":
        path.mkdir()
    elif case == "npy":
        path = tmp_path / "m.npy"
        np.save(path, np.zeros(3))
    with pytest.raises(ModelFormatError) as exc:
        load_weights(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: not a readable .npz weights file (") and why in msg, msg
    assert "pickled" not in msg


def _tiny_weights():
    from idf.model.weights import IdfWeights

    return IdfWeights.random(Architecture(hidden=(8, 8), skip_layer=1), meta={"robot": "panda"})
