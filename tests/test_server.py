"""idf-server: the real server process over real Zenoh on loopback, against the torch reference."""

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

from idf.model.torch_model import reference
from idf.model.weights import Architecture, IdfWeights, load_weights, save_weights
from idf.robot import load_robot
from protocol import IdfClient
from protocol.errors import ErrorCode, ProtocolError, QueryCancelledError, RequestTimeoutError
from protocol.keys import Keys
from protocol.messages import DistanceQuery, QueryMode
from protocol.zenoh_config import ZenohOptions, open_session
from services.idf_server.engine import IdfEngine
from idf.errors import ConfigError, ValidationError
from services.idf_server.server import DEFAULT_MODEL, DistanceHandler, IdfServer, ServerConfig
from services.orchestrate import free_port

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = load_weights(DEFAULT_MODEL)
ROBOT = load_robot(shared=True)
D_TOL = 1e-5  # m
G_TOL = 1e-4  # relative, with a floor of 0.05 m/rad (see tests/test_kernels.py)



def start_server(rdv: str, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, IDF_ZENOH_RENDEZVOUS=rdv, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "services.idf_server", "--device", "cpu", "--log-level", "WARNING", *extra],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read() if proc.stdout else ""


@pytest.fixture(scope="module")
def stack():
    rdv = f"tcp/127.0.0.1:{free_port()}"
    proc = start_server(rdv, "--server-id", "t0")
    session = open_session(ZenohOptions(rendezvous=rdv))
    client = IdfClient(session)
    try:
        client.wait_for_server(timeout=120)
        yield rdv, session, client, proc
    finally:
        session.close()
        stop(proc)


def check_close(dist, grad, ref_d, ref_g):
    assert np.max(np.abs(dist - ref_d)) <= D_TOL
    if grad is not None:
        err = np.abs(grad - ref_g)
        tol = G_TOL * np.maximum(np.abs(ref_g), 0.05)
        # a pair that sits on a ReLU kink has no defined Jacobian: allow a tiny fraction
        assert np.mean(err > tol) <= 0.01, f"{np.mean(err > tol):.3%} of gradient entries off"


def sample(rng, b, p):
    return ROBOT.random_configurations(b, rng), rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.2], (p, 3))


def check_small_min_query(client, rng, b=2, p=4):
    """A b × p MIN query answered right (against torch): the server serves on."""
    q, y = sample(rng, b, p)
    res = client.query(q, y, mode="min", timeout=60)
    d, _ = reference(WEIGHTS, np.repeat(q, p, 0), np.tile(y, (b, 1)))
    assert np.max(np.abs(res.distances - d.reshape(b, p, 9).min(1))) <= D_TOL
    return res


def test_every_mode_matches_torch(stack):
    _, _, client, _ = stack
    rng = np.random.default_rng(1)
    q, y = sample(rng, 5, 33)
    r = rng.uniform(0, 0.1, 33)
    # pairs
    res = client.query(q, y[:5], mode="pairs", gradients=True, radii=r[:5], timeout=30)
    d, g = reference(WEIGHTS, q, y[:5])
    check_close(res.distances, res.gradients, d - r[:5, None], g)
    assert res.model_id == WEIGHTS.model_id
    # grid, with a link subset
    res = client.query(q, y, mode="grid", gradients=True, links=[8, 2], timeout=30)
    d, g = reference(WEIGHTS, np.repeat(q, 33, 0), np.tile(y, (5, 1)))
    d, g = d.reshape(5, 33, 9)[..., [8, 2]], g.reshape(5, 33, 9, 7)[:, :, [8, 2]]
    check_close(res.distances, res.gradients, d, g)
    # min with radii: distance minus radius, arg-min and the gradient at the arg-min point
    res = client.query(q, y, mode="min", gradients=True, radii=r, timeout=30)
    d, g = reference(WEIGHTS, np.repeat(q, 33, 0), np.tile(y, (5, 1)))
    d, g = d.reshape(5, 33, 9) - r[None, :, None], g.reshape(5, 33, 9, 7)
    assert np.max(np.abs(res.distances - d.min(1))) <= D_TOL
    b, k = np.meshgrid(np.arange(5), np.arange(9), indexing="ij")
    picked = d[b, res.argmin, k]
    assert np.max(np.abs(picked - d.min(1))) <= D_TOL  # ties may pick another index of equal value
    check_close(res.distances, res.gradients, d.min(1), g[b, res.argmin, k])
    # distances only (protocol 1.1 omit_argmin), as MPPI's rollout queries ask through ClientProvider
    from services.controller.common import ClientProvider

    values = ClientProvider(client, 30.0).min_distance_values(q, y, r)
    assert values.dtype == np.float32 and np.max(np.abs(values - d.min(1))) <= D_TOL
    assert client.query(q, y, mode="min", radii=r, timeout=30, argmin=False).argmin is None


