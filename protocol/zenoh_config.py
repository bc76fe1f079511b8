"""The one Zenoh configuration helper of every service and client (SPEC.md, "Discovery").

Flags (same on every program): ``--mode``, ``--connect``, ``--listen``, ``--config FILE``,
``--rendezvous``, ``--no-rendezvous``.

Defaults (no flags): peer mode, multicast scouting off, and a **loopback rendezvous**: every
session tries to listen on ``tcp/127.0.0.1:7447`` (the first one gets it; a taken port is not an
error) and connects to it, retrying in the background; each also listens on an ephemeral
loopback port that gossip scouting advertises, so peers form a full mesh that survives the
rendezvous holder leaving (the next session to start takes the port over, the others reconnect).
Nothing listens beyond 127.0.0.1 unless ``--listen`` or ``--config`` says so.
``$IDF_ZENOH_RENDEZVOUS`` replaces the rendezvous endpoint (isolated stacks, tests).

With ``--config FILE`` the file is the base; flags given on the command line override it and
the rendezvous is off unless ``--rendezvous`` is given.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass

import zenoh

from idf.errors import ConfigError
from protocol.errors import UnavailableError

DEFAULT_RENDEZVOUS = "tcp/127.0.0.1:7447"
RENDEZVOUS_ENV = "IDF_ZENOH_RENDEZVOUS"
EPHEMERAL_LISTEN = "tcp/127.0.0.1:0"
MODES = ("peer", "client", "router")


def _port_ok(endpoint: str) -> bool:
    """Whether an IP endpoint (tcp/udp/tls/quic/ws) has a host and a port in 0..65535 (Zenoh itself
    accepts "tcp/127.0.0.1:abc" for --connect and only fails to reach it, silently)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic", "ws"):
        return True
    host, sep, port = rest.split("#", 1)[0].split("?", 1)[0].rpartition(":")
    return bool(sep and host and port.isdigit() and int(port) <= 65535)


@dataclass(frozen=True)
class ZenohOptions:
    """Typed form of the flags. ``rendezvous``: endpoint, ``None`` = default rule, ``""`` = off."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    rendezvous: str | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"--mode: got {self.mode!r}, expected one of {', '.join(MODES)}")
        for name in ("connect", "listen"):
            for ep in getattr(self, name):
                if not isinstance(ep, str) or "/" not in ep or not _port_ok(ep):
                    raise ConfigError(f"--{name}: got {ep!r}, expected an endpoint like tcp/127.0.0.1:7447")
        if self.config_file is not None and not os.path.isfile(self.config_file):
            raise ConfigError(f"--config: {self.config_file!r} is not a file")

    @staticmethod
    def from_args(args: argparse.Namespace) -> "ZenohOptions":
        rdv = getattr(args, "zenoh_rendezvous", None)
        if getattr(args, "zenoh_no_rendezvous", False):
            rdv = ""
        return ZenohOptions(
            mode=getattr(args, "zenoh_mode", None),
            connect=tuple(getattr(args, "zenoh_connect", None) or ()),
            listen=tuple(getattr(args, "zenoh_listen", None) or ()),
            config_file=getattr(args, "zenoh_config", None),
            rendezvous=rdv,
        )

    def rendezvous_endpoint(self) -> str | None:
        """The rendezvous in effect, or None when off."""
        if self.rendezvous is not None:
            return self.rendezvous or None
        if self.config_file is not None:
            return None
        return os.environ.get(RENDEZVOUS_ENV) or DEFAULT_RENDEZVOUS


def add_zenoh_args(parser: argparse.ArgumentParser, default_mode: str = "peer") -> argparse.ArgumentParser:
    """Add the shared Zenoh flags to ``parser`` (in a "zenoh" group); returns ``parser``."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", dest="zenoh_mode", choices=MODES, default=None,
                   help=f"session mode (default: {default_mode})")
    g.add_argument("--connect", dest="zenoh_connect", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    g.add_argument("--listen", dest="zenoh_listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7448 (repeatable; default: loopback only)")
    g.add_argument("--config", dest="zenoh_config", metavar="FILE", help="Zenoh JSON5 config file (flags override it)")
    g.add_argument("--rendezvous", dest="zenoh_rendezvous", metavar="ENDPOINT",
                   help=f"loopback rendezvous endpoint (default: ${RENDEZVOUS_ENV} or {DEFAULT_RENDEZVOUS})")
    g.add_argument("--no-rendezvous", dest="zenoh_no_rendezvous", action="store_true",
                   help="do not use the loopback rendezvous")
    return parser


def zenoh_config(args: argparse.Namespace | ZenohOptions | None = None) -> zenoh.Config:
    """The :class:`zenoh.Config` for the flags (``None`` = no flags: the loopback defaults)."""
    opts = args if isinstance(args, ZenohOptions) else ZenohOptions.from_args(args) if args is not None else ZenohOptions()
    try:
        conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own error type for bad files
        raise ConfigError(f"--config: cannot load {opts.config_file!r}: {exc}") from None
    mode = opts.mode or (None if opts.config_file else "peer")
    rdv = opts.rendezvous_endpoint()
    if mode:
        _insert(conf, "mode", mode)
    effective_mode = mode or str(conf.get_json("mode")).strip('"')  # the file's mode
    if not opts.config_file:
        _insert(conf, "scouting/multicast/enabled", False)
    if effective_mode != "client":
        listen = list(opts.listen) or ([] if opts.config_file else [EPHEMERAL_LISTEN])
        if rdv:
            listen.insert(0, f"{rdv}#exit_on_failure=false")  # a taken rendezvous port is normal
        if listen:
            _insert(conf, "listen/endpoints", listen)
    elif opts.listen:
        raise ConfigError(f"--listen: a client does not listen, got {list(opts.listen)} with --mode client")
    connect = list(opts.connect) + ([rdv] if rdv else [])
    if connect:
        _insert(conf, "connect/endpoints", connect)
    return conf


def open_session(args: argparse.Namespace | ZenohOptions | None = None) -> zenoh.Session:
    """Open a session with :func:`zenoh_config`; use it as a context manager (``with``)."""
    conf = zenoh_config(args)
    try:
        return zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError
        raise UnavailableError(f"zenoh: cannot open a session ({exc})") from None


def _insert(conf: zenoh.Config, key: str, value: object) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as exc:  # noqa: BLE001
        raise ConfigError(f"zenoh config {key}: cannot set {value!r} ({exc})") from None
