"""The protocol over real Zenoh sessions on loopback: client ↔ an in-test distance server,
error replies, timeouts, status, liveliness, topics, sim control, default discovery, and the
example controller as a separate process.

The in-test server answers with an analytic model: link k is the point x_k(q) = c_k + A_k q, so
Γ_k(q, y) = |x_k(q) − y| and ∂Γ_k/∂q = A_kᵀ (x_k − y)/|x_k − y| (checked by finite differences).
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from idf.errors import ValidationError
from protocol import (
    Continued,
    DistanceAnswer,
    DistanceQuery,
    EpisodeMetrics,
    ErrorCode,
    ErrorInfo,
    IdfClient,
    InternalError,
    InvalidArgumentError,
    JointCommand,
    JointState,
    Keys,
    Limits,
    LoadScenario,
    NonFiniteError,
    ObstacleSet,
    ProtocolError,
    QueryMode,
    RequestTimeoutError,
    Reset,
    ServerInfo,
    SimClient,
    SimControlReply,
    Spheres,
    Step,
    TooLargeError,
    Topics,
    UnavailableError,
    ZenohOptions,
    decode,
    encode,
    open_session,
    serve_distance,
    serve_sim_control,
    watch_alive,
)
from protocol.messages import DistanceReply
from protocol.zenoh_config import RENDEZVOUS_ENV
from services.orchestrate import free_port
from tests.loopback import client_session, port, server_session  # noqa: F401 - fixtures

pytestmark = pytest.mark.timeout(120)

K = 3
C = np.array([[0.0, 0.0, 0.3], [0.2, 0.0, 0.6], [0.4, 0.1, 0.8]])
A = np.random.default_rng(0).normal(scale=0.1, size=(K, 3, 7))
LINKS = ("base", "elbow", "hand")
NS = f"test{os.getpid()}"



def euclid(q: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """D (B, P, K) m and G (B, P, K, 7) m/rad of the analytic model."""
    x = C[None] + np.einsum("kij,bj->bki", A, q)           # (B, K, 3)
    diff = x[:, None] - y[None, :, None]                     # (B, P, K, 3)
    d = np.linalg.norm(diff, axis=-1)
    g = np.einsum("kij,bpki->bpkj", A, diff / d[..., None])
    return d, g


def analytic_handler(query: DistanceQuery):
    q = query.q.astype(np.float64)
    if q[0, 0] == 99.0:
        raise RuntimeError("simulated GPU failure")
    if q[0, 0] == 77.0:
        return np.zeros((1, 1), np.float32), None, None     # wrong shape: the server's fault
    if abs(q).max() > 10:
        raise ValidationError(f"q: value {abs(q).max()} rad outside the joint limits [-10, 10]")
    d, g = euclid(q, query.points.astype(np.float64))
    if query.radii is not None:
        d = d - query.radii[None, :, None]
    links = list(query.links) or list(range(K))
    d, g = d[..., links], g[..., links, :]
    grads = query.gradients
    if query.mode is QueryMode.PAIRS:
        i = np.arange(query.batch)
        return DistanceAnswer(d[i, i], g[i, i] if grads else None)
    if query.mode is QueryMode.GRID:
        return DistanceAnswer(d, g if grads else None)
    arg = d.argmin(axis=1)                                   # (B, K)
    b, k = np.meshgrid(np.arange(query.batch), np.arange(d.shape[-1]), indexing="ij")
    return DistanceAnswer(d[b, arg, k], g[b, arg, k] if grads else None, arg)


@pytest.fixture(scope="module")
def keys():
    return Keys("panda", NS)


@pytest.fixture(scope="module")
def service(server_session, keys):
    info = ServerInfo("analytic0", "analytic-v1", link_names=LINKS, joint_names=tuple(f"j{i}" for i in range(7)))
    with serve_distance(server_session, keys, analytic_handler, info, limits=Limits(max_configs=64)) as svc:
        yield svc


@pytest.fixture(scope="module")
def client(client_session, keys, service):
    c = IdfClient(client_session, keys=keys)
    c.wait_for_server(timeout=10)
    return c


RNG = np.random.default_rng(1)
Q = RNG.uniform(-1, 1, size=(4, 7))
Y = RNG.uniform(-0.5, 1.0, size=(5, 3))
R = RNG.uniform(0.0, 0.1, size=5)


def test_min_mode_matches_brute_force_and_finite_differences(client):
    r = client.query(Q, Y, mode="min", gradients=True, radii=R)
    d, g = euclid(Q, Y)
    d = d - R[None, :, None]
    np.testing.assert_allclose(r.distances, d.min(axis=1), atol=1e-6)
    np.testing.assert_array_equal(r.argmin, d.argmin(axis=1))
    assert r.gradients.shape == (4, K, 7) and r.model_id == "analytic-v1" and r.server_id == "analytic0"
    assert r.latency_s >= r.compute_time_s > 0
    b, k = np.meshgrid(np.arange(len(Q)), np.arange(K), indexing="ij")
    np.testing.assert_allclose(r.gradients, g[b, r.argmin, k], atol=1e-6)  # the arg-min point's gradient
    eps = 1e-6  # the reply's gradient is the derivative of the reply's distance w.r.t. q, every row
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        fd = (euclid(Q + dq, Y)[0][b, r.argmin, k] - euclid(Q - dq, Y)[0][b, r.argmin, k]) / (2 * eps)
        np.testing.assert_allclose(r.gradients[..., j], fd, atol=1e-5)


def test_pairs_and_grid_modes_and_link_subsets(client):
    d, g = euclid(Q, Y[:4])
    r = client.query(Q, Y[:4], mode="pairs", gradients=True)
    i = np.arange(4)
    np.testing.assert_allclose(r.distances, d[i, i], atol=1e-6)
    np.testing.assert_allclose(r.gradients, g[i, i], atol=1e-6)
    assert r.argmin is None
    r = client.query(Q, Y, mode="grid", links=["hand", "base"])
    np.testing.assert_allclose(r.distances, euclid(Q, Y)[0][..., [2, 0]], atol=1e-6)
    assert r.gradients is None and r.distances.shape == (4, 5, 2)
    r = client.query(Q[:1].astype(np.float32), Y.astype(np.float32), mode="min", links=[1])
    assert r.distances.shape == (1, 1)
    lean = client.query(Q, Y, mode="min", radii=R, argmin=False)  # distances only, same values
    np.testing.assert_array_equal(lean.distances, client.query(Q, Y, mode="min", radii=R).distances)
    assert lean.argmin is None and lean.gradients is None


def test_async_query_looks_links_up_off_the_event_loop(client_session, keys, service):
    """Links named by string: the first query_async looks the names up (a blocking status get) on
    a worker thread, never on the event loop's; the answer is the named links'."""
    threads = []

    class Recording(IdfClient):
        def statuses(self, timeout: float = 1.0):  # the blocking get
            threads.append(threading.current_thread())
            return super().statuses(timeout)

    fresh = Recording(client_session, keys=keys)

    async def named():
        loop_thread = threading.current_thread()
        r = await fresh.query_async(Q, Y, mode="grid", links=["hand", "base"])
        return loop_thread, r, await fresh.query_async(Q, Y, mode="grid", links=("base",))

    loop_thread, r, again = asyncio.run(named())
    np.testing.assert_allclose(r.distances, euclid(Q, Y)[0][..., [2, 0]], atol=1e-6)
    np.testing.assert_allclose(again.distances, euclid(Q, Y)[0][..., [0]], atol=1e-6)
    assert len(threads) == 1 and threads[0] is not loop_thread  # looked up once, off the loop (then cached)


def test_submitted_queries_are_answered_when_taken(client):
    """IdfClient.submit sends at once and returns a PendingQuery: several are out together, each
    result() is the answer query() gives (the same object on a second call), its latency_s runs
    to the reply's arrival, not to result(); errors are raised by result() — the server's, and
    UNAVAILABLE for a key nobody serves — or by submit() itself for bad arguments."""
    pending = [client.submit(Q, Y), client.submit(Q[:2], Y, mode="grid", gradients=True), client.submit(Q, Y, links=["hand"])]
    assert len({p.request_id for p in pending}) == 3
    assert pending[0].wait(30) and pending[0].done()
    time.sleep(1.0)  # the caller busy with its own work: not counted in latency_s
    first = pending[0].result()
    assert first is pending[0].result() and first.latency_s < 1.0
    np.testing.assert_allclose(first.distances, euclid(Q, Y)[0].min(axis=1), atol=1e-6)
    np.testing.assert_array_equal(first.distances, client.query(Q, Y).distances)
    assert pending[1].wait(float("inf")) and pending[1].wait(-1.0)  # waits are bounded, never refused
    grid = pending[1].result()
    d, g = euclid(Q[:2], Y)
    np.testing.assert_allclose(grid.distances, d, atol=1e-6)
    np.testing.assert_allclose(grid.gradients, g, atol=1e-6)
    np.testing.assert_allclose(pending[2].result().distances, euclid(Q, Y)[0].min(axis=1)[:, [2]], atol=1e-6)
    q99 = np.zeros((1, 7))
    q99[0, 0] = 99.0  # the handler crashes
    failing = client.submit(q99, Y)
    with pytest.raises(InternalError, match="simulated GPU failure"):
        failing.result()
    with pytest.raises(InternalError):  # the same error again
        failing.result()
    with pytest.raises(InvalidArgumentError, match="joint limits"):  # the server's validation
        client.submit(np.full((1, 7), 11.0), Y).result()
    with pytest.raises(UnavailableError):  # nothing serves that server's key
        client.submit(Q, Y, server_id="nobody", timeout=2.0).result()
    with pytest.raises(NonFiniteError):  # refused before sending
        client.submit(Q, Y * np.nan)
    with pytest.raises(InvalidArgumentError, match="timeout"):
        client.submit(Q, Y, timeout=0)
    with client.submit(Q, Y) as p:  # answered before the exit: nothing to cancel
        assert p.result().distances.shape == (4, K)


def test_async_query(client):
    async def both():
        return await asyncio.gather(client.query_async(Q, Y), client.query_async(Q[:2], Y, mode="grid"))

    a, b = asyncio.run(both())
    np.testing.assert_allclose(a.distances, euclid(Q, Y)[0].min(axis=1), atol=1e-6)
    assert b.distances.shape == (2, 5, K)
    np.testing.assert_allclose(b.distances, euclid(Q[:2], Y)[0], atol=1e-6)


def test_provider_sends_groups_at_once_with_the_same_answers(client):
    """services.controller.common.ClientProvider.min_distance_values_many (MPPI's predicted
    obstacles): the groups in flight together give what one query each gives, in order."""
    from services.controller.common import ClientProvider

    prov = ClientProvider(client, timeout_s=2.0)
    groups = [(Q[:3], Y), (Q[1:], Y + 0.1), (Q[:1], Y[:2] - 0.2)]
    radii = R
    many = prov.min_distance_values_many(groups[:2], radii)
    assert [m.shape for m in many] == [(3, K), (3, K)] and all(m.dtype == np.float32 for m in many)
    for (q, y), got in zip(groups[:2], many):
        np.testing.assert_array_equal(got, prov.min_distance_values(q, y, radii))
        np.testing.assert_allclose(got, (euclid(q, y)[0] - radii[None, :, None]).min(axis=1), atol=1e-6)
    assert prov.last_compute_s > 0 and prov.last_latency_s > 0
    before = client.status().requests_ok
    # a bad group (radii of the wrong length) fails the call ...
    with pytest.raises(InvalidArgumentError, match=r"radii: expected shape \(2\), got \(5,\)"):
        prov.min_distance_values_many(groups, radii)
    assert client.status().requests_ok - before == 2  # ... after the good ones were answered
    # each calling thread keeps one event loop (asyncio.run per call cost tens of ms on the main
    # thread); the loop survives a failed call, and another thread gets its own
    loop = prov._event_loop()
    assert not loop.is_running() and prov._event_loop() is loop
    for again, first in zip(prov.min_distance_values_many(groups[:2], radii), many):
        np.testing.assert_array_equal(again, first)
    assert prov._event_loop() is loop
    other: list = []
    t = threading.Thread(target=lambda: other.append((prov._event_loop(), prov.min_distance_values_many(groups[:1], radii))))
    t.start()
    t.join(10)
    assert other and other[0][0] is not loop
    np.testing.assert_array_equal(other[0][1][0], many[0])


def test_server_error_replies_and_keeps_serving(client, client_session, keys, service):
    before = service.status()
    with pytest.raises(InvalidArgumentError) as info:          # decoder: wrong dof
        client.query(np.zeros((1, 6)), Y)
    assert info.value.code is ErrorCode.INVALID_ARGUMENT and "expected dof 7" in info.value.message
    assert info.value.request_id != 0
    with pytest.raises(InvalidArgumentError, match="joint limits"):  # core ValidationError
        client.query(np.full((1, 7), 20.0), Y)
    with pytest.raises(InvalidArgumentError, match="out of range"):
        client.query(Q, Y, links=[5])
    with pytest.raises(TooLargeError, match="65 configurations, limit 64"):
        client.query(np.zeros((65, 7)), Y)
    with pytest.raises(InternalError, match="simulated GPU failure"):
        client.query(np.full((1, 7), 99.0) * np.eye(7)[0], Y)
    with pytest.raises(InternalError, match="invalid answer"):
        client.query(np.eye(7)[:1] * 77.0, Y)
    for raw, code in [(b"\x01\x02garbage", ErrorCode.MALFORMED), (None, ErrorCode.MALFORMED)]:
        replies = list(client_session.get(keys.distance, payload=raw, timeout=2.0))
        assert len(replies) == 1 and replies[0].err is not None
        err = decode(replies[0].err.payload.to_bytes(), DistanceReply, dof=None).error
        assert err.code is code
    assert client.query(Q, Y).distances.shape == (4, K)     # still serving
    after = service.status()
    assert after.requests_invalid - before.requests_invalid == 6
    assert after.requests_failed - before.requests_failed == 2
    assert after.requests_ok - before.requests_ok == 1


def test_timeout_and_unavailable(server_session, client_session):
    keys = Keys("slowbot", NS)

    def slow(query):
        time.sleep(1.0)
        return analytic_handler(query)

    with serve_distance(server_session, keys, slow, ServerInfo("slow0", "m", link_names=LINKS)):
        c = IdfClient(client_session, keys=keys)
        c.wait_for_server(timeout=10)
        t0 = time.perf_counter()
        with pytest.raises(RequestTimeoutError) as info:
            c.query(Q, Y, timeout=0.3)
        assert isinstance(info.value, TimeoutError) and info.value.code is ErrorCode.TIMEOUT
        assert time.perf_counter() - t0 < 1.0
    with pytest.raises(UnavailableError):
        IdfClient(client_session, keys=Keys("nobot", NS)).query(Q, Y, timeout=2.0)
    for bad in (float("inf"), 1e20, True):  # typed errors, not Zenoh's "negative timeout" ValueError
        with pytest.raises(InvalidArgumentError, match="timeout"):
            IdfClient(client_session, keys=Keys("nobot", NS)).query(Q, Y, timeout=bad)


def _in_background(query) -> tuple[threading.Thread, list]:
    """Run ``query()`` on a started thread; the list gets its result or the ProtocolError it raised."""
    box: list = []

    def run() -> None:
        try:
            box.append(query())
        except ProtocolError as exc:
            box.append(exc)

    t = threading.Thread(target=run)
    t.start()
    return t, box


def test_a_query_that_expired_in_the_queue_is_not_computed(server_session, client_session):
    """A query whose timeout_s passed while it waited behind a slow one is answered TIMEOUT without
    reaching the handler (its client gave up), counted in requests_expired; handlers built with
    pass_deadlines get each query's deadline (arrival + timeout_s; inf when it states none)."""
    keys = Keys("queuebot", NS)
    started, seen = threading.Event(), []

    def slow(query, deadline):
        seen.append((query.request_id, query.timeout_s, deadline, time.monotonic()))
        started.set()
        time.sleep(0.6)
        return analytic_handler(query)

    with serve_distance(server_session, keys, slow, ServerInfo("queue0", "m", link_names=LINKS), pass_deadlines=True):
        c = IdfClient(client_session, keys=keys)
        c.wait_for_server(timeout=10)
        t, first = _in_background(lambda: c.query(Q, Y, timeout=5.0))
        assert started.wait(5)
        with pytest.raises(RequestTimeoutError):  # queued behind the first for 0.6 s, beyond its 0.2 s
            c.query(Q, Y, timeout=0.2)
        t.join(10)
        assert len(first) == 1 and first[0].distances.shape == (4, K)
        _wait(lambda: c.status().requests_expired == 1)
        s = c.status()
        assert s.requests_failed == 1 and s.requests_ok == 1
        assert [r[1] for r in seen] == [5.0]  # the expired one never reached the handler
        _, _, deadline, t_in = seen[0]
        assert 0 < deadline - t_in <= 5.0  # the deadline counts from the query's arrival
        # a query stating no timeout_s (an older client) has no deadline
        dq = DistanceQuery(q=Q, points=Y, request_id=5)
        assert dq.timeout_s == 0.0
        replies = list(client_session.get(keys.distance, payload=encode(dq), timeout=5))
        assert replies and replies[0].ok is not None
        assert seen[-1][0] == 5 and seen[-1][2] == float("inf")


