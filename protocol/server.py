"""Server-side helper: serve distance queries, status and liveliness for one model.

``serve_distance(session, keys, handler, info)`` declares

* ``<ns>/<robot>/distance`` (shared by every server) and ``<ns>/<robot>/distance/<server_id>``
  (this server only, for clients that spread load themselves: :mod:`protocol.fleet`): each query
  is decoded and validated (:func:`~protocol.codec.decode_query`), ``handler(DistanceQuery)``
  computes the answer on a worker thread, the reply is checked against the query and sent on the
  key the query came in on; any failure becomes an error reply with its code (invalid input →
  INVALID_ARGUMENT / NON_FINITE / TOO_LARGE …, a handler crash → INTERNAL) and the server keeps
  serving;
* ``<ns>/<robot>/status/<server_id>``: the :class:`ServerStatus` (counts, latency percentiles);
* the liveliness token ``<ns>/<robot>/alive/server/<server_id>``.

The handler returns a :class:`DistanceAnswer` or a tuple ``(distances, gradients, argmin)``
(None for what was not asked). With ``batch_handler``, up to ``max_batch`` queued queries are
handed over together (Triton-style dynamic batching) and it returns one answer per query, or an
exception instance for a query that failed.

Deadlines (SPEC.md §7.1): a query that states ``timeout_s`` and has waited longer than that since
it arrived is answered TIMEOUT without reaching the handler (its client gave up: computing it
would only delay the others). With ``pass_deadlines=True`` the handlers also get each query's
deadline — ``handler(query, deadline)``, ``batch_handler(queries, deadlines)``, in
``time.monotonic()`` seconds, ``math.inf`` for a query without ``timeout_s`` — so they can stop
a long computation once it has passed (raising :class:`~protocol.errors.RequestTimeoutError`).

Long queries (SPEC.md §7.1 "Long queries"): a handler may answer :class:`Continued` — the answer
computed in steps (a generator: each ``next`` one slice, its return value the answer). The
service then runs one step between batches, and steps on while no query waits, oldest such
query first, so a small query that arrives behind a long one waits one step, not the whole.

Cancelling (SPEC.md §7.1, protocol 1.4): the service subscribes to ``<ns>/<robot>/cancel``; a
query its client cancelled (:class:`~protocol.messages.CancelQuery`, by ``client_id`` and
``request_id``) is answered CANCELLED instead of being computed — when it leaves the queue, or
before its next step. Counted in ``ServerStatus.requests_cancelled``.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence, Union

import numpy as np
import zenoh

import idf
from idf.alloc import tune_allocator
from protocol.cancel import CancelBook
from protocol.codec import DEFAULT_DOF, DEFAULT_LINKS, decode_query, encode, encode_error, encode_reply
from protocol.errors import ErrorCode, ProtocolError, code_of
from protocol.keys import Keys, check_chunk
from protocol.limits import DEFAULT_LIMITS, Limits
from protocol.liveliness import declare_alive
from protocol.messages import DistanceQuery, DistanceReply, LatencyStats, ServerStatus
from protocol.transport import QueryWorker, encoding_for, payload_bytes

log = logging.getLogger("protocol.server")

_CLIENT_CODES = {ErrorCode.INVALID_ARGUMENT, ErrorCode.NON_FINITE, ErrorCode.TOO_LARGE, ErrorCode.MALFORMED,
                 ErrorCode.UNSUPPORTED_VERSION, ErrorCode.UNIMPLEMENTED}
_REPLY_ENCODING = encoding_for(DistanceReply)
_STATUS_ENCODING = encoding_for(ServerStatus)


@dataclass(frozen=True)
class DistanceAnswer:
    """distances (…, K) m; gradients (…, K, dof) m/rad or None; argmin (B, K) or None (MIN only)."""

    distances: np.ndarray
    gradients: np.ndarray | None = None
    argmin: np.ndarray | None = None


@dataclass(frozen=True)
class Continued:
    """An answer computed in steps: each ``next(steps)`` does one (a slice of the query); the
    iterator's return value (``StopIteration.value``) is the :class:`DistanceAnswer` or tuple, and
    an exception it raises is the query's error (see the module doc)."""

    steps: Iterator


@dataclass(eq=False)
class _Job:
    """A query answered in steps: its Zenoh query (kept open), decoded form, steps, and the
    seconds spent computing it so far (its compute_time_s)."""

    query: zenoh.Query
    decoded: DistanceQuery
    steps: Iterator
    spent: float


def _close_steps(steps: Iterator) -> None:
    """Run a generator's cleanup (steps abandoned before their end)."""
    if hasattr(steps, "close"):
        steps.close()


