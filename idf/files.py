"""Files written whole or not at all."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def save_npz(path: str | os.PathLike, **arrays) -> Path:
    """Writes ``arrays`` to ``path`` (.npz) atomically: into a temporary file of its own beside it,
    renamed into place, so a reader (or a concurrent writer) never sees half a file and a kill
    mid-write leaves the old file or none. Creates the folder; on failure removes the temporary
    file and raises the ``OSError``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
