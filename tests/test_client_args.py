"""Bad timeouts / poll intervals / FleetConfig seconds raise typed errors at once, over a real
Zenoh session on loopback whose namespace has no server (nothing may hang, overflow or leak a raw
zenoh ValueError/TypeError); valid timeouts still end with the documented UnavailableError."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from idf.errors import ConfigError
from protocol import (
    FleetClient,
    FleetConfig,
    IdfClient,
    InvalidArgumentError,
    Keys,
    SimClient,
    UnavailableError,
    ZenohOptions,
    open_session,
)
from services.orchestrate import free_port

pytestmark = pytest.mark.timeout(60)

NS = f"argtest{os.getpid()}-empty"   # no server ever runs here
BAD = [math.nan, math.inf, -math.inf, -1, -1.0, 0, 0.0, 1e300, "1", None, True, [1.0]]


@pytest.fixture(scope="module")
def session():
    with open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{free_port()}",), rendezvous="")) as s:
        yield s


@pytest.fixture(scope="module")
def keys():
    return Keys("panda", NS)


@pytest.fixture(scope="module")
def client(session, keys):
    return IdfClient(session, keys=keys)


@pytest.fixture()
def fleet(session, keys):
    with FleetClient(session, keys=keys) as f:
        yield f


def rejects(call, name: str, value) -> None:
    """``call`` raises the typed error naming the argument and its value (a call that waited on
    the bad value instead would hang into the module's timeout)."""
    with pytest.raises(InvalidArgumentError, match=name) as info:
        call()
    assert repr(value) in str(info.value)


def q_points():
    return np.zeros((1, 7)), np.zeros((2, 3))


# ---------------------------------------------------------------- IdfClient


@pytest.mark.parametrize("bad", BAD, ids=repr)
@pytest.mark.parametrize("method", ["status", "statuses", "wait_for_server", "live_servers", "link_names", "query"])
def test_idf_client_rejects_bad_timeout(client, method, bad):
    if method == "query":
        rejects(lambda: client.query(*q_points(), timeout=bad), "timeout", bad)
    else:
        rejects(lambda: getattr(client, method)(timeout=bad), "timeout", bad)


@pytest.mark.parametrize("bad", BAD, ids=repr)
def test_idf_client_rejects_bad_poll_interval(client, bad):
    rejects(lambda: client.wait_for_server(timeout=0.2, poll_s=bad), "poll_s", bad)


def test_idf_client_valid_timeouts_still_end_unavailable(client):
    t0 = time.monotonic()
    with pytest.raises(UnavailableError, match="no ready distance server"):
        client.wait_for_server(timeout=0.2)
    assert 0.15 < time.monotonic() - t0 < 10.0  # it waited, then gave up (not a speed bound)
    t0 = time.monotonic()
    with pytest.raises(UnavailableError, match="no ready distance server"):
        client.wait_for_server(timeout=0.3, poll_s=1000.0)  # the pause never outlasts the deadline
    assert time.monotonic() - t0 < 100.0  # far below the 1000 s poll
    with pytest.raises(UnavailableError):
        client.status(timeout=0.2)
    assert client.statuses(timeout=1) == []   # an int is fine
    assert client.live_servers(timeout=0.2) == []


# ---------------------------------------------------------------- FleetClient


@pytest.mark.parametrize("bad", BAD, ids=repr)
@pytest.mark.parametrize("method", ["status", "statuses", "wait_for_server", "wait_for_servers", "live_servers",
                                    "link_names", "query", "query_server"])
def test_fleet_client_rejects_bad_timeout(fleet, method, bad):
    calls = {
        "wait_for_servers": lambda: fleet.wait_for_servers(5, timeout=bad),
        "query": lambda: fleet.query(*q_points(), timeout=bad),
        "query_server": lambda: fleet.query(*q_points(), timeout=bad, server_id="s0"),
    }
    rejects(calls.get(method, lambda: getattr(fleet, method)(timeout=bad)), "timeout", bad)


@pytest.mark.parametrize("bad", BAD, ids=repr)
def test_fleet_client_rejects_bad_poll_interval(fleet, bad):
    rejects(lambda: fleet.wait_for_server(timeout=0.2, poll_s=bad), "poll_s", bad)


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", None, True])
def test_fleet_client_rejects_bad_count(fleet, bad):
    rejects(lambda: fleet.wait_for_servers(bad, timeout=0.2), "count", bad)


def test_fleet_client_valid_timeouts_still_end_unavailable(fleet):
    t0 = time.monotonic()
    with pytest.raises(UnavailableError, match="ready server"):
        fleet.wait_for_servers(5, timeout=0.2)
    assert 0.15 < time.monotonic() - t0 < 10.0  # it waited, then gave up (not a speed bound)
    with pytest.raises(UnavailableError):
        fleet.wait_for_server(timeout=0.2)
    with pytest.raises(UnavailableError):
        fleet.query(*q_points(), timeout=0.2)
    assert fleet.live_servers(timeout=0.2) == []


# ---------------------------------------------------------------- FleetConfig


SECONDS = ["status_period_s", "status_timeout_s", "suspend_s", "retry_backoff_s", "hedge_after_s"]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -1.0, 1e300, "1", True], ids=repr)
@pytest.mark.parametrize("name", SECONDS)
def test_fleet_config_rejects_non_finite_or_negative_seconds(name, bad):
    with pytest.raises(ConfigError, match=name):
        FleetConfig(**{name: bad})


@pytest.mark.parametrize("name", ["status_period_s", "status_timeout_s", "hedge_after_s"])
def test_fleet_config_rejects_zero_where_positive(name):
    with pytest.raises(ConfigError, match=name):
        FleetConfig(**{name: 0})


def test_fleet_config_accepts_valid_seconds():
    FleetConfig(status_period_s=0.1, status_timeout_s=1, suspend_s=0, retry_backoff_s=0.0, hedge_after_s=None)
    FleetConfig(hedge_after_s=0.05)


def test_fleet_poll_thread_survives_short_periods(session, keys):
    with FleetClient(session, keys=keys, config=FleetConfig(status_period_s=0.02, status_timeout_s=0.05)) as f:
        time.sleep(0.3)
        assert f._poller.is_alive()


# ---------------------------------------------------------------- SimClient (shares check_timeout)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1, "1"], ids=repr)
def test_sim_client_rejects_bad_timeout(session, keys, bad):
    sim = SimClient(session, keys=keys)
    rejects(lambda: sim.metrics(timeout=bad), "timeout", bad)