def test_a_long_query_answered_in_steps_lets_the_others_through(server_session, client_session):
    """A handler that answers a long query in steps (Continued): a query arriving meanwhile is
    served between its steps, and the long one's answer follows, whole; an exception in a step is
    its error reply; closing the service answers a query still in steps UNAVAILABLE."""
    keys = Keys("stepbot", NS)
    order: list[str] = []
    started = threading.Event()

    def handler(query):
        if query.batch == 1:
            order.append("short")
            return analytic_handler(query)

        def steps():
            for _ in range(6):
                started.set()
                time.sleep(0.1)
                yield
            if query.batch == 3:
                raise ValidationError("q: simulated bad input found in the last slice")
            if query.batch == 2:
                while True:  # never ends: only close() stops it
                    time.sleep(0.02)
                    yield
            order.append("long")
            return analytic_handler(query)

        return Continued(steps())

    svc = serve_distance(server_session, keys, handler, ServerInfo("step0", "m", link_names=LINKS))
    try:
        c = IdfClient(client_session, keys=keys)
        c.wait_for_server(timeout=10)
        t, long = _in_background(lambda: c.query(Q, Y, timeout=10))
        assert started.wait(5)
        short = c.query(Q[:1], Y, timeout=10)
        t.join(10)
        assert order == ["short", "long"]
        d, _ = euclid(Q, Y)
        np.testing.assert_allclose(long[0].distances, d.min(axis=1), atol=1e-6)
        np.testing.assert_allclose(short.distances, d[:1].min(axis=1), atol=1e-6)
        with pytest.raises(InvalidArgumentError, match="last slice"):
            c.query(Q[:3], Y, timeout=10)
        started.clear()
        t, stuck = _in_background(lambda: c.query(Q[:2], Y, timeout=10))  # never answered
        assert started.wait(5)
    finally:
        svc.close()
    t.join(10)
    assert len(stuck) == 1 and isinstance(stuck[0], UnavailableError) and "shutting down" in str(stuck[0])


