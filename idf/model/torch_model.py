"""PyTorch implementation of the IDF MLP (training and the reference for every other backend).

Same architecture and conventions as :mod:`idf.model.weights`: q (rad), y (m, base frame), Γ (m).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from idf.errors import ConfigError
from idf.model.weights import Architecture, IdfWeights


def features(q: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """[q, cos q, sin q, y] along the last axis."""
    return torch.cat([q, torch.cos(q), torch.sin(q), y], dim=-1)


class IdfMLP(nn.Module):
    """Γ(q, y): five hidden ReLU layers, the input features re-injected at ``arch.skip_layer``."""

    def __init__(self, arch: Architecture | None = None):
        super().__init__()
        self.arch = arch or Architecture()
        self.arch.validate()
        self.layers = nn.ModuleList(nn.Linear(n, o) for o, n in self.arch.layer_shapes())

    def forward(self, q: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """q (..., dof), y (..., 3) → Γ (..., outputs)."""
        return self.forward_features(features(q, y))

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """Γ from precomputed (or normalized, in training) features x (..., n_features)."""
        h = x
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            if i == self.arch.skip_layer:
                h = torch.cat([h, x], dim=-1)
            h = layer(h)
            if i < last:
                h = torch.relu(h)
        return h

    # ------------------------------------------------------------------------ weights file
    @staticmethod
    def from_weights(model: IdfWeights) -> "IdfMLP":
        net = IdfMLP(model.arch)
        with torch.no_grad():
            for layer, w, b in zip(net.layers, model.weights, model.biases):
                layer.weight.copy_(torch.from_numpy(w))
                layer.bias.copy_(torch.from_numpy(b))
        return net

    def to_weights(self, meta: dict | None = None) -> IdfWeights:
        ws = [l.weight.detach().cpu().float().numpy().copy() for l in self.layers]
        bs = [l.bias.detach().cpu().float().numpy().copy() for l in self.layers]
        return IdfWeights(self.arch, ws, bs, dict(meta or {}))


def resolve_device(spec: str = "auto") -> torch.device:
    """``"auto"`` → CUDA when available, else CPU; ``"cpu"``, ``"cuda"``, ``"cuda:N"`` as given."""
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(spec)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"device: {spec!r} is not a device; expected 'auto', 'cpu' or 'cuda[:N]'") from exc
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device: {spec!r} unsupported; expected 'auto', 'cpu' or 'cuda[:N]'")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device: {spec!r} requested but CUDA is not available here; use 'cpu' or 'auto'")
    return dev


def distances_and_jacobian_autograd(
    net: IdfMLP, q: torch.Tensor, y: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Γ (N, K) and ∂Γ/∂q (N, K, dof) for pairs, with eager autograd (one backward per output)."""
    q = q.detach().requires_grad_(True)
    out = net(q, y)
    rows = []
    for k in range(out.shape[-1]):
        (g,) = torch.autograd.grad(out[:, k].sum(), q, retain_graph=k < out.shape[-1] - 1)
        rows.append(g)
    return out.detach(), torch.stack(rows, dim=1)


def distances_and_jacobian_func(
    net: IdfMLP, q: torch.Tensor, y: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Γ (N, K) and ∂Γ/∂q (N, K, dof) with torch.func (vmap of jacfwd)."""
    from torch.func import functional_call, jacfwd, vmap

    params = dict(net.named_parameters())

    def single(qi: torch.Tensor, yi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = functional_call(net, params, (qi, yi))
        return out, out

    jac, out = vmap(jacfwd(single, argnums=0, has_aux=True))(q, y)
    return out, jac


def reference(
    model: IdfWeights, q: np.ndarray, y: np.ndarray, dtype: torch.dtype = torch.float64
) -> tuple[np.ndarray, np.ndarray]:
    """Γ and ∂Γ/∂q for pairs from numpy inputs, on CPU (float64 by default): the test oracle."""
    net = IdfMLP.from_weights(model).to(dtype)
    qt = torch.as_tensor(np.asarray(q), dtype=dtype)
    yt = torch.as_tensor(np.asarray(y), dtype=dtype)
    d, j = distances_and_jacobian_autograd(net, qt, yt)
    return d.numpy(), j.numpy()
