"""Python client of the distance service (SPEC.md, "Distance service").

>>> with open_session() as session:
...     client = IdfClient(session, robot="panda")
...     r = client.query(q, spheres_xyz, mode="min", gradients=True, radii=spheres_r)
...     r.distances, r.argmin, r.gradients   # (B, K) m, (B, K), (B, K, 7) m/rad

``client.submit(...)`` sends without waiting: its :class:`PendingQuery` gives the answer later
(``.result()``) or cancels it (``.cancel()``); ``await client.query_async(...)`` for asyncio.

Failures raise :class:`~protocol.errors.ProtocolError` subclasses carrying the code: the server's
(INVALID_ARGUMENT, TOO_LARGE, …), :class:`UnavailableError` when no server is reachable,
:class:`RequestTimeoutError` (a ``TimeoutError``) when no reply came in time.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import queue
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import zenoh

from idf.alloc import tune_allocator
from protocol.cancel import send_cancel
from protocol.codec import decode, decode_reply, encode
from protocol.errors import InternalError, InvalidArgumentError, MalformedError, ProtocolError, UnavailableError, error_for
from protocol.keys import DEFAULT_NAMESPACE, DEFAULT_ROBOT, Keys
from protocol.liveliness import live
from protocol.messages import DistanceQuery, QueryMode, ServerStatus
from protocol.transport import ReplyData, check_first_reply, check_timeout, encoding_for, spin_until

_QUERY_ENCODING = encoding_for(DistanceQuery)
_UINT64 = (1 << 64) - 1
_TARGET, _CONSOLIDATION = zenoh.QueryTarget.BEST_MATCHING, zenoh.ConsolidationMode.NONE
_GET_END_MARGIN_S = 1.0  # a get ends (None) by its own timeout: waits for it allow this much more


@dataclass(frozen=True)
class DistanceResult:
    """A successful answer. Shapes: see :class:`~protocol.messages.DistanceReply`."""

    distances: np.ndarray          # (B, K) or (B, P, K) m
    gradients: np.ndarray | None   # (..., K, dof) m/rad
    argmin: np.ndarray | None      # (B, K) point index, MIN only
    compute_time_s: float          # server compute time
    latency_s: float               # client-side: encode, round trip, decode
    model_id: str
    server_id: str
    request_id: int


_RESULT_FIELDS = {f.name for f in dataclasses.fields(DistanceResult)}


def _names_a_link(links: object) -> bool:
    """Whether ``links`` (a query's link selection) names a link by string."""
    return isinstance(links, str) or (isinstance(links, (list, tuple)) and any(isinstance(k, str) for k in links))


class IdfClient:
    """Distance queries and server status for one robot (thread safe; one session per process)."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str = DEFAULT_ROBOT,
        namespace: str = DEFAULT_NAMESPACE,
        *,
        keys: Keys | None = None,
        spin_s: float = 0.0,
    ):
        """``spin_s`` > 0: :meth:`query` polls for its reply (yielding the GIL) for up to that long
        before it blocks, so the calling core stays awake for the decode (see
        :class:`~protocol.transport.QueryWorker`'s ``spin_s``); 0 (default): block in Zenoh."""
        self.spin_s = max(0.0, float(spin_s))
        tune_allocator()  # large payloads: no page faults per message (idf/alloc.py)
        self.session = session
        self.keys = keys or Keys(robot, namespace)
        # from the OS's entropy, not `random` (a script that seeds it must not give two clients one id)
        self._ids = itertools.count(secrets.randbits(32) << 16)  # distinct across clients, +1 per query
        # (1.4) names this client's queries in a CancelQuery, with their request ids: random,
        # nonzero; set it to 0 for queries that cannot be cancelled (:meth:`cancel` then sends nothing)
        self.client_id = secrets.randbits(64) or 1
        self._link_names: tuple[str, ...] | None = None

    # ------------------------------------------------------------ distance queries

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
        """Γ(q, y) − r for q (B, dof) rad and points (P, 3) m in the base frame.

        ``mode``: "min" → (B, K) + argmin, "pairs" (B == P) → (B, K), "grid" → (B, P, K).
        ``links``: indices or names (names are looked up in the server status once).
        ``timeout`` s bounds the whole round trip; the query carries it (``timeout_s``), so a
        server answers TIMEOUT rather than compute a query this client no longer waits for.
        ``server_id``: None sends on the shared key (one of the servers answers); an id sends on
        that server's own key ``<ns>/<robot>/distance/<server_id>``.
        ``argmin=False`` (mode "min"): the reply leaves the arg-min indices out (``argmin`` None),
        half the bytes of a no-gradient reply, for clients that need only the distances.
        """
        dq = self._build(q, points, mode, gradients, radii, links, timeout, argmin)
        key = self._key(server_id)
        t0 = time.perf_counter()
        try:
            first = self._wait(dq, key, timeout)
        except BaseException:  # interrupted while waiting (KeyboardInterrupt): the server need not go on
            self.cancel([dq.request_id])
            raise
        return self._finish(dq, first, t0, timeout, key)

    def _wait(self, dq: DistanceQuery, key: str, timeout: float) -> ReplyData | None:
        """Send ``dq`` on ``key`` and wait for its first reply (None: the get ended without one)."""
        first = None
        if self.spin_s > 0:
            box: queue.SimpleQueue = queue.SimpleQueue()
            self._send(dq, key, timeout, box.put)
            spin_until(box, min(self.spin_s, timeout))
            try:
                return box.get(timeout=timeout + _GET_END_MARGIN_S)
            except queue.Empty:
                return None
        for reply in self.session.get(key, payload=encode(dq), encoding=_QUERY_ENCODING, timeout=timeout,
                                      target=_TARGET, consolidation=_CONSOLIDATION):
            first = ReplyData.of(reply)
            break
        return first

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
        """:meth:`query` for asyncio: no thread is blocked while waiting for the reply. Run it on
        one kept event loop: ``asyncio.run`` per call adds a millisecond or more (docs/latency.md).
        Links named by string are looked up (the first time, a status get) on a worker thread."""
        loop = asyncio.get_running_loop()
        if self._link_names is None and _names_a_link(links):
            await loop.run_in_executor(None, self.link_names, timeout)  # not a blocking get on the loop
        dq = self._build(q, points, mode, gradients, radii, links, timeout, argmin)
        key = self._key(server_id)
        fut: asyncio.Future[ReplyData | None] = loop.create_future()

        def settle(value: ReplyData | None) -> None:
            if not fut.done():
                fut.set_result(value)

        def post(value: ReplyData | None) -> None:  # from a Zenoh thread
            if fut.done() or loop.is_closed():
                return
            try:
                loop.call_soon_threadsafe(settle, value)
            except RuntimeError:  # the loop closed meanwhile: nobody waits any more
                pass

        t0 = time.perf_counter()
        self._send(dq, key, timeout, post)
        try:
            first = await asyncio.wait_for(fut, timeout + _GET_END_MARGIN_S)
        except asyncio.TimeoutError:
            first = None
        except asyncio.CancelledError:  # the caller's task was cancelled: so is the query
            self.cancel([dq.request_id])
            raise
        return self._finish(dq, first, t0, timeout, key)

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
    ) -> "PendingQuery":
        """:meth:`query` without waiting: sends the query and returns its :class:`PendingQuery`
        at once — take the answer later (``.result()``), or cancel it — so a thread can overlap a
        query with its own work (e.g. send the next tick's query, then solve). Bad arguments
        raise here, before anything is sent."""
        dq = self._build(q, points, mode, gradients, radii, links, timeout, argmin)
        pending = PendingQuery(self, dq, self._key(server_id), timeout)
        self._send(dq, pending.key, timeout, pending._post)
        return pending

    def cancel(self, request_ids: Sequence[int]) -> None:
        """Tell every server that this client no longer wants the answers to ``request_ids``
        (protocol 1.4 CancelQuery): one still holding such a query answers it CANCELLED rather than
        compute it. Best effort and cheap; a query already answered is not affected. Nothing is
        sent when ``client_id`` is 0 (queries that cannot be cancelled)."""
        if self.client_id:
            send_cancel(self.session, self.keys, self.client_id, request_ids)

    def _key(self, server_id: str | None) -> str:
        return self.keys.distance if server_id is None else self.keys.distance_of(server_id)

    def _send(self, dq: DistanceQuery, key: str, timeout: float, on_first: Callable[[ReplyData | None], None]) -> None:
        """Send ``dq`` on ``key`` without blocking; ``on_first`` is called once, from a Zenoh thread,
        with the first reply or with None when the get ends without one. The query states
        ``timeout`` as its ``timeout_s`` (a retried share of a fleet query: the time left)."""
        lock, called = threading.Lock(), [False]

        def once(value: ReplyData | None) -> None:
            with lock:
                if called[0]:
                    return
                called[0] = True
            on_first(value)

        if dq.timeout_s != timeout:
            dq = dataclasses.replace(dq, timeout_s=timeout)
        self.session.get(
            key, zenoh.handlers.Callback(lambda reply: once(ReplyData.of(reply)), lambda: once(None), indirect=False),
            payload=encode(dq), encoding=_QUERY_ENCODING, timeout=timeout, target=_TARGET, consolidation=_CONSOLIDATION,
        )

    def _build(self, q, points, mode, gradients, radii, links, timeout, argmin: bool = True) -> DistanceQuery:
        check_timeout(timeout)
        return DistanceQuery(q=q, points=points, mode=mode, radii=radii, gradients=gradients,
                             links=() if links is None else self._resolve_links(links, timeout),
                             request_id=next(self._ids) & _UINT64, omit_argmin=not argmin, timeout_s=timeout,
                             client_id=self.client_id)

    def _finish(self, dq: DistanceQuery, first: ReplyData | None, t0: float, timeout: float,
                key: str | None = None) -> DistanceResult:
        """Decode the first reply (or its absence) of a query sent on ``key`` at ``t0`` (perf_counter)."""
        key = key or self.keys.distance
        first = check_first_reply(first, time.perf_counter() - t0, timeout, key, dq.request_id)
        reply = decode_reply(first.payload, None if not first.ok else dq, n_links=None)
        if reply.error is not None:
            raise error_for(reply.error.code, reply.error.message, reply.request_id)
        if not first.ok:
            raise MalformedError(f"{key}: error reply without an error field", dq.request_id)
        if reply.request_id != dq.request_id:
            raise InternalError(f"{key}: reply for request {reply.request_id}, expected {dq.request_id}", dq.request_id)
        values = dict(distances=reply.distances, gradients=reply.gradients, argmin=reply.argmin,
                      compute_time_s=reply.compute_time_s, latency_s=time.perf_counter() - t0,
                      model_id=reply.model_id, server_id=reply.server_id, request_id=reply.request_id)
        if values.keys() != _RESULT_FIELDS:  # a field added to DistanceResult must be set here too
            raise InternalError(f"DistanceResult fields {sorted(_RESULT_FIELDS)}, set {sorted(values)}", dq.request_id)
        result = object.__new__(DistanceResult)  # DistanceResult(...) without the frozen __init__'s per-field setattr
        result.__dict__.update(values)
        return result

    def _resolve_links(self, links: Sequence[int | str] | None, timeout: float) -> tuple[int, ...]:
        if links is None:
            return ()
        if isinstance(links, (str, bytes)):
            links = [links]  # type: ignore[list-item]
        names = None
        out = []
        for link in links:
            if isinstance(link, str):
                names = names or self.link_names(timeout)
                if link not in names:
                    raise InvalidArgumentError(f"links: unknown link {link!r}, expected one of {', '.join(names)}")
                out.append(names.index(link))
            else:
                out.append(link)
        return tuple(out)

    # ------------------------------------------------------------ status, discovery

    def statuses(self, timeout: float = 1.0) -> list[ServerStatus]:
        """Status of every server that answers within ``timeout`` s (sorted by server id)."""
        timeout = check_timeout(timeout)
        out = []
        for reply in self.session.get(self.keys.status_all, timeout=timeout, target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                try:
                    out.append(decode(reply.ok.payload.to_bytes(), ServerStatus))
                except ProtocolError:
                    continue  # a broken server must not hide the others
        return sorted(out, key=lambda s: s.server_id)

    def status(self, timeout: float = 1.0) -> ServerStatus:
        """Status of one server (the first ready one by id); UnavailableError if none answers."""
        timeout = check_timeout(timeout)
        all_ = self.statuses(timeout)
        if not all_:
            raise UnavailableError(f"no server answered on {self.keys.status_all!r} within {timeout} s")
        return next((s for s in all_ if s.ready), all_[0])

    def wait_for_server(self, timeout: float = 10.0, poll_s: float = 0.1) -> ServerStatus:
        """Block until a ready server answers its status (services starting in any order)."""
        timeout, poll_s = check_timeout(timeout), check_timeout(poll_s, "poll_s")
        deadline = time.monotonic() + timeout
        while True:
            try:
                s = self.status(timeout=min(1.0, max(0.05, deadline - time.monotonic())))
                if s.ready:
                    return s
            except UnavailableError:
                pass
            if time.monotonic() >= deadline:
                raise UnavailableError(f"no ready distance server on {self.keys.prefix!r} within {timeout} s")
            time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))

    def live_servers(self, timeout: float = 1.0) -> list[str]:
        """Ids of servers holding a liveliness token."""
        timeout = check_timeout(timeout)
        return live(self.session, self.keys, "server", timeout)

    def link_names(self, timeout: float = 1.0) -> tuple[str, ...]:
        """The model's link names (index = link index), from a server status, cached."""
        timeout = check_timeout(timeout)
        if self._link_names is None:
            names = self.status(timeout).link_names
            if not names:
                raise UnavailableError("server status lists no link names; pass link indices instead")
            self._link_names = names
        return self._link_names


