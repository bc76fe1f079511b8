"""The balanced training set of the IDF (paper, section III), and tools to read and summarize it.

Each sample is a configuration ``q`` (rad, uniform within the joint limits), a point ``y`` (m,
base frame) and the exact signed distances ``d`` (m) from ``y`` to the K links
(:mod:`idf.distances`). The set is balanced:

* ``collided_fraction`` (0.5) of the samples are "collided": ``min_k d_k < threshold`` (3 cm);
  they are split in equal parts between the K links by the closest link ``argmin_k d_k``;
* the rest have ``min_k d_k >= threshold``. Most are uniform in the workspace box
  ``[box_lower, box_upper]`` (default x, y in [-1.1, 1.1] m, z in [-0.5, 1.5] m: 2.2 x 2.2 x 2.0 m,
  which holds every point of the Panda's collision geometry over its joint limits, 0.97 m
  horizontally and z in [-0.42, 1.31] m, with at least 8 cm to spare); ``far_surface_fraction``
  (0.25) of them are drawn 3-20 cm off the surface of a random link, because uniform box points
  almost never fall in the shell just beyond the threshold where controllers act
  (``far_surface_fraction=0`` gives the paper's plain box sampling).

Near points are drawn on the surface of the wanted link (area-uniform over its collision
objects) and moved along the surface normal by an offset uniform in ``near_offset``
([-1.5, +3] cm: inside and out, covering the whole 0-3 cm band). Every candidate's exact
distances decide its class; a collided candidate fills the quota of its closest link while that
quota is open (a near point can turn out closest to a neighbour link), far candidates fill the
far share they were drawn for, the others are dropped.

Determinism: the class of every sample index is fixed by a seeded permutation of the quotas, and
chunk ``i`` (``chunk_size`` samples) is generated from its own seed (``SeedSequence(seed)``
spawn key ``(1, i)``), so the output depends on the parameters only, not on the worker count.
``q`` and ``y`` are rounded to float32 (``q`` kept within the limits) before ``d`` is computed, so
the stored triple is self-consistent.

Files (``.npz``, see :func:`load_dataset`): ``q`` (N, dof) float32 rad, ``y`` (N, 3) float32 m,
``d`` (N, K) float32 m, ``links`` (K,) str, ``params`` a JSON string of :class:`DatasetConfig`
plus ``format``, ``version``, ``links``, ``joint_names``, ``idf_version``.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from tqdm.auto import tqdm

from idf import __version__, validate
from idf.distances import ExactDistance, default_workers, worker_pool
from idf.errors import ConfigError, IdfError, ValidationError
from idf.files import save_npz
from idf.model.data import Q_LIMIT_TOL, read_dataset_file, read_npz, require_float32
from idf.robot import Robot, RobotConfig

log = logging.getLogger("idf.dataset")

FORMAT = "idf-dataset"
FORMAT_VERSION = 1
_MAX_ROUNDS = 200
# Prior share of candidates that land in the class they were drawn for (near links ~0.65-0.96,
# measured on the Panda; far ~1); each chunk refines it from its own draws.
_PRIOR_ACCEPTANCE = {"near": 0.8, "far": 0.98}


@dataclass(frozen=True)
class DatasetConfig:
    """Generation parameters (all stored in the file's ``params``).

    Attributes:
        samples: number of samples N.
        seed: base seed (non-negative integer).
        robot: robot name (``idf/robots/<name>.toml``) or config path.
        collided_fraction: fraction of samples with ``min_k d_k < threshold``.
        threshold: collision threshold (m).
        box_lower, box_upper: workspace box of the far points (m, base frame).
        near_offset: [low, high] offset (m) of near points along the outward surface normal.
        far_surface_fraction: share of the far samples drawn near the surface of a random link
            (offset uniform in ``far_surface_offset``) instead of uniform in the box, so the
            3-20 cm shell where controllers act is well covered (0 gives the box only).
        far_surface_offset: [low, high] offset (m) of those points along the surface normal.
        chunk_size: samples per chunk (the unit of parallel work, seeding and resuming).
    """

    samples: int = 3_000_000
    seed: int = 0
    robot: str = "panda"
    collided_fraction: float = 0.5
    threshold: float = 0.03
    box_lower: tuple[float, float, float] = (-1.1, -1.1, -0.5)
    box_upper: tuple[float, float, float] = (1.1, 1.1, 1.5)
    near_offset: tuple[float, float] = (-0.015, 0.03)
    far_surface_fraction: float = 0.25
    far_surface_offset: tuple[float, float] = (0.03, 0.2)
    chunk_size: int = 5000

    def __post_init__(self) -> None:
        for name in ("samples", "chunk_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValidationError(f"{name}: expected a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValidationError(f"seed: expected a non-negative integer, got {self.seed!r}")
        for name in ("collided_fraction", "far_surface_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and 0.0 <= float(v) <= 1.0):
                raise ValidationError(f"{name}: expected a value in [0, 1], got {v!r}")
        thr = self.threshold
        if not (isinstance(thr, (int, float)) and math.isfinite(thr) and thr > 0):
            raise ValidationError(f"threshold: expected a positive distance in m, got {self.threshold!r}")
        lo = validate.array(self.box_lower, "box_lower", (3,))
        hi = validate.array(self.box_upper, "box_upper", (3,))
        if np.any(lo >= hi):
            raise ValidationError(f"box_lower, box_upper: expected lower < upper per axis, got {lo} and {hi}")
        for name in ("near_offset", "far_surface_offset"):
            off = validate.array(getattr(self, name), name, (2,))
            if not off[0] < off[1]:
                raise ValidationError(f"{name}: expected [low, high] with low < high (m), got {off}")
            object.__setattr__(self, name, tuple(float(v) for v in off))
        object.__setattr__(self, "box_lower", tuple(float(v) for v in lo))
        object.__setattr__(self, "box_upper", tuple(float(v) for v in hi))
        object.__setattr__(self, "collided_fraction", float(self.collided_fraction))
        object.__setattr__(self, "far_surface_fraction", float(self.far_surface_fraction))
        object.__setattr__(self, "samples", int(self.samples))
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "chunk_size", int(self.chunk_size))

    @property
    def num_chunks(self) -> int:
        return -(-self.samples // self.chunk_size)

    def chunk_bounds(self, index: int) -> tuple[int, int]:
        start = index * self.chunk_size
        return start, min(start + self.chunk_size, self.samples)


@dataclass
class Dataset:
    """An in-memory dataset: ``q`` (N, dof) rad, ``y`` (N, 3) m, ``d`` (N, K) m (float32)."""

    q: np.ndarray
    y: np.ndarray
    d: np.ndarray
    links: tuple[str, ...]
    params: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.q)

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (.npz) atomically: a temporary file in the same folder, then a rename."""
        return save_npz(
            path,
            q=self.q.astype(np.float32),
            y=self.y.astype(np.float32),
            d=self.d.astype(np.float32),
            links=np.array(self.links),
            params=np.array(json.dumps(self.params, sort_keys=True)),
        )


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Read and check a dataset file written by :func:`write_dataset`: every field (shapes,
    float32, finite, link names, params) and q within the joint limits of its robot."""
    q, y, d, links, params = read_dataset_file(path, str(path), float32_only=True)
    if params.get("format") != FORMAT:
        raise ValidationError(f"{path}: params.format is {params.get('format')!r}, expected {FORMAT!r}")
    return Dataset(q=q, y=y, d=d, links=links, params=params)


# ------------------------------------------------------------------------------------ sampling
def class_labels(config: DatasetConfig, num_links: int) -> np.ndarray:
    """Target class of every sample index (N,) int8: link k (0..K-1) for collided samples
    closest to link k, K for far samples uniform in the box, K+1 for far samples drawn near a
    link surface. Exact quotas, seeded shuffle."""
    n_near = int(round(config.samples * config.collided_fraction))
    per_link = np.full(num_links, n_near // num_links)
    per_link[: n_near % num_links] += 1
    n_far = config.samples - n_near
    n_far_surface = int(round(n_far * config.far_surface_fraction))
    counts = np.append(per_link, [n_far - n_far_surface, n_far_surface])
    labels = np.repeat(np.arange(num_links + 2, dtype=np.int8), counts)
    rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(0,)))
    return rng.permutation(labels)


class _SurfaceSampler:
    """Area-uniform points on each link's collision surface, in the frame of their solid."""

    def __init__(self, ed: ExactDistance):
        self.links = []
        for k in range(ed.num_links):
            tris, owner = [], []
            for i, s in enumerate(ed.solids):
                if s.link == k and s.surface is not None:
                    tris.append(s.surface)
                    owner.append(np.full(len(s.surface), i))
            if not tris:
                raise ConfigError(f"link {ed.link_names[k]!r}: no triangle surface to sample near points on")
            tri = np.concatenate(tris)
            cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            area = 0.5 * np.linalg.norm(cross, axis=1)
            normal = cross / np.maximum(2 * area, 1e-300)[:, None]
            self.links.append((tri, np.concatenate(owner), np.cumsum(area) / area.sum(), normal))

    def sample(self, k: int, offset: np.ndarray, rng: np.random.Generator):
        """Points on link ``k``'s surface moved by ``offset`` (n,) m along the outward normal:
        (solid index (n,), point in that solid's frame (n, 3))."""
        tri, owner, cdf, normal = self.links[k]
        n = len(offset)
        t = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(cdf) - 1)
        u, v = rng.random((2, n))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        a = tri[t]
        p = a[:, 0] + u[:, None] * (a[:, 1] - a[:, 0]) + v[:, None] * (a[:, 2] - a[:, 0])
        return owner[t], p + normal[t] * offset[:, None]


