"""The Rust client (clients/rust), a second implementation of the protocol written against SPEC.md:
built with cargo, its own tests (the protocol's test vectors, corrupted replies, the Zenoh
configuration), and ``idf-query`` against the real server over Zenoh on loopback, checked against
the torch reference and the Python client."""

from __future__ import annotations

import json
import re
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from idf.model.torch_model import reference
from protocol import IdfClient
from protocol.zenoh_config import ZenohOptions, open_session
from services.orchestrate import free_port
from tests.test_server import ROBOT, WEIGHTS, check_close, start_server, stop

ROOT = Path(__file__).resolve().parents[1]
CRATE = ROOT / "clients" / "rust"
CARGO = shutil.which("cargo") or next((str(p) for p in [Path.home() / ".cargo/bin/cargo"] if p.exists()), None)

pytestmark = pytest.mark.skipif(CARGO is None, reason="cargo (Rust) not installed: the Rust client is not built")


def cargo(*args: str, timeout: float = 1800) -> subprocess.CompletedProcess:
    return subprocess.run([CARGO, *args, "--locked", "--quiet"], cwd=CRATE, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def binary() -> Path:
    out = cargo("build", "--bins")  # the debug profile: what `cargo test` builds too
    assert out.returncode == 0, out.stderr[-4000:]
    path = CRATE / "target" / "debug" / "idf-query"
    assert path.exists()
    return path


@pytest.fixture(scope="module")
def server():
    rdv = f"tcp/127.0.0.1:{free_port()}"
    proc = start_server(rdv, "--server-id", "rs0")
    session = open_session(ZenohOptions(rendezvous=rdv))
    try:
        client = IdfClient(session)
        client.wait_for_server(timeout=120)
        yield rdv, client
    finally:
        session.close()
        stop(proc)


def test_cargo_tests_pass(binary):
    out = cargo("test")
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    assert re.search(r"\b8 passed", out.stdout), out.stdout[-2000:]  # tests/vectors.rs: all of them ran


def query(binary: Path, rdv: str, spec: dict, tmp_path: Path, *flags: str) -> subprocess.CompletedProcess:
    path = tmp_path / "query.json"
    path.write_text(json.dumps(spec))
    env = dict(os.environ, IDF_ZENOH_RENDEZVOUS=rdv)
    return subprocess.run([str(binary), "--input", str(path), "--timeout", "30", *flags],
                          capture_output=True, text=True, timeout=120, env=env)  # fmt: skip


def test_rust_client_answers_match_torch_and_the_python_client(binary, server, tmp_path):
    rdv, client = server
    rng = np.random.default_rng(5)
    q = ROBOT.random_configurations(3, rng)
    y = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.2], (40, 3))
    r = rng.uniform(0.0, 0.1, 40)
    links = [8, 0, 3]
    spec = dict(mode="min", q=q.tolist(), points=y.tolist(), radii=r.tolist(), gradients=True, links=links)
    out = query(binary, rdv, spec, tmp_path)
    assert out.returncode == 0, out.stderr
    ans = json.loads(out.stdout)
    dist = np.array(ans["distances"]["values"]).reshape(ans["distances"]["shape"])
    grad = np.array(ans["gradients"]["values"]).reshape(ans["gradients"]["shape"])
    arg = np.array(ans["argmin"]["values"]).reshape(ans["argmin"]["shape"])
    assert dist.shape == (3, 3) and grad.shape == (3, 3, 7) and arg.shape == (3, 3)
    # the torch reference, on the FP32 values the client sent
    q32, y32, r32 = (a.astype(np.float32).astype(np.float64) for a in (q, y, r))
    d, g = reference(WEIGHTS, np.repeat(q32, 40, 0), np.tile(y32, (3, 1)))
    d = d.reshape(3, 40, 9)[..., links] - r32[None, :, None]
    g = g.reshape(3, 40, 9, 7)[:, :, links]
    b, k = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    check_close(dist, grad, d.min(1), g[b, arg, k])
    # the Python client's answer to the same query: the same numbers
    py = client.query(q, y, mode="min", gradients=True, radii=r, links=links, timeout=30)
    np.testing.assert_array_equal(dist, py.distances)
    np.testing.assert_array_equal(grad, py.gradients)
    np.testing.assert_array_equal(arg, py.argmin)
    assert ans["model_id"] == WEIGHTS.model_id and ans["server_id"] == "rs0"
    # pairs in FP64 on the wire
    spec = dict(mode="pairs", q=q.tolist(), points=y[:3].tolist(), gradients=True, fp64=True)
    out = query(binary, rdv, spec, tmp_path)
    assert out.returncode == 0, out.stderr
    ans = json.loads(out.stdout)
    d, g = reference(WEIGHTS, q, y[:3])
    check_close(np.array(ans["distances"]["values"]).reshape(3, 9),
                np.array(ans["gradients"]["values"]).reshape(3, 9, 7), d, g)  # fmt: skip