def test_concurrent_clients_and_garbage(stack):
    """8 clients with their own sessions query at once; one more sends garbage; all good ones are right."""
    rdv, session, _, _ = stack
    errors: list[str] = []
    done = threading.Event()

    def good(seed: int) -> None:
        rng = np.random.default_rng(seed)
        with open_session(ZenohOptions(rendezvous=rdv)) as s:
            c = IdfClient(s)
            c.wait_for_server(timeout=60)  # a new session needs a moment to learn the routes
            for _ in range(4):
                q, y = sample(rng, 2, 20)
                res = c.query(q, y, mode="min", gradients=False, timeout=60)
                d, _ = reference(WEIGHTS, np.repeat(q, 20, 0), np.tile(y, (2, 1)))
                if np.max(np.abs(res.distances - d.reshape(2, 20, 9).min(1))) > D_TOL:
                    errors.append(f"client {seed}: wrong answer")

    def garbage() -> None:
        keys = Keys()
        rng = np.random.default_rng(99)
        while not done.is_set():
            payload = rng.bytes(int(rng.integers(0, 200)))
            for reply in session.get(keys.distance, payload=payload, timeout=10):
                if reply.ok is not None:
                    errors.append("garbage got an ok reply")

    threads = [threading.Thread(target=good, args=(i,)) for i in range(8)]
    bad = threading.Thread(target=garbage)
    bad.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    done.set()
    bad.join(30)
    assert not errors, errors
    status = IdfClient(session).status()
    assert status.requests_ok >= 32 and status.requests_invalid >= 1


def test_bad_input_gets_typed_errors(stack):
    _, _, client, _ = stack
    rng = np.random.default_rng(2)
    q, y = sample(rng, 2, 4)
    outside = q.copy()
    outside[0, 3] = 0.5  # joint 4's upper limit is -0.0698 rad
    with pytest.raises(ProtocolError) as err:
        client.query(outside, y, timeout=30)
    assert err.value.code is ErrorCode.INVALID_ARGUMENT and "joint 3" in str(err.value)
    with pytest.raises(ProtocolError) as err:
        client.query(q, y, links=[9], timeout=30)
    assert err.value.code is ErrorCode.INVALID_ARGUMENT
    # and it still serves
    assert client.query(q, y, timeout=30).distances.shape == (2, 9)


def test_restart_clients_reconnect(stack):
    """A second server replaces a dead one; a client session opened before keeps working."""
    rdv, session, client, _ = stack
    proc = start_server(rdv, "--server-id", "t1", "--namespace", "restart")
    c = IdfClient(session, namespace="restart")
    try:
        c.wait_for_server(timeout=120)
        q, y = sample(np.random.default_rng(3), 1, 8)
        first = c.query(q, y, timeout=30).distances
        proc.kill()
        proc.wait()
        with pytest.raises(ProtocolError):
            c.query(q, y, timeout=2)
        proc = start_server(rdv, "--server-id", "t2", "--namespace", "restart")
        c.wait_for_server(timeout=120)
        np.testing.assert_array_equal(c.query(q, y, timeout=30).distances, first)
    finally:
        stop(proc)


def test_sigterm_stops_cleanly():
    rdv = f"tcp/127.0.0.1:{free_port()}"
    proc = start_server(rdv, "--no-warmup")
    with open_session(ZenohOptions(rendezvous=rdv)) as s:
        IdfClient(s).wait_for_server(timeout=120)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    assert '"event": "stopped"' in proc.stdout.read()


