"""FleetClient against two real ``idf-server`` processes on CPU over loopback Zenoh.

Answers through the fleet must be bitwise those of a single server (same model, same device:
the CPU kernels are row-independent, so a batch cut along B gives the same bits); a large batch
is split across both servers and reassembled in order; SIGKILLing a server while a share is in
flight on it and while a stream of queries runs loses no query; the live set follows servers
appearing and disappearing. In-process stand-in servers (``serve_distance``) cover what the real
server cannot be made to do: other models, small limits, TOO_LARGE on an advertised size.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from idf.errors import ConfigError
from idf.robot import load_robot
from protocol import (
    DistanceAnswer,
    IdfClient,
    InvalidArgumentError,
    Keys,
    Limits,
    ServerInfo,
    TooLargeError,
    UnavailableError,
    serve_distance,
)
from protocol.convert import REPLY_ENVELOPE_BYTES
from protocol.fleet import FleetClient, FleetConfig, max_rows
from protocol.messages import DistanceQuery, QueryMode, ServerStatus
from tests.loopback import port, server_session  # noqa: F401 - fixtures

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
NS = f"fleet{os.getpid()}"
SPLIT = FleetConfig(split_evaluations=256)   # tiny threshold: CPU-sized queries get split



def start_server(server_id: str, namespace: str, zenoh_args: list[str], log_dir: Path,
                 wrapper: list[str] | None = None) -> subprocess.Popen:
    """An ``idf-server`` process on CPU (shipped Panda model); read its ready line with wait_ready."""
    cmd = [*(wrapper or []), sys.executable, "-m", "services.idf_server", "--device", "cpu", "--server-id", server_id,
           "--namespace", namespace, "--log-level", "WARNING", *zenoh_args]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    err = open(log_dir / f"{server_id}.log", "wb")
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=err)


def wait_ready(proc: subprocess.Popen, what: str, timeout: float = 60.0) -> str:
    """The ``{"event": "ready"...}`` line a service prints once serving."""
    lines: list[bytes] = []
    ready = threading.Event()

    def read() -> None:  # to the end, so the pipe never fills; other libraries (Warp) print too
        for line in iter(proc.stdout.readline, b""):  # type: ignore[union-attr]
            lines.append(line)
            if line.startswith(b'{"event": "ready"'):
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    if not ready.wait(timeout):
        raise AssertionError(f"{what} did not start within {timeout} s (rc={proc.poll()}, stdout {lines[-5:]!r})")
    return next(line for line in lines if line.startswith(b'{"event": "ready"')).decode()


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def wait_until(predicate, timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not met within {timeout} s")
        time.sleep(0.02)


def inputs(b: int, p: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q (b, 7) rad inside the Panda's limits, points (p, 3) m and radii (p,) m."""
    robot = load_robot("panda", shared=True)
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.lower, robot.upper, (b, 7)).astype(np.float32)
    return q, rng.uniform(-0.7, 0.7, (p, 3)).astype(np.float32), rng.uniform(0, 0.05, p).astype(np.float32)


def assert_same(a, b) -> None:
    """Bitwise equal results (distances, gradients, argmin)."""
    for name in ("distances", "gradients", "argmin"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)


def echo_answer(dq: DistanceQuery):
    """Stand-in answer: distances are q[:, 0] repeated over 3 links."""
    d = np.repeat(dq.q[:, :1], 3, axis=1)
    return DistanceAnswer(d, None, np.zeros(d.shape, np.int32) if dq.mode is QueryMode.MIN else None)


# ---------------------------------------------------------------- fixtures: two real servers


@pytest.fixture(scope="module")
def session(server_session):
    """The tests' session (tests/loopback.py's listening one): the servers connect to it."""
    return server_session