def test_rust_client_reports_errors_with_their_codes(binary, server, tmp_path):
    rdv, client = server
    q = ROBOT.random_configurations(1, np.random.default_rng(0))
    # the server's error reply, as the server sent it: a configuration beyond the joint limits
    bad_q = q.copy()
    bad_q[0, 3] = 1.0  # joint 4 of the Panda is limited to [-3.07, -0.07] rad
    out = query(binary, rdv, dict(mode="min", q=bad_q.tolist(), points=[[0.5, 0.0, 0.5]]), tmp_path)
    assert out.returncode == 2 and "ERROR_CODE_INVALID_ARGUMENT" in out.stderr and "limits" in out.stderr, out.stderr
    # caught by the client before sending
    out = query(binary, rdv, dict(mode="min", q=q.tolist(), points=[[0.5, 0.0, 0.5]], radii=[-0.1]), tmp_path)
    assert out.returncode == 2 and "radii" in out.stderr, out.stderr
    out = query(binary, rdv, dict(mode="pairs", q=q.tolist(), points=[[0.5, 0.0, 0.5], [0.1, 0.1, 0.1]]), tmp_path)
    assert out.returncode == 2 and "pairs" in out.stderr, out.stderr
    # and the server keeps serving
    assert client.query(q, np.array([[0.5, 0.0, 0.5]]), mode="min", timeout=30).distances.shape == (1, 9)


