"""A zenoh router as a Python session in router mode: ``python -m rd2oc_swarm.runtime.router``.

The world and the agents are clients of it. Once it listens it prints one
line to stdout, flushed::

    router ready on tcp/127.0.0.1:7447

(the endpoints it actually listens on, space-separated; with port 0 the port
the system chose). It runs until SIGINT, SIGTERM or its lifeline's signal
(its parent died), then closes its session and exits 0 (after its parent died, within 1 s even if the close
is not done). It exits 2 on a bad option or configuration file, 1 if it cannot
listen (e.g. the port is taken), after a message on stderr.

Zenoh's own log (``RUST_LOG=info``) also goes to stdout: a reader of the
ready line should look for the line that starts with ``router ready on``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Sequence

import zenoh

from ..errors import ConfigError
from ..wire.bus import (
    DEFAULT_ENDPOINT,
    BusError,
    add_zenoh_arguments,
    config_from_args,
    endpoints,
    open_session,
)
from .processes import LIFELINE_SIGNAL, die_with_parent

#: Start of the line printed once the router listens.
READY_PREFIX = "router ready on "
#: Seconds a router whose parent died gives its session to close before it exits regardless.
LIFELINE_CLOSE_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the router's options (``--listen``, ``--zenoh-config``, ...) to ``parser``."""
    return add_zenoh_arguments(parser, default_listen=(DEFAULT_ENDPOINT,), default_connect=())


def _listening_on(session: zenoh.Session, configured: list[str]) -> list[str]:
    """The locators the router listens on, from its admin space; the configured endpoints if unavailable."""
    try:
        for reply in session.get(f"@/{session.zid()}/router", timeout=2.0):
            if reply.ok is not None:
                locators = json.loads(reply.ok.payload.to_bytes()).get("locators")
                if isinstance(locators, list) and locators:
                    return [str(x) for x in locators]
    except Exception:
        pass
    return configured


def run(args: argparse.Namespace, ready: threading.Event | None = None, stop: threading.Event | None = None) -> int:
    """Run a router from parsed options until ``stop`` is set (or SIGINT/SIGTERM in :func:`main`)."""
    stop = stop or threading.Event()
    try:
        conf = config_from_args(args, "router")
        if conf.get_json("adminspace/enabled") == zenoh.Config().get_json("adminspace/enabled"):
            conf.insert_json5("adminspace/enabled", "true")
    except ConfigError as exc:
        print(f"rd2oc-swarm router: {exc}", file=sys.stderr, flush=True)
        return 2
    configured = endpoints(conf, "listen/endpoints")
    try:
        with open_session(conf) as session:
            print(READY_PREFIX + " ".join(_listening_on(session, configured)), flush=True)
            if ready is not None:
                ready.set()
            while not stop.wait(0.2):
                pass
    except BusError as exc:
        print(f"rd2oc-swarm router: {exc}", file=sys.stderr, flush=True)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse ``argv``, run until SIGINT/SIGTERM, return the exit status."""
    die_with_parent()
    parser = argparse.ArgumentParser(prog="rd2oc-swarm router", description="Run the swarm's zenoh router.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()
        if signum == LIFELINE_SIGNAL:
            # its parent died: nobody is left to serve, and closing a router session whose clients are
            # going too can take seconds; give the close a moment, then go regardless
            timer = threading.Timer(LIFELINE_CLOSE_S, os._exit, (0,))
            timer.daemon = True
            timer.start()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM, LIFELINE_SIGNAL)}
    try:
        return run(args, stop=stop)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


if __name__ == "__main__":
    sys.exit(main())
