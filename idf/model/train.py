"""Training of the IDF MLP on exact distances: config, loss, normalization, resumable loop, export.

Conventions: q in rad, y in m (robot base frame), distances in m. The whole dataset sits on the
training device as tensors and batches are drawn by index from a per-epoch permutation seeded by
``(seed, epoch)``, so a run stopped anywhere (``max_minutes``, ``max_steps``) and resumed from its
checkpoint takes exactly the steps an uninterrupted run would.

Training-time parametrization (folded away by :meth:`NormalizedIdf.to_weights`, so the exported
file keeps the raw-unit contract of :mod:`idf.model.weights`)::

    x  = [q, cos q, sin q, y]                     # features
    Γ  = offset + unit ⊙ MLP((x − μ) / σ)         # μ, σ: feature mean/std of the training split;
                                                  # offset, unit: per-link mean/std of d (m)

Loss (default ``mse`` with ``near_weight`` 1): the error e = Γ − d is taken in **centimetres**;
each (sample, link) entry has weight w = 1 + near_weight · [d < near_m] (near-surface entries,
where the paper's sign accuracy at 1 cm is measured, count double by default), and the loss is
Σ w·ℓ(e) / Σ w with ℓ(e) = e² (``mse``) or the Huber function with ``huber_delta_cm`` (``huber``).
"""

from __future__ import annotations

import copy
import math
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from idf.errors import ConfigError, IdfError, ModelFormatError
from idf.model.data import Dataset, split_indices
from idf.model.evaluate import NEAR_M, SIGN_THRESHOLD_M
from idf.model.torch_model import IdfMLP, features, resolve_device
from idf.model.weights import Architecture, IdfWeights

