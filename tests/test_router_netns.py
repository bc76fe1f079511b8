"""Two ``idf-server`` processes on CPU behind a Zenoh router (``python -m protocol.router``); every
session connects to the router in client mode, as on separate hosts (docs/scale-out.md).

* Loopback (always runs): router, servers and the test's client on 127.0.0.1. Fleet answers are
  bitwise a single server's, a split batch uses both servers, a server SIGKILLed mid-stream loses
  no query (the router closes the queries pending on the dead link).
* Network namespace (root with ``ip netns``, else skipped with the reason): the client runs in its own
  namespace, a test host joined to this one by a veth pair; it reaches the router only at the
  veth address (its loopback has no router: checked), and its answers are bitwise the host's.

``python tests/test_router_netns.py --probe ...`` is that client (run inside the namespace).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":  # run as the probe: make the repository importable
    sys.path.insert(0, str(ROOT))

from idf.errors import ConfigError  # noqa: E402
from protocol import IdfClient, Keys, ServerInfo, ZenohOptions, open_session, serve_distance  # noqa: E402
from protocol.fleet import FleetClient, FleetConfig  # noqa: E402
from protocol.router import router_options  # noqa: E402
from services.orchestrate import free_port  # noqa: E402
from tests.test_fleet import echo_answer, inputs, start_server, stop, wait_ready, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(120)

NS = f"router{os.getpid()}"
SPLIT = FleetConfig(split_evaluations=256)
SMALL, LARGE = (4, 6, 11), (48, 12, 12)   # (B, P, seed) of the queries compared across hosts


def run_queries(fleet: FleetClient) -> dict[str, np.ndarray]:
    """The small (whole) and large (split) MIN queries with gradients both sides compare."""
    out: dict[str, np.ndarray] = {}
    for name, (b, p, seed) in (("small", SMALL), ("large", LARGE)):
        q, y, r = inputs(b, p, seed)
        res = fleet.query(q, y, mode="min", gradients=True, radii=r, timeout=10)
        out |= {f"{name}_distances": res.distances, f"{name}_gradients": res.gradients, f"{name}_argmin": res.argmin,
                f"{name}_servers": np.array(sorted({s for _, _, s in fleet.last_trace.shares}))}
    return out


# ---------------------------------------------------------------- network namespace


@dataclass(frozen=True)
class NetnsHost:
    """A network namespace joined to the host namespace by a veth pair (/30)."""

    name: str
    veth: str      # host-side interface
    host_ip: str   # the host namespace's address on the link
    ip: str        # the namespace's address


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def make_test_host() -> tuple[NetnsHost | None, str]:
    """(the namespace, "") or (None, why it cannot be made here)."""
    if shutil.which("ip") is None:
        return None, "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return None, "network namespaces need root"
    n = os.getpid() % 16000
    host = NetnsHost(f"idf-test-{os.getpid()}", f"idfh{n}", f"10.213.{n // 64}.{n % 64 * 4 + 1}",
                    f"10.213.{n // 64}.{n % 64 * 4 + 2}")
    steps = [("netns", "add", host.name),
             ("link", "add", host.veth, "type", "veth", "peer", "name", f"idfc{n}"),
             ("link", "set", f"idfc{n}", "netns", host.name),
             ("addr", "add", f"{host.host_ip}/30", "dev", host.veth),
             ("link", "set", host.veth, "up"),
             ("netns", "exec", host.name, "ip", "addr", "add", f"{host.ip}/30", "dev", f"idfc{n}"),
             ("netns", "exec", host.name, "ip", "link", "set", f"idfc{n}", "up"),
             ("netns", "exec", host.name, "ip", "link", "set", "lo", "up")]
    for step in steps:
        try:
            _ip(*step)
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
            remove_test_host(host)
            err = getattr(exc, "stderr", b"") or b""
            return None, f"`ip {' '.join(step)}` failed: {err.decode().strip() or exc}"
    return host, ""


def remove_test_host(host: NetnsHost) -> None:
    for step in (("link", "del", host.veth), ("netns", "del", host.name)):
        try:
            _ip(*step)
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError):
            pass


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def test_host():
    host, why = make_test_host()
    yield host, why
    if host is not None:
        remove_test_host(host)


@pytest.fixture(scope="module")
def router(test_host, tmp_path_factory):
    """The router process: listening on loopback, and on the veth address when there is a test host."""
    host, _ = test_host
    port = free_port()
    listen = [f"tcp/127.0.0.1:{port}"] + ([f"tcp/{host.host_ip}:{port}"] if host else [])
    log = open(tmp_path_factory.mktemp("router") / "router.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "protocol.router", *(a for ep in listen for a in ("--listen", ep))],
                            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, stderr=log)
    try:
        ready = json.loads(wait_ready(proc, "router"))
        assert ready["listen"] == listen
        yield port
    finally:
        stop(proc)


@pytest.fixture(scope="module")
def servers(router, tmp_path_factory):
    logs = tmp_path_factory.mktemp("router-servers")
    args = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{router}", "--no-rendezvous"]
    procs = {sid: start_server(sid, NS, args, logs) for sid in ("r0", "r1")}
    try:
        for sid, p in procs.items():
            wait_ready(p, sid)
        yield procs
    finally:
        for p in procs.values():
            stop(p)


@pytest.fixture(scope="module")
def session(router):
    with open_session(ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{router}",), rendezvous="")) as s:
        yield s


@pytest.fixture(scope="module")
def keys():
    return Keys("panda", NS)


@pytest.fixture(scope="module")
def reference(session, keys, servers) -> dict[str, np.ndarray]:
    """The queries of run_queries answered whole by r0 alone."""
    c = IdfClient(session, keys=keys)
    c.wait_for_server(timeout=20)
    out = {}
    for name, (b, p, seed) in (("small", SMALL), ("large", LARGE)):
        q, y, r = inputs(b, p, seed)
        res = c.query(q, y, mode="min", gradients=True, radii=r, timeout=10, server_id="r0")
        out |= {f"{name}_distances": res.distances, f"{name}_gradients": res.gradients, f"{name}_argmin": res.argmin}
    return out


# ---------------------------------------------------------------- tests


def test_router_options():
    assert router_options(ZenohOptions()).listen == ("tcp/127.0.0.1:7447",)       # the loopback rendezvous
    assert router_options(ZenohOptions(rendezvous="tcp/127.0.0.1:17447")).listen == ("tcp/127.0.0.1:17447",)
    opts = router_options(ZenohOptions(listen=("tcp/0.0.0.0:7447",), connect=("tcp/10.0.0.2:7447",)))
    assert (opts.mode, opts.listen, opts.connect, opts.rendezvous) == ("router", ("tcp/0.0.0.0:7447",),
                                                                      ("tcp/10.0.0.2:7447",), "")
    with pytest.raises(ConfigError, match="mode"):
        router_options(ZenohOptions(mode="client"))
    with pytest.raises(ConfigError, match="--listen"):
        router_options(ZenohOptions(rendezvous=""))


def test_loopback_fleet_behind_router_matches_single_server(session, keys, reference):
    with FleetClient(session, keys=keys, config=SPLIT) as fleet:
        fleet.wait_for_servers(2, timeout=20)
        assert fleet.live_servers() == ["r0", "r1"]          # liveliness through the router
        got = run_queries(fleet)
    for name in ("small", "large"):
        for part in ("distances", "gradients", "argmin"):
            np.testing.assert_array_equal(got[f"{name}_{part}"], reference[f"{name}_{part}"], err_msg=f"{name} {part}")
    assert len(got["small_servers"]) == 1 and list(got["large_servers"]) == ["r0", "r1"]
    single = IdfClient(session, keys=keys)   # the shared key through the router: one server answers
    before = sum(s.requests_ok for s in single.statuses())
    q, y, r = inputs(*SMALL)
    for _ in range(4):
        np.testing.assert_array_equal(single.query(q, y, mode="min", gradients=True, radii=r).distances,
                                      reference["small_distances"])
    assert sum(s.requests_ok for s in single.statuses()) - before == 4


def test_client_in_its_own_network_namespace(test_host, router, servers, reference, tmp_path):
    host, why = test_host
    if host is None:
        pytest.skip(f"no network namespace for the client: {why}")
    out = tmp_path / "probe.npz"
    cmd = ["ip", "netns", "exec", host.name, sys.executable, str(Path(__file__).resolve()), "--probe",
           "--connect", f"tcp/{host.host_ip}:{router}", "--namespace", NS, "--loopback-port", str(router),
           "--out", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, timeout=90)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    info = json.loads(proc.stdout.decode().strip().splitlines()[-1])
    assert info["loopback_isolated"], "the probe reached the router on its own loopback: not another host"
    assert info["live"] == ["r0", "r1"]
    got = np.load(out)
    for name in ("small", "large"):
        for part in ("distances", "gradients", "argmin"):
            np.testing.assert_array_equal(got[f"{name}_{part}"], reference[f"{name}_{part}"], err_msg=f"{name} {part}")
    assert len(got["small_servers"]) == 1 and list(got["large_servers"]) == ["r0", "r1"]


def test_killing_a_server_behind_the_router_loses_no_query(session, keys, servers, reference):
    q, y, r = inputs(*LARGE)
    results, errors, stop_stream = [], [], threading.Event()
    with FleetClient(session, keys=keys, config=SPLIT) as fleet:
        fleet.wait_for_servers(2, timeout=20)

        def stream() -> None:
            while not stop_stream.is_set():
                try:
                    res = fleet.query(q, y, mode="min", gradients=True, radii=r, timeout=5)
                    np.testing.assert_array_equal(res.distances, reference["large_distances"])
                    np.testing.assert_array_equal(res.gradients, reference["large_gradients"])
                    results.append(res.server_id)
                except Exception as exc:  # noqa: BLE001 - collected and reported
                    errors.append(exc)

        threads = [threading.Thread(target=stream) for _ in range(2)]
        for t in threads:
            t.start()
        try:
            wait_until(lambda: len(results) > 4, what="the stream runs on both servers")
            # freeze r1 (SIGSTOP) so that a share sent to it stays in flight until the SIGKILL. A
            # reply r1 sent before it stopped arrives long before the 0.3 s pause ends, so a share
            # in flight on r1 after it can only end by the kill (a stream's query sends its two
            # shares to the servers with the fewest in flight: r1 keeps getting shares until one
            # is stuck there, and that stream then waits on it).
            servers["r1"].send_signal(signal.SIGSTOP)
            time.sleep(0.3)
            wait_until(lambda: any(v.server_id == "r1" and v.in_flight for v in fleet.servers()),
                       what="a share in flight on the stopped r1")
            assert fleet.stats().retries == 0, fleet.stats()
            servers["r1"].send_signal(signal.SIGKILL)
            servers["r1"].wait(5)
            wait_until(lambda: "r1" not in fleet.live_servers(), what="r1 leaves the live set")
            n = len(results)
            wait_until(lambda: len(results) > n + 4, what="the stream goes on with r0")
        finally:
            stop_stream.set()
            for t in threads:
                t.join(30)
        assert not errors, errors[:3]
        assert "r1" in ",".join(results[:4]) and set(results[-4:]) == {"r0"}
        stats = fleet.stats()
        assert stats.queries == len(results)
        assert stats.retries >= 1, stats  # the shares lost with r1 were sent again (to r0)


def documented_config(name: str) -> str:
    """The JSON5 block marked ``<!-- tested: name -->`` in docs/scale-out.md."""
    text = (ROOT / "docs" / "scale-out.md").read_text()
    match = re.search(rf"<!-- tested: {re.escape(name)} -->\s*```json5\n(.*?)```", text, re.S)
    assert match, f"docs/scale-out.md has no tested block {name!r}"
    return match.group(1)


def test_documented_configs(tmp_path):
    """The router and client configuration files of docs/scale-out.md, addresses substituted."""
    port = free_port()
    router_conf, client_conf = tmp_path / "router.json5", tmp_path / "client.json5"
    text = documented_config("router.json5")
    assert "tcp/0.0.0.0:7447" in text
    router_conf.write_text(text.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}"))
    text = documented_config("client.json5")
    assert "tcp/hostA:7447" in text
    client_conf.write_text(text.replace("tcp/hostA:7447", f"tcp/127.0.0.1:{port}"))
    proc = subprocess.Popen([sys.executable, "-m", "protocol.router", "--config", str(router_conf)], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL)
    keys = Keys("panda", f"{NS}-conf")
    try:
        wait_ready(proc, "router from router.json5")
        opts = ZenohOptions(config_file=str(client_conf))
        info = ServerInfo("conf0", "echo-v1", link_names=("a", "b", "c"))
        with open_session(opts) as server_side, open_session(opts) as client_side, \
                serve_distance(server_side, keys, echo_answer, info), FleetClient(client_side, keys=keys) as fleet:
            fleet.wait_for_servers(1, timeout=10)
            q = np.full((3, 7), 0.5, np.float32)
            r = fleet.query(q, np.zeros((2, 3), np.float32), timeout=5)
            assert r.server_id == "conf0" and r.distances.shape == (3, 3)
    finally:
        stop(proc)


# ---------------------------------------------------------------- the probe (inside the namespace)


def probe(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--probe", action="store_true")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--namespace", required=True)
    parser.add_argument("--loopback-port", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:   # the router must not be on this host's loopback
        socket.create_connection(("127.0.0.1", args.loopback_port), timeout=1.0).close()
        isolated = False
    except OSError:
        isolated = True
    with open_session(ZenohOptions(mode="client", connect=(args.connect,), rendezvous="")) as session:
        with FleetClient(session, keys=Keys("panda", args.namespace), config=SPLIT) as fleet:
            fleet.wait_for_servers(2, timeout=30)
            live = fleet.live_servers()
            got = run_queries(fleet)
    np.savez(args.out, **got)
    print(json.dumps({"loopback_isolated": isolated, "live": live}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(probe(sys.argv[1:]))
