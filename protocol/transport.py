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
from typing import Callable

import zenoh

from protocol.codec import CODECS
from protocol.errors import InternalError, RequestTimeoutError, UnavailableError

log = logging.getLogger("protocol")

PROTOBUF = "application/protobuf"


def encoding_for(cls: type) -> zenoh.Encoding:
    """``application/protobuf;idf.v1.<Message>`` for a top-level message dataclass."""
    return zenoh.Encoding(PROTOBUF).with_schema(CODECS[cls].pb_class.DESCRIPTOR.full_name)


def payload_bytes(obj: zenoh.Sample | zenoh.Query | zenoh.ReplyError) -> bytes | None:
    """The payload of a sample, query or reply error as bytes (None when the query has none)."""
    p = obj.payload
    return None if p is None else p.to_bytes()


@dataclass(frozen=True)
class ReplyData:
    """What the client keeps of a Zenoh reply: ok or error, payload and encoding."""

    ok: bool
    payload: bytes
    encoding: str

    @staticmethod
    def of(reply: zenoh.Reply) -> "ReplyData":
        if reply.ok is not None:
            return ReplyData(True, reply.ok.payload.to_bytes(), str(reply.ok.encoding))
        err = reply.err
        return ReplyData(False, err.payload.to_bytes(), str(err.encoding))

    @property
    def is_protobuf(self) -> bool:
        return self.encoding.startswith(PROTOBUF)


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


class QueryWorker:
    """A queryable whose queries are handled on one worker thread, never on a Zenoh thread.

    Zenoh's callback only enqueues; the worker takes up to ``max_batch`` queued queries at a time
    and calls ``handle(queries)``, which must reply to each one. Every query is dropped
    (finalized) after ``handle`` returns, even if it raised. When the queue is full, ``reject``
    replies immediately (e.g. UNAVAILABLE) so the client is not left waiting. ``extra_keys``
    declare more queryables feeding the same queue (a server's own distance key).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        handle: Callable[[list[zenoh.Query]], None],
        reject: Callable[[zenoh.Query, str], None],
        *,
        max_batch: int = 1,
        max_wait_s: float = 0.0,
        queue_size: int = 64,
        name: str = "idf-query-worker",
        extra_keys: tuple[str, ...] = (),
    ):
        self.key = key
        self._max_wait_s = max(0.0, float(max_wait_s))
        self._handle = handle
        self._reject = reject
        self._max_batch = max(1, int(max_batch))
        self._queue: queue.Queue[zenoh.Query] = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        self._queryables = [session.declare_queryable(k, self._on_query, complete=True) for k in (key, *extra_keys)]

    def _on_query(self, query: zenoh.Query) -> None:
        if self._stop.is_set():
            self._finish(query, "server is shutting down")
            return
        try:
            self._queue.put_nowait(query)
        except queue.Full:
            self._finish(query, f"server queue full ({self._queue.maxsize} queries waiting)")

    def _finish(self, query: zenoh.Query, reason: str) -> None:
        try:
            self._reject(query, reason)
        except Exception:  # noqa: BLE001 - the querier will time out instead
            log.exception("%s: cannot reject a query", self.key)
        finally:
            query.drop()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                batch = [self._queue.get(timeout=0.1)]
            except queue.Empty:
                continue
            # Dynamic batching: after the first query, wait at most max_wait_s for more.
            deadline = time.monotonic() + self._max_wait_s
            while len(batch) < self._max_batch:
                left = deadline - time.monotonic()
                try:
                    batch.append(self._queue.get(timeout=left) if left > 0 else self._queue.get_nowait())
                except queue.Empty:
                    break
            try:
                self._handle(batch)
            except Exception:  # noqa: BLE001 - keep serving; handle() should have replied
                log.exception("%s: handler failed on a batch of %d", self.key, len(batch))
            finally:
                for q in batch:
                    q.drop()

    def close(self) -> None:
        """Undeclare the queryable, stop the worker, reject what is still queued."""
        if self._stop.is_set():
            return
        self._stop.set()
        for queryable in self._queryables:
            queryable.undeclare()
        self._thread.join(timeout=5.0)
        while True:
            try:
                self._finish(self._queue.get_nowait(), "server is shutting down")
            except queue.Empty:
                break

    def __enter__(self) -> "QueryWorker":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
