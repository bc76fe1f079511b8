"""Training data of the IDF: loading dataset files (possibly in parts), hashing and splitting.

A dataset file is an ``.npz`` with (N samples, dof joints, K links)::

    q       (N, dof) float32   joint configuration, rad
    y       (N, 3)   float32   workspace point, m, robot base frame
    d       (N, K)   float32   signed distance from y to each link at q, m (negative inside)
    links   (K,)     str       link names, in the order of d's columns
    params  ()       str       JSON: how the file was generated (seed, sampler, robot, ...)

Every part is checked on load: those shapes, finite numbers, string link names, params a JSON
object, and q within the joint limits (the caller's, else those the file was generated with,
else those of ``params["robot"]``; :func:`check_limits`), give or take float32 rounding
(:data:`Q_LIMIT_TOL`).

Several files are concatenated in the order given (a large dataset may arrive in parts); they must
agree on ``links`` and ``dof``. Each part is identified by the sha256 of its arrays (not of the
file, whose zip headers carry timestamps).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from idf import validate
from idf.errors import ConfigError, IdfError, ValidationError

KEYS = ("q", "y", "d", "links", "params")
log = logging.getLogger("idf.data")
Q_LIMIT_TOL = 1e-5  # rad: how far a stored q may pass a joint limit (float32 rounding is ~2e-7)
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a zip with members, an empty zip
_NPY_MAGIC = b"\x93NUMPY"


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


def read_npz(
    path: str | os.PathLike, error: Callable[[str], IdfError], keys: Sequence[str] | None = None
) -> dict[str, np.ndarray]:
    """The arrays ``keys`` (default: all; absent ones are left out) of the ``.npz`` at ``path``,
    never unpickled. Anything else raises ``error(reason)``, the reason naming what the file is
    instead: missing, a directory, empty, no zip (text, pickle, ...), a single .npy, truncated."""
    path = Path(path)
    if not path.exists():
        raise error("no such file")
    if path.is_dir():
        raise error("it is a directory")
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise error(f"cannot open it: {exc.strerror or exc}") from exc
    if not head:
        raise error("the file is empty")
    if head.startswith(_NPY_MAGIC):
        raise error("it holds a single .npy array, not named arrays")
    if head[:4] not in _ZIP_MAGIC:
        raise error(f"no .npz (zip) signature; the file starts with {head!r}")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in (z.files if keys is None else [k for k in keys if k in z.files])}
    except (zipfile.BadZipFile, EOFError) as exc:
        raise error(f"truncated or corrupt .npz: {exc}") from exc
    except (OSError, ValueError) as exc:
        raise error(str(exc)) from exc


def check_fields(
    raw: dict[str, np.ndarray], where: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...], dict]:
    """q (N, dof), y (N, 3), d (N, K) float32 finite, links (K,) names and params (a JSON object)
    of a dataset file's arrays ``raw`` (all of :data:`KEYS`); errors start with ``where``."""
    links = raw["links"]
    if links.dtype.kind not in "US" or links.ndim != 1 or links.size == 0:
        raise ValidationError(
            f"{where} links: expected a 1-D array of link names (strings), got {links.dtype} shape {links.shape}"
        )
    links = tuple(str(s) for s in links)
    q = validate.array(raw["q"], f"{where} q", (None, None), np.float32)
    n = q.shape[0]
    y = validate.array(raw["y"], f"{where} y", (n, 3), np.float32)
    d = validate.array(raw["d"], f"{where} d", (n, len(links)), np.float32)
    try:
        params = json.loads(str(raw["params"]))
    except json.JSONDecodeError as exc:
        raise ValidationError(f"{where} params: not JSON ({exc}); expected a JSON object string") from None
    if not isinstance(params, dict):
        raise ValidationError(f"{where} params: expected a JSON object, got a JSON {type(params).__name__}")
    return q, y, d, links, params


