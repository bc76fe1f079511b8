"""``python -m protocol.router``: a Zenoh router joining idf services across hosts (docs/scale-out.md).

    python -m protocol.router                                  # on loopback: this host's rendezvous
    python -m protocol.router --listen tcp/0.0.0.0:7447        # reachable from other hosts
    python -m protocol.router --listen tcp/0.0.0.0:7447 --connect tcp/10.0.0.2:7447   # two sites

Services and clients elsewhere connect with ``--mode client --connect tcp/<router-host>:7447``.
Flags are every program's (``--listen``, ``--connect``, ``--config FILE``, ``--rendezvous``), the mode
is ``router``. Without ``--listen`` (or a ``--config`` that lists endpoints) the router listens on the
loopback rendezvous (``$IDF_ZENOH_RENDEZVOUS`` or ``tcp/127.0.0.1:7447``), so the services of this
host find it with their defaults; it never listens beyond loopback unless told to. It prints one JSON
line ``{"event": "ready", ...}`` once listening, logs liveliness tokens (services joining and leaving)
under ``--watch``, and exits on SIGINT/SIGTERM. ``zenohd`` with the same endpoints is equivalent.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading

import zenoh

from idf.errors import ConfigError, IdfError
from protocol.zenoh_config import DEFAULT_RENDEZVOUS, RENDEZVOUS_ENV, ZenohOptions, add_zenoh_args, open_session

log = logging.getLogger("protocol.router")


def router_options(opts: ZenohOptions) -> ZenohOptions:
    """The session options of a router for the shared flags ``opts`` (pure; see the module doc)."""
    if opts.mode not in (None, "router"):
        raise ConfigError(f"--mode: got {opts.mode!r}, a router runs in mode 'router'")
    listen = opts.listen
    if not listen and opts.config_file is None:
        if opts.rendezvous == "":
            raise ConfigError("--no-rendezvous: a router must listen somewhere; give --listen ENDPOINT "
                              "(or --config FILE)")
        listen = (opts.rendezvous or os.environ.get(RENDEZVOUS_ENV) or DEFAULT_RENDEZVOUS,)
    # The router is the rendezvous (or listens elsewhere): it never connects to one itself.
    return ZenohOptions(mode="router", connect=opts.connect, listen=listen, config_file=opts.config_file, rendezvous="")


def run(opts: ZenohOptions, watch: str, stop: threading.Event) -> int:
    """Serve as a router until ``stop`` is set."""
    opts = router_options(opts)
    with open_session(opts) as session:
        subscriber = None
        if watch:
            def on_token(sample: zenoh.Sample) -> None:
                joined = sample.kind == zenoh.SampleKind.PUT
                log.info("%s %s", "joined" if joined else "left  ", sample.key_expr)

            subscriber = session.liveliness().declare_subscriber(watch, on_token, history=True)
        print(json.dumps({"event": "ready", "zid": str(session.zid()), "listen": list(opts.listen),
                          "connect": list(opts.connect), "config": opts.config_file}), flush=True)
        try:
            while not stop.wait(0.2):
                pass
        finally:
            if subscriber is not None:
                subscriber.undeclare()
    print(json.dumps({"event": "stopped"}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m protocol.router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--watch", default="**/alive/**",
                        help="liveliness key expression whose tokens are logged (default **/alive/**; '' = none)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"), type=str.upper)
    add_zenoh_args(parser, default_mode="router")  # router_options refuses any other mode
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        return run(ZenohOptions.from_args(args), args.watch, stop)
    except IdfError as exc:
        print(f"protocol.router: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