SCHEDULES = ("cosine", "onecycle", "plateau", "constant")
LOSSES = ("mse", "huber")
CHECKPOINT_FORMAT = "idf-train-checkpoint"
CHECKPOINT_VERSION = 1
STD_FLOOR = 1e-3  # smallest feature std used for input standardization


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines the trained weights (a resumed run must keep it unchanged)."""

    hidden: tuple[int, ...] = (256, 256, 256, 256, 256)  # hidden layer widths
    skip_layer: int = 3  # hidden layer that re-takes the input features (paper: the fourth)
    epochs: int = 200
    batch_size: int = 4096  # samples per step
    lr: float = 1e-3  # peak learning rate of AdamW
    weight_decay: float = 0.0  # AdamW decoupled weight decay
    schedule: str = "cosine"  # one of SCHEDULES; cosine/onecycle are per step, plateau per epoch
    warmup_epochs: float = 2.0  # linear warmup (cosine) / rise (onecycle), in epochs
    min_lr_ratio: float = 0.01  # final lr / lr (cosine, onecycle)
    plateau_factor: float = 0.5  # lr multiplier on a validation plateau (plateau)
    plateau_patience: int = 5  # epochs without improvement before reducing lr (plateau)
    grad_clip: float = 0.0  # max global gradient norm, 0 = off
    loss: str = "mse"  # one of LOSSES, on errors in cm
    huber_delta_cm: float = 1.0  # Huber transition (cm)
    near_weight: float = 1.0  # extra weight of entries with true distance < near_m
    near_m: float = 0.05  # near-surface threshold (m)
    normalize_inputs: bool = True  # standardize the features with training-split statistics
    normalize_outputs: bool = True  # MLP predicts (d − mean_k) / std_k; else (d − mean_k) / output_unit_m
    output_unit_m: float = 0.01  # output unit (m) when normalize_outputs is off
    val_fraction: float = 0.05  # share of the samples held out for validation
    seed: int = 0  # weights init, split and batch order
    patience: int = 30  # early stopping: epochs without a better validation loss, 0 = off
    min_delta: float = 0.0  # improvement (loss units, cm²) that resets the patience counter
    robot: str = "panda"  # robot description the data was made for (metadata, link check)

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        checks: list[tuple[bool, str]] = [
            (self.epochs >= 1, f"epochs: expected ≥ 1, got {self.epochs}"),
            (self.batch_size >= 1, f"batch_size: expected ≥ 1, got {self.batch_size}"),
            (self.lr > 0 and self.lr < float("inf"), f"lr: expected finite and > 0, got {self.lr}"),
            (isinstance(self.seed, int) and not isinstance(self.seed, bool) and 0 <= self.seed < 2**32,
             f"seed: expected an integer in [0, 2^32), got {self.seed!r}"),
            (self.weight_decay >= 0, f"weight_decay: expected ≥ 0, got {self.weight_decay}"),
            (self.schedule in SCHEDULES, f"schedule: {self.schedule!r} unknown; expected one of {SCHEDULES}"),
            (0 <= self.warmup_epochs < self.epochs,
             f"warmup_epochs: expected in [0, epochs={self.epochs}), got {self.warmup_epochs}"),
            (0 <= self.min_lr_ratio <= 1, f"min_lr_ratio: expected in [0, 1], got {self.min_lr_ratio}"),
            (0 < self.plateau_factor < 1, f"plateau_factor: expected in (0, 1), got {self.plateau_factor}"),
            (self.plateau_patience >= 0, f"plateau_patience: expected ≥ 0, got {self.plateau_patience}"),
            (self.grad_clip >= 0, f"grad_clip: expected ≥ 0 (0 = off), got {self.grad_clip}"),
            (self.loss in LOSSES, f"loss: {self.loss!r} unknown; expected one of {LOSSES}"),
            (self.huber_delta_cm > 0, f"huber_delta_cm: expected > 0, got {self.huber_delta_cm}"),
            (self.near_weight >= 0, f"near_weight: expected ≥ 0, got {self.near_weight}"),
            (self.near_m > 0, f"near_m: expected > 0 m, got {self.near_m}"),
            (self.output_unit_m > 0, f"output_unit_m: expected > 0 m, got {self.output_unit_m}"),
            (0 < self.val_fraction < 1, f"val_fraction: expected in (0, 1), got {self.val_fraction}"),
            (self.patience >= 0, f"patience: expected ≥ 0 (0 = off), got {self.patience}"),
            (self.min_delta >= 0, f"min_delta: expected ≥ 0, got {self.min_delta}"),
            (len(self.hidden) >= 2 and min(self.hidden) >= 1,
             f"hidden: expected ≥ 2 positive widths, got {list(self.hidden)}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(msg)
        try:
            self.architecture(outputs=1)
        except ModelFormatError as exc:
            raise ConfigError(f"skip_layer/hidden: {exc}") from exc

    def architecture(self, outputs: int, dof: int = 7) -> Architecture:
        arch = Architecture(dof=dof, hidden=self.hidden, skip_layer=self.skip_layer, outputs=outputs)
        arch.validate()
        return arch

    def to_json(self) -> dict:
        return {**asdict(self), "hidden": list(self.hidden)}

    @staticmethod
    def from_json(raw: dict) -> "TrainConfig":
        known = {f.name for f in fields(TrainConfig)}
        unknown = set(raw) - known
        if unknown:
            raise ConfigError(f"train config: unknown keys {sorted(unknown)}; expected a subset of {sorted(known)}")
        return TrainConfig(**raw)


@dataclass(frozen=True)
class RunLimits:
    """How this call runs (does not change the result of a completed training)."""

    device: str = "auto"  # auto | cpu | cuda[:N]
    max_minutes: float | None = None  # stop cleanly (checkpoint) before this budget, from started_at
    max_steps: int | None = None  # stop after this many optimizer steps in this call
    reserve_s: float = 30.0  # of max_minutes, kept for the wrap-up (+ 4 validation passes)
    started_at: float | None = None  # time.monotonic() when the budget started (default: fit start)
    progress: bool = True  # tqdm bars
    log_every: int = 10  # one log line every this many epochs (and on stop)
    eval_batch: int = 65536  # samples per validation forward pass

    def __post_init__(self) -> None:
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ConfigError(f"max_minutes: expected > 0, got {self.max_minutes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps: expected ≥ 1, got {self.max_steps}")
        if self.reserve_s < 0:
            raise ConfigError(f"reserve_s: expected ≥ 0 s, got {self.reserve_s}")
        if self.log_every < 1 or self.eval_batch < 1:
            raise ConfigError(f"log_every/eval_batch: expected ≥ 1, got {self.log_every}/{self.eval_batch}")


# ------------------------------------------------------------------------------- the model
class NormalizedIdf(nn.Module):
    """Training wrapper of :class:`IdfMLP`: Γ (m) = offset + unit ⊙ MLP((x − μ) / σ).

    feat_mean, feat_std: (n_features,); out_offset, out_unit: (K,) m (a scalar unit broadcasts).
    """

    def __init__(self, arch: Architecture, feat_mean: np.ndarray, feat_std: np.ndarray,
                 out_offset: np.ndarray, out_unit: np.ndarray | float):
        super().__init__()
        self.net = IdfMLP(arch)
        self.register_buffer("feat_mean", torch.as_tensor(feat_mean, dtype=torch.float32).clone())
        self.register_buffer("feat_std", torch.as_tensor(feat_std, dtype=torch.float32).clone())
        self.register_buffer("out_offset", torch.as_tensor(out_offset, dtype=torch.float32).clone())
        unit = np.array(np.broadcast_to(np.asarray(out_unit, np.float64), (arch.outputs,)))
        self.register_buffer("out_unit", torch.as_tensor(unit, dtype=torch.float32).clone())

    @property
    def arch(self) -> Architecture:
        return self.net.arch

    def forward(self, q: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """q (..., dof) rad, y (..., 3) m → Γ (..., K) m."""
        x = (features(q, y) - self.feat_mean) / self.feat_std
        return self.out_offset + self.out_unit * self.net.forward_features(x)

    def to_weights(self, meta: dict | None = None) -> IdfWeights:
        """Raw-unit weights with the normalization folded into W0/b0, W_skip/b_skip and W_L/b_L."""
        ws = [l.weight.detach().cpu().double().numpy().copy() for l in self.net.layers]
        bs = [l.bias.detach().cpu().double().numpy().copy() for l in self.net.layers]
        mu = self.feat_mean.detach().cpu().double().numpy()
        inv = 1.0 / self.feat_std.detach().cpu().double().numpy()
        nf = self.arch.n_features
        for i in (0, self.arch.skip_layer):  # layers that read x: fold (x − μ)/σ
            wx = ws[i][:, -nf:]
            bs[i] = bs[i] - wx @ (mu * inv)
            ws[i][:, -nf:] = wx * inv
        unit = self.out_unit.detach().cpu().double().numpy()
        ws[-1] = ws[-1] * unit[:, None]
        bs[-1] = bs[-1] * unit + self.out_offset.detach().cpu().double().numpy()
        return IdfWeights(self.arch, [w.astype(np.float32) for w in ws],
                          [b.astype(np.float32) for b in bs], dict(meta or {}))


def normalization_stats(data: Dataset, index: np.ndarray, config: TrainConfig, chunk: int = 1 << 20):
    """(feature mean (F,), feature std (F,), output offset (K,) m, output unit (K,) m) over the
    samples ``index`` (float64), as :class:`NormalizedIdf` takes them."""
    nf = 3 * data.dof + 3
    s1, s2 = np.zeros(nf), np.zeros(nf)
    dsum, dsq = np.zeros(len(data.links)), np.zeros(len(data.links))
    for s in range(0, len(index), chunk):
        idx = index[s : s + chunk]
        q = data.q[idx].astype(np.float64)
        x = np.concatenate([q, np.cos(q), np.sin(q), data.y[idx].astype(np.float64)], axis=1)
        s1 += x.sum(0)
        s2 += (x * x).sum(0)
        d = data.d[idx].astype(np.float64)
        dsum += d.sum(0)
        dsq += (d * d).sum(0)
    n = len(index)
    mean = s1 / n
    std = np.sqrt(np.maximum(s2 / n - mean * mean, 0.0))
    if not config.normalize_inputs:
        mean, std = np.zeros(nf), np.ones(nf)
    offset = dsum / n
    unit = np.sqrt(np.maximum(dsq / n - offset * offset, 0.0))
    if not config.normalize_outputs:
        unit = np.full_like(offset, config.output_unit_m)
    return mean, np.maximum(std, STD_FLOOR), offset, np.maximum(unit, STD_FLOOR)


def weighted_loss_sums(pred: torch.Tensor, d: torch.Tensor, config: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(Σ w·ℓ(e), Σ w) over a batch; see the module docstring. pred, d: (B, K) m."""
    e = (pred - d) * 100.0
    if config.loss == "mse":
        ell = e * e
    else:
        ell = nn.functional.huber_loss(e, torch.zeros_like(e), reduction="none", delta=config.huber_delta_cm)
    if config.near_weight == 0:
        return ell.sum(), torch.full((), float(ell.numel()), dtype=ell.dtype, device=ell.device)
    w = 1.0 + config.near_weight * (d < config.near_m).to(ell.dtype)
    return (w * ell).sum(), w.sum()


