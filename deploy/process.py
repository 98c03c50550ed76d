"""Service processes: ``python -m deploy.process cloud|edge ...``.

This is where a service is handed its transport (DESIGN.md: `deploy` decides whether a service
gets the plain or the chaos-wrapped one). The module keeps its imports lean (no Typer, no Rich,
no SciPy in an edge) so a fleet of processes starts fast; `neurotwin cloud` and `neurotwin edge`
call the same `serve_cloud` / `serve_edge`.

Each process exits 0 on SIGTERM/SIGINT or when the clock sends the stop tick, 2 on bad input
(the message on stderr), 1 on an unexpected error.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from common import protocol
from common.scenario import Scenario, ScenarioError, load_builtin, load_file, loads
from common.transport import Transport, ZenohTransport

log = logging.getLogger("neurotwin")

# After the stop tick a service lingers this long (or until SIGTERM) before it closes its session:
# Zenoh drops puts still queued when a session closes, and the final summaries must arrive.
LINGER_S = 3.0


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    return stop


def open_transport(connect: list[str], lease_ms: int | None = None) -> Transport:
    """The plain Zenoh client transport (the chaos layer wraps this when asked)."""
    return ZenohTransport.connect(connect, lease_ms=lease_ms)


def fetch_scenario(transport: Transport, fleet: str, timeout_s: float = 30.0) -> Scenario:
    """Ask the cloud's ``scenario`` queryable (retrying until ``timeout_s``)."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        payload = transport.get(protocol.scenario_key(fleet), timeout_s=2.0)
        if payload:
            return loads(payload.decode("utf-8"), source="scenario from the cloud")
        if time.monotonic() > deadline:
            raise ScenarioError(f"no scenario from the cloud on {protocol.scenario_key(fleet)} within {timeout_s:g} s")
        time.sleep(0.2)


def _scenario(name: str | None, path: str | None) -> Scenario | None:
    if path:
        return load_file(path)
    if name:
        return load_builtin(name)
    return None


def serve_cloud(scenario: Scenario, connect: list[str], fleet: str = "default", stop: threading.Event | None = None,
                lease_ms: int | None = None) -> int:
    from cloud_service.service import CloudService

    stop = stop or _stop_on_signals()
    transport = open_transport(connect, lease_ms)
    try:
        service = CloudService(transport, scenario, fleet)
        log.info("cloud up: fleet %s, scenario %s, %d UAVs", fleet, scenario.name, scenario.n_uavs)
        try:
            service.run_lockstep(stop)
            stop.wait(LINGER_S)
        finally:
            service.close()
    finally:
        transport.close()
    return 0


def serve_edge(uav: int, connect: list[str], fleet: str = "default", scenario: Scenario | None = None,
               stop: threading.Event | None = None, lease_ms: int | None = None) -> int:
    from edge_agent.service import EdgeService

    stop = stop or _stop_on_signals()
    transport = open_transport(connect, lease_ms)
    try:
        scenario = scenario or fetch_scenario(transport, fleet)
        service = EdgeService(transport, scenario, uav, fleet)
        log.info("edge %d up: fleet %s, scenario %s", uav, fleet, scenario.name)
        try:
            service.run_lockstep(stop)
            stop.wait(LINGER_S)
        finally:
            service.close()
    finally:
        transport.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.process", description="Run one NeuroTwin service.")
    parser.add_argument("role", choices=("cloud", "edge"))
    parser.add_argument("--connect", action="append", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--fleet", default="default")
    parser.add_argument("--scenario", default=None)
    parser.add_argument("--scenario-file", default=None)
    parser.add_argument("--uav", type=int, default=None)
    parser.add_argument("--lease-ms", type=int, default=None)
    parser.add_argument("--log-level", default="WARNING")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format=f"%(asctime)s {args.role}{args.uav or ''} %(levelname)s %(message)s")
    try:
        protocol.validate_fleet(args.fleet)
        scenario = _scenario(args.scenario, args.scenario_file)
        if args.role == "cloud":
            if scenario is None:
                raise ScenarioError("the cloud needs --scenario or --scenario-file")
            return serve_cloud(scenario, args.connect, args.fleet, lease_ms=args.lease_ms)
        if args.uav is None:
            raise ScenarioError("an edge needs --uav ID")
        if scenario is not None and not 1 <= args.uav <= scenario.n_uavs:
            raise ScenarioError(f"--uav {args.uav}: scenario {scenario.name} has UAVs 1..{scenario.n_uavs}")
        return serve_edge(args.uav, args.connect, args.fleet, scenario, lease_ms=args.lease_ms)
    except (ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["fetch_scenario", "main", "open_transport", "serve_cloud", "serve_edge"]