def test_long_queries_in_steps_count_against_the_queue(server_session, client_session):
    """Queries in steps hold their decoded payloads: beyond queue_size of them a new long query is
    answered UNAVAILABLE at once, like a full queue, while short ones are still served."""
    keys = Keys("busybot", NS)
    release, started = threading.Event(), threading.Event()

    def handler(query):
        if query.batch == 1:
            return analytic_handler(query)

        def steps():
            started.set()
            while not release.wait(0.01):
                yield
            return analytic_handler(query)

        return Continued(steps())

    with serve_distance(server_session, keys, handler, ServerInfo("busy0", "m", link_names=LINKS), queue_size=1):
        c = IdfClient(client_session, keys=keys)
        c.wait_for_server(timeout=10)
        t, first = _in_background(lambda: c.query(Q, Y, timeout=10))
        assert started.wait(5)
        with pytest.raises(UnavailableError, match="busy with 1 long"):
            c.query(Q[:2], Y, timeout=10)
        assert c.query(Q[:1], Y, timeout=10).distances.shape == (1, K)
        release.set()
        t.join(10)
        assert len(first) == 1 and first[0].distances.shape == (4, K)


def test_a_query_in_a_step_longer_than_the_close_wait_is_still_answered(server_session, client_session):
    """close() waits 5 s for the worker; a step still running then must not leave its query
    unanswered: the worker answers it (UNAVAILABLE) as it stops."""
    keys = Keys("slowstepbot", NS)
    started = threading.Event()

    def handler(query):
        def steps():
            started.set()
            time.sleep(5.5)  # longer than close()'s wait for the worker
            yield
            return analytic_handler(query)

        return Continued(steps())

    svc = serve_distance(server_session, keys, handler, ServerInfo("slowstep0", "m", link_names=LINKS))
    c = IdfClient(client_session, keys=keys)
    c.wait_for_server(timeout=10)
    t, errors = _in_background(lambda: c.query(Q, Y, timeout=20))
    assert started.wait(5)
    svc.close()
    t.join(20)
    assert len(errors) == 1 and isinstance(errors[0], UnavailableError) and "shutting down" in str(errors[0])


