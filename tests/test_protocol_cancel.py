"""Cancelling distance queries (protocol 1.4, CancelQuery) over real Zenoh sessions on loopback:
the server's book of cancels, a queued query and one computed in steps answered CANCELLED without
being computed (further), an asyncio task's cancel reaching the server, a fleet's losing hedge
and the other shares of a failed query stopped on their servers, and bad cancels ignored."""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time

import numpy as np
import pytest

from idf.errors import ValidationError
from protocol import (
    CancelQuery,
    Continued,
    DistanceAnswer,
    ErrorCode,
    FleetClient,
    FleetConfig,
    IdfClient,
    InvalidArgumentError,
    Keys,
    QueryCancelledError,
    ServerInfo,
    TooLargeError,
    ZenohOptions,
    decode,
    encode,
    open_session,
    serve_distance,
)
from protocol.cancel import CancelBook
from protocol.errors import error_for
from protocol.messages import DistanceQuery, QueryMode
from tests.loopback import client_session, port, server_session  # noqa: F401 - fixtures

pytestmark = pytest.mark.timeout(120)

NS = f"cancel{os.getpid()}"
LINKS = ("a", "b", "c")
Q, Y = np.full((4, 7), 0.25, np.float32), np.zeros((2, 3), np.float32)


def echo(dq: DistanceQuery) -> DistanceAnswer:
    """Distances q[:, 0] on each of 3 links (argmin 0)."""
    d = np.repeat(dq.q[:, :1], 3, axis=1)
    return DistanceAnswer(d, None, np.zeros(d.shape, np.int32) if dq.mode is QueryMode.MIN else None)


