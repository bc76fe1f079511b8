"""Liveliness: who is up (``<ns>/<robot>/alive/<role>/<id>``, SPEC.md "Liveliness and health").

A token lives as long as its session (or until undeclared); Zenoh withdraws it when the process
dies or the link is lost (after the transport lease, 10 s by default).
"""

from __future__ import annotations

from typing import Callable

import zenoh

from protocol.keys import Keys


def declare_alive(session: zenoh.Session, keys: Keys, role: str, ident: str) -> zenoh.LivelinessToken:
    """Declare ``<ns>/<robot>/alive/<role>/<ident>``; keep the token, undeclare it to leave."""
    return session.liveliness().declare_token(keys.alive(role, ident))


def live(session: zenoh.Session, keys: Keys, role: str = "server", timeout: float = 1.0) -> list[str]:
    """Sorted ids of the live ``role`` tokens of this robot."""
    ids = set()
    for reply in session.liveliness().get(keys.alive_all(role), timeout=timeout):
        if reply.ok is not None:
            ids.add(keys.parse_alive(str(reply.ok.key_expr))[1])
    return sorted(ids)


def watch_alive(
    session: zenoh.Session, keys: Keys, role: str, callback: Callable[[str, bool], None]
) -> zenoh.Subscriber:
    """Call ``callback(id, alive)`` for tokens of ``role`` appearing (True, current ones included)
    and disappearing (False). Keep the returned subscriber; undeclare it to stop."""

    def on_sample(sample: zenoh.Sample) -> None:
        ident = keys.parse_alive(str(sample.key_expr))[1]
        callback(ident, sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(keys.alive_all(role), on_sample, history=True)