def test_status_and_liveliness(client, client_session, server_session, keys):
    s = client.status()
    assert s.server_id == "analytic0" and s.ready and s.link_names == LINKS and s.dof == 7
    assert s.limits.max_configs == 64 and s.compute_latency.count >= 1 and s.uptime_s > 0
    events: list[tuple[str, bool]] = []
    watcher = watch_alive(client_session, keys, "server", lambda ident, alive: events.append((ident, alive)))
    _wait(lambda: ("analytic0", True) in events)  # history: the tokens already there
    temp = serve_distance(server_session, keys, analytic_handler, ServerInfo("temp1", "m", link_names=LINKS))
    deadline = time.monotonic() + 5
    while "temp1" not in client.live_servers() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert client.live_servers() == ["analytic0", "temp1"]
    assert [x.server_id for x in client.statuses()] == ["analytic0", "temp1"]
    temp.set_ready(False)
    assert client.status().server_id == "analytic0"          # the ready one
    temp.close()
    deadline = time.monotonic() + 5
    while "temp1" in client.live_servers() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert client.live_servers() == ["analytic0"]
    _wait(lambda: ("temp1", False) in events)
    assert events.index(("temp1", True)) < events.index(("temp1", False))
    watcher.undeclare()


def _wait(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.02)