@pytest.fixture(scope="module")
def servers(session, port, tmp_path_factory):
    logs = tmp_path_factory.mktemp("fleet-logs")
    args = ["--connect", f"tcp/127.0.0.1:{port}", "--no-rendezvous"]
    procs = {sid: start_server(sid, NS, args, logs) for sid in ("s0", "s1")}
    try:
        for sid, p in procs.items():
            wait_ready(p, sid)
        yield procs
    finally:
        for p in procs.values():
            stop(p)


@pytest.fixture(scope="module")
def keys():
    return Keys("panda", NS)


@pytest.fixture(scope="module")
def single(session, keys, servers):
    c = IdfClient(session, keys=keys)
    c.wait_for_server(timeout=20)
    return c


@pytest.fixture()
def fleet(session, keys, servers):
    with FleetClient(session, keys=keys, config=SPLIT) as f:
        f.wait_for_servers(2, timeout=20)
        yield f


# ---------------------------------------------------------------- tests


def test_small_queries_go_whole_and_match_a_single_server(fleet, single, session, keys):
    q, y, r = inputs(4, 6)
    whole = {sid: single.query(q, y, mode="min", gradients=True, radii=r, server_id=sid) for sid in ("s0", "s1")}
    assert whole["s0"].server_id == "s0" and whole["s1"].server_id == "s1"
    assert_same(whole["s0"], whole["s1"])                      # same model, same device: same bits
    assert_same(single.query(q, y, mode="min", gradients=True, radii=r), whole["s0"])   # the shared key
    used = set()
    for _ in range(4):
        res = fleet.query(q, y, mode="min", gradients=True, radii=r)
        assert_same(res, whole["s0"])
        assert len(fleet.last_trace.shares) == 1 and fleet.last_trace.attempts == 1
        used.add(res.server_id)
        assert res.latency_s >= res.compute_time_s > 0 and res.model_id == whole["s0"].model_id
    assert used == {"s0", "s1"}                                  # idle servers tie: round robin breaks it
    assert_same(asyncio.run(fleet.query_async(q, y, mode="min", gradients=True, radii=r)), whole["s0"])
    pending = [fleet.submit(q, y, mode="min", gradients=True, radii=r) for _ in range(3)]  # out together
    for p in pending:
        assert_same(p.result(), whole["s0"])
    assert len({p.request_id for p in pending}) == 3
    assert fleet.submit(q, y, server_id="s1").result().server_id == "s1"
    assert fleet.query(q, y, server_id="s1").server_id == "s1"
    with FleetClient(session, keys=keys, config=FleetConfig(policy="round_robin")) as rr:
        rr.wait_for_servers(2, timeout=20)
        ids = [rr.query(q, y, timeout=5).server_id for _ in range(4)]
        assert ids[0] != ids[1] and ids[:2] == ids[2:]


def test_shared_key_is_answered_by_exactly_one_server(single):
    before = {s.server_id: s.requests_ok for s in single.statuses()}
    q, y, _ = inputs(2, 3)
    for _ in range(6):
        single.query(q, y, timeout=5)
    after = {s.server_id: s.requests_ok for s in single.statuses()}
    assert sum(after.values()) - sum(before.values()) == 6