def wait_for(cond, timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "condition not met in time"
        time.sleep(0.01)


class Endless:
    """A handler whose queries of more than one row run in steps until cancelled (or ``release``);
    it records which queries it started and which generators were closed before their end."""

    def __init__(self):
        self.started, self.closed, self.release = [], [], threading.Event()
        self.running = threading.Event()

    def __call__(self, dq: DistanceQuery):
        if dq.batch == 1:
            return echo(dq)
        self.started.append(dq.request_id)

        def steps():
            try:
                while not self.release.is_set():
                    self.running.set()
                    time.sleep(0.01)
                    yield
            except GeneratorExit:
                self.closed.append(dq.request_id)
                raise
            return echo(dq)

        return Continued(steps())


# ---------------------------------------------------------------- the book


def test_the_book_remembers_cancels_once_for_a_while_and_within_its_size():
    book = CancelBook(memory_s=10.0, max_size=3)
    assert not book.take(5, 1)  # empty
    book.add(5, [1, 2])
    assert len(book) == 2
    assert not book.take(6, 1) and not book.take(5, 3)  # another client's, another request
    assert book.take(5, 1) and not book.take(5, 1)      # answered once
    assert not book.take(0, 2)                            # client 0: never cancelled
    book.add(7, [1, 2, 3])                                # beyond max_size: the oldest forgotten
    assert len(book) == 3 and not book.take(5, 2) and book.take(7, 1)
    book = CancelBook(memory_s=10.0)
    book.add(8, [9], now=time.monotonic() - 11.0)         # heard 11 s ago: past memory_s
    book.add(8, [10], now=time.monotonic() - 1.0)
    assert not book.take(8, 9) and len(book) == 1 and book.take(8, 10)


def test_cancel_messages_are_checked():
    with pytest.raises(InvalidArgumentError, match="client_id"):
        CancelQuery(client_id=0, request_ids=(1,))
    with pytest.raises(InvalidArgumentError, match="request_ids"):
        CancelQuery(client_id=1, request_ids=())
    with pytest.raises(TooLargeError, match="request_ids"):
        CancelQuery(client_id=1, request_ids=tuple(range(1025)))
    with pytest.raises(InvalidArgumentError, match="client_id"):
        DistanceQuery(q=Q, points=Y, client_id=-1)
    assert isinstance(error_for(ErrorCode.CANCELLED, "x"), QueryCancelledError)


def test_cancel_checks_its_ids_splits_long_lists_and_survives_a_closed_session(server_session, port):
    keys = Keys("closed", NS)
    heard: list[CancelQuery] = []
    sub = server_session.declare_subscriber(keys.cancel, lambda s: heard.append(decode(s.payload.to_bytes(), CancelQuery)))
    try:
        with open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as s:
            c = IdfClient(s, keys=keys)
            with pytest.raises(InvalidArgumentError, match="request_ids"):
                c.cancel([-1])
            with pytest.raises(InvalidArgumentError, match="request_ids"):
                c.cancel([1 << 64])
            c.cancel([])             # nothing to say: nothing sent
            c.cancel(range(3000))    # three messages of at most 1024 ids
            wait_for(lambda: len(heard) == 3)
            cid = c.client_id
        c.cancel([1])  # the session closed: logged, not raised
        c.client_id = 0  # a client whose queries cannot be cancelled: cancel() sends nothing
        with open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as s:
            c.session = s
            c.cancel([5])
            assert c._build(Q, Y, "min", False, None, None, 1.0).client_id == 0
            time.sleep(0.3)  # (a cancel sent would have arrived by now)
    finally:
        sub.undeclare()
    assert [len(m.request_ids) for m in heard] == [1024, 1024, 952]
    assert sum((m.request_ids for m in heard), ()) == tuple(range(3000))
    assert {m.client_id for m in heard} == {cid}


# ---------------------------------------------------------------- one server


def test_a_queued_query_cancelled_by_its_asyncio_task_is_not_computed(server_session, client_session):
    """A query waiting behind a slow one whose asyncio task is cancelled: the client puts a
    CancelQuery, the server answers CANCELLED without computing it, counted in
    requests_cancelled (of requests_failed); the slow one and later ones are unaffected."""
    keys = Keys("queued", NS)
    gate, seen = threading.Event(), []

    def handler(dq):
        seen.append(dq.request_id)
        if dq.batch == 2:
            gate.wait(5)
        return echo(dq)

    with serve_distance(server_session, keys, handler, ServerInfo("q0", "m", link_names=LINKS)) as svc:
        c = IdfClient(client_session, keys=keys)
        c.wait_for_server(timeout=10)

        async def until(cond) -> None:
            end = time.monotonic() + 5.0
            while not cond():
                assert time.monotonic() < end, "condition not met in time"
                await asyncio.sleep(0.01)

        async def run():
            slow = asyncio.ensure_future(c.query_async(Q[:2], Y, timeout=10))
            await until(lambda: len(seen) == 1)
            doomed = asyncio.ensure_future(c.query_async(Q, Y, timeout=10))
            await asyncio.sleep(0.2)  # sent and queued behind the slow one
            doomed.cancel()
            with pytest.raises(asyncio.CancelledError):
                await doomed
            await until(lambda: len(svc.cancels) == 1)  # heard while the query waits in the queue
            gate.set()
            return await slow

        first = asyncio.run(run())
        assert first.distances.shape == (2, 3)
        wait_for(lambda: c.status().requests_cancelled == 1)
        s = c.status()
        assert s.requests_failed == 1 and s.requests_ok == 1
        assert len(seen) == 1  # the cancelled query never reached the handler
        assert c.query(Q, Y, timeout=5).distances.shape == (4, 3)  # same shape, later: computed
        assert len(svc.cancels) == 0  # the cancel was used up


def test_a_query_in_steps_stops_at_its_cancel(server_session, client_session):
    """A query computed in steps (it would never end) is stopped by a CancelQuery naming it: its
    steps are closed and it is answered CANCELLED; a cancel naming another client's query with
    the same request id does not touch it."""
    keys = Keys("stepped", NS)
    h = Endless()
    with serve_distance(server_session, keys, h, ServerInfo("st0", "m", link_names=LINKS)):
        c = IdfClient(client_session, keys=keys)
        other = IdfClient(client_session, keys=keys)
        c.wait_for_server(timeout=10)
        box = []
        t = threading.Thread(target=lambda: box.append(_catch(lambda: c.query(Q, Y, timeout=20))))
        t.start()
        assert h.running.wait(5)
        rid = h.started[0]
        other.cancel([rid])  # another client's (client_id differs): not this query
        time.sleep(0.3)
        assert t.is_alive() and h.closed == []
        t0 = time.monotonic()
        c.cancel([rid])
        t.join(5)
        assert not t.is_alive() and time.monotonic() - t0 < 2.0
        assert isinstance(box[0], QueryCancelledError) and "cancelled by its client" in str(box[0])
        assert h.closed == [rid]
        wait_for(lambda: c.status().requests_cancelled == 1)
        assert c.query(Q[:1], Y, timeout=5).distances.shape == (1, 3)  # and it serves on


def test_bad_cancels_are_ignored_and_the_server_serves_on(server_session, client_session):
    keys = Keys("badcancel", NS)
    with serve_distance(server_session, keys, echo, ServerInfo("b0", "m", link_names=LINKS)) as svc:
        c = IdfClient(client_session, keys=keys)
        c.wait_for_server(timeout=10)
        client_session.put(keys.cancel, b"\xff\xff garbage")
        good = encode(CancelQuery(client_id=3, request_ids=(1,)))
        client_session.put(keys.cancel, good[:-3])  # cut before its version
        wait_for(lambda: svc.cancels.rejected == 2)
        assert svc.cancels.heard == 0 and len(svc.cancels) == 0
        assert c.query(Q, Y, timeout=5).distances.shape == (4, 3)


def _catch(fn):
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - the test looks at it
        return exc


# ---------------------------------------------------------------- a fleet


def test_the_losing_hedge_is_cancelled_on_its_server(server_session, client_session):
    """A share hedged to a second server: when that one answers, the first (hung) is told to
    stop, and stops computing."""
    keys = Keys("hedge", NS)
    hung = Endless()
    with serve_distance(server_session, keys, hung, ServerInfo("hung", "m", link_names=LINKS)), \
            serve_distance(server_session, keys, echo, ServerInfo("ok", "m", link_names=LINKS)), \
            FleetClient(client_session, keys=keys,
                        config=FleetConfig(policy="round_robin", hedge_after_s=0.2)) as f:
        f.wait_for_servers(2, timeout=10)
        for _ in range(2):  # one of the two lands on "hung" first
            assert f.query(Q, Y, timeout=5).server_id == "ok"
        n = len(hung.started)
        assert n >= 1 and f.stats().hedges == n
        wait_for(lambda: sorted(hung.closed) == sorted(hung.started))
        wait_for(lambda: {s.server_id: s for s in f.statuses()}["hung"].requests_cancelled == n)
        assert {s.server_id: s for s in f.statuses()}["ok"].requests_cancelled == 0


def test_a_failed_fleet_query_cancels_its_other_shares(server_session, client_session):
    """A query split over two servers whose share fails on one with a client error: the share
    still being computed on the other is cancelled there."""
    keys = Keys("split", NS)
    slow = Endless()

    def bad(dq):
        slow.running.wait(5)  # a-slow computes its share by then (its cancel stops steps, not a queued query)
        raise ValidationError("q: stand-in for bad input found by the core")

    with serve_distance(server_session, keys, slow, ServerInfo("a-slow", "m", link_names=LINKS)), \
            serve_distance(server_session, keys, bad, ServerInfo("b-bad", "m", link_names=LINKS)), \
            FleetClient(client_session, keys=keys, config=FleetConfig(split_evaluations=4)) as f:
        f.wait_for_servers(2, timeout=10)
        with pytest.raises(InvalidArgumentError, match="stand-in"):
            f.query(np.full((8, 7), 0.25, np.float32), Y, timeout=5)
        wait_for(lambda: slow.started and sorted(slow.closed) == sorted(slow.started))
        # every share a-slow got is cancelled: those in steps (closed above) and any still queued
        wait_for(lambda: {s.server_id: s for s in f.statuses()}["a-slow"].requests_cancelled >= len(slow.started))


@contextlib.contextmanager
def endless_pair(server_session, client_session, robot: str, a: Endless, b: Endless):
    """Two stand-in servers fa, fb answering with ``a`` and ``b``, and a FleetClient that splits
    every query of more than 4 evaluations between them."""
    keys = Keys(robot, NS)
    with serve_distance(server_session, keys, a, ServerInfo("fa", "m", link_names=LINKS)), \
            serve_distance(server_session, keys, b, ServerInfo("fb", "m", link_names=LINKS)), \
            FleetClient(client_session, keys=keys, config=FleetConfig(split_evaluations=4)) as f:
        f.wait_for_servers(2, timeout=10)
        yield f


def test_a_fleet_query_cancelled_by_its_asyncio_task_is_stopped_on_its_servers(server_session, client_session):
    """FleetClient.query_async runs the query on a worker thread: cancelling the task stops that
    thread's query and cancels its shares on the servers, split over two of them here."""
    a, b = Endless(), Endless()
    with endless_pair(server_session, client_session, "fleettask", a, b) as f:

        async def run():
            task = asyncio.ensure_future(f.query_async(np.full((8, 7), 0.25, np.float32), Y, timeout=60))
            end = time.monotonic() + 5
            while not (a.running.is_set() and b.running.is_set()):
                assert time.monotonic() < end, "the shares did not start on both servers"
                await asyncio.sleep(0.01)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

        loop = asyncio.new_event_loop()  # (asyncio.run would wait for the worker thread's end)
        try:
            loop.run_until_complete(run())
            wait_for(lambda: a.started and b.started and sorted(a.closed) == sorted(a.started)
                     and sorted(b.closed) == sorted(b.started))  # within 5 s: long before the 60 s timeout
        finally:
            loop.close()
        by_id = {s.server_id: s for s in f.statuses()}
        assert by_id["fa"].requests_cancelled == len(a.started) and by_id["fb"].requests_cancelled == len(b.started)
        assert f.query(Q[:1], Y, timeout=5).distances.shape == (1, 3)  # the fleet serves on


def test_a_submitted_fleet_query_cancelled_is_stopped_on_its_servers(server_session, client_session):
    """FleetClient.submit runs the query on a thread of its own: cancel() stops it (result()
    raises QueryCancelledError) and cancels its shares, split over two servers here; a
    FleetPendingQuery left by its ``with`` block unfinished is cancelled too."""
    a, b = Endless(), Endless()
    with endless_pair(server_session, client_session, "fleetsubmit", a, b) as f:
        for use_with in (False, True):
            a.running.clear()
            b.running.clear()
            pending = f.submit(np.full((8, 7), 0.25, np.float32), Y, timeout=60)
            with pending if use_with else contextlib.nullcontext():
                wait_for(lambda: a.running.is_set() and b.running.is_set())  # shares on both servers
                assert not pending.done()
                if not use_with:
                    pending.cancel()
            with pytest.raises(QueryCancelledError):
                pending.result()
            wait_for(lambda: sorted(a.closed) == sorted(a.started) and sorted(b.closed) == sorted(b.started))
        by_id = {s.server_id: s for s in f.statuses()}
        assert by_id["fa"].requests_cancelled == len(a.started) == 2
        assert by_id["fb"].requests_cancelled == len(b.started) == 2
        assert f.submit(Q[:1], Y, timeout=5).result().distances.shape == (1, 3)  # the fleet serves on
