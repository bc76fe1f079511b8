"""What the low-latency request path must keep: the worker's bounded queue and batching over real
Zenoh (queue full → UNAVAILABLE at once, queries queued during a launch come as one batch, a
closing server rejects what is queued), and the codec's fast paths accepting and rejecting exactly
what the general checks do. No timing assertions (speed: ``python -m protocol.bench``)."""

from __future__ import annotations

import os
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from protocol import (
    DistanceAnswer,
    DistanceQuery,
    ErrorCode,
    IdfClient,
    Keys,
    ServerInfo,
    UnavailableError,
    ZenohOptions,
    decode_query,
    encode,
    open_session,
    serve_distance,
)
from protocol.codec import decode_reply, encode_reply, to_protobuf
from protocol.errors import InvalidArgumentError, NonFiniteError, ProtocolError
from protocol.messages import DistanceReply, QueryMode
from services.orchestrate import free_port

pytestmark = pytest.mark.timeout(120)

K = 3
LINKS = ("a", "b", "c")
NS = f"lat{os.getpid()}"
Q = np.zeros((1, 7), np.float32)
Y = np.zeros((2, 3), np.float32)


def zeros(query: DistanceQuery) -> DistanceAnswer:
    shape = query.distances_shape(K)
    g = np.zeros((*shape, query.dof), np.float32) if query.gradients else None
    return DistanceAnswer(np.zeros(shape, np.float32), g, np.zeros(shape, np.int32) if query.mode is QueryMode.MIN else None)


class Gate:
    """A handler that blocks in its first call until released, recording the batch sizes."""

    def __init__(self):
        self.entered, self.release = threading.Event(), threading.Event()
        self.batches: list[int] = []

    def one(self, query: DistanceQuery) -> DistanceAnswer:
        return self.many([query])[0]

    def many(self, queries: list[DistanceQuery]) -> list[DistanceAnswer]:
        self.batches.append(len(queries))
        self.entered.set()
        assert self.release.wait(30)
        return [zeros(q) for q in queries]


@pytest.fixture(scope="module")
def sessions():
    port = free_port()
    with open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as server, \
            open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as client:
        yield server, client


def _wait(cond, what: str) -> None:
    deadline = time.monotonic() + 10
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


def _serve(sessions, name: str, gate: Gate, **kwargs):
    server, client_session = sessions
    keys = Keys("panda", f"{NS}/{name}")
    svc = serve_distance(server, keys, gate.one, ServerInfo(f"{name}0", "zeros", link_names=LINKS),
                         batch_handler=gate.many, **kwargs)
    client = IdfClient(client_session, keys=keys)
    client.wait_for_server(timeout=10)
    return svc, client


def test_full_queue_is_answered_unavailable_at_once(sessions):
    gate = Gate()
    svc, client = _serve(sessions, "full", gate, max_batch=8, queue_size=2)
    with ThreadPoolExecutor(4) as pool:
        try:
            busy = pool.submit(client.query, Q, Y, timeout=20)
            assert gate.entered.wait(10)  # the worker is in the handler: the queue fills up
            queued = [pool.submit(client.query, Q, Y, timeout=20) for _ in range(2)]
            _wait(lambda: svc._worker._queue.qsize() == 2, "two queued queries")
            with pytest.raises(UnavailableError, match="queue full"):
                client.query(Q, Y, timeout=20)  # answered while the handler still blocks
        finally:
            gate.release.set()
        for f in [busy, *queued]:
            assert f.result(20).distances.shape == (1, K)
    assert gate.batches == [1, 2]  # the two that queued during the launch came as one batch
    svc.close()


def test_batches_wait_for_more_only_with_max_wait(sessions):
    gate = Gate()
    gate.release.set()
    svc, client = _serve(sessions, "wait", gate, max_batch=3, max_wait_s=2.0)
    with ThreadPoolExecutor(3) as pool:  # three queries within the window: one full batch, sent at once
        done = [pool.submit(client.query, Q, Y, timeout=20) for _ in range(3)]
        for f in done:
            assert f.result(20).distances.shape == (1, K)
    assert gate.batches == [3]
    client.query(Q, Y, timeout=20)  # alone: served once max_wait_s is over, as a batch of one
    assert gate.batches == [3, 1]
    svc.close()


