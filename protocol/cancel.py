"""Cancelling distance queries (protocol 1.4, SPEC.md §7.1 "Cancelling").

A client that no longer wants an answer — a hedged share another server answered first, a fleet
query that failed elsewhere, an asyncio task cancelled — puts a :class:`CancelQuery` on
``<ns>/<robot>/cancel`` naming its queries by ``(client_id, request_id)``. Every server
subscribes and drops those it still holds: queued ones are answered CANCELLED without being
computed, one being computed in slices stops at the next slice. A query the server already
answered (or never got) is not affected: cancelling is only ever an optimisation, the client
ignores the reply either way.

:class:`CancelBook` is the server's side: a thread-safe record of the cancels heard (from the
subscriber's Zenoh thread) that the worker thread consults; :func:`send_cancel` the client's.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Iterable

import zenoh

from protocol.codec import decode, encode
from protocol.errors import ProtocolError
from protocol.keys import Keys
from protocol.messages import MAX_CANCEL_IDS, CancelQuery
from protocol.transport import encoding_for, payload_bytes

log = logging.getLogger("protocol.cancel")

_ENCODING = encoding_for(CancelQuery)

CANCEL_MEMORY_S = 600.0   # how long a server remembers a cancel for a query it has not reached (yet)
CANCEL_MEMORY_SIZE = 65536  # at most this many remembered cancels (the oldest are forgotten first)


class CancelBook:
    """The cancels a server heard: ``(client_id, request_id)`` pairs, each kept until the query
    it names is looked up (:meth:`take`), or until a later cancel finds it older than ``memory_s``
    or beyond the newest ``max_size`` (forgetting happens as cancels arrive, not per query).

    A cancel is remembered even for a query not (yet) seen, so one that overtakes its query — they
    travel on different Zenoh paths — still counts, and one for a query still queued behind long
    ones counts when the worker reaches it (within ``memory_s``). Every server hears every cancel
    and at most one holds the query, so entries for queries served elsewhere stay until they
    expire (or are pushed out by ``max_size``). Thread safe; :meth:`take` takes no lock when the
    book is empty."""

    def __init__(self, memory_s: float = CANCEL_MEMORY_S, max_size: int = CANCEL_MEMORY_SIZE):
        self.memory_s, self.max_size = float(memory_s), int(max_size)
        self._seen: collections.OrderedDict[tuple[int, int], float] = collections.OrderedDict()  # -> time heard
        self._lock = threading.Lock()
        self.heard = 0      # CancelQuery messages accepted
        self.rejected = 0   # samples that did not decode

    def __len__(self) -> int:
        return len(self._seen)

    def add(self, client_id: int, request_ids: Iterable[int], now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            for rid in request_ids:
                self._seen[(client_id, rid)] = now
                self._seen.move_to_end((client_id, rid))
            self._forget(now)

    def _forget(self, now: float) -> None:
        """Drop cancels older than ``memory_s`` and those beyond ``max_size`` (caller holds the lock)."""
        seen = self._seen
        while seen and (len(seen) > self.max_size or next(iter(seen.values())) < now - self.memory_s):
            seen.popitem(last=False)

    def take(self, client_id: int, request_id: int) -> bool:
        """Whether that query was cancelled (forgetting the cancel: it is answered once). On every
        query's path: a lock-free check when the book is empty, else one locked lookup."""
        if not self._seen or not client_id:
            return False
        with self._lock:
            return self._seen.pop((client_id, request_id), None) is not None

    def on_sample(self, sample: zenoh.Sample) -> None:
        """The subscriber's callback (a Zenoh thread): record a CancelQuery, log a bad one."""
        try:
            msg = decode(payload_bytes(sample) or b"", CancelQuery)
        except ProtocolError as exc:
            with self._lock:
                self.rejected += 1
            log.warning("%s: ignored a bad CancelQuery: %s", sample.key_expr, exc)
            return
        self.add(msg.client_id, msg.request_ids)
        with self._lock:
            self.heard += 1


def send_cancel(session: zenoh.Session, keys: Keys, client_id: int, request_ids: Iterable[int]) -> None:
    """Put CancelQuery messages for ``request_ids`` of client ``client_id`` (in messages of at most
    MAX_CANCEL_IDS ids; none for no ids). Bad ids raise InvalidArgumentError; sending is best
    effort — a transport failure (a closed session) is logged, not raised: cancelling only saves
    the servers work."""
    ids = list(dict.fromkeys(request_ids))
    messages = [encode(CancelQuery(client_id=client_id, request_ids=tuple(ids[i:i + MAX_CANCEL_IDS])))
                for i in range(0, len(ids), MAX_CANCEL_IDS)]
    try:
        for payload in messages:
            session.put(keys.cancel, payload, encoding=_ENCODING)
    except Exception as exc:  # noqa: BLE001 - the servers just compute on
        log.warning("%s: cannot cancel requests %s: %s", keys.cancel, ids[:8], exc)


__all__ = ["CANCEL_MEMORY_S", "CANCEL_MEMORY_SIZE", "CancelBook", "send_cancel"]