# ------------------------------------------------------------------------------ optimizer
def _optimizer(model: nn.Module, config: TrainConfig, device: torch.device) -> torch.optim.Optimizer:
    return torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay,
                             fused=device.type == "cuda")


def _scheduler(opt: torch.optim.Optimizer, config: TrainConfig, steps_per_epoch: int):
    total = config.epochs * steps_per_epoch
    warm = int(round(config.warmup_epochs * steps_per_epoch))
    if config.schedule == "cosine":
        lo = config.min_lr_ratio

        def factor(step: int) -> float:
            if step < warm:
                return (step + 1) / warm
            t = min(1.0, (step - warm) / max(1, total - warm))
            return lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * t))

        return torch.optim.lr_scheduler.LambdaLR(opt, factor)
    if config.schedule == "onecycle":
        div = 25.0
        return torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=config.lr, total_steps=total, pct_start=max(warm, 1) / total, div_factor=div,
            final_div_factor=1.0 / max(config.min_lr_ratio * div, 1e-8))
    if config.schedule == "plateau":
        return torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, factor=config.plateau_factor, patience=config.plateau_patience)
    return torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)


def _epoch_seed(seed: int, epoch: int) -> int:
    return (seed * 1_000_003 + epoch * 7_919 + 12_345) % (2**63 - 1)


