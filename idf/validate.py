"""Argument validation shared by every boundary (core APIs, decoders, services).

All functions raise :class:`idf.errors.ValidationError` with a message that names the argument,
what it got and what was expected.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from idf.errors import ValidationError

Shape = Sequence[int | None]


def array(
    value: object,
    name: str,
    shape: Shape | None = None,
    dtype: type | np.dtype = np.float64,
    finite: bool = True,
) -> np.ndarray:
    """Return ``value`` as a C-contiguous array of ``dtype`` after checking it.

    ``shape`` entries of ``None`` accept any size on that axis. Integer and floating inputs are
    converted to ``dtype``; booleans, strings and objects are refused rather than reinterpreted.
    """
    try:
        arr = np.asarray(value)
    except Exception as exc:  # noqa: BLE001 - anything unconvertible is a validation error
        raise ValidationError(f"{name}: cannot be read as an array ({exc})") from exc
    if arr.dtype.kind not in "iuf":
        raise ValidationError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise ValidationError(f"{name}: expected shape {want}, got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=dtype)
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ValidationError(f"{name}: expected finite values, got {arr[tuple(bad)]} at index {bad}")
    return arr


def within_limits(
    q: np.ndarray, lower: np.ndarray, upper: np.ndarray, name: str = "q", tol: float = 1e-9
) -> None:
    """Raise if any joint value of ``q`` (..., n) lies outside [lower - tol, upper + tol]."""
    bad = (q < lower - tol) | (q > upper + tol)
    if np.any(bad):
        idx = tuple(np.argwhere(bad)[0].tolist())
        j = idx[-1]
        raise ValidationError(
            f"{name}: joint {j} value {q[idx]:.6g} rad at index {list(idx)} is outside its limits "
            f"[{lower[j]:.6g}, {upper[j]:.6g}] rad"
        )



def writable_folder(folder, flag: str) -> None:
    """Raise ConfigError unless files can be created in ``folder``, or, where it does not exist
    yet, in its nearest existing ancestor (which must be a folder): tried with a probe file, as
    permission bits mislead root (and /proc)."""
    import tempfile
    from pathlib import Path

    from idf.errors import ConfigError

    p = Path(folder)
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise ConfigError(f"{flag}: {str(p)!r} (in the path of {str(folder)!r}) is not a directory")
    try:
        with tempfile.NamedTemporaryFile(dir=p, prefix=".idf-probe-"):
            pass
    except OSError as exc:
        raise ConfigError(f"{flag}: folder {str(p)!r} is not writable ({exc.strerror or exc})") from None


def output_path(path, flag: str, suffixes: Sequence[str] = (), make_folder: bool = False) -> None:
    """Raise ConfigError unless a file can be written at ``path`` (checked before a long run, so
    its result is not lost to a bad path at the end): not a directory, writable if it exists, its
    folder existing (or, with ``make_folder``, one the run may create: :func:`writable_folder`)
    and taking a new file, its suffix one of ``suffixes`` if given."""
    import os
    from pathlib import Path

    from idf.errors import ConfigError

    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise ConfigError(f"{flag}: {str(p)!r} should end in one of {list(suffixes)}")
    if p.is_dir():
        raise ConfigError(f"{flag}: {str(p)!r} is a directory, expected a file path")
    if not make_folder and not p.parent.is_dir():
        raise ConfigError(f"{flag}: folder {str(p.parent)!r} does not exist")
    if p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(f"{flag}: {str(p)!r} is not writable")
    writable_folder(p.parent, flag)
