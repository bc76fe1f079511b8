"""Load spreading over the distance servers of one robot (SPEC.md §7.5, docs/scale-out.md).

>>> with open_session() as session, FleetClient(session, robot="panda") as fleet:
...     fleet.wait_for_servers(2)
...     r = fleet.query(q, points, mode="min", gradients=True)   # the call and result of IdfClient

* Servers are followed through their liveliness tokens (``<ns>/<robot>/alive/server/*``); their
  status (``…/status/*``: ready, model, limits, request counts, latency) is polled every
  ``status_period_s``, and a busy fraction is estimated from two consecutive statuses.
* A query costing at most ``split_evaluations`` (B·P; B for pairs) goes whole to one server, on
  that server's own key ``<ns>/<robot>/distance/<server_id>``: the least loaded (fewest shares of
  this client outstanding there, then the lowest busy fraction, then round robin) or, with
  ``policy="round_robin"``, the next one.
* A larger query is cut along B (configurations; rows of q and points for pairs) into one share
  per server (``shares_per_server`` × more for fleets of unequal servers: the faster ones then take
  more of them), and into more if the servers' advertised limits require it. Shares are sent
  concurrently (at most ``max_in_flight_per_server`` of one query per server) and the replies
  concatenated in order. The points are never split, so MIN ``argmin`` indices stay global.
* A share whose server answers UNAVAILABLE or TIMEOUT, whose get ends without a reply (a server
  that dies: Zenoh closes the pending queries of a dropped link), or whose server's token
  disappears is sent again to another live server within the caller's ``timeout``; such a
  server gets no new work for ``suspend_s`` while others are left. TOO_LARGE halves the share.
  Every other error (INVALID_ARGUMENT, NON_FINITE, INTERNAL, …) is raised at once.
* One query is answered by servers of one model only (``model_id`` pins it; default: the model
  most ready servers run), so a split answer equals one server's up to the kernel's rounding.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import logging
import math
import queue
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import zenoh

from idf.errors import ConfigError
from protocol.client import DistanceResult, IdfClient, PendingQuery, _Pending
from protocol.codec import decode
from protocol.convert import REPLY_ENVELOPE_BYTES, Context, check_query
from protocol.errors import (
    ErrorCode,
    InternalError,
    InvalidArgumentError,
    ProtocolError,
    QueryCancelledError,
    RequestTimeoutError,
    TooLargeError,
    UnavailableError,
)
from protocol.keys import DEFAULT_NAMESPACE, DEFAULT_ROBOT, Keys, check_chunk
from protocol.limits import DEFAULT_LIMITS
from protocol.liveliness import watch_alive
from protocol.messages import DistanceQuery, QueryMode, ServerStatus
from protocol.transport import MAX_TIMEOUT_S, ReplyData, check_timeout

log = logging.getLogger("protocol.fleet")

POLICIES = ("least_loaded", "round_robin")
RETRY_CODES = frozenset({ErrorCode.UNAVAILABLE, ErrorCode.TIMEOUT})
_PAYLOAD_SLACK = 4096  # bytes of a DistanceQuery besides its tensors (ids, shapes, version)
_MAX_BACKOFF_S = 0.2   # longest pause before retrying a share on a server that failed it


def _is_seconds(v: object) -> bool:
    """A real, finite number (not a bool): NaN and inf fail every later comparison or overflow."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class FleetConfig:
    """How :class:`FleetClient` spreads queries.

    policy: ``least_loaded`` or ``round_robin`` (which server takes a whole query or a share).
    split_evaluations: a query of more evaluations (B·P; B for pairs) is split across servers,
        into shares of at least about this many.
    shares_per_server: shares per server of a split query (> 1 balances unequal servers).
    max_in_flight_per_server: shares of one query outstanding on one server at a time.
    status_period_s: s between status polls; status_timeout_s: s a poll waits for replies.
    suspend_s: s a server that failed with UNAVAILABLE/TIMEOUT is passed over while others are left.
    retry_backoff_s: s before a share is retried on a server that already failed it (doubling per
        failure, at most 0.2 s).
    hedge_after_s: s after which a share still unanswered is also sent to another server (the
        first answer wins and the other server is told to stop, a CancelQuery; None = never).
        Covers a server that hangs without losing its link.
    model_id: use only servers of this model (None: the model that most ready servers run).
    servers: use only the servers with these ids (None: every server).
    """

    policy: str = "least_loaded"
    split_evaluations: int = 1 << 16
    shares_per_server: int = 1
    max_in_flight_per_server: int = 2
    status_period_s: float = 0.5
    status_timeout_s: float = 0.5
    suspend_s: float = 1.0
    retry_backoff_s: float = 0.01
    hedge_after_s: float | None = None
    model_id: str | None = None
    servers: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ConfigError(f"policy: got {self.policy!r}, expected one of {', '.join(POLICIES)}")
        for name in ("split_evaluations", "shares_per_server", "max_in_flight_per_server"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name}: got {v!r}, expected an int >= 1")
        for name in ("status_period_s", "status_timeout_s"):
            v = getattr(self, name)
            if not _is_seconds(v) or not 0 < v <= MAX_TIMEOUT_S:
                raise ConfigError(f"{name}: got {v!r}, expected finite seconds in (0, {MAX_TIMEOUT_S:g}]")
        for name in ("suspend_s", "retry_backoff_s"):
            v = getattr(self, name)
            if not _is_seconds(v) or not 0 <= v <= MAX_TIMEOUT_S:
                raise ConfigError(f"{name}: got {v!r}, expected finite seconds in [0, {MAX_TIMEOUT_S:g}]")
        hedge = self.hedge_after_s
        if hedge is not None and not (_is_seconds(hedge) and 0 < hedge <= MAX_TIMEOUT_S):
            raise ConfigError(f"hedge_after_s: got {self.hedge_after_s!r}, "
                              f"expected finite seconds in (0, {MAX_TIMEOUT_S:g}] or None")
        if self.servers is not None:
            if isinstance(self.servers, str) or not self.servers:
                raise ConfigError(f"servers: got {self.servers!r}, expected a non-empty tuple of server ids or None")
            object.__setattr__(self, "servers", tuple(check_chunk(v, "servers[]") for v in self.servers))