def test_closing_server_rejects_what_is_queued(sessions):
    gate = Gate()
    svc, client = _serve(sessions, "close", gate, max_batch=1, queue_size=8)
    with ThreadPoolExecutor(4) as pool:
        busy = pool.submit(client.query, Q, Y, timeout=20)
        assert gate.entered.wait(10)
        queued = [pool.submit(client.query, Q, Y, timeout=20) for _ in range(2)]
        _wait(lambda: svc._worker._queue.qsize() == 2, "two queued queries")
        closing = pool.submit(svc.close)
        _wait(lambda: svc._worker._closing, "close() to start")
        gate.release.set()
        closing.result(20)
        assert busy.result(20).distances.shape == (1, K)  # the query being served is answered
        for f in queued:
            with pytest.raises(UnavailableError, match="shutting down"):
                f.result(20)


# ---------------------------------------------------------------- codec fast paths


def test_decoded_arrays_are_writable_native_copies():
    q = DistanceQuery(q=np.ones((2, 7), ">f8"), points=np.ones((3, 3)), gradients=True)
    back = decode_query(encode(q))
    assert back.q.dtype == np.float64 and back.q.dtype.isnative and back.q.flags.writeable and back.q.flags.c_contiguous
    back.q[0, 0] = 5.0  # a copy, not a view of the payload
    assert back == decode_query(encode(back)) and back.q[0, 0] == 5.0


def test_constructor_normalizes_what_the_fast_path_does_not_take():
    q = np.arange(14, dtype=np.float64).reshape(7, 2).T  # not C-contiguous
    dq = DistanceQuery(q=q, points=[[0, 0, 1]], mode=QueryMode.MIN, links=[2, 0], request_id=np.uint64(3))
    assert dq.q.flags.c_contiguous and np.array_equal(dq.q, q) and dq.points.dtype == np.float64
    assert dq.links == (2, 0) and type(dq.request_id) is int and dq.mode is QueryMode.MIN
    assert DistanceQuery(q=Q, points=Y, mode="grid").mode is QueryMode.GRID
    with pytest.raises(InvalidArgumentError, match="mode: got 'MIN'"):
        DistanceQuery(q=Q, points=Y, mode="MIN")
    with pytest.raises(InvalidArgumentError, match="gradients: expected a bool"):
        DistanceQuery(q=Q, points=Y, gradients=1)
    with pytest.raises(InvalidArgumentError, match="radii: expected values >= 0"):
        DistanceQuery(q=Q, points=Y, radii=np.array([0.1, -0.1], np.float32))


def test_finite_checks_are_exact():
    for big in (np.full((1, 3), 1e308), np.full((1000, 3), 3e38, np.float32)):  # finite; their sums overflow
        assert decode_query(encode(DistanceQuery(q=Q, points=big))).points.max() == big.max()
    for bad, where in ((np.nan, [2, 1]), (-np.inf, [0, 0])):
        pts = np.zeros((1000, 3), np.float32)
        pts[tuple(where)] = bad
        p = to_protobuf(DistanceQuery(q=Q, points=np.zeros((1000, 3), np.float32)))
        p.points.raw_contents = pts.tobytes()
        with pytest.raises(NonFiniteError, match=re.escape(f"points: expected finite values, got {bad} at index {where}")):
            decode_query(p.SerializeToString())


def test_unrepresentable_tensor_shape_is_invalid_argument_not_a_crash():
    p = to_protobuf(DistanceQuery(q=Q, points=Y))
    p.points.shape[:] = [0, 2**63]  # no bytes, but more dimensions than numpy allows
    p.points.raw_contents = b""
    with pytest.raises(ProtocolError) as info:
        decode_query(p.SerializeToString())
    assert info.value.code is ErrorCode.INVALID_ARGUMENT


def test_reply_checks_on_both_sides():
    dq = DistanceQuery(q=Q, points=Y, gradients=True, request_id=9)
    d, g, a = np.zeros((1, K), np.float32), np.zeros((1, K, 7), np.float32), np.ones((1, K), np.int32)
    reply = decode_reply(encode_reply(dq, d, g, a, model_id="m", server_id="s"), dq)
    assert reply.request_id == 9 and reply.argmin.tolist() == [[1] * K] and reply.compute_time_s == 0.0
    with pytest.raises(InvalidArgumentError, match="argmin: index 2 out of range for 2 points"):
        encode_reply(dq, d, g, a + 1)
    with pytest.raises(InvalidArgumentError, match="argmin: expected indices >= 0"):
        encode_reply(dq, d, g, a - 2)
    with pytest.raises(NonFiniteError, match="gradients"):
        encode_reply(dq, d, np.full((1, K, 7), np.inf, np.float32), a)
    with pytest.raises(NonFiniteError, match="compute_time_s"):
        encode_reply(dq, d, g, a, compute_time_s=float("nan"))
    with pytest.raises(TypeError, match="every field"):
        DistanceReply._from_fields(distances=d)


