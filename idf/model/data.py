"""Training data of the IDF: loading dataset files (possibly in parts), hashing and splitting.

A dataset file is an ``.npz`` with (N samples, dof joints, K links)::

    q       (N, dof) float32   joint configuration, rad
    y       (N, 3)   float32   workspace point, m, robot base frame
    d       (N, K)   float32   signed distance from y to each link at q, m (negative inside)
    links   (K,)     str       link names, in the order of d's columns
    params  ()       str       JSON: how the file was generated (seed, sampler, robot, ...)

Several files are concatenated in the order given (a large dataset may arrive in parts); they must
agree on ``links`` and ``dof``. Each part is identified by the sha256 of its arrays (not of the
file, whose zip headers carry timestamps).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from idf import validate
from idf.errors import ValidationError

KEYS = ("q", "y", "d", "links", "params")


@dataclass(frozen=True)
class DataSource:
    """One loaded part: where it came from, its array hash, its sample count and its params."""

    path: str
    sha256: str
    samples: int
    params: dict

    def to_json(self) -> dict:
        return {"path": self.path, "sha256": self.sha256, "samples": self.samples, "params": self.params}


@dataclass(frozen=True)
class Dataset:
    """Samples (q rad, y m base frame) → signed distances d (m) per link."""

    q: np.ndarray
    y: np.ndarray
    d: np.ndarray
    links: tuple[str, ...]
    sources: tuple[DataSource, ...] = ()

    def __post_init__(self) -> None:
        n = self.q.shape[0]
        if self.q.ndim != 2 or self.y.shape != (n, 3) or self.d.shape != (n, len(self.links)):
            raise ValidationError(
                f"dataset: inconsistent shapes q {self.q.shape}, y {self.y.shape}, d {self.d.shape} "
                f"for {len(self.links)} links; expected (N, dof), (N, 3), (N, {len(self.links)})"
            )

    def __len__(self) -> int:
        return int(self.q.shape[0])

    @property
    def dof(self) -> int:
        return int(self.q.shape[1])

    @property
    def sha256(self) -> str:
        """Hash over the parts' hashes, in order: identifies the concatenated training data."""
        h = hashlib.sha256()
        for s in self.sources:
            h.update(s.sha256.encode())
        return h.hexdigest()

    def subset(self, index: np.ndarray) -> "Dataset":
        """The samples at ``index`` (same links and sources)."""
        return Dataset(self.q[index], self.y[index], self.d[index], self.links, self.sources)


def arrays_sha256(q: np.ndarray, y: np.ndarray, d: np.ndarray, links: Sequence[str]) -> str:
    """sha256 over the raw bytes of q, y, d (float32, C order) and the link names."""
    h = hashlib.sha256()
    for a in (q, y, d):
        a = np.ascontiguousarray(a, np.float32)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(json.dumps(list(links)).encode())
    return h.hexdigest()


def _load_part(path: Path, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...], dict]:
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(f"holds a single {type(z).__name__}, not named arrays")
        with z:
            raw = {k: z[k] for k in KEYS if k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValidationError(f"{name}: {path} is not a readable dataset .npz ({exc})") from exc
    missing = [k for k in KEYS if k not in raw]
    if missing:
        raise ValidationError(f"{name}: {path} lacks arrays {missing}; a dataset file has {list(KEYS)}")
    links = raw["links"]
    if links.dtype.kind not in "US" or links.ndim != 1:
        raise ValidationError(f"{name}: {path} 'links' must be a 1-D string array, got {links.dtype} {links.shape}")
    links = tuple(str(s) for s in links)
    q = validate.array(raw["q"], f"{name} ({path}) q", (None, None), np.float32)
    n = q.shape[0]
    y = validate.array(raw["y"], f"{name} ({path}) y", (n, 3), np.float32)
    d = validate.array(raw["d"], f"{name} ({path}) d", (n, len(links)), np.float32)
    if n == 0:
        raise ValidationError(f"{name}: {path} holds no samples")
    try:
        params = json.loads(str(raw["params"]))
    except json.JSONDecodeError as exc:
        raise ValidationError(f"{name}: {path} 'params' is not a JSON string ({exc})") from exc
    if not isinstance(params, dict):
        raise ValidationError(f"{name}: {path} 'params' must be a JSON object, got {type(params).__name__}")
    return q, y, d, links, params


def load_dataset(
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    expect_links: Sequence[str] | None = None,
    expect_dof: int | None = None,
    name: str = "data",
) -> Dataset:
    """Load and concatenate dataset files; check they agree (and match ``expect_*`` if given)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValidationError(f"{name}: expected at least one dataset file, got none")
    qs, ys, ds, sources = [], [], [], []
    links0: tuple[str, ...] | None = None
    for i, path in enumerate(paths):
        if not path.is_file():
            raise ValidationError(f"{name}[{i}]: {path} does not exist or is not a file")
        q, y, d, links, params = _load_part(path, f"{name}[{i}]")
        if links0 is None:
            links0 = links
        elif links != links0:
            raise ValidationError(f"{name}[{i}]: {path} has links {list(links)}, {paths[0]} has {list(links0)}")
        if qs and q.shape[1] != qs[0].shape[1]:
            raise ValidationError(f"{name}[{i}]: {path} has dof {q.shape[1]}, {paths[0]} has {qs[0].shape[1]}")
        sha = arrays_sha256(q, y, d, links)
        for j, s in enumerate(sources):
            if s.sha256 == sha:
                raise ValidationError(
                    f"{name}[{i}]: {path} holds the same samples as {name}[{j}] ({s.path}); a part given "
                    f"twice would put copies of validation samples in the training split"
                )
        qs.append(q)
        ys.append(y)
        ds.append(d)
        sources.append(DataSource(str(path), sha, int(q.shape[0]), params))
    assert links0 is not None
    if expect_links is not None and list(links0) != list(expect_links):
        raise ValidationError(f"{name}: links {list(links0)} do not match expected {list(expect_links)}")
    if expect_dof is not None and qs[0].shape[1] != expect_dof:
        raise ValidationError(f"{name}: q has {qs[0].shape[1]} joints, expected {expect_dof}")
    cat = (lambda a: a[0]) if len(qs) == 1 else np.concatenate
    return Dataset(cat(qs), cat(ys), cat(ds), links0, tuple(sources))


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random disjoint (train, validation) sample indices, sorted; deterministic in ``seed``.

    At least one sample lands in each part when ``0 < val_fraction < 1`` and n ≥ 2.
    """
    if not (0.0 < val_fraction < 1.0):
        raise ValidationError(f"val_fraction: expected a value in (0, 1), got {val_fraction}")
    if n < 2:
        raise ValidationError(f"dataset: expected at least 2 samples to split, got {n}")
    n_val = min(max(1, int(round(n * val_fraction))), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])
