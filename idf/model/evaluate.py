"""Accuracy of a distance model against exact distances: the paper's metrics, predictions, plots.

The metric functions are pure numpy on (N, K) arrays in metres (N samples, K links) and report in
centimetres:

- ``rmse_cm``, ``mae_cm``, ``std_cm`` (standard deviation of the error Γ − d), ``bias_cm`` (its
  mean) and ``max_abs_cm``, over every (sample, link) entry;
- ``acc_5cm`` (paper, section III): over the entries whose true distance d_k < 5 cm, the fraction
  where sign(Γ_k − 1 cm) == sign(d_k − 1 cm), computed per link and then averaged over the links
  that have such entries (``None`` when no entry is that close);
- ``near_rmse_cm``: the RMSE over those near entries only;
- ``per_link``: every value above for each link separately.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from idf import validate
from idf.errors import ValidationError

NEAR_M = 0.05  # entries with a true distance below this count for acc_5cm (m)
SIGN_THRESHOLD_M = 0.01  # the sign of (distance − this) is what acc_5cm compares (m)


def _check_pair(pred: object, true: object) -> tuple[np.ndarray, np.ndarray]:
    true = validate.array(true, "true", (None, None))
    pred = validate.array(pred, "pred", true.shape)
    return pred, true


def sign_accuracy(
    pred: np.ndarray, true: np.ndarray, near_m: float = NEAR_M, threshold_m: float = SIGN_THRESHOLD_M
) -> tuple[np.ndarray, np.ndarray]:
    """Per link (K,): fraction of near entries (true < near_m) whose sign(· − threshold_m) agree,
    NaN for a link without near entries; and the count of near entries per link (K,)."""
    pred, true = _check_pair(pred, true)
    near = true < near_m
    agree = (np.sign(pred - threshold_m) == np.sign(true - threshold_m)) & near
    count = near.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        acc = np.where(count > 0, agree.sum(axis=0) / np.maximum(count, 1), np.nan)
    return acc, count


def _finite_or_none(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def _error_stats(err_m: np.ndarray) -> dict:
    """rmse/mae/std/bias/max of a 1-D error array (m), in cm; NaN-free (empty → None)."""
    if err_m.size == 0:
        return {"rmse_cm": None, "mae_cm": None, "std_cm": None, "bias_cm": None, "max_abs_cm": None}
    e = err_m * 100.0
    return {
        "rmse_cm": float(np.sqrt(np.mean(e * e))),
        "mae_cm": float(np.mean(np.abs(e))),
        "std_cm": float(np.std(e)),
        "bias_cm": float(np.mean(e)),
        "max_abs_cm": float(np.max(np.abs(e))),
    }


def distance_metrics(
    pred: object,
    true: object,
    link_names: Sequence[str],
    near_m: float = NEAR_M,
    threshold_m: float = SIGN_THRESHOLD_M,
) -> dict:
    """All metrics of predicted vs true distances (both (N, K), m) as a JSON-ready dict."""
    pred, true = _check_pair(pred, true)
    if len(link_names) != true.shape[1]:
        raise ValidationError(
            f"link_names: expected {true.shape[1]} names (one per column), got {len(link_names)}"
        )
    err = pred - true
    near = true < near_m
    acc, count = sign_accuracy(pred, true, near_m, threshold_m)
    per_link = {}
    for k, name in enumerate(link_names):
        per_link[name] = {
            **_error_stats(err[:, k]),
            "acc_5cm": _finite_or_none(acc[k]),
            "near_rmse_cm": _error_stats(err[near[:, k], k])["rmse_cm"],
            "n_near": int(count[k]),
        }
    valid = np.isfinite(acc)
    return {
        "n_samples": int(true.shape[0]),
        "n_entries": int(true.size),
        **_error_stats(err.ravel()),
        "acc_5cm": float(np.mean(acc[valid])) if np.any(valid) else None,
        "near_rmse_cm": _error_stats(err[near])["rmse_cm"],
        "n_near": int(count.sum()),
        "near_m": float(near_m),
        "sign_threshold_m": float(threshold_m),
        "per_link": per_link,
    }


# ------------------------------------------------------------------------------- prediction
def predict(weights, q: object, y: object, device: str = "cpu", batch: int = 65536) -> np.ndarray:
    """Γ (N, K) m of an :class:`~idf.model.weights.IdfWeights` for pairs q (N, dof) rad and
    y (N, 3) m (base frame), in float32 with the torch model on ``device``, ``batch`` at a time."""
    import torch

    from idf.model.torch_model import IdfMLP, resolve_device

    q = validate.array(q, "q", (None, weights.arch.dof), np.float32)
    y = validate.array(y, "y", (q.shape[0], 3), np.float32)
    if batch < 1:
        raise ValidationError(f"batch: expected a positive number of samples, got {batch}")
    dev = resolve_device(device)
    net = IdfMLP.from_weights(weights).to(dev).eval()
    out = np.empty((q.shape[0], weights.arch.outputs), np.float32)
    with torch.no_grad():
        for s in range(0, q.shape[0], batch):
            qt = torch.from_numpy(q[s : s + batch]).to(dev)
            yt = torch.from_numpy(y[s : s + batch]).to(dev)
            out[s : s + batch] = net(qt, yt).cpu().numpy()
    return out


# ------------------------------------------------------------------------------------ plots
def plot_errors(
    pred: object,
    true: object,
    link_names: Sequence[str],
    path: str | Path,
    title: str = "",
    max_points: int = 40000,
    seed: int = 0,
) -> Path:
    """PNG of the error Γ − d (cm) against the true distance d (cm): a sample of entries, the
    binned RMSE and bias, a near-surface zoom with the 1 cm sign threshold, and per-link bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pred, true = _check_pair(pred, true)
    m = distance_metrics(pred, true, link_names)
    d_cm, e_cm = true.ravel() * 100.0, (pred - true).ravel() * 100.0
    rng = np.random.default_rng(seed)
    pick = rng.choice(d_cm.size, size=min(max_points, d_cm.size), replace=False)

    fig, axes = plt.subplots(1, 3, figsize=(17, 5))
    ax = axes[0]
    ax.scatter(d_cm[pick], e_cm[pick], s=1, alpha=0.25, color="tab:blue", rasterized=True)
    edges = np.linspace(d_cm.min(), d_cm.max(), 41)
    which = np.clip(np.digitize(d_cm, edges) - 1, 0, len(edges) - 2)
    cnt = np.bincount(which, minlength=len(edges) - 1)
    ok = cnt > 0
    rmse_b = np.sqrt(np.bincount(which, e_cm * e_cm, len(edges) - 1)[ok] / cnt[ok])
    bias_b = np.bincount(which, e_cm, len(edges) - 1)[ok] / cnt[ok]
    mid = 0.5 * (edges[1:] + edges[:-1])[ok]
    ax.plot(mid, rmse_b, color="tab:red", label="binned RMSE")
    ax.plot(mid, bias_b, color="black", lw=1, label="binned bias")
    ax.axhline(0, color="grey", lw=0.5)
    ax.set(xlabel="true distance d (cm)", ylabel="error Γ − d (cm)", title="error vs distance")
    ax.legend(loc="upper right")

    ax = axes[1]
    zoom = true.ravel() < 2 * NEAR_M
    zd, ze = d_cm[zoom], e_cm[zoom]
    if zd.size:
        zp = rng.choice(zd.size, size=min(max_points, zd.size), replace=False)
        wrong = np.sign(zd[zp] + ze[zp] - 1.0) != np.sign(zd[zp] - 1.0)
        ax.scatter(zd[zp][~wrong], ze[zp][~wrong], s=2, alpha=0.3, label="sign right", rasterized=True)
        ax.scatter(zd[zp][wrong], ze[zp][wrong], s=3, color="tab:red", label="sign wrong (1 cm)")
    ax.axvline(100 * SIGN_THRESHOLD_M, color="black", lw=0.8, ls="--")
    ax.axvline(100 * NEAR_M, color="grey", lw=0.8, ls=":")
    ax.axhline(0, color="grey", lw=0.5)
    ax.set(xlabel="true distance d (cm)", ylabel="error Γ − d (cm)",
           title=f"near surface (d < {200 * NEAR_M:.0f} cm)")
    ax.legend(loc="upper right")

    ax = axes[2]
    names = list(link_names)
    x = np.arange(len(names))
    ax.bar(x - 0.2, [m["per_link"][n]["rmse_cm"] for n in names], 0.4, label="RMSE (cm)")
    ax.bar(x + 0.2, [m["per_link"][n]["near_rmse_cm"] or 0.0 for n in names], 0.4, label="near RMSE (cm)")
    ax.set_xticks(x, names, rotation=45)
    ax.set_ylabel("cm")
    ax2 = ax.twinx()
    ax2.plot(x, [m["per_link"][n]["acc_5cm"] or np.nan for n in names], "ko-", label="acc_5cm")
    ax2.set_ylim(min(0.8, min(m["per_link"][n]["acc_5cm"] or 1.0 for n in names) - 0.02), 1.0)
    ax2.set_ylabel("acc_5cm")
    ax.legend(loc="upper left")
    ax2.legend(loc="upper right")
    ax.set_title("per link")
    acc = "n/a" if m["acc_5cm"] is None else f"{m['acc_5cm']:.4f}"
    fig.suptitle(
        f"{title}  RMSE {m['rmse_cm']:.3f} cm, std {m['std_cm']:.3f} cm, MAE {m['mae_cm']:.3f} cm, "
        f"acc_5cm {acc}  (N = {m['n_samples']})"
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
