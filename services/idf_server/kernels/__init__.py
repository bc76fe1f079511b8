"""Fused Warp kernels of the IDF server: MLP inference and forward-mode ∂Γ/∂q in one launch.

``mlp_kernel(layout, tangents, precision)`` builds (and caches) one tile-kernel variant (Warp's
tile API, every precision); ``layout_for`` picks its tile extents for a model and device;
``pack_weights`` lays the weights out for it. ``mma.mma_kernel`` is the warp-level tensor-core
kernel for the half-precision storage types on CUDA (``mma_layout_for``, ``pack_mma``);
``simt.simt_kernel`` the register-blocked exact-fp32 kernel on the CUDA cores (``simt_layout_for``,
``pack_simt``). The two snippet kernels share their input and result stages (:mod:`.native`).
:class:`services.idf_server.engine.IdfEngine` is the object that allocates buffers and launches.
"""

from services.idf_server.kernels.layout import KernelLayout, PackedWeights, layout_for, pack_weights
from services.idf_server.kernels.mlp import (
    ABLATIONS,
    EPILOGUES,
    MODE_GRID,
    MODE_MIN_GRAD,
    MODE_MIN_PARTIAL,
    MODE_PAIRS,
    min_finish,
    mlp_kernel,
)

__all__ = [
    "ABLATIONS",
    "EPILOGUES",
    "MODE_GRID",
    "MODE_MIN_GRAD",
    "MODE_MIN_PARTIAL",
    "MODE_PAIRS",
    "KernelLayout",
    "PackedWeights",
    "layout_for",
    "min_finish",
    "mlp_kernel",
    "pack_weights",
]