Answer = Union[DistanceAnswer, tuple]
Handler = Callable[[DistanceQuery], Union[Answer, Continued]]
BatchHandler = Callable[[list[DistanceQuery]], Sequence[Union[Answer, Continued, BaseException]]]


@dataclass(frozen=True)
class ServerInfo:
    """Identity of a distance server, reported in its status."""

    server_id: str
    model_id: str
    device: str = "cpu"
    dof: int = DEFAULT_DOF
    joint_names: tuple[str, ...] = ()
    link_names: tuple[str, ...] = ()
    software_version: str = field(default_factory=lambda: f"idf {idf.__version__}")

    def __post_init__(self) -> None:
        check_chunk(self.server_id, "server_id")

    @property
    def n_links(self) -> int | None:
        return len(self.link_names) or None


class LatencyWindow:
    """The last ``size`` latency samples (s), thread safe."""

    def __init__(self, size: int = 1024):
        self._samples: collections.deque[float] = collections.deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        with self._lock:
            self._samples.append(seconds)

    def stats(self) -> LatencyStats:
        with self._lock:
            samples = list(self._samples)
        return LatencyStats.of(samples)


class DistanceService:
    """Distance queryable + status queryable + liveliness token of one server (see module doc)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        handler: Handler,
        info: ServerInfo,
        *,
        limits: Limits = DEFAULT_LIMITS,
        batch_handler: BatchHandler | None = None,
        max_batch: int = 1,
        max_wait_s: float = 0.0,
        queue_size: int = 64,
        ready: bool = True,
        spin_s: float = 0.0,
        pass_deadlines: bool = False,
    ):
        tune_allocator()  # large payloads: no page faults per message (idf/alloc.py)
        self.keys, self.info, self.limits = keys, info, limits
        self._handler, self._batch_handler = handler, batch_handler
        self._pass_deadlines = bool(pass_deadlines)
        self._started = time.monotonic()
        self._ready = ready
        self._lock = threading.Lock()
        self._counts = {"ok": 0, "invalid": 0, "failed": 0, "expired": 0, "cancelled": 0}
        self.cancels = CancelBook()
        self._cancel_sub = session.declare_subscriber(keys.cancel, self.cancels.on_sample)
        self.latency = LatencyWindow()
        # queries answered in steps (Continued), oldest first; only the worker thread touches them
        # (handle, background and on_exit all run there). At most queue_size of them: beyond, a
        # long query is answered UNAVAILABLE like a full queue
        self._jobs: collections.deque[_Job] = collections.deque()
        self._max_jobs = max(1, int(queue_size))
        self._worker = QueryWorker(session, keys.distance, self._handle, self._reject,
                                   max_batch=max_batch if batch_handler else 1, max_wait_s=max_wait_s,
                                   queue_size=queue_size, extra_keys=(keys.distance_of(info.server_id),),
                                   name=f"idf-distance-{info.server_id}", spin_s=spin_s, background=self._step,
                                   on_exit=self._abandon_jobs)
        self._shared_key = zenoh.KeyExpr(keys.distance)
        self._status = session.declare_queryable(keys.status(info.server_id), self._on_status, complete=True)
        self._token = declare_alive(session, keys, "server", info.server_id)

    # ------------------------------------------------------------ state

    def set_ready(self, ready: bool) -> None:
        """While not ready, queries get UNAVAILABLE (e.g. during a model swap)."""
        self._ready = bool(ready)

    def set_model(self, model_id: str) -> None:
        self.info = dataclasses.replace(self.info, model_id=model_id)

    def status(self) -> ServerStatus:
        with self._lock:
            counts = dict(self._counts)
        i = self.info
        return ServerStatus(
            server_id=i.server_id, robot=self.keys.robot, model_id=i.model_id, device=i.device,
            software_version=i.software_version, ready=self._ready, uptime_s=time.monotonic() - self._started,
            requests_ok=counts["ok"], requests_invalid=counts["invalid"], requests_failed=counts["failed"],
            requests_expired=counts["expired"], requests_cancelled=counts["cancelled"],
            compute_latency=self.latency.stats(), dof=i.dof, joint_names=i.joint_names, link_names=i.link_names,
            limits=self.limits, stamp_ns=time.time_ns(),
        )

    # ------------------------------------------------------------ serving

    def _count(self, code: ErrorCode) -> None:
        key = "ok" if code is ErrorCode.OK else "invalid" if code in _CLIENT_CODES else "failed"
        with self._lock:
            self._counts[key] += 1
            if code is ErrorCode.TIMEOUT:  # the query's timeout_s passed (queued, or stopped by the handler)
                self._counts["expired"] += 1
            elif code is ErrorCode.CANCELLED:
                self._counts["cancelled"] += 1

    def _reply_error(self, query: zenoh.Query, code: ErrorCode, message: str, request_id: int) -> None:
        self._count(code)
        payload = encode_error(code, message, request_id, server_id=self.info.server_id, model_id=self.info.model_id)
        query.reply_err(payload, encoding=_REPLY_ENCODING)

    def _reply_key(self, query: zenoh.Query) -> str:
        """The queryable key a query reached: the shared one if it intersects, else this server's."""
        return self.keys.distance if self._shared_key.intersects(query.key_expr) else self.keys.distance_of(self.info.server_id)

    def _reject(self, query: zenoh.Query, reason: str) -> None:
        log.warning("%s: rejected a query: %s", self.keys.distance, reason)
        self._reply_error(query, ErrorCode.UNAVAILABLE, reason, 0)

    def _handle(self, queries: list[zenoh.Query], received: list[float]) -> list[zenoh.Query]:
        decoded: list[tuple[zenoh.Query, DistanceQuery, float]] = []
        deadlines: list[float] = []
        for zq, t_in in zip(queries, received):
            t0 = time.perf_counter()
            if not self._ready:
                self._reply_error(zq, ErrorCode.UNAVAILABLE, f"server {self.info.server_id} is not ready", 0)
                continue
            try:
                dq = decode_query(payload_bytes(zq), dof=self.info.dof, n_links=self.info.n_links or DEFAULT_LINKS, limits=self.limits)
            except ProtocolError as exc:
                self._reply_error(zq, exc.code, exc.message, exc.request_id)
                continue
            deadline = t_in + dq.timeout_s if dq.timeout_s > 0 else math.inf
            if time.monotonic() >= deadline:  # its client gave up: computing it only delays the others
                self.cancels.take(dq.client_id, dq.request_id)  # (a cancel for it is used up too)
                self._expired(zq, dq, time.monotonic() - t_in)
                continue
            if self.cancels.take(dq.client_id, dq.request_id):
                self._cancelled(zq, dq, "in the queue")
                continue
            decoded.append((zq, dq, t0))
            deadlines.append(deadline)
        if not decoded:
            return []
        answers = self._answers([dq for _, dq, _ in decoded], deadlines)
        kept = []
        for (zq, dq, t0), answer in zip(decoded, answers):
            if isinstance(answer, Continued):  # computed in steps from _step; the worker keeps zq open
                if len(self._jobs) >= self._max_jobs:
                    try:
                        _close_steps(answer.steps)
                        self._reply_error(zq, ErrorCode.UNAVAILABLE, f"server {self.info.server_id} is busy with "
                                          f"{len(self._jobs)} long queries; retry later", dq.request_id)
                    except Exception:  # noqa: BLE001 - as for any reply below
                        log.exception("request %d: reply not sent", dq.request_id)
                    continue
                self._jobs.append(_Job(zq, dq, answer.steps, time.perf_counter() - t0))
                kept.append(zq)
                continue
            try:
                self._send(zq, dq, t0, answer)
            except Exception:  # noqa: BLE001 - one failed reply (a querier gone) must not cost the others theirs
                log.exception("request %d: reply not sent", dq.request_id)
        return kept

    def _step(self) -> bool:
        """One step of the oldest query answered in steps (they finish in arrival order: for equal
        ones the least mean wait); whether any such query remains. Its end (answer or error) is
        replied and the query dropped."""
        if self.cancels:
            self._drop_cancelled_jobs()
        if not self._jobs:
            return False
        job = self._jobs.popleft()
        t0 = time.perf_counter()
        try:
            next(job.steps)
        except StopIteration as done:
            job.spent += time.perf_counter() - t0
            self._finish_job(job, done.value)
        except Exception as exc:  # noqa: BLE001 - becomes its error reply
            self._finish_job(job, exc)
        else:
            job.spent += time.perf_counter() - t0
            self._jobs.appendleft(job)
        return bool(self._jobs)

    def _finish_job(self, job: "_Job", answer: Answer | BaseException) -> None:
        try:  # compute_time_s: the time in its steps, not the batches served between them
            self._send(job.query, job.decoded, time.perf_counter() - job.spent, answer)
        except Exception:  # noqa: BLE001
            log.exception("request %d: reply not sent", job.decoded.request_id)
        finally:
            job.query.drop()

    def _drop_cancelled_jobs(self) -> None:
        """Answer CANCELLED the queries in steps whose client cancelled them (worker thread)."""
        for job in [j for j in self._jobs if self.cancels.take(j.decoded.client_id, j.decoded.request_id)]:
            self._jobs.remove(job)
            self._end_job(job, ErrorCode.CANCELLED, self._cancel_message(job.decoded, f"after {job.spent:.3g} s of computing"))

    def _cancelled(self, zq: zenoh.Query, dq: DistanceQuery, where: str) -> None:
        self._reply_error(zq, ErrorCode.CANCELLED, self._cancel_message(dq, where), dq.request_id)

    def _cancel_message(self, dq: DistanceQuery, where: str) -> str:
        return (f"request {dq.request_id} cancelled by its client {where} (server {self.info.server_id}); "
                "not computed further")

    def _end_job(self, job: "_Job", code: ErrorCode, message: str) -> None:
        """Stop a query in steps before its end: close its steps, answer ``code``, drop it."""
        try:
            _close_steps(job.steps)
            self._reply_error(job.query, code, message, job.decoded.request_id)
        except Exception:  # noqa: BLE001 - the querier will time out (or is gone anyway)
            log.exception("request %d: cannot answer it %s", job.decoded.request_id, code.name)
        finally:
            job.query.drop()

    def _abandon_jobs(self) -> None:
        """On the worker thread as it stops: queries still in steps are answered UNAVAILABLE."""
        while self._jobs:
            self._end_job(self._jobs.popleft(), ErrorCode.UNAVAILABLE, f"server {self.info.server_id} is shutting down")

    def _expired(self, zq: zenoh.Query, dq: DistanceQuery, waited_s: float) -> None:
        self._reply_error(zq, ErrorCode.TIMEOUT, f"request {dq.request_id} waited {waited_s:.3g} s in the queue of server "
                          f"{self.info.server_id}, beyond its timeout_s {dq.timeout_s:g} s; not computed", dq.request_id)

    def _answers(self, queries: list[DistanceQuery], deadlines: list[float]) -> list[Answer | BaseException]:
        extra = (deadlines,) if self._pass_deadlines else ()
        if self._batch_handler is not None and len(queries) > 1:
            try:
                answers = list(self._batch_handler(queries, *extra))
            except Exception as exc:  # noqa: BLE001 - every query of the batch fails with it
                return [exc] * len(queries)
            if len(answers) != len(queries):
                err = RuntimeError(f"batch_handler returned {len(answers)} answers for {len(queries)} queries")
                return [err] * len(queries)
            return answers
        out: list[Answer | BaseException] = []
        for q, deadline in zip(queries, deadlines):
            try:
                out.append(self._handler(q, deadline) if self._pass_deadlines else self._handler(q))
            except Exception as exc:  # noqa: BLE001 - becomes an error reply
                out.append(exc)
        return out

    def _send(self, zq: zenoh.Query, dq: DistanceQuery, t0: float, answer: Answer | BaseException) -> None:
        if isinstance(answer, BaseException):
            code = code_of(answer)
            msg = answer.message if isinstance(answer, ProtocolError) else str(answer)
            if code is ErrorCode.INTERNAL:
                msg = f"handler raised {type(answer).__name__}: {answer}"
                log.error("request %d: %s", dq.request_id, msg, exc_info=answer)
            self._reply_error(zq, code, msg, dq.request_id)
            return
        try:
            parts = (answer.distances, answer.gradients, answer.argmin) if isinstance(answer, DistanceAnswer) else tuple(answer)
            if len(parts) != 3:
                raise TypeError(f"expected (distances, gradients, argmin), got a tuple of {len(parts)}")
            dt = time.perf_counter() - t0
            payload = encode_reply(dq, *parts, compute_time_s=dt, model_id=self.info.model_id,
                                   server_id=self.info.server_id, n_links=None if dq.links else self.info.n_links)
        except Exception as exc:  # noqa: BLE001 - a bad answer is the server's fault
            log.error("request %d: handler returned an invalid answer: %s", dq.request_id, exc)
            self._reply_error(zq, ErrorCode.INTERNAL, f"handler returned an invalid answer: {exc}", dq.request_id)
            return
        self.latency.add(dt)
        self._count(ErrorCode.OK)
        zq.reply(self._reply_key(zq), payload, encoding=_REPLY_ENCODING)

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys.status(self.info.server_id), encode(self.status()), encoding=_STATUS_ENCODING)
        except Exception as exc:  # noqa: BLE001
            log.exception("status reply failed")
            query.reply_err(encode_error(ErrorCode.INTERNAL, f"status failed: {exc}"), encoding=_REPLY_ENCODING)

    def close(self) -> None:
        """Withdraw the liveliness token and the queryables (pending queries get UNAVAILABLE)."""
        self._token.undeclare()
        self._status.undeclare()
        self._cancel_sub.undeclare()
        self._worker.close()  # its thread answers the queries still in steps as it stops

    def __enter__(self) -> "DistanceService":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_distance(session: zenoh.Session, keys: Keys, handler: Handler, info: ServerInfo, **kwargs) -> DistanceService:
    """Start serving ``handler`` (see :class:`DistanceService` for the keyword arguments)."""
    return DistanceService(session, keys, handler, info, **kwargs)