class _Pending:
    """What :class:`PendingQuery` and :class:`~protocol.fleet.FleetPendingQuery` share: a query
    out, whose end (``_ended``) comes at most ``timeout + margin_s`` after it was sent. A subclass
    gives :meth:`_outcome` (the answer, or raises) and :meth:`_cancel`."""

    def __init__(self, request_id: int, timeout: float, margin_s: float):
        self.request_id, self.timeout = request_id, timeout
        self._margin_s = margin_s
        self._ended = threading.Event()

    def done(self) -> bool:
        """Whether the query has ended (its reply came, or it ended without one)."""
        return self._ended.is_set()

    def wait(self, seconds: float) -> bool:
        """Wait at most ``seconds`` (never beyond the query's end) for the query to end; whether
        it has (it stays pending if not)."""
        return self._ended.wait(min(max(0.0, float(seconds)), self.timeout + self._margin_s))  # (NaN → 0)

    def result(self) -> DistanceResult:
        """The answer, waiting for it (at most until the query's end); raises the query's error
        (the server's, CANCELLED, TIMEOUT, UNAVAILABLE …), the same on every call."""
        return self._outcome(self._ended.wait(self.timeout + self._margin_s))

    def cancel(self) -> None:
        """Cancel the query unless it has ended (protocol 1.4: see :meth:`IdfClient.cancel`)."""
        if not self._ended.is_set():
            self._cancel()

    def _outcome(self, ended: bool) -> DistanceResult:
        raise NotImplementedError

    def _cancel(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.cancel()


class PendingQuery(_Pending):
    """A query sent by :meth:`IdfClient.submit` whose answer has not been taken yet.

    ``result()`` waits for the reply (at most until the query's timeout, with the get's margin)
    and returns the :class:`DistanceResult` or raises its error, the same each time; ``wait(s)``
    waits at most ``s`` seconds and says whether the reply (or the get's end) came; ``cancel()``
    tells the servers it is no longer wanted (protocol 1.4: a server still holding it answers
    CANCELLED, so ``result()`` then raises :class:`~protocol.errors.QueryCancelledError` — or
    returns the answer, if that came first). As a context manager it cancels on exit a query
    whose reply has not come. ``latency_s`` of its result runs from sending to the reply's arrival
    (plus decoding), not to the call of ``result()``.
    """

    def __init__(self, client: IdfClient, dq: DistanceQuery, key: str, timeout: float):
        super().__init__(dq.request_id, timeout, _GET_END_MARGIN_S)
        self.client, self.key = client, key
        self._dq = dq
        self._reply: ReplyData | None = None
        self._t_reply = 0.0
        self._answer: DistanceResult | ProtocolError | None = None
        self._lock, self._post_lock = threading.Lock(), threading.Lock()
        self._t0 = time.perf_counter()

    def _post(self, value: ReplyData | None) -> None:  # from a Zenoh thread: no decoding here
        with self._post_lock:  # the first wins (_outcome posts None for a get that never ended)
            if not self._ended.is_set():
                self._reply, self._t_reply = value, time.perf_counter()
                self._ended.set()

    def _outcome(self, ended: bool) -> DistanceResult:
        if not ended:
            self._post(None)  # the get never ended: as if without a reply (TIMEOUT)
        with self._lock:  # decoded once
            if self._answer is None:
                t0 = self._t0 + (time.perf_counter() - self._t_reply)  # latency to the reply's arrival
                try:
                    self._answer = self.client._finish(self._dq, self._reply, t0, self.timeout, self.key)
                except ProtocolError as exc:
                    self._answer = exc
        if isinstance(self._answer, ProtocolError):
            raise self._answer
        return self._answer

    def _cancel(self) -> None:
        self.client.cancel([self.request_id])


__all__ = ["DistanceResult", "IdfClient", "PendingQuery"]