def test_rust_client_timed_series(binary, server):
    """``--q`` (B copies of one configuration, random points) with ``--repeat``: a latency row
    with the fields of the benchmarks' e2e rows; without ``--q`` or ``--input``, a usage error."""
    rdv, _ = server
    env = dict(os.environ, IDF_ZENOH_RENDEZVOUS=rdv)
    q = ",".join(f"{v:.6f}" for v in ROBOT.random_configurations(1, np.random.default_rng(4))[0])
    out = subprocess.run([str(binary), "--q", q, "--configs", "2", "--points", "30", "--gradients", "--repeat", "20",
                          "--warmup", "2", "--timeout", "30"], capture_output=True, text=True, timeout=120, env=env)  # fmt: skip
    assert out.returncode == 0, out.stderr
    row = json.loads(out.stdout)
    assert row["queries"] == 20 and row["configs"] == 2 and row["points"] == 30 and row["gradients"] is True
    assert 0 < row["server_compute_p50_ms"] < row["p50_ms"] <= row["p99_ms"]
    out = subprocess.run([str(binary), "--points", "30"], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2 and "--q" in out.stderr, out.stderr


def test_rust_client_cancels_a_long_query(binary, server):
    """Protocol 1.4 from Rust: ``idf-query --cancel-after`` gives up on a long query (tens of
    seconds of CPU, timeout 120 s) and cancels it; the real server stops it at its next slice —
    answered CANCELLED (exit status 3), counted in requests_cancelled, never as answered — and
    serves on. A query answered before its patience ran out is printed as usual."""
    rdv, client = server
    env = dict(os.environ, IDF_ZENOH_RENDEZVOUS=rdv)
    q = ",".join(f"{v:.6f}" for v in ROBOT.random_configurations(1, np.random.default_rng(6))[0])
    before = client.status()
    out = subprocess.run([str(binary), "--q", q, "--configs", "2048", "--points", "1024", "--gradients",
                          "--timeout", "120", "--cancel-after", "0.5"], capture_output=True, text=True, timeout=180, env=env)  # fmt: skip
    assert out.returncode == 3, out.stderr
    assert "cancelled request" in out.stderr and "ERROR_CODE_CANCELLED" in out.stderr and out.stdout == "", out.stderr
    after = client.status()
    assert after.requests_cancelled - before.requests_cancelled == 1
    assert after.requests_failed - before.requests_failed == 1 and after.requests_ok == before.requests_ok
    # patience enough: answered, nothing cancelled
    out = subprocess.run([str(binary), "--q", q, "--points", "20", "--timeout", "30", "--cancel-after", "30"],
                         capture_output=True, text=True, timeout=120, env=env)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["distances"]["shape"] == [1, 9] and "cancelled" not in out.stderr
    assert client.status().requests_cancelled == after.requests_cancelled
    for bad in (["--cancel-after", "-1"], ["--cancel-after", "1", "--repeat", "5"]):
        out = subprocess.run([str(binary), "--q", q, *bad], capture_output=True, text=True, timeout=60, env=env)
        assert out.returncode == 2 and "--cancel-after" in out.stderr, out.stderr


def test_rust_library_against_the_live_server(binary, server):
    """clients/rust/tests/live.rs (ignored without a server) against the real one: a PendingQuery
    dropped unanswered cancels its long query (the server counts it CANCELLED), the server serves
    on, and Client::cancel refuses id 0."""
    rdv, _ = server
    out = subprocess.run([CARGO, "test", "--locked", "--quiet", "--test", "live", "--", "--ignored"], cwd=CRATE,
                         capture_output=True, text=True, timeout=1800, env=dict(os.environ, IDF_ZENOH_RENDEZVOUS=rdv))  # fmt: skip
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    assert re.search(r"\b1 passed", out.stdout), out.stdout[-2000:]


def test_bench_rows_of_the_rust_client(binary, server, tmp_path):
    """bench.server's Rust rows (``--rust-client``): the e2e fields of the issue's benchmark."""
    from bench.server import _rust_rows, rust_client_path

    rdv, _ = server
    rng = np.random.default_rng(2)
    q, y = ROBOT.random_configurations(1, rng), rng.uniform(-0.8, 0.8, (20, 3))
    rows = _rust_rows(binary, rdv, q, y, 10, tmp_path)
    assert [(r["impl"], r["points"], r["gradients"]) for r in rows] == [("rust-zenoh", 20, True), ("rust-zenoh-tiny", 1, False)]
    for r in rows:
        assert 0 < r["server_compute_p50_ms"] < r["p50_ms"] <= r["p99_ms"] and r["pairs_per_s"] > 0
    assert rust_client_path("none") is None and rust_client_path(str(binary)) == binary
    with pytest.raises(SystemExit, match="make rust-client"):
        rust_client_path(str(tmp_path / "missing"))


def test_rust_client_waits_for_a_server_started_after_it(binary, tmp_path):
    """Services start in any order: idf-query started first waits (``--wait``) for a ready server's
    status, then queries it; with no server at all it fails UNAVAILABLE after its wait."""
    rdv = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, IDF_ZENOH_RENDEZVOUS=rdv)
    q = ROBOT.random_configurations(1, np.random.default_rng(3))
    spec = tmp_path / "q.json"
    spec.write_text(json.dumps(dict(mode="min", q=q.tolist(), points=[[0.5, 0.0, 0.5], [0.2, 0.3, 0.4]], gradients=True)))
    lone = subprocess.run([str(binary), "--input", str(spec), "--wait", "1"], capture_output=True, text=True,
                          timeout=60, env=env)  # fmt: skip
    assert lone.returncode == 1 and "ERROR_CODE_UNAVAILABLE" in lone.stderr, lone.stderr
    early = subprocess.Popen([str(binary), "--input", str(spec), "--wait", "120", "--timeout", "30"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
    proc = start_server(rdv, "--server-id", "late")
    try:
        out, err = early.communicate(timeout=180)
    finally:
        stop(proc)
    assert early.returncode == 0, err
    ans = json.loads(out)
    assert ans["server_id"] == "late" and ans["distances"]["shape"] == [1, 9] and ans["gradients"]["shape"] == [1, 9, 7]


def test_rust_client_rejects_replies_that_break_the_contract(binary, tmp_path):
    """SPEC §6.2/§7.1 against a fake server: an error reply without ``error``, an ``error`` with
    code OK, and a GRID reply carrying argmin are failures (MALFORMED), never answers."""
    import zenoh

    from protocol import Keys, ServerStatus, encode
    from protocol import idf_pb2 as pb
    from protocol.codec import decode_query
    from protocol.tensors import to_tensor

    rdv = f"tcp/127.0.0.1:{free_port()}"
    cases = {"err_reply": "error reply without an error field", "ok_code": "ERROR_CODE_OK", "grid_argmin": "argmin"}
    with open_session(ZenohOptions(rendezvous=rdv)) as session:
        for ns, words in cases.items():
            keys = Keys("panda", f"fake{ns.replace('_', '')}")

            def on_query(q, ns=ns):
                dq = decode_query(q.payload.to_bytes())
                m = pb.DistanceReply(request_id=dq.request_id)
                to_tensor(np.zeros(dq.distances_shape(9), np.float32), m.distances)
                to_tensor(np.zeros((dq.batch, 9), np.int32), m.argmin)  # a full MIN answer (and GRID's stray argmin)
                if ns == "ok_code":
                    m.error.code = 0
                m.version.major, m.version.minor = 1, 1
                enc = zenoh.Encoding("application/protobuf").with_schema("idf.v1.DistanceReply")
                (q.reply_err(m.SerializeToString(), encoding=enc) if ns == "err_reply"
                 else q.reply(q.key_expr, m.SerializeToString(), encoding=enc))

            decls = [session.declare_queryable(keys.distance, on_query, complete=True),
                     session.declare_queryable(keys.status("fake"), lambda q, k=keys: q.reply(
                         k.status("fake"), encode(ServerStatus(server_id="fake", ready=True, dof=7))), complete=True)]
            mode = "grid" if ns == "grid_argmin" else "min"
            spec = dict(mode=mode, q=[[0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]], points=[[0.5, 0.0, 0.5]])
            out = query(binary, rdv, spec, tmp_path, "--namespace", keys.namespace, "--wait", "30")
            assert out.returncode == 1 and "ERROR_CODE_MALFORMED" in out.stderr and words in out.stderr, (ns, out.stderr)
            for d in decls:
                d.undeclare()