def test_topics_round_trip_and_rejection(server_session, client_session, keys):
    pub_side, sub_side = Topics(server_session, keys=keys), Topics(client_session, keys=keys)
    got: list[JointCommand] = []
    with sub_side.state_subscriber() as states, sub_side.obstacles_subscriber() as obstacles, \
            pub_side.command_subscriber(got.append) as commands, pub_side.state_publisher() as sp, \
            sub_side.command_publisher() as cp, pub_side.obstacles_publisher() as op:
        time.sleep(0.3)  # declarations propagate
        msg = JointState(positions=Q[0], velocities=Q[1], stamp_ns=5, sequence=1)
        _wait(lambda: (sp.put(msg), states.latest() is not None)[1])
        assert states.recv(timeout=2.0) == msg
        cp.put(JointCommand(values=np.ones(7), mode="acceleration", state_sequence=1))
        _wait(lambda: len(got) == 1)
        assert got[0].mode.value == "acceleration" and got[0].state_sequence == 1
        obs = ObstacleSet(spheres=Spheres(centers=Y, radii=R))
        op.put(obs)
        assert obstacles.recv(timeout=2.0) == obs
        server_session.put(keys.state, b"not a JointState")
        _wait(lambda: states.rejected == 1)
        assert states.last_error.code is ErrorCode.MALFORMED
        server_session.put(keys.state, encode(JointState(positions=np.zeros(6), velocities=np.zeros(6))))
        _wait(lambda: states.rejected == 2)
        assert states.last_error.code is ErrorCode.INVALID_ARGUMENT and states.latest() == msg
        with pytest.raises(InvalidArgumentError, match="expected a JointState"):
            sp.put(obs)  # type: ignore[arg-type]