class Formula:
    """A handler whose answer is a function of the query (:func:`formula`), batched or not."""

    def one(self, query: DistanceQuery) -> DistanceAnswer:
        return formula(query)

    def many(self, queries: list[DistanceQuery]) -> list[DistanceAnswer]:
        return [formula(q) for q in queries]


def formula(query: DistanceQuery) -> DistanceAnswer:
    """MIN over the points of ``d[b, p, k] = (k + 1)·Σq[b] + y[p]·q[b, k:k+3] − r[p]`` (float32),
    its argmin, and gradients ``(k + 1)·q[b, j] + argmin``: every output depends on q, y and r."""
    q, y = np.asarray(query.q, np.float32), np.asarray(query.points, np.float32)
    r = np.zeros(len(y), np.float32) if query.radii is None else np.asarray(query.radii, np.float32)
    k1 = np.arange(1, K + 1, dtype=np.float32)
    w = np.stack([q[:, k:k + 3] for k in range(K)], axis=2)  # (B, 3, K)
    d = q.sum(1)[:, None, None] * k1 + y @ w - r[None, :, None]  # (B, P, K)
    arg = d.argmin(1).astype(np.int32)
    g = q[:, None, :] * k1[None, :, None] + arg[:, :, None].astype(np.float32)  # (B, K, dof)
    return DistanceAnswer(d.min(1), g if query.gradients else None, arg)


def test_polling_server_and_client_answer_like_blocking_ones(sessions):
    """spin_s on both sides (poll before blocking): the same answers, batching of what queued
    the client still validates before sending, a client with nothing to answer it still fails
    fast (UNAVAILABLE when the get ends, not at its timeout)."""
    from protocol.transport import spin_until
    import queue as queue_mod

    rng = np.random.default_rng(7)
    inputs = [(rng.uniform(-2, 2, (2, 7)).astype(np.float32), rng.uniform(-1, 1, (4, 3)).astype(np.float32),
               rng.uniform(0, 0.2, 4).astype(np.float32)) for _ in range(3)]
    svc, client = _serve(sessions, "spin", Formula(), max_batch=4, spin_s=0.05)
    blocking_svc, _ = _serve(sessions, "block", Formula(), max_batch=4)  # spin_s = 0
    spinning = IdfClient(sessions[1], keys=client.keys, spin_s=0.05)
    on_blocking_server = [IdfClient(sessions[1], keys=blocking_svc.keys, spin_s=s) for s in (0.0, 0.05)]
    for q, y, r in inputs:  # in turn, so a reply of another query (or a stale one) would not match
        want = formula(DistanceQuery(q=q, points=y, radii=r, mode="min", gradients=True))
        assert len(np.unique(want.argmin)) > 1 and np.ptp(want.distances) > 0  # not a constant answer
        for c in (client, spinning, *on_blocking_server):
            got = c.query(q, y, radii=r, mode="min", gradients=True, timeout=10)
            for name in ("distances", "gradients", "argmin"):
                a, b = getattr(got, name), getattr(want, name)
                assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), (name, c.spin_s)
    blocking_svc.close()
    with pytest.raises(InvalidArgumentError):
        spinning.query(np.full((1, 7), np.nan, np.float32), Y, timeout=10)
    nobody = IdfClient(sessions[1], keys=Keys("panda", f"{NS}/nobody"), spin_s=0.05)
    t0 = time.monotonic()
    with pytest.raises(UnavailableError):
        nobody.query(Q, Y, timeout=5.0)
    assert time.monotonic() - t0 < 4.5  # ended with the get, not by the timeout
    box = queue_mod.SimpleQueue()
    assert spin_until(box, 0.01) is False
    box.put(1)
    assert spin_until(box, 10.0) is True
    svc.close()
