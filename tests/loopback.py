"""Two real Zenoh sessions on loopback for a test module: ``server_session`` listens on a free
port, ``client_session`` connects to it (no rendezvous, no multicast). Import the fixtures:
``from tests.loopback import client_session, port, server_session  # noqa: F401``."""

from __future__ import annotations

import pytest

from protocol import ZenohOptions, open_session
from services.orchestrate import free_port


@pytest.fixture(scope="module")
def port():
    return free_port()


@pytest.fixture(scope="module")
def server_session(port):
    with open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as s:
        yield s


@pytest.fixture(scope="module")
def client_session(port, server_session):
    with open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), rendezvous="")) as s:
        yield s
