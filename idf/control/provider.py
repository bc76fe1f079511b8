"""Where a controller gets Γ and ∂Γ/∂q from.

A controller core depends only on :class:`DistanceProvider`; the service shell passes an adapter
over the Zenoh client (protocol.client.IdfClient), tests pass :class:`TorchProvider`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from idf import validate
from idf.model.weights import IdfWeights


@dataclass
class MinDistances:
    """Per configuration and link, the minimum over the obstacle points (spheres).

    distances: (B, K) m, Γ_k(q_b, y_s*) − r_s* at the closest point s*.
    argmin: (B, K) int, index s* of that point (None from a distances-only query).
    gradients: (B, K, dof) ∂Γ/∂q at (q_b, y_s*) (1/1: m/rad), or None when not requested.
    """

    distances: np.ndarray
    argmin: np.ndarray | None
    gradients: np.ndarray | None


class DistanceProvider(Protocol):
    """What controllers need. A provider may also offer ``min_distance_values(q, points, radii)``
    → (B, K) float32 distances only (no arg-mins, no gradients; MPPI's rollout queries use it when
    present, e.g. to halve a remote reply); without it :meth:`min_distances` serves."""

    def min_distances(
        self, q: np.ndarray, points: np.ndarray, radii: np.ndarray | None = None, gradients: bool = True
    ) -> MinDistances:
        """q (B, dof) rad, points (P, 3) m in the base frame, radii (P,) m → :class:`MinDistances`."""
        ...


class TorchProvider:
    """In-process provider over the torch model (tests, offline experiments)."""

    def __init__(self, weights: IdfWeights, device: str = "cpu"):
        from idf.model.torch_model import IdfMLP  # lazy: Zenoh-side controllers need no torch

        self.net = IdfMLP.from_weights(weights).to(device).eval()
        self.device = device

    def min_distances(self, q, points, radii=None, gradients=True) -> MinDistances:
        import torch

        q = validate.array(q, "q", (None, self.net.arch.dof), np.float32)
        points = validate.array(points, "points", (None, 3), np.float32)
        radii = np.zeros(len(points), np.float32) if radii is None else validate.array(radii, "radii", (len(points),), np.float32)
        B, P = len(q), len(points)
        qt = torch.from_numpy(q).to(self.device)
        yt = torch.from_numpy(points).to(self.device)
        rt = torch.from_numpy(radii).to(self.device)
        with torch.no_grad():
            d = self.net(qt[:, None, :].expand(B, P, -1), yt[None].expand(B, P, -1)) - rt[None, :, None]
            dmin, arg = d.min(dim=1)  # (B, K)
        grads = None
        if gradients:
            K = dmin.shape[1]
            qg = qt[:, None, :].expand(B, K, -1).reshape(-1, qt.shape[1]).clone().requires_grad_(True)
            yg = yt[arg.reshape(-1)]
            out = self.net(qg, yg).reshape(B, K, K)
            sel = torch.diagonal(out, dim1=1, dim2=2).sum()
            (g,) = torch.autograd.grad(sel, qg)
            grads = g.reshape(B, K, -1).detach().cpu().numpy()
        return MinDistances(dmin.cpu().numpy(), arg.cpu().numpy().astype(np.int32), grads)