@dataclass(frozen=True)
class ServerView:
    """What the fleet knows of one live server (a snapshot)."""

    server_id: str
    ready: bool                 # its status is known and says ready
    model_id: str
    device: str
    busy: float                 # fraction of time computing over the last status period (all clients)
    in_flight: int              # shares of this client outstanding there
    suspended: bool             # failed recently with UNAVAILABLE/TIMEOUT
    shares_ok: int              # shares it answered for this client
    shares_failed: int          # shares it failed (retried elsewhere)


@dataclass(frozen=True)
class QueryTrace:
    """How the last query of the calling thread was served."""

    request_id: int
    shares: tuple[tuple[int, int, str], ...]  # (start row, stop row, server_id), in row order
    attempts: int                             # gets sent (shares + retries + hedges)


@dataclass(frozen=True)
class FleetStats:
    """Counters of one FleetClient since it was made."""

    queries: int = 0     # answered queries
    shares: int = 0      # shares of answered queries
    attempts: int = 0    # gets sent (first attempts, retries and hedges)
    retries: int = 0     # shares sent again after a failure or a server leaving
    hedges: int = 0      # duplicate gets of slow shares


@dataclass
class _Server:
    server_id: str
    status: ServerStatus | None = None
    busy: float = 0.0
    in_flight: int = 0
    suspended_until: float = 0.0
    shares_ok: int = 0
    shares_failed: int = 0


@dataclass
class _Share:
    start: int
    stop: int
    query: DistanceQuery
    attempts: dict[int, str] = field(default_factory=dict)  # outstanding: attempt id -> server id
    failed_on: set[str] = field(default_factory=set)
    ready_at: float = 0.0      # monotonic time before which it is not (re)sent
    sent_at: float = 0.0       # monotonic time of the latest attempt
    hedged: bool = False
    failures: int = 0          # retryable failures so far
    result: DistanceResult | None = None
    last_error: ProtocolError | None = None


