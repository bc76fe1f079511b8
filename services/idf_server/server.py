"""The IDF server: a model on a device (:class:`~services.idf_server.engine.IdfEngine`) answering the
protocol's distance queries over Zenoh.

Wiring only: decoding, validation of the wire format, error replies, status and liveliness come
from :mod:`protocol.server`; the numbers come from the engine. What this module adds:

* joint-limit validation at the boundary (the model is only trained within the limits);
* dynamic batching: up to ``max_batch`` queued queries (by default those that queued up while the
  previous launch ran; ``batch_wait_s`` > 0 also waits that long after the first) are grouped
  into as few engine launches as possible — ``pairs`` queries with the same options are
  concatenated; ``min`` and ``grid`` queries that share the same points and radii are concatenated
  along the configurations; small ``grid`` queries, small ``min`` queries with gradients where the
  engine runs them dense, and small distances-only ``min`` queries over different point sets are
  expanded to pairs and run as one ``pairs`` launch (reduced on the host); the rest run one after
  another;
* long queries and deadlines: a query costing more than ``slice_evaluations`` runs in slices
  along its configurations (rows). The server answers it in steps (:class:`protocol.server.Continued`):
  queries that arrive meanwhile are served between its slices, so a controller's small query waits
  one slice, not the whole point-cloud query. A query that states ``timeout_s`` (its client's wait)
  stops with TIMEOUT once that passed (its client gave up) rather than hold the server; a batch
  checks each query's deadline before its launch, and :mod:`protocol.server` answers a query that
  expired in the queue;
* engine warm-up (kernel compilation) before the server reports ready.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from idf.errors import ConfigError, ValidationError
from idf.model.weights import IdfWeights, load_weights
from idf.robot import load_robot
from protocol.keys import Keys
from protocol.errors import RequestTimeoutError
from protocol.limits import DEFAULT_LIMITS
from protocol.liveliness import live
from protocol.messages import DistanceQuery, QueryMode
from protocol.server import Continued, DistanceAnswer, DistanceService, ServerInfo, serve_distance
from services.idf_server.engine import IdfEngine

log = logging.getLogger("idf.server")

DEFAULT_MODEL = Path(__file__).parent / "models" / "panda.npz"
ID_CHECK_TIMEOUT_S = 0.5  # s the start waits for the liveliness tokens of servers of the same id


@dataclass(frozen=True)
class ServerConfig:
    """Options of one server process."""

    model: str = str(DEFAULT_MODEL)  # weights file (.npz, idf-mlp format)
    device: str = "auto"  # "auto" (first CUDA device, else CPU) | "cpu" | "cuda" | "cuda:N"
    precision: str = "auto"  # engine precision, see IdfEngine ("auto": fp16x3 on CUDA, fp32 on the CPU)
    namespace: str = "idf"
    server_id: str = ""  # default: <host>-<pid>
    max_batch: int = 64  # queries coalesced into one launch at most
    # After the first query, wait at most this long for more (s). 0: no added latency; queries that
    # arrive while a launch runs still form the next batch (batching grows with the load).
    batch_wait_s: float = 0.0
    queue_size: int = 256  # queued queries before new ones get UNAVAILABLE
    q_tolerance: float = 0.02  # rad beyond the joint limits still accepted (extrapolation)
    warmup: bool = True  # compile and run every kernel variant before reporting ready
    # After each query, poll for the next one this long (s) before blocking: keeps the core awake
    # for latency-critical clients at the cost of a busy core while they query (0: off).
    spin_s: float = 0.0
    # A query of more evaluations than this runs in slices of about this many, other queries
    # served between them and its deadline checked (None: by device, SLICE_EVALUATIONS; 0: never)
    slice_evaluations: int | None = None

    def __post_init__(self) -> None:
        if self.slice_evaluations is not None:
            _check_slice_evaluations(self.slice_evaluations)
        if self.max_batch < 1:
            raise ConfigError(f"max_batch: expected ≥ 1, got {self.max_batch}")
        if self.queue_size < 1:  # (0 used to become 1 silently)
            raise ConfigError(f"queue_size: expected ≥ 1 queued queries, got {self.queue_size}")
        if not (0.0 <= self.batch_wait_s <= 1.0):
            raise ConfigError(f"batch_wait_s: expected in [0, 1] s, got {self.batch_wait_s}")
        if not (0.0 <= self.spin_s <= 1.0):
            raise ConfigError(f"spin_s: expected in [0, 1] s, got {self.spin_s}")
        if not (isinstance(self.q_tolerance, (int, float)) and 0 <= self.q_tolerance <= 1.0) \
                or isinstance(self.q_tolerance, bool):  # NaN or inf would turn the limit check off
            raise ConfigError(f"q_tolerance: expected a value in [0, 1] rad, got {self.q_tolerance!r}")

    def resolved_server_id(self) -> str:
        return self.server_id or f"{socket.gethostname()}-{os.getpid()}"


# Evaluations per slice of a long query, by device kind — how long a small query may wait behind
# it: ~0.15 s of min + gradients on a 2-core CPU (18 µs each), ~35 ms of fp16x3 pairs + gradients
# on an H200 (a million of them is already a full GPU)
SLICE_EVALUATIONS = {"cpu": 1 << 13, "cuda": 1 << 20}


def _check_slice_evaluations(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"slice_evaluations: expected an integer ≥ 0 (0: never slice), got {value!r}")
    return value


class DistanceHandler:
    """Turns decoded :class:`DistanceQuery` objects into engine launches (transport-free, testable).

    Deadlines are ``time.monotonic()`` seconds (``math.inf``: none); ``slice_evaluations`` None
    takes :data:`SLICE_EVALUATIONS` for the engine's device, 0 never slices."""

    def __init__(self, engine: IdfEngine, lower: np.ndarray, upper: np.ndarray, q_tolerance: float = 0.02,
                 slice_evaluations: int | None = None):
        self.engine = engine
        if not 0.0 <= q_tolerance <= 1.0:  # (NaN fails this too)
            raise ConfigError(f"q_tolerance: expected a value in [0, 1] rad, got {q_tolerance!r}")
        if slice_evaluations is None:
            slice_evaluations = SLICE_EVALUATIONS["cuda" if str(engine.device).startswith("cuda") else "cpu"]
        self.slice_evaluations = _check_slice_evaluations(slice_evaluations)
        self.lower = np.asarray(lower, np.float64) - q_tolerance
        self.upper = np.asarray(upper, np.float64) + q_tolerance
        # float32 states are compared with float32 limits rounded outwards (no float64 upcast of
        # the whole batch: 0.17 against 0.30 ms for MPPI's 15 000 states on this box's CPU): they
        # never reject a state the float64 limits accept, and accept at most one ulp more
        lo32, hi32 = self.lower.astype(np.float32), self.upper.astype(np.float32)
        self._limits32 = (np.where(lo32 > self.lower, np.nextafter(lo32, np.float32(-np.inf)), lo32),
                          np.where(hi32 < self.upper, np.nextafter(hi32, np.float32(np.inf)), hi32))
        self.launches = 0

    # ---------------------------------------------------------------- one query
    def _check(self, dq: DistanceQuery) -> None:
        q = dq.q
        lower, upper = self._limits32 if q.dtype == np.float32 else (self.lower, self.upper)
        bad = (q < lower) | (q > upper)
        if bad.any():  # (the method, not np.any: no Python-level dispatch on every query)
            b, j = (int(v) for v in np.argwhere(bad)[0])
            raise ValidationError(
                f"q[{b}, {j}] = {q[b, j]:.6g} rad is outside joint {j}'s limits "
                f"[{self.lower[j]:.6g}, {self.upper[j]:.6g}] rad (limits ± tolerance); the model is only "
                f"valid within them"
            )
        if dq.links and max(dq.links) >= self.engine.n_links:
            raise ValidationError(f"links: index {max(dq.links)} out of range; the model has {self.engine.n_links} links")

    def __call__(self, dq: DistanceQuery, deadline: float = math.inf) -> DistanceAnswer:
        """The answer to one query (in slices, checking ``deadline`` between them, if it is long)."""
        answer = self.serve(dq, deadline)
        return _drive(answer.steps) if isinstance(answer, Continued) else answer

    def serve(self, dq: DistanceQuery, deadline: float = math.inf) -> DistanceAnswer | Continued:
        """:meth:`__call__` for :mod:`protocol.server`: a long query is answered in steps."""
        self._check(dq)
        if self._sliced(dq):
            return Continued(self._slices(dq, deadline))
        return self._answer(dq)

    # ---------------------------------------------------------------- long queries, deadlines
    def _sliced(self, dq: DistanceQuery) -> bool:
        """Whether ``dq`` runs in slices: it costs more than one."""
        return 0 < self.slice_evaluations < dq.evaluations

    @staticmethod
    def _expired(dq: DistanceQuery, deadline: float, done: str = "") -> RequestTimeoutError | None:
        if time.monotonic() < deadline:
            return None
        return RequestTimeoutError(f"request {dq.request_id}: its timeout_s {dq.timeout_s:g} s passed{done}; "
                                   "not computed further (its client no longer waits)", dq.request_id)

    def _slices(self, dq: DistanceQuery, deadline: float) -> Iterator[None]:
        """``dq`` in slices of at most ``slice_evaluations`` evaluations, one per ``next``, the
        deadline checked before each; returns the answer. Slices cut the rows (configurations; and
        points for pairs) and, when one row costs more than a slice (P > slice_evaluations), the
        points of grid and min queries too: grid slices are concatenated along P, min slices
        merged (the lower distance wins, the earlier slice on ties as in one launch; argmin
        offset by the slice's first point), so the answer is the whole query's."""
        pairs = dq.mode is QueryMode.PAIRS
        per_row = 1 if pairs else dq.n_points
        rows = max(1, self.slice_evaluations // per_row)
        cols = per_row if pairs or per_row <= self.slice_evaluations else self.slice_evaluations
        parts: list[DistanceAnswer] = []
        done = 0
        for r0 in range(0, dq.batch, rows):
            r1 = min(dq.batch, r0 + rows)
            q = dq.q[r0:r1]
            if pairs:
                pieces = [(dq.points[r0:r1], None if dq.radii is None else dq.radii[r0:r1], 0)]
            else:
                pieces = [(dq.points[c0:c0 + cols], None if dq.radii is None else dq.radii[c0:c0 + cols], c0)
                          for c0 in range(0, dq.n_points, cols)]
            row: list[tuple[DistanceAnswer, int]] = []
            for points, radii, c0 in pieces:
                if (exc := self._expired(dq, deadline, f" after {done} of its {dq.evaluations} evaluations")) is not None:
                    raise exc
                row.append((self._run(dq.mode, q, points, radii, dq.gradients, dq.links, dq.omit_argmin), c0))
                done += len(q) * (1 if pairs else len(points))
                yield
            parts.append(row[0][0] if len(row) == 1 else _join_points(dq.mode, row))
        return _concat(parts, axis=0)

    def _answer(self, dq: DistanceQuery) -> DistanceAnswer:
        """One checked query, one launch."""
        return self._run(dq.mode, dq.q, dq.points, dq.radii, dq.gradients, dq.links, dq.omit_argmin)

    def _run(self, mode, q, points, radii, gradients, links, omit_argmin: bool = False) -> DistanceAnswer:
        links = list(links) or None
        self.launches += 1
        if mode is QueryMode.PAIRS:
            d, g = self.engine.pairs(q, points, radii, gradients=gradients, links=links)
            return DistanceAnswer(d, g)
        if mode is QueryMode.GRID:
            d, g = self.engine.grid(q, points, radii, gradients=gradients, links=links)
            return DistanceAnswer(d, g)
        d, a, g = self.engine.min(q, points, radii, gradients=gradients, links=links, argmin=not omit_argmin)
        return DistanceAnswer(d, g, a)

    # ---------------------------------------------------------------- a batch
    def _group_key(self, dq: DistanceQuery) -> tuple:
        """Queries with the same key run in one launch: ``pairs`` queries concatenated; small
        ``grid`` queries and small-P ``min`` queries (the usual controller query: a few spheres)
        expanded to pairs whatever their points ("dense"); other ``min``/``grid`` queries when they
        share the same points and radii."""
        base = (dq.gradients, tuple(dq.links))
        if dq.mode is QueryMode.PAIRS:
            return ("pairs",) + base
        small = dq.evaluations <= DENSE_FUSION_MAX_PAIRS
        K = len(dq.links) or self.engine.n_links
        if small and (dq.mode is QueryMode.GRID or self.engine.min_runs_dense(dq.batch, dq.n_points, K, dq.gradients)):
            return ("dense",) + base
        radii = b"" if dq.radii is None or not np.any(dq.radii) else dq.radii.tobytes()
        return (dq.mode,) + base + (dq.points.shape, dq.points.tobytes(), radii)

    def batch(self, queries: Sequence[DistanceQuery],
              deadlines: Sequence[float] | None = None) -> list[DistanceAnswer | BaseException]:
        """One answer (or the exception) per query, in order, with compatible queries fused.
        A query whose deadline passes before its launch gets a RequestTimeoutError; one that runs
        in slices (see :meth:`__call__`) runs alone."""
        return [_drive_or_error(a.steps) if isinstance(a, Continued) else a for a in self.serve_batch(queries, deadlines)]

    def serve_batch(self, queries: Sequence[DistanceQuery],
                    deadlines: Sequence[float] | None = None) -> list[DistanceAnswer | Continued | BaseException]:
        """:meth:`batch` for :mod:`protocol.server`: long queries are answered in steps."""
        deadlines = [math.inf] * len(queries) if deadlines is None else list(deadlines)
        if len(deadlines) != len(queries):
            raise ValueError(f"batch: {len(deadlines)} deadlines for {len(queries)} queries")
        out: list[DistanceAnswer | BaseException | None] = [None] * len(queries)
        groups: dict[tuple, list[int]] = {}
        solo: list[int] = []
        for i, dq in enumerate(queries):
            try:
                self._check(dq)
            except Exception as exc:  # noqa: BLE001 - this query alone fails
                out[i] = exc
                continue
            if self._sliced(dq):
                solo.append(i)
            else:
                groups.setdefault(self._group_key(dq), []).append(i)
        self._merge_point_sets(queries, groups)
        chunks = []
        for key, members in groups.items():  # fused launches stay within the engine's max_pairs
            dense = key[0] == "dense"
            chunk, pairs = [], 0
            for i in members:
                n = queries[i].evaluations
                if chunk and pairs + n > self.engine.config.max_pairs:
                    chunks.append((dense, chunk))
                    chunk, pairs = [], 0
                chunk.append(i)
                pairs += n
            chunks.append((dense, chunk))
        for dense, members in chunks:
            pending = []
            for i in members:  # (a long launch before this one may have used up their time)
                if (exc := self._expired(queries[i], deadlines[i], " before its launch")) is not None:
                    out[i] = exc
                else:
                    pending.append(i)
            if not pending:
                continue
            members = pending
            try:
                answers = self._fused([queries[i] for i in members], dense)
            except Exception as exc:  # noqa: BLE001 - the fused launch failed: retry one by one
                log.warning("fused launch of %d queries failed (%s); running them separately", len(members), exc)
                answers = []
                for i in members:
                    if (exc := self._expired(queries[i], deadlines[i], " before its launch")) is not None:
                        answers.append(exc)
                        continue
                    try:
                        answers.append(self.serve(queries[i], deadlines[i]))
                    except Exception as e:  # noqa: BLE001
                        answers.append(e)
            for i, a in zip(members, answers):
                out[i] = a
        for i in solo:
            out[i] = Continued(self._slices(queries[i], deadlines[i]))
        return out  # type: ignore[return-value]

    @staticmethod
    def _merge_point_sets(queries: Sequence[DistanceQuery], groups: dict[tuple, list[int]]) -> None:
        """Small ``min`` queries without gradients over different point sets (MPPI's queries for
        its predicted obstacle times, several controllers' rollouts) join one dense launch: min mode
        evaluates every (configuration, point) pair too, so the expansion costs only the host
        reduction, against a launch per point set. Queries sharing their points stay one min launch
        when no other point set is in the batch."""
        by_base: dict[tuple, list[tuple]] = {}
        for key, members in groups.items():  # keys: (mode, gradients, links, …) (_group_key)
            if key[0] is QueryMode.MIN and not key[1] and all(
                queries[i].evaluations <= DENSE_FUSION_MAX_PAIRS for i in members
            ):
                by_base.setdefault(key[1:3], []).append(key)
        for base, keys in by_base.items():
            dense = ("dense",) + base
            if len(keys) + (dense in groups) < 2:
                continue
            merged = groups.setdefault(dense, [])
            for key in keys:
                merged.extend(groups.pop(key))
            merged.sort()

    def _fused(self, qs: list[DistanceQuery], dense: bool) -> list[DistanceAnswer]:
        """One launch for the queries of a group (``dense``: the "dense" group, expanded to pairs)."""
        if len(qs) == 1:  # already checked by batch()
            return [self._answer(qs[0])]
        first = qs[0]
        if dense:
            return self._fused_dense(qs)
        sizes = [len(dq.q) for dq in qs]
        cut = np.cumsum(sizes)[:-1]
        q = np.concatenate([dq.q for dq in qs])
        if first.mode is QueryMode.PAIRS:
            points = np.concatenate([dq.points for dq in qs])
            radii = None
            if any(dq.radii is not None for dq in qs):
                radii = np.concatenate([dq.radii if dq.radii is not None else np.zeros(len(dq.points)) for dq in qs])
        else:
            points, radii = first.points, first.radii
        ans = self._run(first.mode, q, points, radii, first.gradients, first.links, all(dq.omit_argmin for dq in qs))
        split = lambda a: [None] * len(qs) if a is None else np.split(a, cut)  # noqa: E731
        return [DistanceAnswer(d, g, a) for d, g, a in zip(split(ans.distances), split(ans.gradients), split(ans.argmin))]

    def _fused_dense(self, qs: list[DistanceQuery]) -> list[DistanceAnswer]:
        """Grid / small min queries with different points: every (configuration, point) pair of
        every query in one ``pairs`` launch, then each query's block reshaped (and reduced for min)."""
        first = qs[0]
        q = np.concatenate([np.repeat(dq.q, dq.n_points, axis=0) for dq in qs])
        y = np.concatenate([np.tile(dq.points, (dq.batch, 1)) for dq in qs])
        r = np.concatenate([np.tile(dq.radii if dq.radii is not None else np.zeros(dq.n_points), dq.batch) for dq in qs])
        ans = self._run(QueryMode.PAIRS, q, y, r, first.gradients, first.links)
        cut = np.cumsum([dq.evaluations for dq in qs])[:-1]
        gs = [None] * len(qs) if ans.gradients is None else np.split(ans.gradients, cut)
        out = []
        for dq, d, g in zip(qs, np.split(ans.distances, cut), gs):
            d = d.reshape(dq.batch, dq.n_points, -1)
            g = None if g is None else g.reshape(dq.batch, dq.n_points, *g.shape[1:])
            out.append(DistanceAnswer(d, g) if dq.mode is QueryMode.GRID else _reduce_min(d, g, dq.omit_argmin))
        return out


DENSE_FUSION_MAX_PAIRS = 1 << 16  # larger grid/min queries are not expanded to pairs for fusing


def _concat(parts: list[DistanceAnswer], axis: int) -> DistanceAnswer:
    """The answers of consecutive slices as one: each field concatenated along ``axis``."""
    cat = lambda name: None if getattr(parts[0], name) is None else np.concatenate(  # noqa: E731
        [getattr(a, name) for a in parts], axis=axis)
    return DistanceAnswer(cat("distances"), cat("gradients"), cat("argmin"))


def _join_points(mode: QueryMode, row: list[tuple[DistanceAnswer, int]]) -> DistanceAnswer:
    """One row slice's answer from its point slices ``(answer, first point)``, in point order:
    grid concatenated along P; min merged, the lower distance winning (the earlier on ties)."""
    if mode is QueryMode.GRID:
        return _concat([a for a, _ in row], axis=1)
    first = row[0][0]
    d = first.distances.copy()
    g = None if first.gradients is None else first.gradients.copy()
    a = None if first.argmin is None else first.argmin.copy()
    for ans, c0 in row[1:]:
        better = ans.distances < d  # (B, K)
        d[better] = ans.distances[better]
        if g is not None:
            g[better] = ans.gradients[better]
        if a is not None:
            a[better] = ans.argmin[better] + c0
    return DistanceAnswer(d, g, a)


def _drive(steps: Iterator):
    """Run an answer computed in steps to its end; its return value."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def _drive_or_error(steps: Iterator):
    """:func:`_drive`, or the exception that ended it (a batch's answer for that query)."""
    try:
        return _drive(steps)
    except Exception as exc:  # noqa: BLE001 - this query alone fails
        return exc


def _reduce_min(d: np.ndarray, g: np.ndarray | None, omit_argmin: bool = False) -> DistanceAnswer:
    """min over the points of a grid answer d (B, P, K), g (B, P, K, dof): the min-mode answer
    (without the arg-min when the query omits it and has no gradients to pick)."""
    if g is None and omit_argmin:
        return DistanceAnswer(d.min(axis=1), None, None)
    a = np.argmin(d, axis=1).astype(np.int32)  # (B, K); lowest index on ties, like the engine
    b, k = np.meshgrid(np.arange(d.shape[0]), np.arange(d.shape[2]), indexing="ij")
    return DistanceAnswer(d[b, a, k], None if g is None else g[b, a, k], a)


class IdfServer:
    """Loads the model, builds the engine and serves it on ``session`` until :meth:`close`."""

    def __init__(self, session, config: ServerConfig):
        self.config = config
        t0 = time.perf_counter()
        weights: IdfWeights = load_weights(config.model)
        robot_name = weights.meta.get("robot", "panda")
        robot = load_robot(robot_name, shared=True)
        if list(weights.meta.get("link_names", robot.link_names)) != list(robot.link_names) or list(
            weights.meta.get("joint_names", robot.joint_names)
        ) != list(robot.joint_names):
            raise ConfigError(
                f"{config.model}: trained for links {weights.meta.get('link_names')} / joints "
                f"{weights.meta.get('joint_names')}, robot {robot_name!r} has {list(robot.link_names)} / "
                f"{list(robot.joint_names)}"
            )
        if weights.arch.dof != len(robot.joint_names) or weights.arch.outputs != len(robot.link_names):
            raise ConfigError(
                f"{config.model}: the model has {weights.arch.dof} joints / {weights.arch.outputs} outputs, robot "
                f"{robot_name!r} has {len(robot.joint_names)} joints / {len(robot.link_names)} links"
            )
        self.engine = IdfEngine(weights, device=config.device, precision=config.precision)
        self.handler = DistanceHandler(self.engine, robot.lower, robot.upper, config.q_tolerance,
                                       config.slice_evaluations)
        self.keys = keys = Keys(robot=robot_name, namespace=config.namespace)
        server_id = config.resolved_server_id()
        info = ServerInfo(
            server_id=server_id,
            model_id=weights.model_id,
            device=f"{self.engine.device} ({self.engine.device_name}, {self.engine.precision}"
                   + (f", {self.engine.cpu_threads} threads)" if self.engine.cpu_threads > 1 else ")"),
            dof=weights.arch.dof,
            joint_names=tuple(robot.joint_names),
            link_names=tuple(robot.link_names),
        )
        # what the engine can evaluate in one call is what the server admits (and advertises, so
        # clients and the fleet split larger queries instead of getting an internal failure)
        limits = dataclasses.replace(
            DEFAULT_LIMITS, max_evaluations=min(DEFAULT_LIMITS.max_evaluations, self.engine.config.max_pairs))
        # just before this server's token is declared (serve_distance): the narrowest gap
        if server_id in live(session, keys, "server", timeout=ID_CHECK_TIMEOUT_S):
            raise ConfigError(
                f"server_id {server_id!r}: a server with this id already serves {keys.prefix} (its liveliness "
                f"token {keys.alive('server', server_id)} is held); give each server its own id (a server that "
                "just died loses its token when its connections close, at most a 10 s lease later)"
            )
        self.service: DistanceService = serve_distance(
            session, self.keys, self.handler.serve, info, limits=limits,
            batch_handler=self.handler.serve_batch, max_batch=config.max_batch, max_wait_s=config.batch_wait_s,
            queue_size=config.queue_size, ready=False, spin_s=config.spin_s, pass_deadlines=True,
        )
        if config.warmup:
            self.engine.warmup()
        self.service.set_ready(True)
        self.startup_s = time.perf_counter() - t0
        log.info("serving %s on %s as %s (ready in %.1f s)", weights.model_id, self.keys.distance,
                 info.server_id, self.startup_s)

    def close(self) -> None:
        self.service.close()