@pytest.mark.parametrize("mode", ["min", "grid", "pairs"])
def test_large_batch_is_split_across_both_servers_and_reassembled(fleet, single, mode):
    b, p = (300, 300) if mode == "pairs" else (50, 11)
    q, y, r = inputs(b, p, seed=3)
    links = [8, 0, 3] if mode == "grid" else None
    ref = single.query(q, y, mode=mode, gradients=True, radii=r, links=links, server_id="s0", timeout=10)
    res = fleet.query(q, y, mode=mode, gradients=True, radii=r, links=links, timeout=10)
    assert_same(res, ref)
    trace = fleet.last_trace
    assert [s[:2] for s in trace.shares] == [(0, b // 2), (b // 2, b)]
    assert {s[2] for s in trace.shares} == {"s0", "s1"} and set(res.server_id.split(",")) == {"s0", "s1"}
    assert res.request_id == trace.request_id and res.latency_s >= res.compute_time_s
    if mode == "min":  # argmin indexes the query's points (never split): the minimiser's distance
        d_all = single.query(q, y, mode="grid", radii=r, server_id="s1", timeout=10).distances   # (B, P, K)
        picked = np.take_along_axis(d_all, res.argmin[:, None, :].astype(np.int64), axis=1)[:, 0]
        np.testing.assert_allclose(picked, res.distances, atol=1e-6)


def test_bad_input_is_raised_not_retried(fleet):
    q, y, _ = inputs(2, 3)
    with pytest.raises(InvalidArgumentError, match="dof 7"):
        fleet.query(np.zeros((300, 6), np.float32), y)          # split, every share invalid
    with pytest.raises(InvalidArgumentError, match="outside joint"):
        fleet.query(np.full((1, 7), 3.5, np.float32), y)        # the server's joint-limit check
    assert all(v.shares_failed == 0 for v in fleet.servers())
    with pytest.raises(ConfigError, match="policy"):
        FleetConfig(policy="random")
    with pytest.raises(ConfigError, match="split_evaluations"):
        FleetConfig(split_evaluations=0)


def test_live_set_and_model_groups_follow_servers(fleet, session, keys):
    views = {v.server_id: v for v in fleet.servers()}
    assert set(views) == {"s0", "s1"} and all(v.ready for v in views.values())
    assert len({v.model_id for v in views.values()}) == 1 and views["s0"].device.startswith("cpu")
    q, y, _ = inputs(2, 3)

    def zeros(dq: DistanceQuery):
        return DistanceAnswer(np.zeros(dq.distances_shape(9), np.float32), None,
                              np.zeros(dq.distances_shape(9), np.int32) if dq.mode is QueryMode.MIN else None)

    other = serve_distance(session, keys, zeros, ServerInfo("other", "zeros-v1", link_names=tuple("abcdefghi")))
    try:
        wait_until(lambda: "other" in fleet.live_servers() and any(v.ready for v in fleet.servers()
                                                                  if v.server_id == "other"), what="'other' joins")
        for _ in range(4):   # the majority model answers; the odd one out gets nothing
            assert fleet.query(q, y).server_id in ("s0", "s1")
        with FleetClient(session, keys=keys, config=FleetConfig(model_id="zeros-v1")) as pinned:
            pinned.wait_for_servers(1, timeout=10)
            assert pinned.query(q, y).server_id == "other"
    finally:
        other.close()
    wait_until(lambda: "other" not in fleet.live_servers(), what="'other' leaves")


def test_no_server_is_unavailable_within_the_timeout(session):
    with FleetClient(session, keys=Keys("panda", f"{NS}-empty")) as empty:
        t0 = time.monotonic()
        with pytest.raises(UnavailableError, match="no ready distance server"):
            empty.query(*inputs(1, 2)[:2], timeout=0.3)
        assert 0.25 < time.monotonic() - t0 < 2.0


def test_limits_force_more_shares_and_too_large_halves(session, keys):
    """Stand-ins: one advertises max_configs 8 (the fleet cuts to fit), one says TOO_LARGE above 4
    rows while advertising the defaults (the fleet halves the share until it fits)."""
    def picky(dq: DistanceQuery):
        if dq.batch > 4:
            raise TooLargeError(f"q: {dq.batch} configurations, this stand-in takes 4")
        return echo_answer(dq)

    q = np.arange(30, dtype=np.float32)[:, None] * np.ones((1, 7), np.float32) / 10
    y = np.zeros((2, 3), np.float32)
    for sid, handler, limits in [("small", echo_answer, Limits(max_configs=8)), ("picky", picky, Limits())]:
        k = Keys("panda", f"{NS}-{sid}")
        with serve_distance(session, k, handler, ServerInfo(sid, "m", link_names=("a", "b", "c")), limits=limits), \
                FleetClient(session, keys=k) as f:
            f.wait_for_servers(1, timeout=10)
            r = f.query(q, y, timeout=5)
            np.testing.assert_array_equal(r.distances, np.repeat(q[:, :1], 3, axis=1))
            rows = [b - a for a, b, _ in f.last_trace.shares]
            assert sum(rows) == 30 and max(rows) <= (8 if sid == "small" else 4), rows


def test_every_share_states_the_time_left_as_its_timeout(session):
    """Protocol 1.3: each share a fleet sends carries timeout_s = the caller's deadline left at
    sending (> 0, less than the caller's timeout), so a server drops it once it passed."""
    k = Keys("panda", f"{NS}-timeouts")
    seen: list[float] = []

    def recording(dq: DistanceQuery):
        seen.append(dq.timeout_s)
        time.sleep(0.05)
        return echo_answer(dq)

    q = np.arange(30, dtype=np.float32)[:, None] * np.ones((1, 7), np.float32) / 10
    y = np.zeros((2, 3), np.float32)
    with serve_distance(session, k, recording, ServerInfo("rec", "m", link_names=("a", "b", "c")),
                        limits=Limits(max_configs=8)), FleetClient(session, keys=k) as f:
        f.wait_for_servers(1, timeout=10)
        f.query(q, y, timeout=5)
    assert len(seen) == 4 and all(0 < t < 5 for t in seen), seen


def test_unavailable_is_retried_elsewhere_and_a_hung_server_is_hedged(session):
    k = Keys("panda", f"{NS}-retry")
    info = lambda sid: ServerInfo(sid, "echo-v1", link_names=("a", "b", "c"))  # noqa: E731
    release = threading.Event()

    def busy(dq):
        raise UnavailableError("stand-in: queue full")

    def hung(dq):
        release.wait(5.0)
        return echo_answer(dq)

    q, y = np.full((2, 7), 0.25, np.float32), np.zeros((1, 3), np.float32)
    try:
        with serve_distance(session, k, busy, info("busy")), serve_distance(session, k, echo_answer, info("ok")), \
                FleetClient(session, keys=k, config=FleetConfig(policy="round_robin")) as f:
            f.wait_for_servers(2, timeout=10)
            for _ in range(4):
                assert f.query(q, y, timeout=2).server_id == "ok"
            views = {v.server_id: v for v in f.servers()}
            assert views["busy"].shares_failed >= 1 and views["busy"].suspended and views["ok"].shares_ok == 4
            assert f.stats().retries == views["busy"].shares_failed
        with serve_distance(session, k, hung, info("hung")), serve_distance(session, k, echo_answer, info("ok")), \
                FleetClient(session, keys=k, config=FleetConfig(policy="round_robin", hedge_after_s=0.1)) as f:
            f.wait_for_servers(2, timeout=10)
            for _ in range(2):   # one of the two lands on "hung" first
                t0 = time.monotonic()
                assert f.query(q, y, timeout=3).server_id == "ok" and time.monotonic() - t0 < 1.5
            assert f.stats().hedges >= 1
            release.set()   # let "hung" finish before its service closes
    finally:
        release.set()


def test_busy_counts_only_queries_that_were_computed():
    """The fleet's load estimate: answered and failed queries × mean compute time over the status
    period; those answered TIMEOUT or CANCELLED (mostly from the queue) are left out."""
    from protocol.fleet import _busy
    from protocol.messages import LatencyStats

    def status(t, ok=0, failed=0, expired=0, cancelled=0):
        return ServerStatus(server_id="x", uptime_s=t, requests_ok=ok, requests_failed=failed,
                            requests_expired=expired, requests_cancelled=cancelled,
                            compute_latency=LatencyStats(10, 0.01, 0.01, 0.01, 0.01, 0.01))

    prev = status(10.0)
    assert _busy(None, prev) == 0.0 and _busy(prev, prev) == 0.0
    assert _busy(prev, status(11.0, ok=20, failed=10)) == pytest.approx(0.3)
    assert _busy(prev, status(11.0, ok=20, failed=10, expired=4, cancelled=6)) == pytest.approx(0.2)
    assert _busy(prev, status(11.0, ok=200)) == 1.0


def test_max_rows_follows_each_limit():
    def status(**limits) -> ServerStatus:
        return ServerStatus(server_id="x", link_names=tuple("abcdefghi"), limits=Limits(**limits))

    q, y, _ = inputs(3, 20)
    mn, pairs = DistanceQuery(q=q, points=y, mode="min"), DistanceQuery(q=q, points=y[:3], mode="pairs")
    assert max_rows(mn, status(max_evaluations=10_000)) == 500                       # evaluations / 20 points
    reply_row = 4 * 9 * (1 + 7 + 1)                                # K × (distance + 7 gradients + argmin) × 4 B
    with_grads = DistanceQuery(q=q, points=y, mode="min", gradients=True)
    assert max_rows(with_grads, status(max_reply_bytes=50 * reply_row + REPLY_ENVELOPE_BYTES)) == 50
    assert max_rows(pairs, status(max_configs=1000)) == 1000 and max_rows(pairs, status(max_points=70)) == 70
    assert max_rows(mn, status(max_payload_bytes=4096 + 240 + 28 * 10)) == 10        # slack + points + rows × 28 B


def test_killing_a_server_mid_query_and_mid_stream_loses_no_query(fleet, single, servers, session, keys):
    """SIGKILL s1 while a big query has a share in flight on it and two threads stream small queries."""
    q, y, r = inputs(320, 24, seed=5)   # 8 shares of 40 rows, one at a time per server: s1 always busy
    ref = single.query(q, y, mode="min", gradients=True, radii=r, server_id="s0", timeout=30)
    qs, ys, rs = inputs(3, 5, seed=6)
    small_ref = single.query(qs, ys, mode="min", gradients=True, radii=rs, server_id="s0")
    results, errors, big, stop_stream = [], [], [], threading.Event()

    def stream() -> None:
        while not stop_stream.is_set():
            try:
                res = fleet.query(qs, ys, mode="min", gradients=True, radii=rs, timeout=5)
                assert_same(res, small_ref)
                results.append(res.server_id)
            except Exception as exc:  # noqa: BLE001 - collected and reported
                errors.append(exc)

    cfg = FleetConfig(split_evaluations=256, shares_per_server=4, max_in_flight_per_server=1)
    with FleetClient(session, keys=keys, config=cfg) as bulk:
        bulk.wait_for_servers(2, timeout=20)

        def big_query() -> None:
            big.append(bulk.query(q, y, mode="min", gradients=True, radii=r, timeout=30))
            big.append(bulk.last_trace)

        threads = [threading.Thread(target=stream) for _ in range(2)] + [threading.Thread(target=big_query)]
        for t in threads:
            t.start()
        try:
            wait_until(lambda: len(results) > 4 and not big and any(v.server_id == "s1" and v.in_flight
                                                                    for v in bulk.servers()),
                       what="a share of the big query in flight on s1")
            servers["s1"].send_signal(signal.SIGKILL)
            servers["s1"].wait(5)
            wait_until(lambda: "s1" not in fleet.live_servers(), what="s1 leaves the live set")
            n = len(results)
            wait_until(lambda: len(results) > n + 5, what="the stream goes on with s0")
        finally:
            stop_stream.set()
            for t in threads:
                t.join(40)
        stats = bulk.stats()
    assert not errors, errors[:3]
    assert len(big) == 2, "the big query did not finish"
    assert_same(big[0], ref)
    trace = big[1]
    assert [s[:2] for s in trace.shares] == [(i * 40, i * 40 + 40) for i in range(8)]
    assert stats.retries >= 1 and trace.attempts >= 9 and trace.shares[-1][2] == "s0"
    assert fleet.live_servers() == ["s0"] and set(results[-5:]) == {"s0"}