def test_sim_control(server_session, client_session, keys):
    state = {"q": np.zeros(7), "t": 0.0, "steps": 0}

    def sim(req):
        a = req.action
        if isinstance(a, LoadScenario) and a.name != "two_spheres":
            return SimControlReply(error=ErrorInfo(ErrorCode.INVALID_ARGUMENT, f"scenario {a.name!r} unknown"))
        if isinstance(a, Reset):
            state.update(q=np.zeros(7) if a.positions is None else a.positions, t=0.0, steps=0)
        if isinstance(a, Step):
            state["q"] = state["q"] + 0.01 * a.periods
            state["t"] += 0.005 * a.periods
            state["steps"] += a.periods
        return SimControlReply(state=JointState(positions=state["q"], velocities=np.zeros(7), sequence=state["steps"]),
                               metrics=EpisodeMetrics(scenario="two_spheres", sim_time_s=state["t"], steps=state["steps"]))

    with serve_sim_control(server_session, keys, sim):
        c = SimClient(client_session, keys=keys)
        _wait(lambda: _sim_up(c))
        r = c.reset(positions=np.full(7, 0.5))
        np.testing.assert_array_equal(r.state.positions, np.full(7, 0.5))
        r = c.step(10)
        assert r.metrics.steps == 10 and r.metrics.sim_time_s == pytest.approx(0.05) and r.state.sequence == 10
        assert c.load_scenario(name="two_spheres").metrics.scenario == "two_spheres"
        with pytest.raises(InvalidArgumentError, match="'nope' unknown"):
            c.load_scenario(name="nope")
        with pytest.raises(InvalidArgumentError, match="7"):  # decoder on the sim side: wrong dof
            SimClient(client_session, keys=keys, dof=None).reset(positions=np.zeros(3))
        assert c.metrics().metrics.steps == 10
    with pytest.raises(UnavailableError):
        SimClient(client_session, keys=keys).metrics(timeout=2.0)