class FleetClient:
    """Distance queries spread over every live server of one robot (thread safe).

    ``query``/``query_async``/``statuses``/``status``/``link_names``/``live_servers`` behave as
    :class:`~protocol.client.IdfClient`'s, so a FleetClient can stand in for one. Close it (or use
    ``with``) before its session closes.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str = DEFAULT_ROBOT,
        namespace: str = DEFAULT_NAMESPACE,
        *,
        keys: Keys | None = None,
        config: FleetConfig = FleetConfig(),
    ):
        if not isinstance(config, FleetConfig):
            raise ConfigError(f"config: expected a FleetConfig, got {type(config).__name__}")
        self.session, self.config = session, config
        self.keys = keys or Keys(robot, namespace)
        self._client = IdfClient(session, keys=self.keys)
        self._ids = itertools.count(random.getrandbits(32) << 16)
        self._attempt_ids = itertools.count()
        self._lock = threading.Lock()
        self._servers: dict[str, _Server] = {}
        self._runs: set[queue.SimpleQueue] = set()   # event queues of the queries in progress
        self._rr = 0
        self._stats = FleetStats()
        self._local = threading.local()
        self._stop, self._wake = threading.Event(), threading.Event()
        self._poller = threading.Thread(target=self._poll_loop, name="idf-fleet-status", daemon=True)
        self._poller.start()
        self._watch = watch_alive(session, self.keys, "server", self._on_alive)

    # ------------------------------------------------------------ servers

    def servers(self) -> list[ServerView]:
        """The live servers, sorted by id."""
        now = time.monotonic()
        with self._lock:
            return [ServerView(s.server_id, bool(s.status and s.status.ready), s.status.model_id if s.status else "",
                               s.status.device if s.status else "", s.busy, s.in_flight, s.suspended_until > now,
                               s.shares_ok, s.shares_failed)
                    for s in sorted(self._servers.values(), key=lambda s: s.server_id)]

    def live_servers(self, timeout: float = 1.0) -> list[str]:
        """Ids of the servers whose liveliness token this client currently sees (``timeout`` unused)."""
        check_timeout(timeout)
        with self._lock:
            return sorted(self._servers)

    def wait_for_servers(self, count: int = 1, timeout: float = 10.0) -> list[str]:
        """Block until ``count`` live servers of one model are ready; their ids."""
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise InvalidArgumentError(f"count: expected an int >= 1, got {count!r}")
        timeout = check_timeout(timeout)
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                model, group = self._group(self.config.model_id)
            if len(group) >= count:
                return [s.server_id for s in group]
            if time.monotonic() >= deadline:
                raise UnavailableError(f"{self.keys.prefix}: {len(group)} ready server(s) of one model within "
                                       f"{timeout} s, expected {count} (live: {self.live_servers() or 'none'})")
            time.sleep(0.02)

    def wait_for_server(self, timeout: float = 10.0, poll_s: float = 0.1) -> ServerStatus:
        """Block until a ready server is known; its status (as :meth:`IdfClient.wait_for_server`)."""
        check_timeout(poll_s, "poll_s")  # kept for IdfClient's signature; servers are followed by events
        sid = self.wait_for_servers(1, timeout)[0]
        with self._lock:
            status = self._servers[sid].status
        assert status is not None
        return status

    def statuses(self, timeout: float = 1.0) -> list[ServerStatus]:
        return self._client.statuses(timeout)

    def status(self, timeout: float = 1.0) -> ServerStatus:
        return self._client.status(timeout)

    def link_names(self, timeout: float = 1.0) -> tuple[str, ...]:
        return self._client.link_names(timeout)

    def stats(self) -> FleetStats:
        """Counters since this client was made."""
        with self._lock:
            return self._stats

    @property
    def last_trace(self) -> QueryTrace | None:
        """How the calling thread's last successful query was served."""
        return getattr(self._local, "trace", None)

    # ------------------------------------------------------------ queries

    def query(
        self,
        q: np.ndarray,
        points: np.ndarray,
        mode: str | QueryMode = "min",
        gradients: bool = False,
        radii: np.ndarray | None = None,
        links: Sequence[int | str] | None = None,
        timeout: float = 1.0,
        server_id: str | None = None,
        *,
        argmin: bool = True,
    ) -> DistanceResult:
        """Γ(q, y) − r for q (B, dof) rad and points (P, 3) m (base frame), as :meth:`IdfClient.query`.

        ``timeout`` s bounds everything: waiting for a server, every share and every retry.
        ``server_id`` pins the whole query to that server (no splitting, no retry elsewhere).
        """
        if server_id is not None:
            return self._client.query(q, points, mode, gradients, radii, links, timeout, server_id=server_id,
                                      argmin=argmin)
        return self._query(self._client._build(q, points, mode, gradients, radii, links, timeout, argmin), timeout,
                           queue.SimpleQueue())

    def _query(self, dq: DistanceQuery, timeout: float, events: queue.SimpleQueue) -> DistanceResult:
        """Answer ``dq`` over the fleet; ``events`` receives its replies, server changes, and
        ("cancelled",) from :meth:`query_async` when the caller's task is cancelled."""
        t0, deadline = time.perf_counter(), time.monotonic() + timeout
        with self._lock:
            self._runs.add(events)
        try:
            return self._run(dq, events, t0, deadline, timeout)
        finally:
            with self._lock:
                self._runs.discard(events)

    async def query_async(
        self,
        q: np.ndarray,
        points: np.ndarray,
        mode: str | QueryMode = "min",
        gradients: bool = False,
        radii: np.ndarray | None = None,
        links: Sequence[int | str] | None = None,
        timeout: float = 1.0,
        server_id: str | None = None,
        *,
        argmin: bool = True,
    ) -> DistanceResult:
        """:meth:`query` for asyncio (runs it on a worker thread). Cancelling the task stops the
        query there and cancels its shares on the servers (protocol 1.4 CancelQuery)."""
        if server_id is not None:
            return await self._client.query_async(q, points, mode, gradients, radii, links, timeout, server_id,
                                                   argmin=argmin)
        events: queue.SimpleQueue = queue.SimpleQueue()

        def run() -> DistanceResult:  # on the worker thread: _build may ask a server for link names
            return self._query(self._client._build(q, points, mode, gradients, radii, links, timeout, argmin),
                               timeout, events)

        try:
            return await asyncio.to_thread(run)
        except asyncio.CancelledError:
            events.put(("cancelled",))  # the worker thread stops and cancels what is still out
            raise

    def submit(
        self,
        q: np.ndarray,
        points: np.ndarray,
        mode: str | QueryMode = "min",
        gradients: bool = False,
        radii: np.ndarray | None = None,
        links: Sequence[int | str] | None = None,
        timeout: float = 1.0,
        server_id: str | None = None,
        *,
        argmin: bool = True,
    ) -> "PendingQuery | FleetPendingQuery":
        """:meth:`query` without waiting, as :meth:`IdfClient.submit`: the query runs over the
        fleet on a thread of its own and the returned :class:`FleetPendingQuery` (the same calls
        as :class:`~protocol.client.PendingQuery`) gives its answer or cancels it — the thread
        then stops and cancels its shares on the servers. Bad arguments raise here."""
        if server_id is not None:
            return self._client.submit(q, points, mode, gradients, radii, links, timeout, server_id, argmin=argmin)
        dq = self._client._build(q, points, mode, gradients, radii, links, timeout, argmin)
        events: queue.SimpleQueue = queue.SimpleQueue()
        return FleetPendingQuery(lambda: self._query(dq, timeout, events), dq.request_id, events, timeout)

    def _run(self, dq: DistanceQuery, events: queue.SimpleQueue, t0: float, deadline: float,
             timeout: float) -> DistanceResult:
        model, group = self._await_group(dq, events, deadline, timeout)
        shares = self._plan(dq, group)
        load: Counter[str] = Counter()       # this query's outstanding shares per server
        attempts = 0
        try:
            while True:
                now = time.monotonic()
                if all(s.result is not None for s in shares):
                    break
                if now >= deadline:
                    raise self._deadline_error(dq, shares, timeout)
                attempts += self._dispatch(shares, events, load, model, deadline)
                try:
                    event = events.get(timeout=self._next_wake(shares, deadline) - time.monotonic())
                except queue.Empty:
                    continue
                shares = self._on_event(event, dq, shares, load)
        except BaseException:  # the query failed (or was interrupted): its other shares need no computing
            self._client.cancel([s.query.request_id for s in shares if s.attempts and s.result is None])
            raise
        return self._assemble(dq, shares, t0, attempts)

    # ------------------------------------------------------------ planning

    def _await_group(self, dq, events, deadline, timeout) -> tuple[str, list[_Server]]:
        while True:
            with self._lock:
                model, group = self._group(self.config.model_id)
            if group:
                return model, group
            left = deadline - time.monotonic()
            if left <= 0:
                pinned = f" of model {self.config.model_id!r}" if self.config.model_id else ""
                raise UnavailableError(f"{self.keys.prefix}: no ready distance server{pinned} within {timeout} s "
                                       f"(live: {', '.join(self.live_servers()) or 'none'})", dq.request_id)
            self._wake.set()
            try:
                event = events.get(timeout=left)
            except queue.Empty:
                continue
            if event[0] == "cancelled":
                raise self._cancelled_error(dq)

    def _usable(self, s: _Server) -> bool:
        allowed = self.config.servers
        return s.status is not None and s.status.ready and (allowed is None or s.server_id in allowed)

    def _group(self, model_id: str | None) -> tuple[str, list[_Server]]:
        """(model, ready servers of it); caller holds the lock."""
        ready = [s for s in self._servers.values() if self._usable(s)]
        if model_id is None:
            counts = Counter(s.status.model_id for s in ready)  # type: ignore[union-attr]
            if not counts:
                return "", []
            model_id = min(counts, key=lambda m: (-counts[m], m))
        group = [s for s in ready if s.status.model_id == model_id]  # type: ignore[union-attr]
        return model_id, sorted(group, key=lambda s: s.server_id)

    def _plan(self, dq: DistanceQuery, group: list[_Server]) -> list[_Share]:
        cfg, rows = self.config, dq.batch
        n = 1
        if dq.evaluations > cfg.split_evaluations:
            n = min(len(group) * cfg.shares_per_server, math.ceil(dq.evaluations / cfg.split_evaluations))
        cap = min(max_rows(dq, s.status) for s in group)  # type: ignore[arg-type]
        if cap < 1:
            one = dataclasses.replace(self._slice(dq, 0, 1), request_id=dq.request_id)
            for s in group:
                check_query(one, _context(s.status))  # raises TooLargeError naming the limit
            raise TooLargeError(f"one configuration with {dq.n_points} points is above the request size limit of "
                                f"server(s) {', '.join(s.server_id for s in group)}", dq.request_id)
        n = min(max(n, math.ceil(rows / cap)), rows)
        if n == 1:
            return [_Share(0, rows, dq)]
        bounds = np.linspace(0, rows, n + 1).round().astype(int)
        return [_Share(int(a), int(b), self._slice(dq, int(a), int(b))) for a, b in zip(bounds[:-1], bounds[1:])]

    def _slice(self, dq: DistanceQuery, start: int, stop: int) -> DistanceQuery:
        rows: dict = {"q": dq.q[start:stop]}
        if dq.mode is QueryMode.PAIRS:
            rows["points"] = dq.points[start:stop]
            rows["radii"] = None if dq.radii is None else dq.radii[start:stop]
        return dataclasses.replace(dq, request_id=next(self._ids) & ((1 << 64) - 1), **rows)

    # ------------------------------------------------------------ dispatching

    def _dispatch(self, shares: list[_Share], events, load: Counter, model: str, deadline: float) -> int:
        """Send every share that waits (and hedges that are due) to a server; gets sent."""
        now, sent = time.monotonic(), 0
        for share in shares:
            if share.result is not None:
                continue
            hedge = (self.config.hedge_after_s is not None and share.attempts and not share.hedged
                     and now - share.sent_at >= self.config.hedge_after_s)
            if (share.attempts and not hedge) or share.ready_at > now:
                continue
            with self._lock:
                server = self._choose(share, load, model, now)
                if server is None:
                    share.hedged = share.hedged or hedge  # no other server to hedge on: wait for this one
                    continue
                server.in_flight += 1
                st = self._stats
                self._stats = dataclasses.replace(st, attempts=st.attempts + 1, hedges=st.hedges + bool(share.attempts),
                                                  retries=st.retries + (not share.attempts and bool(share.failed_on)))
            share.hedged = bool(share.attempts)
            load[server.server_id] += 1
            self._send(events, share, server.server_id, deadline)
            sent += 1
        return sent

    def _choose(self, share: _Share, load: Counter, model: str, now: float) -> _Server | None:
        """The server for ``share`` (caller holds the lock), or None when none may take it now."""
        window = self.config.max_in_flight_per_server
        cands = [s for s in self._servers.values()
                 if self._usable(s) and s.status.model_id == model  # type: ignore[union-attr]
                 and load[s.server_id] < window and s.server_id not in share.attempts.values()]
        if not cands:
            return None
        order = sorted(s.server_id for s in cands)
        rank = {sid: (i - self._rr) % len(order) for i, sid in enumerate(order)}
        self._rr += 1

        def key(s: _Server) -> tuple:
            head = (s.suspended_until > now, s.server_id in share.failed_on)
            if self.config.policy == "round_robin":
                return (*head, rank[s.server_id])
            return (*head, s.in_flight, round(s.busy, 1), rank[s.server_id])

        return min(cands, key=key)

    def _send(self, events, share: _Share, sid: str, deadline: float) -> None:
        aid = next(self._attempt_ids)
        share.attempts[aid] = sid
        share.sent_at = time.monotonic()
        attempt_timeout = max(1e-3, deadline - share.sent_at)
        sent = time.perf_counter()

        once = iter((True,))  # (next() on it is atomic: the first caller wins)

        def on_first(reply: ReplyData | None) -> None:  # a Zenoh thread: no decoding here
            if not next(once, False):  # the get failed after registering it: counted once
                return
            self._release(sid)
            events.put(("reply", share, aid, sid, reply, sent, attempt_timeout))

        try:
            self._client._send(share.query, self.keys.distance_of(sid), attempt_timeout, on_first)
        except Exception as exc:  # noqa: BLE001 - zenoh refused the get: as if the server were gone
            log.warning("get to %s failed: %s", sid, exc)
            on_first(None)

    def _release(self, sid: str) -> None:
        with self._lock:
            s = self._servers.get(sid)
            if s is not None:
                s.in_flight = max(0, s.in_flight - 1)

    def _next_wake(self, shares: list[_Share], deadline: float) -> float:
        wake = deadline
        for s in shares:
            if s.result is None:
                if not s.attempts and s.ready_at > time.monotonic():
                    wake = min(wake, s.ready_at)
                if s.attempts and not s.hedged and self.config.hedge_after_s is not None:
                    wake = min(wake, s.sent_at + self.config.hedge_after_s)
        return max(wake, time.monotonic() + 1e-4)

    # ------------------------------------------------------------ replies and events

    def _on_event(self, event: tuple, dq: DistanceQuery, shares: list[_Share], load: Counter) -> list[_Share]:
        """Apply one event to the shares of a query; the (possibly re-cut) shares."""
        if event[0] == "cancelled":  # _run's caller cancels the shares still out
            raise self._cancelled_error(dq)
        if event[0] == "gone":
            sid = event[1]
            for share in shares:
                lost = [aid for aid, s in share.attempts.items() if s == sid]
                for aid in lost:
                    del share.attempts[aid]
                    load[sid] -= 1
                if lost and share.result is None:
                    share.failed_on.add(sid)
                    share.last_error = UnavailableError(f"server {sid} left during the query", share.query.request_id)
            return shares
        if event[0] != "reply":
            return shares  # "changed": the loop dispatches again
        _, share, aid, sid, reply, sent, attempt_timeout = event
        if aid not in share.attempts:
            return shares  # an attempt given up on (its server left)
        del share.attempts[aid]
        load[sid] -= 1
        if share.result is not None:
            return shares  # a hedge that lost the race
        key = self.keys.distance_of(sid)
        try:
            share.result = self._client._finish(share.query, reply, sent, attempt_timeout, key)
        except ProtocolError as exc:
            return self._on_failure(dq, shares, share, sid, exc)
        self._count(sid, ok=True)
        if share.attempts:  # a hedge won (or lost to the first attempt): the other server can stop
            self._client.cancel([share.query.request_id])
        return shares

    def _cancelled_error(self, dq: DistanceQuery) -> QueryCancelledError:
        return QueryCancelledError(f"{self.keys.prefix}: query cancelled by its caller", dq.request_id)

    def _on_failure(self, dq: DistanceQuery, shares: list[_Share], share: _Share, sid: str,
                    exc: ProtocolError) -> list[_Share]:
        if exc.code is ErrorCode.TOO_LARGE and share.stop - share.start > 1:
            if share.attempts:
                return shares  # another attempt may still answer it
            mid = (share.start + share.stop) // 2
            log.info("%s: share [%d, %d) too large for %s, halving it", self.keys.prefix, share.start, share.stop, sid)
            halves = [_Share(a, b, self._slice(dq, a, b)) for a, b in ((share.start, mid), (mid, share.stop))]
            return [x for s in shares for x in (halves if s is share else [s])]
        if exc.code not in RETRY_CODES:
            raise exc
        self._count(sid, ok=False)
        now = time.monotonic()
        share.failed_on.add(sid)
        share.last_error = exc
        share.failures += 1
        with self._lock:
            if sid in self._servers:
                self._servers[sid].suspended_until = now + self.config.suspend_s
            fresh = any(self._usable(s) and s.server_id not in share.failed_on for s in self._servers.values())
        if not share.attempts:  # at once on a server it has not failed on, else after a growing pause
            backoff = min(_MAX_BACKOFF_S, self.config.retry_backoff_s * 2 ** (share.failures - 1))
            share.ready_at = now if fresh else now + backoff
        log.info("%s: share [%d, %d) failed on %s (%s), retrying", self.keys.prefix, share.start, share.stop, sid, exc)
        return shares

    def _count(self, sid: str, ok: bool) -> None:
        with self._lock:
            s = self._servers.get(sid)
            if s is not None:
                if ok:
                    s.shares_ok += 1
                else:
                    s.shares_failed += 1

    def _deadline_error(self, dq: DistanceQuery, shares: list[_Share], timeout: float) -> ProtocolError:
        missing = [s for s in shares if s.result is None]
        what = f"{len(shares) - len(missing)} of {len(shares)} shares answered"
        timed_out = any(s.last_error is not None and s.last_error.code is ErrorCode.TIMEOUT for s in missing)
        if timed_out or any(s.attempts for s in missing):
            return RequestTimeoutError(f"{self.keys.prefix}: no complete answer within {timeout} s ({what})",
                                       dq.request_id)
        last = next((s.last_error for s in missing if s.last_error), None)
        return UnavailableError(f"{self.keys.prefix}: no live server took the rest within {timeout} s ({what}; "
                                f"last error: {last})", dq.request_id)

    def _assemble(self, dq: DistanceQuery, shares: list[_Share], t0: float, attempts: int) -> DistanceResult:
        shares = sorted(shares, key=lambda s: s.start)
        parts: list[DistanceResult] = [s.result for s in shares if s.result is not None]
        assert len(parts) == len(shares)
        with self._lock:
            st = self._stats
            self._stats = dataclasses.replace(st, queries=st.queries + 1, shares=st.shares + len(shares))
        rows = tuple((s.start, s.stop, p.server_id) for s, p in zip(shares, parts))
        self._local.trace = QueryTrace(dq.request_id, rows, attempts)
        if len(parts) == 1:
            return dataclasses.replace(parts[0], latency_s=time.perf_counter() - t0)
        models = {p.model_id for p in parts}
        if len(models) != 1:
            raise InternalError(f"{self.keys.prefix}: shares answered by models {sorted(models)}", dq.request_id)

        def cat(name: str):
            arrays = [getattr(p, name) for p in parts]
            return None if arrays[0] is None else np.concatenate(arrays)

        return DistanceResult(distances=cat("distances"), gradients=cat("gradients"), argmin=cat("argmin"),
                              compute_time_s=max(p.compute_time_s for p in parts), latency_s=time.perf_counter() - t0,
                              model_id=models.pop(), server_id=",".join(dict.fromkeys(p.server_id for p in parts)),
                              request_id=dq.request_id)

    # ------------------------------------------------------------ liveliness and status

    def _on_alive(self, sid: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._servers.setdefault(sid, _Server(sid))
            else:
                self._servers.pop(sid, None)
            runs = list(self._runs)
        log.info("%s: server %s %s", self.keys.prefix, sid, "joined" if alive else "left")
        for events in runs:
            events.put(("changed",) if alive else ("gone", sid))
        self._wake.set()

    def _poll_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._poll()
            except Exception:  # noqa: BLE001 - e.g. the session closing under us
                if self._stop.is_set() or self.session.is_closed():
                    return
                log.exception("status poll failed")
            self._wake.wait(self.config.status_period_s)
            self._wake.clear()

    def _poll(self) -> None:
        got: list[ServerStatus] = []
        for reply in self.session.get(self.keys.status_all, timeout=self.config.status_timeout_s,
                                      target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                try:
                    got.append(decode(reply.ok.payload.to_bytes(), ServerStatus))
                except ProtocolError:
                    continue
        changed = False
        with self._lock:
            for st in got:
                s = self._servers.get(st.server_id)
                if s is None:
                    continue  # no token (yet, or any more)
                changed |= s.status is None or s.status.ready != st.ready or s.status.model_id != st.model_id
                s.busy = _busy(s.status, st)
                s.status = st
            runs = list(self._runs) if changed else []
        for events in runs:
            events.put(("changed",))

    def close(self) -> None:
        """Stop following the servers (queries in progress finish or time out)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        self._watch.undeclare()
        self._poller.join(timeout=self.config.status_timeout_s + 2.0)

    def __enter__(self) -> "FleetClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def max_rows(dq: DistanceQuery, status: ServerStatus) -> int:
    """Most rows of B (configurations; pairs for PAIRS) of ``dq`` one query to that server may hold
    under its advertised limits (SPEC.md §9)."""
    lim = status.limits or DEFAULT_LIMITS
    pairs, p = dq.mode is QueryMode.PAIRS, dq.n_points
    k = len(dq.links) or len(status.link_names) or 1
    rows = min(lim.max_configs, lim.max_evaluations // (1 if pairs else p))
    if pairs:
        rows = min(rows, lim.max_points)
    per_elem = 1 + (dq.dof if dq.gradients else 0) + (1 if dq.mode is QueryMode.MIN else 0)
    rows = min(rows, max(0, lim.max_reply_bytes - REPLY_ENVELOPE_BYTES)
               // (4 * per_elem * (k * p if dq.mode is QueryMode.GRID else k)))
    row_bytes = dq.q.itemsize * dq.dof
    fixed = _PAYLOAD_SLACK
    point_bytes = dq.points.nbytes + (0 if dq.radii is None else dq.radii.nbytes)
    if pairs:
        row_bytes += point_bytes // dq.n_points
    else:
        fixed += point_bytes
    return min(rows, max(0, lim.max_payload_bytes - fixed) // row_bytes)


def _context(status: ServerStatus | None) -> Context:
    if status is None:
        return Context()
    return Context(dof=status.dof or None, n_links=len(status.link_names) or None,
                   limits=status.limits or DEFAULT_LIMITS)


def _busy(prev: ServerStatus | None, cur: ServerStatus) -> float:
    """Fraction of the time between two statuses spent computing (from counts × mean latency)."""
    if prev is None or cur.uptime_s <= prev.uptime_s:
        return 0.0
    n = (cur.requests_ok - prev.requests_ok) + (cur.requests_failed - prev.requests_failed)
    # expired (TIMEOUT) and cancelled ones were mostly answered from the queue: no compute
    n -= (cur.requests_expired - prev.requests_expired) + (cur.requests_cancelled - prev.requests_cancelled)
    mean = cur.compute_latency.mean_s
    return float(min(1.0, max(0.0, n * mean / (cur.uptime_s - prev.uptime_s))))


class FleetPendingQuery(_Pending):
    """A fleet query sent by :meth:`FleetClient.submit`, run on a thread of its own, with the
    calls of :class:`~protocol.client.PendingQuery`: ``result()`` (its answer, or raises its
    error — :class:`~protocol.errors.QueryCancelledError` once cancelled), ``wait(s)``, ``done()``,
    ``cancel()`` (the thread stops and cancels the shares still out), ``request_id``; as a context
    manager it cancels on exit a query not yet done."""

    def __init__(self, run, request_id: int, events: queue.SimpleQueue, timeout: float):
        super().__init__(request_id, timeout, 5.0)  # (the thread itself ends by the timeout)
        self._events = events
        self._answer: DistanceResult | BaseException | None = None
        threading.Thread(target=self._work, args=(run,), name=f"idf-fleet-query-{request_id}", daemon=True).start()

    def _work(self, run) -> None:
        try:
            self._answer = run()
        except BaseException as exc:  # noqa: BLE001 - result() raises it on the caller's thread
            self._answer = exc
        finally:
            self._ended.set()

    def _outcome(self, ended: bool) -> DistanceResult:
        if not ended:
            raise RequestTimeoutError(f"fleet query {self.request_id}: not ended {self.timeout} s + "
                                      f"{self._margin_s:g} s after it was sent", self.request_id)
        if isinstance(self._answer, BaseException):
            raise self._answer
        return self._answer  # type: ignore[return-value]

    def _cancel(self) -> None:
        self._events.put(("cancelled",))


__all__ = ["FleetClient", "FleetConfig", "FleetPendingQuery", "FleetStats", "QueryTrace", "ServerView", "max_rows"]