def test_bad_model_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    out = subprocess.run([sys.executable, "-m", "services.idf_server", "--model", str(bad), "--device", "cpu"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "not a readable .npz" in out.stderr


def test_fused_batch_equals_separate_queries():
    """Dynamic batching: fusing compatible queries gives the same answers as one by one."""
    engine = IdfEngine(WEIGHTS, device="cpu")
    handler = DistanceHandler(engine, ROBOT.lower, ROBOT.upper)
    rng = np.random.default_rng(4)
    shared = rng.uniform(-0.5, 0.5, (12, 3))
    radii = rng.uniform(0, 0.05, 12)
    queries = []
    for i in range(6):
        q, y = sample(rng, 1 + i % 3, 1 + i % 3)
        queries.append(DistanceQuery(q=q, points=y, mode=QueryMode.PAIRS, gradients=True))
        queries.append(DistanceQuery(q=q, points=shared, radii=radii, mode=QueryMode.MIN, gradients=True))
    queries.append(DistanceQuery(q=q * 0 + 5.0, points=shared, mode=QueryMode.MIN))  # outside the limits
    launches = handler.launches
    fused = handler.batch(queries)
    assert handler.launches - launches == 2  # one pairs launch, one min launch
    # the bad query fails alone, for its own reason; the others are served
    assert isinstance(fused[-1], ValidationError) and "outside joint" in str(fused[-1])
    assert not any(isinstance(a, Exception) for a in fused[:-1])
    for dq, a in zip(queries[:-1], fused[:-1]):
        alone = handler(dq)
        np.testing.assert_allclose(a.distances, alone.distances, atol=1e-6)
        np.testing.assert_allclose(a.gradients, alone.gradients, atol=1e-5)
        if alone.argmin is not None:
            np.testing.assert_array_equal(a.argmin, alone.argmin)


@pytest.mark.parametrize("gradients", [False, True])
def test_min_with_few_points_agrees_with_a_reduced_grid(gradients):
    """With fewer spheres than links and gradients the engine runs min as one dense launch
    (fewer rows: P·8 < P + K·8) and reduces on the device; without gradients, or with fewer links
    than points, it runs min mode. Either way the handler's answer equals the grid reduced here
    (distances, arg-min, gradients at the arg-min point)."""
    engine = IdfEngine(WEIGHTS, device="cpu")
    handler = DistanceHandler(engine, ROBOT.lower, ROBOT.upper)
    rng = np.random.default_rng(5)
    q, y = sample(rng, 9, 3)
    r = rng.uniform(0, 0.1, 3)
    for links in ((8, 1, 0, 2, 3), (4,)):
        assert engine.min_runs_dense(9, 3, len(links), gradients) == (gradients and len(links) > 1)
        a = handler(DistanceQuery(q=q, points=y, radii=r, mode=QueryMode.MIN, gradients=gradients, links=links))
        d, g = engine.grid(q, y, r, gradients=gradients, links=list(links))
        am = np.argmin(d, axis=1)
        b, k = np.meshgrid(np.arange(9), np.arange(len(links)), indexing="ij")
        np.testing.assert_array_equal(a.argmin, am)
        np.testing.assert_allclose(a.distances, d[b, am, k], atol=1e-6)
        if gradients:
            np.testing.assert_allclose(a.gradients, g[b, am, k], atol=1e-5)


def test_small_queries_with_different_points_fuse_into_one_launch():
    """Controllers each send their own few spheres: min and grid queries with different points
    (and radii, link subsets alike) run as one pairs launch and equal the separate answers."""
    engine = IdfEngine(WEIGHTS, device="cpu")
    handler = DistanceHandler(engine, ROBOT.lower, ROBOT.upper)
    rng = np.random.default_rng(6)
    queries = []
    for i in range(5):
        q, y = sample(rng, 1 + i % 2, 2 + i % 3)
        mode = QueryMode.GRID if i == 2 else QueryMode.MIN
        queries.append(DistanceQuery(q=q, points=y, radii=rng.uniform(0, 0.1, len(y)), mode=mode, gradients=True,
                                     links=(0, 8, 4)))
    launches = handler.launches
    fused = handler.batch(queries)
    assert handler.launches - launches == 1
    for dq, a in zip(queries, fused):
        alone = handler(dq)
        np.testing.assert_allclose(a.distances, alone.distances, atol=1e-6)
        np.testing.assert_allclose(a.gradients, alone.gradients, atol=1e-5)
        if dq.mode is QueryMode.MIN:
            np.testing.assert_array_equal(a.argmin, alone.argmin)


def _recording(handler: DistanceHandler) -> list:
    """The modes and batch sizes of the handler's engine launches, in order."""
    calls, run = [], handler._run

    def spy(mode, q, *rest):
        calls.append((mode, len(q)))
        return run(mode, q, *rest)

    handler._run = spy
    return calls


def test_min_queries_without_gradients_over_different_points_fuse():
    """MPPI's queries for its predicted obstacle times (and several controllers' rollouts) are
    distances-only min queries over different point sets: they run as one pairs launch, reduced
    here, and equal the separate answers (arg-min included unless omitted). Queries that share
    their points alone stay one min launch over the concatenated configurations."""
    engine = IdfEngine(WEIGHTS, device="cpu")
    handler = DistanceHandler(engine, ROBOT.lower, ROBOT.upper)
    calls = _recording(handler)
    rng = np.random.default_rng(7)
    r = np.array([0.05, 0.12])
    queries = []
    for i in range(6):
        q, y = sample(rng, 40, 2)
        queries.append(DistanceQuery(q=q.astype(np.float32), points=y, radii=r, mode=QueryMode.MIN,
                                     omit_argmin=i % 2 == 0, links=() if i < 5 else (1, 7)))
    fused = handler.batch(queries)
    assert sorted(calls) == [(QueryMode.MIN, 40), (QueryMode.PAIRS, 5 * 80)]  # the links subset alone
    for dq, a in zip(queries, fused):
        alone = handler(dq)
        assert a.gradients is None
        np.testing.assert_allclose(a.distances, alone.distances, atol=1e-6)
        if dq.omit_argmin:
            assert a.argmin is None
        else:
            np.testing.assert_array_equal(a.argmin, alone.argmin)
    calls.clear()
    shared = [DistanceQuery(q=dq.q, points=queries[0].points, radii=r, mode=QueryMode.MIN, omit_argmin=i == 1)
              for i, dq in enumerate(queries[:3])]
    together = handler.batch(shared)
    assert calls == [(QueryMode.MIN, 120)]
    for dq, a in zip(shared, together):
        alone = handler(dq)
        np.testing.assert_array_equal(a.distances, alone.distances)
        assert (alone.argmin is None) == dq.omit_argmin
        if not dq.omit_argmin:
            np.testing.assert_array_equal(a.argmin, alone.argmin)


def test_a_non_finite_joint_tolerance_is_refused_not_a_disabled_limit_check():
    """NaN or inf limits would accept every q (NaN comparisons are False): refused, in the
    config and in the handler."""
    engine = IdfEngine(WEIGHTS, device="cpu")
    for bad in (float("nan"), float("inf"), -0.01, 1.5):
        with pytest.raises(ConfigError, match="q_tolerance: expected a value in \\[0, 1\\] rad"):
            ServerConfig(q_tolerance=bad)
        with pytest.raises(ConfigError, match="q_tolerance"):
            DistanceHandler(engine, ROBOT.lower, ROBOT.upper, q_tolerance=bad)
    out = subprocess.run([sys.executable, "-m", "services.idf_server", "--q-tolerance", "nan", "--device", "cpu"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "q_tolerance: expected a value in [0, 1] rad, got nan" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_an_empty_queue_is_refused():
    with pytest.raises(ConfigError, match="queue_size: expected ≥ 1 queued queries, got 0"):
        ServerConfig(queue_size=0)


def test_float32_states_are_checked_against_the_float64_limits():
    """The handler compares float32 states with float32 limits rounded outwards: a state just
    inside a limit (in float64) passes, one a float32 ulp beyond the rounded limit fails."""
    engine = IdfEngine(WEIGHTS, device="cpu")
    handler = DistanceHandler(engine, ROBOT.lower, ROBOT.upper, q_tolerance=0.02)
    lo32, hi32 = handler._limits32
    assert np.all(lo32 <= handler.lower) and np.all(hi32 >= handler.upper)
    assert np.all(np.nextafter(lo32, np.float32(-np.inf)) < handler.lower)
    assert np.all(np.nextafter(hi32, np.float32(np.inf)) > handler.upper)
    y = np.zeros((1, 3))
    mid = (ROBOT.lower + ROBOT.upper) / 2
    for j in range(ROBOT.dof):
        for side, limits32, step in ((handler.lower, lo32, -np.inf), (handler.upper, hi32, np.inf)):
            q = mid[None].astype(np.float32)
            q[0, j] = limits32[j]
            handler(DistanceQuery(q=q, points=y, mode=QueryMode.MIN))
            q[0, j] = np.nextafter(limits32[j], np.float32(step))
            with pytest.raises(ValidationError, match=f"joint {j}'s limits"):
                handler(DistanceQuery(q=q, points=y, mode=QueryMode.MIN))
            q64 = mid[None].copy()
            q64[0, j] = side[j] + (1e-9 if step > 0 else -1e-9)
            with pytest.raises(ValidationError, match=f"joint {j}'s limits"):
                handler(DistanceQuery(q=q64, points=y, mode=QueryMode.MIN))


@pytest.mark.parametrize("arch", [Architecture(dof=6), Architecture(outputs=7)], ids=["dof6", "outputs7"])
def test_server_refuses_a_model_that_does_not_fit_the_robot(tmp_path, arch):
    """A model without link/joint names whose joints or outputs differ from the robot's must not
    start a server that then fails every query (the check runs before any Zenoh use)."""
    path = tmp_path / "m.npz"
    save_weights(path, IdfWeights.random(arch, seed=0, meta={"robot": "panda"}))
    with pytest.raises(ConfigError, match="joints"):
        IdfServer(None, ServerConfig(model=str(path), device="cpu", warmup=False))


def test_server_admits_and_advertises_what_its_engine_evaluates(monkeypatch):
    """An engine configured for fewer pairs per call (IDF_ENGINE=max_pairs=…) lowers the server's
    max_evaluations: a larger query is TOO_LARGE at the boundary (the client splits it), not an
    internal failure after decoding, and the status says so."""
    from protocol.errors import TooLargeError

    monkeypatch.setenv("IDF_ENGINE", "max_pairs=1000")
    rdv = f"tcp/127.0.0.1:{free_port()}"
    ns = f"maxpairs-{os.getpid()}"
    session = open_session(ZenohOptions(rendezvous=rdv))
    server = IdfServer(session, ServerConfig(device="cpu", warmup=False, namespace=ns, server_id="mp"))
    try:
        client = IdfClient(session, keys=Keys("panda", ns))
        assert client.wait_for_server(timeout=30).limits.max_evaluations == 1000
        q = np.tile(np.float32([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]), (10, 1))
        d = client.query(q, np.zeros((100, 3), np.float32), mode="grid", timeout=30).distances  # 1000: admitted
        assert d.shape == (10, 100, 9)
        with pytest.raises(TooLargeError, match="evaluations"):
            client.query(q, np.zeros((101, 3), np.float32), mode="grid", timeout=30)
    finally:
        server.close()
        session.close()


# ---------------------------------------------------------------- deadlines


def _deadline_queries(rng) -> list[DistanceQuery]:
    q, y = sample(rng, 13, 13)
    _, pts = sample(rng, 1, 7)
    radii = rng.uniform(0, 0.05, 7)
    _, cloud = sample(rng, 1, 37)  # more points than a slice of 10: the points are cut too
    return [
        DistanceQuery(q=q, points=y, mode=QueryMode.PAIRS, gradients=True, links=(8, 0, 3)),
        DistanceQuery(q=q, points=pts, radii=radii, mode=QueryMode.GRID, gradients=True),
        DistanceQuery(q=q, points=pts, radii=radii, mode=QueryMode.MIN, gradients=True),
        DistanceQuery(q=q, points=pts, mode=QueryMode.MIN, omit_argmin=True, links=(2,)),
        DistanceQuery(q=q[:2], points=cloud, mode=QueryMode.MIN, gradients=True, links=(6, 1)),
        DistanceQuery(q=q[:1], points=cloud, mode=QueryMode.MIN),
        DistanceQuery(q=q[:1], points=cloud, mode=QueryMode.MIN, omit_argmin=True, gradients=True),
        DistanceQuery(q=q[:2], points=cloud, radii=rng.uniform(0, 0.05, 37), mode=QueryMode.GRID, gradients=True),
    ]


def test_a_long_query_runs_in_slices_with_the_whole_answer():
    """Above slice_evaluations a query runs in slices of its rows (and of its points where one row
    costs more than a slice); the answer is the unsliced one (argmin indices over all the points)
    in every mode, with gradients, radii, links, one configuration or several."""
    engine = IdfEngine(WEIGHTS, device="cpu")
    sliced = DistanceHandler(engine, ROBOT.lower, ROBOT.upper, slice_evaluations=10)
    whole = DistanceHandler(engine, ROBOT.lower, ROBOT.upper, slice_evaluations=0)
    for dq in _deadline_queries(np.random.default_rng(11)):
        per_row = 1 if dq.mode is QueryMode.PAIRS else dq.n_points
        slices = -(-dq.batch // (10 // per_row)) if per_row <= 10 else dq.batch * -(-dq.n_points // 10)
        n0 = sliced.launches
        a = sliced(dq, time.monotonic() + 600)
        assert sliced.launches - n0 == slices > 1, dq.mode
        n0 = sliced.launches
        np.testing.assert_array_equal(sliced(dq).distances, a.distances)  # no deadline: sliced the same
        assert sliced.launches - n0 > 1
        b = whole(dq, time.monotonic() + 600)
        np.testing.assert_allclose(a.distances, b.distances, atol=1e-6)
        assert (a.gradients is None) == (b.gradients is None) and (a.argmin is None) == (b.argmin is None)
        if b.gradients is not None:
            np.testing.assert_allclose(a.gradients, b.gradients, atol=1e-5)
        if b.argmin is not None:
            np.testing.assert_array_equal(a.argmin, b.argmin)


def test_a_query_stops_once_its_deadline_passed():
    """Past the deadline before its first slice: nothing launched; between slices: it stops there.
    Both raise RequestTimeoutError (TIMEOUT: its client no longer waits)."""
    engine = IdfEngine(WEIGHTS, device="cpu")
    handler = DistanceHandler(engine, ROBOT.lower, ROBOT.upper, slice_evaluations=20)
    dq = _deadline_queries(np.random.default_rng(12))[1]  # grid, 13 x 7: 7 slices of 2 rows
    n0 = handler.launches
    with pytest.raises(RequestTimeoutError, match="after 0 of its 91 evaluations"):
        handler(dq, time.monotonic() - 1.0)
    assert handler.launches == n0
    run = handler._run

    def slow_run(*args, **kwargs):  # the first slice outlasts the deadline
        out = run(*args, **kwargs)
        time.sleep(0.3)
        return out

    handler._run = slow_run
    with pytest.raises(RequestTimeoutError) as err:
        handler(dq, time.monotonic() + 0.2)
    assert err.value.code is ErrorCode.TIMEOUT and "after 14 of its 91" in str(err.value)
    assert handler.launches == n0 + 1


def test_a_batch_skips_the_queries_whose_deadline_passed():
    engine = IdfEngine(WEIGHTS, device="cpu")
    handler = DistanceHandler(engine, ROBOT.lower, ROBOT.upper, slice_evaluations=20)
    qs = _deadline_queries(np.random.default_rng(13))
    small = DistanceQuery(q=qs[0].q[:2], points=qs[0].points[:2], mode=QueryMode.PAIRS)
    now = time.monotonic()
    out = handler.batch([small, qs[1], qs[2], small], [now + 600, now - 1, now + 600, now - 1])
    assert isinstance(out[1], RequestTimeoutError) and isinstance(out[3], RequestTimeoutError)
    np.testing.assert_allclose(out[0].distances, handler(small).distances, atol=1e-6)
    np.testing.assert_allclose(out[2].distances, handler(qs[2]).distances, atol=1e-6)
    with pytest.raises(ValueError, match="deadlines"):
        handler.batch([small], [])


@pytest.mark.parametrize("bad", [-1, True, 1.5, "big"])
def test_slice_evaluations_is_checked(bad):
    with pytest.raises(ConfigError, match="slice_evaluations"):
        ServerConfig(slice_evaluations=bad)
    with pytest.raises(ConfigError, match="slice_evaluations"):
        DistanceHandler(IdfEngine(WEIGHTS, device="cpu"), ROBOT.lower, ROBOT.upper, slice_evaluations=bad)


def test_the_server_stops_a_query_its_client_gave_up_on(stack):
    """The real server: a large query whose client waits 0.3 s is dropped between slices (TIMEOUT,
    counted in requests_expired) rather than computed to the end; the server answers the next."""
    _, _, client, _ = stack
    rng = np.random.default_rng(14)
    q, y = sample(rng, 2048, 1024)  # 2^21 evaluations with gradients: tens of seconds on a CPU
    before = client.status()
    with pytest.raises(RequestTimeoutError):
        client.query(q, y, mode="min", gradients=True, timeout=0.3)
    check_small_min_query(client, rng)
    after = client.status()
    assert after.requests_expired - before.requests_expired == 1
    assert after.requests_failed - before.requests_failed == 1


def test_the_server_answers_small_queries_between_the_slices_of_a_long_one(stack):
    """A long query (2^18 evaluations with gradients: 32 slices, seconds on a CPU) does not hold up
    a small one sent while it runs: the small one's answer comes first, both right."""
    _, _, client, _ = stack
    rng = np.random.default_rng(15)
    q, y = sample(rng, 1024, 256)
    done: list[str] = []
    results: dict = {}

    def long_query():
        results["long"] = client.query(q, y, mode="min", gradients=True, timeout=120)
        done.append("long")

    t = threading.Thread(target=long_query)
    t.start()
    time.sleep(0.5)  # the long query is in its slices by now (if not, the test checks nothing new)
    check_small_min_query(client, rng, b=1)  # answered right, and before the long one
    done.append("short")
    t.join(180)
    assert done == ["short", "long"]
    rows = rng.choice(1024, 8, replace=False)  # spot-check the long answer, rows from every slice
    d, _ = reference(WEIGHTS, np.repeat(q[rows], 256, 0), np.tile(y, (8, 1)))
    assert np.max(np.abs(results["long"].distances[rows] - d.reshape(8, 256, 9).min(1))) <= D_TOL


def test_a_cancelled_long_query_stops_on_the_server(stack):
    """Protocol 1.4: a long query (tens of seconds of CPU, timeout 120 s) whose asyncio task is
    cancelled is stopped by the real server at its next slice (CANCELLED, counted in
    requests_cancelled) rather than computed to its end, and the server serves on."""
    _, _, client, _ = stack
    rng = np.random.default_rng(16)
    q, y = sample(rng, 2048, 1024)
    before = client.status()

    async def start_and_cancel():
        task = asyncio.ensure_future(client.query_async(q, y, mode="min", gradients=True, timeout=120))
        await asyncio.sleep(0.5)  # sent, and in its slices
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(start_and_cancel())
    end = time.monotonic() + 30.0  # computed to its end, it would take longer than that here
    while client.status().requests_cancelled == before.requests_cancelled:
        assert time.monotonic() < end, "the cancelled query was not stopped"
        time.sleep(0.05)
    check_small_min_query(client, rng)
    after = client.status()
    assert after.requests_cancelled - before.requests_cancelled == 1
    assert after.requests_failed - before.requests_failed == 1 and after.requests_ok - before.requests_ok == 1


def test_a_submitted_long_query_can_be_cancelled(stack):
    """IdfClient.submit against the real server: a long query (tens of seconds of CPU) is out
    while a small one is submitted and answered right; cancelling the long one makes its
    result() raise QueryCancelledError (the server stopped it: counted CANCELLED, not OK); a
    PendingQuery left by its ``with`` block unanswered is cancelled too."""
    _, _, client, _ = stack
    rng = np.random.default_rng(17)
    q, y = sample(rng, 2048, 1024)
    before = client.status()
    long = client.submit(q, y, mode="min", gradients=True, timeout=120)
    qs, ys = sample(rng, 2, 4)
    small = client.submit(qs, ys, mode="min", timeout=60)
    d, _ = reference(WEIGHTS, np.repeat(qs, 4, 0), np.tile(ys, (2, 1)))
    assert np.max(np.abs(small.result().distances - d.reshape(2, 4, 9).min(1))) <= D_TOL
    assert not long.done()  # (if it were, the test would check nothing)
    long.cancel()
    with pytest.raises(QueryCancelledError):
        long.result()
    with client.submit(q, y, mode="min", gradients=True, timeout=120) as left:
        assert not left.wait(0.3)
    with pytest.raises(QueryCancelledError):
        left.result()
    after = client.status()
    assert after.requests_cancelled - before.requests_cancelled == 2
    assert after.requests_ok - before.requests_ok == 1


def test_a_second_server_with_a_live_id_is_refused(stack):
    rdv, session, _, _ = stack  # the stack's server holds the id t0
    with pytest.raises(ConfigError, match="'t0'.*already serves"):
        IdfServer(session, ServerConfig(device="cpu", warmup=False, server_id="t0"))
    out = subprocess.run([sys.executable, "-m", "services.idf_server", "--device", "cpu", "--no-warmup",
                          "--server-id", "t0"], cwd=ROOT, env=dict(os.environ, IDF_ZENOH_RENDEZVOUS=rdv),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "already serves" in out.stderr and "Traceback" not in out.stderr