def _sim_up(c: SimClient) -> bool:
    try:
        c.metrics(timeout=1.0)
        return True
    except UnavailableError:
        return False


def test_default_sessions_find_each_other(monkeypatch):
    """Three sessions with no flags meet through the loopback rendezvous; the mesh survives
    the rendezvous holder leaving and a later session joins it."""
    monkeypatch.setenv(RENDEZVOUS_ENV, f"tcp/127.0.0.1:{free_port()}")
    key = f"{NS}/discovery"
    sessions = [open_session() for _ in range(3)]
    try:
        for i, s in enumerate(sessions):
            s.declare_queryable(f"{key}/{i}", lambda q, i=i: q.reply(q.key_expr, str(i).encode()))

        def seen_by(s: zenoh.Session) -> set[str]:
            return {r.ok.payload.to_bytes().decode() for r in s.get(f"{key}/*", timeout=1.0, target=zenoh.QueryTarget.ALL,
                                                               consolidation=zenoh.ConsolidationMode.NONE) if r.ok}

        _wait(lambda: all(seen_by(s) == {"0", "1", "2"} for s in sessions), timeout=15)
        sessions.pop(0).close()                  # the rendezvous holder leaves
        sessions.append(open_session())          # a newcomer takes the rendezvous over
        sessions[-1].declare_queryable(f"{key}/3", lambda q: q.reply(q.key_expr, b"3"))
        _wait(lambda: all(seen_by(s) == {"1", "2", "3"} for s in sessions), timeout=15)
    finally:
        for s in sessions:
            s.close()