# ---------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | Path, state: dict) -> Path:
    """Write a training checkpoint atomically (temp file + rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (tensors on CPU)."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a format error
        raise ModelFormatError(f"resume: {path} is not a readable training checkpoint ({exc})") from exc
    if not isinstance(state, dict) or (state.get("format"), state.get("version")) != (
        CHECKPOINT_FORMAT, CHECKPOINT_VERSION):
        raise ModelFormatError(f"resume: {path} is not an {CHECKPOINT_FORMAT} v{CHECKPOINT_VERSION} file")
    return state


def _cpu_state(model: nn.Module) -> dict:
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}


def _model_from_state(state: dict, config: TrainConfig, dof: int, outputs: int) -> NormalizedIdf:
    model = NormalizedIdf(config.architecture(outputs, dof), np.zeros(3 * dof + 3), np.ones(3 * dof + 3),
                          np.zeros(outputs), 1.0)
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise ModelFormatError(f"checkpoint model does not fit the configured architecture ({exc})") from exc
    return model


# ------------------------------------------------------------------------------- training
@dataclass
class TrainResult:
    """Outcome of :func:`fit`. ``model`` (CPU) holds the best validation weights seen so far."""

    status: str  # completed | early_stopped | time_limit | step_limit
    model: NormalizedIdf
    config: TrainConfig
    epochs_run: int  # completed epochs, over all calls
    global_step: int
    best_epoch: int | None
    best_val_loss: float | None
    history: list[dict]
    elapsed_s: float  # training time over all calls
    device: str
    commands: list[str]
    checkpoint: Path | None
    train_index: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    val_index: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))

    @property
    def finished(self) -> bool:
        """False when stopped by a limit: resume the checkpoint to go on."""
        return self.status in ("completed", "early_stopped")


def validation_metrics(model: NormalizedIdf, q: torch.Tensor, y: torch.Tensor, d: torch.Tensor,
                       index: torch.Tensor, config: TrainConfig, batch: int = 65536) -> dict:
    """Loss, ``rmse_cm`` and ``acc_5cm`` over the samples ``index``, accumulated on the device.

    A fast mirror of :func:`idf.model.evaluate.distance_metrics` (same definitions; the tests
    check they agree) so that validating every epoch does not copy predictions to the host.
    """
    model.eval()
    dev = q.device
    num, den, sq = (torch.zeros((), dtype=torch.float64, device=dev) for _ in range(3))
    near = torch.zeros(model.arch.outputs, dtype=torch.float64, device=dev)
    agree = torch.zeros_like(near)
    with torch.no_grad():
        for s in range(0, index.numel(), batch):
            idx = index[s : s + batch]
            pred, true = model(q[idx], y[idx]), d[idx]
            a, b = weighted_loss_sums(pred, true, config)
            num += a.double()
            den += b.double()
            e = (pred - true).double() * 100.0
            sq += (e * e).sum()
            close = true < NEAR_M
            near += close.sum(0).double()
            same = torch.sign(pred - SIGN_THRESHOLD_M) == torch.sign(true - SIGN_THRESHOLD_M)
            agree += (same & close).sum(0).double()
    model.train()
    n_entries = index.numel() * model.arch.outputs
    has = near > 0
    acc = float((agree[has] / near[has]).mean()) if bool(has.any()) else None
    return {"loss": float(num / den), "rmse_cm": float(torch.sqrt(sq / n_entries)), "acc_5cm": acc}


STATE_KEYS = ("epoch", "step_in_epoch", "global_step", "loss_sum", "loss_count", "best_val_loss", "best_epoch",
              "best_model", "bad_epochs", "history", "elapsed_s", "commands", "status", "val_seconds")


class Trainer:
    """One training call on one device: sets everything up once, then runs epochs until done or
    a limit (time, steps) stops it. ``state`` (:data:`STATE_KEYS`) is what a checkpoint resumes."""

    def __init__(self, config: TrainConfig, data: Dataset, limits: RunLimits = RunLimits(),
                 checkpoint: str | Path | None = None, resume: dict | None = None, command: str = "",
                 log: Callable[[str], None] | None = None):
        from tqdm.auto import tqdm

        self.config, self.data, self.limits = config, data, limits
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.log = log or (lambda line: tqdm.write(line, file=sys.stderr))
        started = limits.started_at if limits.started_at is not None else time.monotonic()
        self.deadline = None if limits.max_minutes is None else started + 60.0 * limits.max_minutes
        self.device = dev = resolve_device(limits.device)
        if resume is not None:
            self._check_resume(resume)
        self.train_index, self.val_index = split_indices(len(data), config.val_fraction, config.seed)
        self.steps_per_epoch = max(1, len(self.train_index) // config.batch_size)
        K = len(data.links)
        if resume is None:
            torch.manual_seed(config.seed)
            mean, std, offset, unit = normalization_stats(data, self.train_index, config)
            model = NormalizedIdf(config.architecture(K, data.dof), mean, std, offset, unit)
        else:
            model = _model_from_state(resume["model"], config, data.dof, K)
            torch.set_rng_state(resume["rng"]["torch"])
            if dev.type == "cuda" and len(resume["rng"].get("cuda", [])) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all(resume["rng"]["cuda"])
        self.model = model.to(dev).train()
        self.opt = _optimizer(self.model, config, dev)
        self.sched = _scheduler(self.opt, config, self.steps_per_epoch)
        self.per_step_schedule = config.schedule != "plateau"
        # the whole dataset on the device; batches are gathered by index
        self.q, self.y, self.d = (torch.from_numpy(a).to(dev) for a in (data.q, data.y, data.d))
        self.train_t = torch.from_numpy(self.train_index).to(dev)
        self.val_t = torch.from_numpy(self.val_index).to(dev)
        if resume is None:
            self.state = dict(epoch=0, step_in_epoch=0, global_step=0, loss_sum=0.0, loss_count=0,
                              best_val_loss=None, best_epoch=None, best_model=None, bad_epochs=0, history=[],
                              elapsed_s=0.0, commands=[command], status="running", val_seconds=None)
            t0 = time.monotonic()
            m = self.validate()
            self.state["val_seconds"] = time.monotonic() - t0
            self.state["history"].append(dict(epoch=0, train_loss=None, val_loss=m["loss"],
                                              val_rmse_cm=m["rmse_cm"], val_acc_5cm=m["acc_5cm"],
                                              lr=self.opt.param_groups[0]["lr"], elapsed_s=0.0))
        else:
            self.opt.load_state_dict(resume["optimizer"])
            self.sched.load_state_dict(resume["scheduler"])
            self.state = {k: resume[k] for k in STATE_KEYS}
            self.state["history"] = list(self.state["history"])
            self.state["commands"] = list(self.state["commands"]) + [command]
            if self.state["status"] in ("time_limit", "step_limit"):
                self.state["status"] = "running"
        if self.state["status"] == "running" and self.state["epoch"] >= config.epochs:
            self.state["status"] = "completed"
        self.steps_this_call = 0

    def _check_resume(self, resume: dict) -> None:
        cfg = TrainConfig.from_json(dict(resume["config"]))
        if cfg != self.config:
            diff = {k: (v, getattr(self.config, k)) for k, v in asdict(cfg).items() if getattr(self.config, k) != v}
            raise ConfigError(f"resume: config differs from the checkpoint's (checkpoint, given): {diff}")
        if resume["data_sha256"] != self.data.sha256 or resume["samples"] != len(self.data):
            raise ConfigError(
                f"resume: the data ({len(self.data)} samples, sha256 {self.data.sha256[:12]}) is not the data "
                f"the checkpoint was trained on ({resume['samples']} samples, sha256 "
                f"{resume['data_sha256'][:12]}); pass the same --data files in the same order"
            )

    # ------------------------------------------------------------------------------ steps
    def validate(self) -> dict:
        return validation_metrics(self.model, self.q, self.y, self.d, self.val_t, self.config,
                                  self.limits.eval_batch)

    def _limit(self) -> str | None:
        if self.limits.max_steps is not None and self.steps_this_call >= self.limits.max_steps:
            return "step_limit"
        reserve = self.limits.reserve_s + 4.0 * (self.state["val_seconds"] or 1.0)
        if self.deadline is not None and time.monotonic() + reserve > self.deadline:
            return "time_limit"
        return None

    def _train_epoch(self, bar_factory) -> str | None:
        """Steps of the current epoch from ``step_in_epoch``; the limit that stopped it, if any."""
        st, cfg = self.state, self.config
        gen = torch.Generator(device=self.device)
        gen.manual_seed(_epoch_seed(cfg.seed, st["epoch"]))
        perm = torch.randperm(len(self.train_index), generator=gen, device=self.device)
        loss_sum = torch.tensor(st["loss_sum"], dtype=torch.float64, device=self.device)
        inner = bar_factory(st["epoch"])
        stop = None
        for step in range(st["step_in_epoch"], self.steps_per_epoch):
            stop = self._limit()
            if stop:
                st["step_in_epoch"] = step
                break
            idx = self.train_t[perm[step * cfg.batch_size : (step + 1) * cfg.batch_size]]
            num, den = weighted_loss_sums(self.model(self.q[idx], self.y[idx]), self.d[idx], cfg)
            loss = num / den
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
            self.opt.step()
            if self.per_step_schedule:
                self.sched.step()
            loss_sum += loss.detach().double()
            st["loss_count"] += 1
            st["global_step"] += 1
            self.steps_this_call += 1
            inner.update(1)
        inner.close()
        st["loss_sum"] = float(loss_sum)
        return stop

    def _end_epoch(self) -> dict:
        """Validate, step a plateau schedule, keep the best weights, decide early stopping."""
        st, cfg = self.state, self.config
        m = self.validate()
        if not math.isfinite(m["loss"]):
            raise IdfError(f"training diverged in epoch {st['epoch'] + 1}: validation loss {m['loss']}; lower lr")
        lr = self.opt.param_groups[0]["lr"]
        if not self.per_step_schedule:
            self.sched.step(m["loss"])
        train_loss = st["loss_sum"] / max(1, st["loss_count"])
        st.update(epoch=st["epoch"] + 1, step_in_epoch=0, loss_sum=0.0, loss_count=0)
        row = dict(epoch=st["epoch"], train_loss=train_loss, val_loss=m["loss"], val_rmse_cm=m["rmse_cm"],
                   val_acc_5cm=m["acc_5cm"], lr=lr, elapsed_s=st["elapsed_s"])
        st["history"].append(row)
        if st["best_val_loss"] is None or m["loss"] < st["best_val_loss"] - cfg.min_delta:
            st.update(best_val_loss=m["loss"], best_epoch=st["epoch"], best_model=_cpu_state(self.model),
                      bad_epochs=0)
        else:
            st["bad_epochs"] += 1
        if cfg.patience and st["bad_epochs"] >= cfg.patience:
            st["status"] = "early_stopped"
        elif st["epoch"] >= cfg.epochs:
            st["status"] = "completed"
        return row

    # ---------------------------------------------------------------------------- running
    def run(self) -> TrainResult:
        from tqdm.auto import tqdm

        st, cfg, lim = self.state, self.config, self.limits
        tty = lim.progress and _isatty()
        every = 1.0 if tty else 30.0
        bar = tqdm(total=cfg.epochs, initial=st["epoch"], desc="train", unit="epoch", disable=not lim.progress,
                   mininterval=every, dynamic_ncols=True)

        def inner(epoch: int):
            return tqdm(total=self.steps_per_epoch, initial=st["step_in_epoch"], desc=f"epoch {epoch + 1}",
                        unit="step", leave=False, disable=not (tty and self.steps_per_epoch >= 50),
                        mininterval=every, dynamic_ncols=True)

        t_run, elapsed0 = time.monotonic(), st["elapsed_s"]
        try:
            while st["status"] == "running":
                stop = self._train_epoch(inner)
                st["elapsed_s"] = elapsed0 + time.monotonic() - t_run
                if stop:
                    st["status"] = stop
                    break
                t0 = time.monotonic()
                row = self._end_epoch()
                acc = "n/a" if row["val_acc_5cm"] is None else f"{row['val_acc_5cm']:.4f}"
                bar.set_postfix(train=f"{row['train_loss']:.4g}", val=f"{row['val_loss']:.4g}",
                                rmse_cm=f"{row['val_rmse_cm']:.3f}", acc=acc)
                bar.update(1)
                if st["epoch"] % lim.log_every == 0 or st["status"] != "running" or st["epoch"] == 1:
                    self.log(f"epoch {st['epoch']}/{cfg.epochs}  train {row['train_loss']:.4g}  "
                             f"val {row['val_loss']:.4g}  val rmse {row['val_rmse_cm']:.3f} cm  acc_5cm {acc}  "
                             f"lr {row['lr']:.3g}  best {st['best_val_loss']:.4g}@{st['best_epoch']}  "
                             f"{st['elapsed_s']:.0f} s")
                if self.checkpoint is not None:
                    save_checkpoint(self.checkpoint, self.state_dict())
                st["val_seconds"] = max(st["val_seconds"] or 0.0, time.monotonic() - t0)
        finally:
            bar.close()
        if st["status"] in ("time_limit", "step_limit"):
            self.log(f"stopped by {st['status']} in epoch {st['epoch'] + 1} at step {st['step_in_epoch']}/"
                     f"{self.steps_per_epoch} (global step {st['global_step']}); resume from {self.checkpoint}")
            if self.checkpoint is not None:
                save_checkpoint(self.checkpoint, self.state_dict())
        return self.result()

    def state_dict(self) -> dict:
        """Everything a checkpoint holds (tensors on CPU)."""
        rng = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state_all()
        return dict(self.state, config=self.config.to_json(), data_sha256=self.data.sha256,
                    samples=len(self.data), links=list(self.data.links), model=_cpu_state(self.model),
                    optimizer=self.opt.state_dict(), scheduler=self.sched.state_dict(), rng=rng,
                    device=str(self.device))

    def result(self) -> TrainResult:
        st = self.state
        best = copy.deepcopy(self.model).cpu().eval()
        if st["best_model"] is not None:
            best.load_state_dict(st["best_model"])
        return TrainResult(
            status=st["status"], model=best, config=self.config, epochs_run=st["epoch"],
            global_step=st["global_step"], best_epoch=st["best_epoch"], best_val_loss=st["best_val_loss"],
            history=st["history"], elapsed_s=st["elapsed_s"], device=str(self.device), commands=st["commands"],
            checkpoint=self.checkpoint, train_index=self.train_index, val_index=self.val_index,
        )


def fit(
    config: TrainConfig,
    data: Dataset,
    limits: RunLimits = RunLimits(),
    checkpoint: str | Path | None = None,
    resume: dict | None = None,
    command: str = "",
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train (or continue from the checkpoint state ``resume``, see :func:`load_checkpoint`) on ``data``.

    The validation split is drawn from ``data`` with ``config.val_fraction`` and ``config.seed``.
    The state is written to ``checkpoint`` after every epoch and when a limit stops the call; the
    best-validation weights are kept in it and returned in :attr:`TrainResult.model`.
    """
    return Trainer(config, data, limits, checkpoint, resume, command, log).run()


