"""Growable flat device buffers with a host staging mirror (pinned on CUDA).

A buffer is allocated once and grown geometrically, never shrunk, so repeated calls with the same
or smaller shapes allocate nothing. Views (``view``) are zero-copy reshapes of a prefix. On the
CPU the device array *is* host memory, so staging and transfers are no-ops.
"""

from __future__ import annotations

import numpy as np
import warp as wp


class FlatBuffer:
    """One 1-D device array of ``dtype`` (float32 or int32) plus its host mirror."""

    def __init__(self, device: wp.Device, dtype, staged: bool, initial: int = 1024):
        self.device = device
        self.dtype = dtype
        self.staged = staged and device.is_cuda
        self.capacity = 0
        self.dev: wp.array | None = None
        self.host: wp.array | None = None
        self._host_np: np.ndarray | None = None
        self.reserve(initial)

    def reserve(self, n: int) -> bool:
        """Make room for ``n`` elements; True when the storage moved (views and graphs are stale)."""
        if n <= self.capacity:
            return False
        cap = max(int(n), 2 * self.capacity, 1024)
        self.dev = wp.empty(cap, dtype=self.dtype, device=self.device)
        if self.staged:
            self.host = wp.empty(cap, dtype=self.dtype, device="cpu", pinned=True)
            self._host_np = self.host.numpy()
        else:
            self.host = None
            self._host_np = self.dev.numpy() if self.device.is_cpu else None
        self.capacity = cap
        return True

    def view(self, offset: int, shape: tuple[int, ...]) -> wp.array:
        """Device view of ``prod(shape)`` elements starting at ``offset``."""
        n = int(np.prod(shape))
        return self.dev[offset : offset + n].reshape(shape)

    def host_view(self, offset: int, n: int) -> np.ndarray:
        """Numpy view of the host side (the staging mirror on CUDA, the array itself on CPU)."""
        return self._host_np[offset : offset + n]

    def upload(self, n: int) -> None:
        if self.staged:
            wp.copy(self.dev, self.host, count=n)

    def download(self, n: int) -> None:
        if self.staged:
            wp.copy(self.host, self.dev, count=n)
