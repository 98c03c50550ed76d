"""The embedded Zenoh router: ``python -m deploy.launcher.router --listen tcp/127.0.0.1:7447``.

A Zenoh session opened in router mode is a working router; clients in other processes connect
to it. `run_router` blocks until SIGINT/SIGTERM (when run in the main thread) or until ``stop``
is set, then closes the session so the process exits. Prints one line ``router ready <endpoints>``
on stdout once listening, for launchers that wait for it; exit status 2 for a malformed endpoint or
config, 1 when it cannot listen (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

from common.endpoints import EndpointError
from common.transport import open_router


def run_router(
    listen: list[str],
    stop: threading.Event | None = None,
    *,
    connect: Sequence[str] = (),
    lease_ms: int | None = None,
    on_ready: Callable[[Any], None] | None = None,
    config_file: str | None = None,
) -> None:
    """Run an embedded router on ``listen`` until SIGINT/SIGTERM or ``stop`` is set.

    ``connect`` lists other routers to peer with (multi-host). ``on_ready(session)`` is called
    once the router is listening. Signal handlers are installed only in the main thread and
    restored on return. ``config_file`` is a Zenoh router json5 (the same file ``zenohd -c``
    takes, e.g. deploy/zenoh/router.json5 with access control and TLS); a non-empty ``listen``
    replaces its listen endpoints.
    """
    stop = stop if stop is not None else threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_router(listen, connect=connect, lease_ms=lease_ms, config_file=config_file)
        try:
            if on_ready is not None:
                on_ready(session)
            while not stop.wait(0.2):
                pass
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _listening(config_file: str) -> list[str]:
    """The listen endpoints a router json5 names (for the ready line)."""
    import zenoh

    try:
        endpoints = json.loads(zenoh.Config.from_file(config_file).get_json("listen/endpoints"))
    except Exception:  # only for the ready line; a bad file fails in run_router with a clear message
        return []
    return endpoints.get("router", []) if isinstance(endpoints, dict) else list(endpoints or [])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.launcher.router", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--listen", action="append", default=None, help="endpoint to listen on (repeatable), default tcp/127.0.0.1:7447"
    )
    parser.add_argument("--connect", action="append", default=[], help="router endpoint to peer with")
    parser.add_argument("--lease-ms", type=int, default=None, help="transport lease (default 10000)")
    parser.add_argument("--config", default=None,
                        help="Zenoh router json5 (as for zenohd -c), e.g. deploy/zenoh/router.json5; "
                             "--listen, if given, replaces its listen endpoints")
    args = parser.parse_args(argv)
    listen = args.listen or ([] if args.config else ["tcp/127.0.0.1:7447"])

    def ready(session: Any) -> None:
        shown = listen or _listening(args.config)
        print(f"router ready {' '.join(shown)}", flush=True)

    try:
        run_router(listen, connect=args.connect, lease_ms=args.lease_ms, on_ready=ready, config_file=args.config)
    except EndpointError as e:  # a malformed endpoint or config: bad input
        print(f"router: {e}", file=sys.stderr, flush=True)
        return 2
    except Exception as e:  # ConnectError: a taken port, an address not on this host
        print(f"router: {e}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