def check_limits(
    q: np.ndarray, params: dict, where: str, limits: tuple[Sequence[float], Sequence[float]] | None = None
) -> None:
    """Raise unless every configuration of ``q`` (N, dof) lies within the joint limits (rad,
    ± :data:`Q_LIMIT_TOL`): ``limits`` (lower, upper) if given; else the limits the file was
    generated with (``params['joint_lower']``/``['joint_upper']``, written by idf-data); else those
    of the robot ``params['robot']`` names (the Panda when absent). A robot this machine cannot
    load (a .toml path of another machine) is not a reason to refuse the data: warned, unchecked."""
    if limits is not None:
        lower, upper = (np.asarray(v, np.float64) for v in limits)
        who = "limits"
    elif "joint_lower" in params or "joint_upper" in params:
        try:
            lower, upper = (np.asarray(params[k], np.float64) for k in ("joint_lower", "joint_upper"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValidationError(f"{where} params.joint_lower/joint_upper: expected two lists of numbers (rad), "
                                  f"got {params.get('joint_lower')!r} / {params.get('joint_upper')!r} ({exc})") from None
        if lower.ndim != 1 or lower.shape != upper.shape or not np.all(lower <= upper):
            raise ValidationError(f"{where} params.joint_lower/joint_upper: expected equal-length lists with "
                                  f"lower ≤ upper, got {lower.tolist()} / {upper.tolist()}")
        who = f"the limits it was generated with, robot {params.get('robot', 'unnamed')!r}"
    else:
        from idf.robot import load_robot

        spec = params.get("robot", "panda")
        if not isinstance(spec, str):
            raise ValidationError(f"{where} params.robot: expected a robot name or .toml path, got {spec!r}")
        try:
            robot = load_robot(spec, shared=True)
        except ConfigError as exc:
            log.warning("%s: q not checked against joint limits: params.robot %s", where, exc)
            return
        lower, upper, who = robot.lower, robot.upper, f"robot {robot.name!r}"
    if q.shape[1] != len(lower):
        raise ValidationError(f"{where} q: expected {len(lower)} joints ({who}), got {q.shape[1]}")
    validate.within_limits(q, lower, upper, f"{where} q ({who})", tol=Q_LIMIT_TOL)


def require_float32(raw: dict[str, np.ndarray], keys: Sequence[str], where: str) -> None:
    """Raise unless the arrays ``keys`` of ``raw`` are float32 (no silent conversion)."""
    for key in keys:
        if raw[key].dtype != np.float32:
            raise ValidationError(f"{where} {key}: expected dtype float32, got {raw[key].dtype}")


def read_dataset_file(
    path: str | os.PathLike,
    where: str,
    limits: tuple[Sequence[float], Sequence[float]] | None = None,
    float32_only: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...], dict]:
    """q, y, d, links, params of one dataset file, every field checked (:func:`check_fields`,
    :func:`check_limits`; ``float32_only``: q, y, d must already be float32); errors start
    with ``where``."""
    raw = read_npz(path, lambda why: ValidationError(f"{where}: cannot read dataset, not a readable .npz ({why})"),
                   KEYS)
    missing = sorted(set(KEYS) - raw.keys())
    if missing:
        raise ValidationError(f"{where}: not an idf dataset, missing arrays {missing}; a dataset file has {list(KEYS)}")
    if float32_only:
        require_float32(raw, ("q", "y", "d"), where)
    q, y, d, links, params = check_fields(raw, where)
    if len(q) == 0:
        raise ValidationError(f"{where}: holds no samples")
    check_limits(q, params, where, limits)
    return q, y, d, links, params


def load_dataset(
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    expect_links: Sequence[str] | None = None,
    expect_dof: int | None = None,
    name: str = "data",
    limits: tuple[Sequence[float], Sequence[float]] | None = None,
) -> Dataset:
    """Load and concatenate dataset files; check they agree (and match ``expect_*`` if given).

    Every part is checked field by field (:func:`check_fields`) and its q against the joint
    limits (:func:`check_limits`: ``limits`` if given, else the robot of the part's params)."""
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
        q, y, d, links, params = read_dataset_file(path, f"{name}[{i}] ({path})", limits)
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