def _float32_within(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``q`` rounded to float32 and kept inside [lower, upper] after the rounding."""
    lo, hi = lower.astype(np.float32), upper.astype(np.float32)
    lo = np.where(lo < lower, np.nextafter(lo, np.float32(np.inf)), lo)
    hi = np.where(hi > upper, np.nextafter(hi, np.float32(-np.inf)), hi)
    return np.clip(q.astype(np.float32), lo, hi)


class ChunkGenerator:
    """Generates the chunks of one :class:`DatasetConfig` (one instance per process)."""

    def __init__(self, config: DatasetConfig, robot: Robot | None = None):
        self.config = config
        self.ed = ExactDistance(robot if robot is not None else config.robot, check_limits=False)
        self.robot = self.ed.robot
        self.sampler = _SurfaceSampler(self.ed)
        self.lower, self.upper = self.robot.lower, self.robot.upper

    def _candidates(self, kinds: np.ndarray, rng: np.random.Generator):
        """Candidates of the given kinds (k < K: near link k; K: uniform in the box; K+1: near
        the surface of a random link, beyond the threshold) → q32, y32, d (float64)."""
        c, K = self.config, self.ed.num_links
        n = len(kinds)
        q = rng.uniform(self.lower, self.upper, (n, self.robot.dof))
        q32 = _float32_within(q, self.lower, self.upper)
        H = self.ed.placements(q32.astype(np.float64))
        y = np.empty((n, 3))
        box = kinds == K
        y[box] = rng.uniform(c.box_lower, c.box_upper, size=(int(box.sum()), 3))
        shell = np.flatnonzero(kinds == K + 1)
        link = kinds.copy()
        link[shell] = rng.integers(0, K, size=shell.size)
        offset = np.empty(n)
        offset[kinds < K] = rng.uniform(*c.near_offset, size=int(np.sum(kinds < K)))
        offset[shell] = rng.uniform(*c.far_surface_offset, size=shell.size)
        for k in range(K):
            idx = np.flatnonzero((link == k) & ~box)
            if idx.size:
                solid, p = self.sampler.sample(k, offset[idx], rng)
                Hs = H[idx, solid]
                y[idx] = np.einsum("nij,nj->ni", Hs[:, :3, :3], p) + Hs[:, :3, 3]
        y32 = y.astype(np.float32)
        return q32, y32, self.ed.at_placements(H, y32.astype(np.float64))

    def chunk(self, index: int, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples of chunk ``index`` whose target classes are ``labels`` (n,) →
        q (n, dof), y (n, 3), d (n, K), float32."""
        c, K = self.config, self.ed.num_links
        rng = np.random.default_rng(np.random.SeedSequence(c.seed, spawn_key=(1, int(index))))
        n = len(labels)
        q = np.empty((n, self.robot.dof), np.float32)
        y = np.empty((n, 3), np.float32)
        d = np.empty((n, K), np.float32)
        slots = [np.flatnonzero(labels == k) for k in range(K + 2)]
        filled = np.zeros(K + 2, dtype=int)
        prior = np.array([_PRIOR_ACCEPTANCE["near"]] * K + [_PRIOR_ACCEPTANCE["far"]] * 2)
        drawn, landed = np.full(K + 2, 20.0), 20.0 * prior  # acceptance estimate landed / drawn
        for _ in range(_MAX_ROUNDS):
            missing = np.array([len(s) for s in slots]) - filled
            if not missing.any():
                return q, y, d
            rate = np.clip(landed / drawn, 0.02, 1.0)
            want = np.where(missing > 0, np.ceil(missing / rate * 1.03).astype(int) + 1, 0)
            kinds = np.repeat(np.arange(K + 2), want)
            qc, yc, dc = self._candidates(kinds, rng)
            m = dc.min(axis=1)
            # Collided candidates count for their closest link whatever their kind; far ones
            # only for the far share (box or surface shell) they were drawn for (-1: dropped).
            cls = np.where(m < c.threshold, dc.argmin(axis=1), np.where(kinds >= K, kinds, -1))
            drawn += want
            landed += np.bincount(cls[cls >= 0], minlength=K + 2)
            for k in np.flatnonzero(missing):
                take = np.flatnonzero(cls == k)[: missing[k]]
                at = slots[k][filled[k] : filled[k] + len(take)]
                q[at], y[at], d[at] = qc[take], yc[take], dc[take]
                filled[k] += len(take)
        names = list(self.ed.link_names) + ["far (box)", "far (surface shell)"]
        short = {names[k]: int(v) for k, v in enumerate(missing) if v}
        raise IdfError(
            f"chunk {index}: quotas still short after {_MAX_ROUNDS} rounds of candidates {short}; "
            f"the geometry or near_offset/box makes some class (almost) impossible"
        )


# ------------------------------------------------------------------------------------ running
_GEN: ChunkGenerator | None = None


def _init_chunk_worker(config: DatasetConfig) -> None:
    global _GEN
    _GEN = ChunkGenerator(config)


def _chunk_task(args: tuple[int, np.ndarray]) -> tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    assert _GEN is not None
    index, labels = args
    return index, _GEN.chunk(index, labels)


def dataset_params(config: DatasetConfig, robot: Robot) -> dict[str, Any]:
    """The ``params`` entry of a file: the config plus format, version and robot description."""
    params = asdict(config) | {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "idf_version": __version__,
        "links": list(robot.link_names),
        "joint_names": list(robot.joint_names),
        "joint_lower": robot.lower.tolist(),
        "joint_upper": robot.upper.tolist(),
    }
    return json.loads(json.dumps(params))  # JSON types (lists, not tuples): compares with files


def _run_chunks(
    config: DatasetConfig,
    todo: list[int],
    labels: np.ndarray,
    workers: int,
    robot: Robot | None,
) -> Iterator[tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    tasks = [(i, labels[slice(*config.chunk_bounds(i))]) for i in todo]
    workers = min(workers, max(1, len(tasks)))
    if workers == 1:
        gen = ChunkGenerator(config, robot)
        for i, lab in tasks:
            yield i, gen.chunk(i, lab)
        return
    with worker_pool(workers, _init_chunk_worker, (config,)) as pool:
        yield from pool.imap_unordered(_chunk_task, tasks)


def _check_workers(workers: int | None) -> int:
    workers = default_workers() if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValidationError(f"workers: expected a positive integer, got {workers!r}")
    return workers


def generate_dataset(config: DatasetConfig, workers: int | None = None, progress: bool = False) -> Dataset:
    """Generate the dataset of ``config`` in memory (see :func:`write_dataset` for files)."""
    return _generate(config, workers, progress, parts=None)


def write_dataset(
    config: DatasetConfig,
    out: str | os.PathLike,
    workers: int | None = None,
    progress: bool = True,
    resume: bool = True,
) -> Path:
    """Generate the dataset of ``config`` into ``out`` (.npz), safe to interrupt.

    Finished chunks go to ``<out>.parts/`` as they complete; the final file is written to a
    temporary name and renamed, then the parts folder is removed. With ``resume`` (default) a
    parts folder left by an interrupted run with the same parameters is reused; one made with
    other parameters is an error (``resume=False`` discards it); a corrupt chunk in it is
    regenerated, with a warning. The output paths are checked before any work.
    """
    out = Path(out)
    if out.suffix != ".npz":
        raise ValidationError(f"out: expected a path ending in .npz, got {str(out)!r}")
    validate.output_path(out, "out", make_folder=True)
    parts = parts_folder(out)
    check_parts_folder(parts, "out")
    ds = _generate(config, workers, progress, parts=(parts, resume))
    ds.save(out)
    for f in [*parts.glob("chunk-*.npz"), *parts.glob("chunk-*.npz.tmp"), parts / "params.json"]:
        f.unlink(missing_ok=True)
    if not any(parts.iterdir()):  # never remove files this module did not write
        parts.rmdir()
    return out


def parts_folder(out: str | os.PathLike) -> Path:
    """Where :func:`write_dataset` keeps the finished chunks of ``out`` until it is complete."""
    out = Path(out)
    return out.with_name(out.stem + ".parts")


def check_parts_folder(folder: Path, flag: str) -> None:
    """Raise ConfigError unless the parts folder can be created, or exists as a writable folder."""
    if folder.exists() and not folder.is_dir():
        raise ConfigError(
            f"{flag}: {str(folder)!r} (the folder of partial results) exists and is not a directory; "
            f"move or delete it"
        )
    validate.writable_folder(folder, flag)


def _generate(
    config: DatasetConfig, workers: int | None, progress: bool, parts: tuple[Path, bool] | None
) -> Dataset:
    workers = _check_workers(workers)
    robot = Robot(RobotConfig.named(config.robot))
    params = dataset_params(config, robot)
    labels = class_labels(config, robot.num_links)
    n, K = config.samples, robot.num_links
    q = np.empty((n, robot.dof), np.float32)
    y = np.empty((n, 3), np.float32)
    d = np.empty((n, K), np.float32)
    done: set[int] = set()
    folder = None
    if parts is not None:
        folder, resume = parts
        done = _open_parts(folder, params, resume, config, (q, y, d), (robot.lower, robot.upper))
    todo = [i for i in range(config.num_chunks) if i not in done]
    bar = tqdm(
        total=n,
        initial=sum(e - s for s, e in map(config.chunk_bounds, done)),
        unit="sample",
        unit_scale=True,
        desc=f"idf-data {Path(folder).stem if folder else 'dataset'}",
        disable=not progress,
        smoothing=0.05,
    )
    with bar:
        for i, (qc, yc, dc) in _run_chunks(config, todo, labels, workers, robot):
            s, e = config.chunk_bounds(i)
            q[s:e], y[s:e], d[s:e] = qc, yc, dc
            if folder is not None:
                save_npz(folder / f"chunk-{i:06d}.npz", q=qc, y=yc, d=dc)
            bar.update(e - s)
    return Dataset(q=q, y=y, d=d, links=robot.link_names, params=params)


def _read_parts_params(meta: Path) -> dict:
    """The parameters an earlier run left in its parts folder (``params.json``, a JSON object)."""
    try:
        old = json.loads(meta.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{meta}: unreadable record of an earlier run's parameters ({exc}); delete its folder "
                          f"{meta.parent} or rerun with --fresh") from None
    if not isinstance(old, dict):
        raise ConfigError(f"{meta}: expected the JSON object of an earlier run's parameters, got "
                          f"{type(old).__name__}; delete its folder {meta.parent} or rerun with --fresh")
    return old


def _open_parts(
    folder: Path,
    params: dict[str, Any],
    resume: bool,
    config: DatasetConfig,
    arrays: tuple[np.ndarray, ...],
    limits: tuple[np.ndarray, np.ndarray],
) -> set[int]:
    """Prepare the parts folder; load the chunks finished by an earlier run into ``arrays``.

    A chunk file that is torn, foreign or fails a check (:func:`_read_chunk`) is deleted, with a
    warning, and regenerated: chunk ``i`` depends only on the seed, so the output is the same."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = folder / "params.json"
    old = _read_parts_params(meta) if meta.exists() and resume else None  # (--fresh: whatever it holds)
    if old is not None and old != params:
        if resume:
            keys = sorted(k for k in params.keys() | old.keys() if old.get(k) != params.get(k))
            diff = {k: (old.get(k), params.get(k)) for k in keys}
            raise ConfigError(
                f"{folder}: partial results of a run with other parameters {diff} (old, new); "
                f"rerun with the same parameters to resume, or discard them (--fresh / resume=False)"
            )
    if not resume or old != params:
        for f in folder.glob("chunk-*.npz"):
            f.unlink()
    tmp = meta.with_suffix(".json.tmp")  # atomically: a kill mid-write leaves the old one or the new
    tmp.write_text(json.dumps(params, sort_keys=True))
    os.replace(tmp, meta)
    done = set()
    for f in sorted(folder.glob("chunk-*.npz")):
        try:
            i = _chunk_index(f, config)
            s, e = config.chunk_bounds(i)
            parts = _read_chunk(f, [(e - s,) + a.shape[1:] for a in arrays], limits)
        except ValidationError as exc:
            log.warning("idf-data: %s: bad chunk file (%s); deleted, it is regenerated", f, exc)
            f.unlink()
            continue
        for a, p in zip(arrays, parts):
            a[s:e] = p
        done.add(i)
    return done


def _chunk_index(path: Path, config: DatasetConfig) -> int:
    """``i`` of ``chunk-<i:06d>.npz``, one of the chunks of ``config``."""
    stem = path.name[len("chunk-") : -len(".npz")]
    if not (len(stem) == 6 and stem.isdigit() and int(stem) < config.num_chunks):
        raise ValidationError(f"not one of chunk-000000.npz .. chunk-{config.num_chunks - 1:06d}.npz of this run")
    return int(stem)


def _read_chunk(
    path: Path, shapes: list[tuple[int, ...]], limits: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, y, d of a chunk file: float32 arrays of ``shapes``, finite, q within ``limits``."""
    raw = read_npz(path, ValidationError, ("q", "y", "d"))
    out = []
    missing = sorted({"q", "y", "d"} - raw.keys())
    if missing:
        raise ValidationError(f"no arrays {missing}; a chunk has q, y, d")
    require_float32(raw, ("q", "y", "d"), "chunk")
    for key, shape in zip(("q", "y", "d"), shapes):
        out.append(validate.array(raw[key], key, shape, np.float32))
    validate.within_limits(out[0], *limits, name="q", tol=Q_LIMIT_TOL)
    q, y, d = out
    return q, y, d


# ------------------------------------------------------------------------------------ summary
def _histogram(values: np.ndarray, edges: np.ndarray) -> dict[str, list]:
    return {"edges": edges.tolist(), "counts": np.histogram(values, edges)[0].tolist()}


def summarize_dataset(ds: Dataset) -> dict[str, Any]:
    """Counts per class and link, distance statistics and histograms (JSON-able)."""
    thr = float(ds.params.get("threshold", DatasetConfig.threshold))
    n = len(ds)
    d = ds.d.astype(np.float64)
    m = d.min(axis=1) if n else np.zeros(0)
    closest = d.argmin(axis=1) if n else np.zeros(0, int)
    collided = m < thr
    lowest = min(-0.04, math.floor(float(m.min()) / 0.005) * 0.005) if n else -0.04
    near_edges = np.round(np.arange(lowest, thr + 1e-9, 0.005), 6) + 0.0  # no -0.0
    far_edges = np.array([thr, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2])
    per_link = np.bincount(closest[collided], minlength=len(ds.links))
    lower = np.array(ds.params.get("joint_lower", [-np.inf] * ds.q.shape[1]))
    upper = np.array(ds.params.get("joint_upper", [np.inf] * ds.q.shape[1]))
    return {
        "samples": n,
        "links": list(ds.links),
        "collided": int(collided.sum()),
        "collided_fraction": float(collided.mean()) if n else 0.0,
        "far": int((~collided).sum()),
        "inside": int((m < 0).sum()),
        "closest_link_collided": dict(zip(ds.links, per_link.tolist())),
        "closest_link_collided_fraction_of_all": dict(
            zip(ds.links, (per_link / max(n, 1)).round(5).tolist())
        ),
        "min_distance": {
            "min": float(m.min()) if n else None,
            "max": float(m.max()) if n else None,
            "mean": float(m.mean()) if n else None,
            "near_histogram": _histogram(m, near_edges),
            "far_histogram": _histogram(m, far_edges),
        },
        "per_link_distance": {
            name: {"min": float(d[:, k].min()), "mean": float(d[:, k].mean()), "max": float(d[:, k].max())}
            for k, name in enumerate(ds.links)
        }
        if n
        else {},
        "y_bounds": {"lower": ds.y.min(axis=0).tolist(), "upper": ds.y.max(axis=0).tolist()} if n else None,
        "q_within_limits": bool(np.all((ds.q >= lower) & (ds.q <= upper))),
        "params": ds.params,
    }


def plot_dataset(ds: Dataset, path: str | os.PathLike, max_points: int = 20000) -> Path:
    """PNG overview: min-distance histograms, closest-link counts and an x-z scatter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    thr = float(ds.params.get("threshold", DatasetConfig.threshold))
    d = ds.d.astype(np.float64)
    m = d.min(axis=1)
    collided = m < thr
    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    ax[0, 0].hist(m[collided] * 100, bins=np.arange(-4.0, thr * 100 + 0.01, 0.1), color="tab:red")
    ax[0, 0].set(title=f"collided half: min_k d_k (N={collided.sum()})", xlabel="cm", ylabel="samples")
    ax[0, 1].hist(m[~collided], bins=100, color="tab:blue", log=True)
    ax[0, 1].set(title=f"far half: min_k d_k (N={(~collided).sum()})", xlabel="m", ylabel="samples")
    counts = np.bincount(d[collided].argmin(axis=1), minlength=len(ds.links))
    ax[1, 0].bar(ds.links, counts, color="tab:red")
    ax[1, 0].axhline(collided.sum() / len(ds.links), color="k", ls="--", label="equal share")
    ax[1, 0].set(title="collided samples by closest link", ylabel="samples")
    ax[1, 0].legend()
    sel = np.random.default_rng(0).permutation(len(ds))[:max_points]
    ax[1, 1].scatter(ds.y[sel, 0], ds.y[sel, 2], s=1, c=np.where(collided[sel], "tab:red", "tab:blue"))
    ax[1, 1].set(title="points y (x-z, base frame): red collided, blue far", xlabel="x (m)", ylabel="z (m)")
    ax[1, 1].set_aspect("equal")
    robot, seed = ds.params.get("robot", "?"), ds.params.get("seed", "?")
    fig.suptitle(f"idf dataset: {len(ds)} samples, robot {robot}, seed {seed}")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path

