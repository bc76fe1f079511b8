"""Zenoh glue shared by the client and server helpers: encodings, reply reading, query workers.

Replies and samples carry the Zenoh encoding ``application/protobuf;idf.v1.<Message>``; decoders
do not depend on it (the key says which message to expect) but tools can show it.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable, Collection

import zenoh

from protocol.codec import CODECS
from protocol.errors import InternalError, InvalidArgumentError, RequestTimeoutError, UnavailableError
from protocol.limits import MAX_TIMEOUT_S

log = logging.getLogger("protocol")

PROTOBUF = "application/protobuf"


def encoding_for(cls: type) -> zenoh.Encoding:
    """``application/protobuf;idf.v1.<Message>`` for a top-level message dataclass."""
    return zenoh.Encoding(PROTOBUF).with_schema(CODECS[cls].pb_class.DESCRIPTOR.full_name)


def payload_bytes(obj: zenoh.Sample | zenoh.Query | zenoh.ReplyError) -> bytes | None:
    """The payload of a sample, query or reply error as bytes (None when the query has none)."""
    p = obj.payload
    return None if p is None else p.to_bytes()


@dataclass
class ReplyData:
    """What the client keeps of a Zenoh reply: ok or error, payload, and for an error reply its
    encoding (which tells an idf error reply from one of Zenoh's own; "" for a sample)."""

    ok: bool
    payload: bytes
    encoding: str

    @staticmethod
    def of(reply: zenoh.Reply) -> "ReplyData":
        sample = reply.ok
        if sample is not None:
            return ReplyData(True, sample.payload.to_bytes(), "")
        err = reply.err
        return ReplyData(False, err.payload.to_bytes(), str(err.encoding))

    @property
    def is_protobuf(self) -> bool:
        return self.encoding.startswith(PROTOBUF)




def check_timeout(timeout: object, name: str = "timeout") -> float:
    """A duration in seconds (a request timeout, a poll interval: ``name`` in the message), in
    (0, MAX_TIMEOUT_S] (InvalidArgumentError otherwise: NaN, inf, ≤ 0, not a number)."""
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout <= MAX_TIMEOUT_S:
        raise InvalidArgumentError(f"{name}: expected a number of seconds in (0, {MAX_TIMEOUT_S:g}], got {timeout!r}")
    return float(timeout)


def check_first_reply(first: ReplyData | None, elapsed: float, timeout: float, key: str, request_id: int) -> ReplyData:
    """The first reply if it is an idf reply; otherwise the client-side error of SPEC.md §7.4.

    No reply: UNAVAILABLE if the get ended well before ``timeout`` (nothing matched the key),
    TIMEOUT otherwise. An error reply that is not protobuf: Zenoh's own ``Timeout`` → TIMEOUT,
    anything else → INTERNAL.
    """
    if first is None:
        if elapsed < 0.9 * timeout:
            raise UnavailableError(f"nothing answers on {key!r} (no queryable matched)", request_id)
        raise RequestTimeoutError(f"no reply on {key!r} within {timeout} s", request_id)
    if not first.ok and not first.is_protobuf:
        if first.payload == b"Timeout" or elapsed >= 0.9 * timeout:
            raise RequestTimeoutError(f"no reply on {key!r} within {timeout} s", request_id)
        raise InternalError(f"{key}: non-protocol error reply {first.payload[:200]!r}", request_id)
    return first


def spin_until(box: queue.SimpleQueue, seconds: float) -> bool:
    """Poll ``box`` for up to ``seconds``, releasing the GIL on every turn (``time.sleep(0)``), so
    the thread that fills it (a Zenoh callback) is never held up; True once it is not empty."""
    end = time.perf_counter() + seconds
    while box.empty():
        if time.perf_counter() >= end:
            return False
        time.sleep(0)
    return True


class QueryWorker:
    """A queryable whose queries are handled on one worker thread, never on a Zenoh thread.

    Zenoh's callback only enqueues, stamping each query with ``time.monotonic()``; the worker takes
    up to ``max_batch`` queued queries at a time and calls ``handle(queries, received)`` (the
    stamps, s, for deadlines), which must reply to each one. Every query is dropped
    (finalized) after ``handle`` returns, even if it raised — except those ``handle`` returns:
    it keeps them, to reply and drop later from ``background``.

    ``background()``, if given, runs one step of the handler's deferred work (a slice of a long
    query) on the worker thread and returns whether more remains. The worker runs one step between
    batches, so long work progresses under any load, and steps on while no query waits: a query
    arriving behind a long one waits at most one step. ``on_exit()``, if given, runs on the worker
    thread when it stops (after :meth:`close`): the place to answer the work still deferred. When ``queue_size`` queries wait,
    ``reject`` replies to a new one immediately (e.g. UNAVAILABLE) so the client is not left
    waiting. ``extra_keys`` declare more queryables feeding the same queue (a server's own
    distance key).

    Batching never delays a query on an idle worker: it takes what is already queued, and only
    with ``max_wait_s`` > 0 waits that long after the first query for more.

    ``spin_s`` > 0 keeps the worker polling the queue (yielding the GIL on every turn) for that
    long after each batch before it blocks: a core that slept ~1 ms runs the next query's Python
    about twice as slowly (measured: 0.44 vs 0.21–0.27 ms for decode + handler of a 1 × 1k query
    on an H200 host, bench/results/query-breakdown-gpu-h200.json), so a latency-critical server
    trades a busy core while clients are active for that. 0 (default): block at once.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        handle: Callable[[list[zenoh.Query], list[float]], Collection[zenoh.Query] | None],
        reject: Callable[[zenoh.Query, str], None],
        *,
        max_batch: int = 1,
        max_wait_s: float = 0.0,
        queue_size: int = 64,
        name: str = "idf-query-worker",
        extra_keys: tuple[str, ...] = (),
        spin_s: float = 0.0,
        background: Callable[[], bool] | None = None,
        on_exit: Callable[[], None] | None = None,
    ):
        self.key = key
        self._background, self._on_exit = background, on_exit
        self._spin_s = max(0.0, float(spin_s))
        self._max_wait_s = max(0.0, float(max_wait_s))
        self._handle = handle
        self._reject = reject
        self._max_batch = max(1, int(max_batch))
        self._queue_size = max(1, int(queue_size))
        # A SimpleQueue (C, one wake-up per put) and a lock for the bound, instead of queue.Queue
        # (Python locks and conditions): the enqueue/dequeue hop is on every query's path.
        self._queue: queue.SimpleQueue[tuple[zenoh.Query, float] | None] = queue.SimpleQueue()
        self._enqueue_lock = threading.Lock()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        self._queryables = [session.declare_queryable(k, self._on_query, complete=True) for k in (key, *extra_keys)]

    def _on_query(self, query: zenoh.Query) -> None:
        with self._enqueue_lock:
            reason = ("server is shutting down" if self._closing
                      else f"server queue full ({self._queue_size} queries waiting)" if self._queue.qsize() >= self._queue_size
                      else None)
            if reason is None:
                self._queue.put((query, time.monotonic()))
                return
        self._finish(query, reason)

    def _finish(self, query: zenoh.Query, reason: str) -> None:
        try:
            self._reject(query, reason)
        except Exception:  # noqa: BLE001 - the querier will time out instead
            log.exception("%s: cannot reject a query", self.key)
        finally:
            query.drop()

    def _next_batch(self) -> list[tuple[zenoh.Query, float]] | None:
        """The next batch: the first query (blocking), what else is queued, and with ``max_wait_s``
        what comes within that time after the first; None once :meth:`close` was called.
        Before it: one step of background work, and more while the queue is empty."""
        if self._background is not None:
            while not self._closing and self._background_step() and self._queue.empty():
                pass
        if self._spin_s > 0:
            spin_until(self._queue, self._spin_s)
        first = self._queue.get()
        if first is None or self._closing:
            if first is not None:
                self._finish(first[0], "server is shutting down")
            return None
        batch = [first]
        deadline = time.monotonic() + self._max_wait_s if self._max_wait_s > 0 else 0.0
        while len(batch) < self._max_batch:
            if not self._queue.empty():
                query = self._queue.get_nowait()
            elif deadline and (left := deadline - time.monotonic()) > 0:
                try:
                    query = self._queue.get(timeout=left)
                except queue.Empty:
                    break
            else:
                break
            if query is None:  # close(): serve this batch, then stop
                self._queue.put(None)
                break
            batch.append(query)
        return batch

    def _background_step(self) -> bool:
        try:
            return bool(self._background())  # type: ignore[misc]
        except Exception:  # noqa: BLE001 - keep serving; background() should have replied
            log.exception("%s: background work failed", self.key)
            return False

    def _run(self) -> None:
        try:
            self._serve()
        finally:
            if self._on_exit is not None:
                try:
                    self._on_exit()
                except Exception:  # noqa: BLE001
                    log.exception("%s: on_exit failed", self.key)

    def _serve(self) -> None:
        while (batch := self._next_batch()) is not None:
            queries = [q for q, _ in batch]
            kept: Collection[zenoh.Query] = ()
            try:
                kept = self._handle(queries, [t for _, t in batch]) or ()
            except Exception:  # noqa: BLE001 - keep serving; handle() should have replied
                log.exception("%s: handler failed on a batch of %d", self.key, len(batch))
            finally:
                keep = {id(q) for q in kept}
                for q in queries:
                    if id(q) not in keep:
                        q.drop()

    def close(self) -> None:
        """Undeclare the queryable, stop the worker, reject what is still queued."""
        with self._enqueue_lock:
            if self._closing:
                return
            self._closing = True
        for queryable in self._queryables:
            queryable.undeclare()
        self._queue.put(None)
        self._thread.join(timeout=5.0)
        while not self._queue.empty():
            item = self._queue.get_nowait()
            if item is not None:
                self._finish(item[0], "server is shutting down")
        self._queue.put(None)  # a worker still in handle() after the join timeout stops next

    def __enter__(self) -> "QueryWorker":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