def test_example_controller_as_a_process(port, server_session, keys, service):
    """protocol/examples/controller.py answers states with velocity commands using the server."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    q_goal, gain, margin, repulsion, max_speed = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]), 1.0, 5.0, 2.0, 2.0
    proc = subprocess.Popen(
        [sys.executable, "-m", "protocol.examples.controller", "--connect", f"tcp/127.0.0.1:{port}",
         "--no-rendezvous", "--robot", "panda", "--q-goal", *map(str, q_goal), "--gain", str(gain),
         "--margin", str(margin), "--repulsion", str(repulsion), "--max-speed", str(max_speed)],
        cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    # the example's command for state Q[0] and spheres (Y[:2], R[:2]), from the analytic model:
    # toward q_goal, plus per link the gradient of its distance to the closest sphere, weighted by
    # how far inside the margin it is (every link here: the margin is 5 m), clipped to max_speed
    d, g = euclid(Q[:1], Y[:2])
    d = d[0] - R[:2, None]                                                   # (P, K)
    arg, k = d.argmin(axis=0), np.arange(K)
    push = np.clip((margin - d[arg, k]) / margin, 0.0, None)
    goal_only = np.clip(gain * (q_goal - Q[0]), -max_speed, max_speed)      # no obstacles (yet)
    expected = np.clip(gain * (q_goal - Q[0]) + repulsion * (push[:, None] * g[0, arg, k]).sum(axis=0),
                       -max_speed, max_speed)
    assert np.abs(expected - goal_only).max() > 0.1 and 0 < np.sum(np.abs(expected) == max_speed) < 7
    # the example uses the default namespace: serve the analytic model there too
    topics = Topics(server_session)
    got: list[JointCommand] = []
    try:
        with serve_distance(server_session, Keys(), analytic_handler, ServerInfo("ex0", "m", link_names=LINKS)) as svc, \
                topics.command_subscriber(got.append), topics.state_publisher() as sp, topics.obstacles_publisher() as op:
            seq = 0

            def tick() -> bool:
                nonlocal seq
                seq += 1
                op.put(ObstacleSet(spheres=Spheres(centers=Y[:2], radii=R[:2])))
                sp.put(JointState(positions=Q[0], velocities=np.zeros(7), sequence=seq))
                # a command from a state answered with distances: neither the goal term alone (no
                # obstacle set received yet) nor the stand-still of a failed query
                return any(not (np.allclose(c.values, goal_only, rtol=0, atol=1e-5) or not c.values.any())
                           for c in list(got))

            try:
                _wait(tick, timeout=60)
            except AssertionError:
                raise AssertionError(f"no command from the server's distances in 60 s: expected {expected}, "
                                     f"got {[c.values for c in got[-3:]]}") from None
            assert svc.status().requests_ok >= 1
            c = next(c for c in list(got) if not (np.allclose(c.values, goal_only, rtol=0, atol=1e-5)
                                                  or not c.values.any()))
            assert c.mode.value == "velocity" and c.values.shape == (7,)
            np.testing.assert_allclose(c.values, expected, rtol=0, atol=1e-5)  # the server's gradients, used
            assert 1 <= c.state_sequence <= seq and c.sequence == c.state_sequence  # the state it answers
    finally:
        proc.terminate()
        out = proc.communicate(timeout=10)[0].decode()
    assert proc.returncode in (0, -15), out