def _isatty() -> bool:
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


# --------------------------------------------------------------------------------- plots
def plot_history(history: list[dict], path: str | Path, title: str = "") -> Path:
    """PNG of training/validation loss, validation RMSE and acc_5cm, and the lr against epochs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    tr = [(h["epoch"], h["train_loss"]) for h in history if h["train_loss"] is not None]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    ax = axes[0]
    if tr:
        ax.plot(*zip(*tr), label="train loss")
    ax.plot(ep, [h["val_loss"] for h in history], label="validation loss")
    ax.set(yscale="log", xlabel="epoch", ylabel="weighted loss (cm²)", title="loss")
    ax.legend()
    ax = axes[1]
    ax.plot(ep, [h["val_rmse_cm"] for h in history], color="tab:red", label="val RMSE (cm)")
    ax.set(yscale="log", xlabel="epoch", ylabel="RMSE (cm)", title="validation metrics")
    ax2 = ax.twinx()
    ax2.plot(ep, [np.nan if h["val_acc_5cm"] is None else h["val_acc_5cm"] for h in history],
             color="black", label="val acc_5cm")
    ax2.set_ylabel("acc_5cm")
    ax.legend(loc="upper left")
    ax2.legend(loc="upper right")
    ax = axes[2]
    ax.plot(ep, [h["lr"] for h in history])
    ax.set(yscale="log", xlabel="epoch", ylabel="lr (end of epoch)", title="learning rate")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------- export
def export_weights(result: TrainResult, data: Dataset, robot, metrics: dict, extra: dict | None = None) -> IdfWeights:
    """Raw-unit :class:`IdfWeights` of ``result.model`` with the documented metadata.

    The folded weights are checked against the training model on validation samples.
    """
    training = {
        "commands": result.commands,
        "data": [s.to_json() for s in data.sources],
        "data_sha256": data.sha256,
        "samples_train": int(len(result.train_index)),
        "samples_val": int(len(result.val_index)),
        "seed": result.config.seed,
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "best_val_loss": result.best_val_loss,
        "global_step": result.global_step,
        "status": result.status,
        "elapsed_s": round(result.elapsed_s, 2),
        "config": result.config.to_json(),
        "loss": "Σ w·ℓ(e_cm) / Σ w, w = 1 + near_weight·[d < near_m]",
        "torch_version": torch.__version__,
        "device": result.device,
        "device_name": torch.cuda.get_device_name(torch.device(result.device))
        if result.device.startswith("cuda") else "cpu",
        **(extra or {}),
    }
    meta = {
        "robot": robot.name,
        "link_names": list(data.links),
        "joint_names": list(robot.joint_names),
        "lower": [float(v) for v in robot.lower],
        "upper": [float(v) for v in robot.upper],
        "units": {"q": "rad", "y": "m", "output": "m", "frame": "robot base"},
        "training": training,
        "metrics": metrics,
    }
    weights = result.model.to_weights(meta)
    pick = result.val_index[: min(512, len(result.val_index))]
    with torch.no_grad():
        want = result.model(torch.from_numpy(data.q[pick]), torch.from_numpy(data.y[pick])).double().numpy()
    got = weights.forward(data.q[pick], data.y[pick])
    err = float(np.max(np.abs(got - want))) if len(pick) else 0.0
    if err > 1e-4:
        raise IdfError(f"export: folded weights disagree with the training model by {err:.3g} m")
    return weights
