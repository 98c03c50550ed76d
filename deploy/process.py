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
from pathlib import Path

from common import protocol
from common.scenario import Scenario, ScenarioError, load_builtin, load_file, loads
from common.transport import Transport, ZenohTransport, zenoh_client_config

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


def open_transport(connect: list[str], lease_ms: int | None = None, zenoh_config: str | None = None) -> Transport:
    """The plain Zenoh client transport (the chaos layer wraps this when asked).

    ``zenoh_config``: a client json5 file (credentials, TLS; see deploy/zenoh/) to start from;
    ``connect`` (if not empty) replaces its endpoints.
    """
    if zenoh_config:
        return ZenohTransport(zenoh_client_config(connect, lease_ms=lease_ms, config_file=zenoh_config))
    return ZenohTransport.connect(connect, lease_ms=lease_ms)


def load_fleet_key(path: str | None) -> bytes | None:
    """The fleet key from ``path`` (or ``$NEUROTWIN_FLEET_KEY_FILE``); None, with a warning, if neither."""
    import os

    from common.auth import load_key_file

    path = path or os.environ.get("NEUROTWIN_FLEET_KEY_FILE") or None
    if path is None:
        log.warning("no --fleet-key-file: control references are NOT authenticated (any publisher that the "
                    "router lets through can command a UAV)")
        return None
    return load_key_file(path)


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


def with_chaos(transport: Transport, chaos_plan: str | None, role: str, fleet: str, dt: float,
               realtime: bool = False) -> Transport:
    """The chaos-wrapped transport when a plan is given (lockstep: decisions by seed, link and seq)."""
    if not chaos_plan:
        return transport
    from chaos.link import ChaosTransport
    from chaos.plan import ChaosPlan

    mode = "realtime" if realtime else "lockstep"
    return ChaosTransport(transport, ChaosPlan.load(chaos_plan), role, fleet, mode=mode, dt=dt)


def serve_cloud(scenario: Scenario, connect: list[str], fleet: str = "default", stop: threading.Event | None = None,
                lease_ms: int | None = None, fleet_key: bytes | None = None, zenoh_config: str | None = None,
                chaos_plan: str | None = None, realtime: bool = False) -> int:
    from cloud_service.service import CloudService

    stop = stop or _stop_on_signals()
    transport = with_chaos(open_transport(connect, lease_ms, zenoh_config), chaos_plan, "cloud", fleet, scenario.dt,
                           realtime)
    try:
        service = CloudService(transport, scenario, fleet, fleet_key=fleet_key)
        log.info("cloud up: fleet %s, scenario %s, %d UAVs", fleet, scenario.name, scenario.n_uavs)
        try:
            (service.run_realtime if realtime else service.run_lockstep)(stop)
            stop.wait(LINGER_S)
        finally:
            service.close()
    finally:
        transport.close()
    return 0


def serve_edge(uav: int, connect: list[str], fleet: str = "default", scenario: Scenario | None = None,
               stop: threading.Event | None = None, lease_ms: int | None = None, fleet_key: bytes | None = None,
               zenoh_config: str | None = None, checkpoint: str | None = None, chaos_plan: str | None = None,
               realtime: bool = False) -> int:
    from edge_agent.service import EdgeService

    stop = stop or _stop_on_signals()
    plain = open_transport(connect, lease_ms, zenoh_config)
    transport = plain
    try:
        scenario = scenario or fetch_scenario(plain, fleet)
        transport = with_chaos(plain, chaos_plan, f"edge{uav}", fleet, scenario.dt, realtime)
        service = EdgeService(transport, scenario, uav, fleet, fleet_key=fleet_key,
                              checkpoint=Path(checkpoint) if checkpoint else None)
        log.info("edge %d up: fleet %s, scenario %s", uav, fleet, scenario.name)
        try:
            (service.run_realtime if realtime else service.run_lockstep)(stop)
            stop.wait(LINGER_S)
        finally:
            service.close()
    finally:
        transport.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.process", description="Run one NeuroTwin service.")
    parser.add_argument("role", choices=("cloud", "edge"))
    parser.add_argument("--connect", action="append", default=[],
                        help="router endpoint, e.g. tcp/127.0.0.1:7447 (needed unless --zenoh-config names one)")
    parser.add_argument("--fleet-key-file", default=None,
                        help="fleet key (hex, mode 0600) to sign (cloud) / verify (edge) every reference; "
                             "default $NEUROTWIN_FLEET_KEY_FILE, else references are not authenticated")
    parser.add_argument("--zenoh-config", default=None, help="client json5 (credentials, TLS), see deploy/zenoh/")
    parser.add_argument("--fleet", default="default")
    parser.add_argument("--scenario", default=None)
    parser.add_argument("--scenario-file", default=None)
    parser.add_argument("--uav", type=int, default=None)
    parser.add_argument("--lease-ms", type=int, default=None)
    parser.add_argument("--log-level", default="WARNING")
    parser.add_argument("--realtime", action="store_true", help="pace on the wall clock (default: lockstep)")
    parser.add_argument("--checkpoint", default=None, help="edge: checkpoint file (resumed from if it exists)")
    parser.add_argument("--chaos-plan", default=None, help="chaos plan TOML: wrap the transport in the chaos layer")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format=f"%(asctime)s {args.role}{args.uav or ''} %(levelname)s %(message)s")
    try:
        protocol.validate_fleet(args.fleet)
        if not args.connect and not args.zenoh_config:
            raise ValueError("need --connect ENDPOINT (or a --zenoh-config that names one)")
        scenario = _scenario(args.scenario, args.scenario_file)
        key = load_fleet_key(args.fleet_key_file)
        if args.role == "cloud":
            if scenario is None:
                raise ScenarioError("the cloud needs --scenario or --scenario-file")
            return serve_cloud(scenario, args.connect, args.fleet, lease_ms=args.lease_ms, fleet_key=key,
                               zenoh_config=args.zenoh_config, chaos_plan=args.chaos_plan, realtime=args.realtime)
        if args.uav is None:
            raise ScenarioError("an edge needs --uav ID")
        if scenario is not None and not 1 <= args.uav <= scenario.n_uavs:
            raise ScenarioError(f"--uav {args.uav}: scenario {scenario.name} has UAVs 1..{scenario.n_uavs}")
        return serve_edge(args.uav, args.connect, args.fleet, scenario, lease_ms=args.lease_ms, fleet_key=key,
                          zenoh_config=args.zenoh_config, checkpoint=args.checkpoint, chaos_plan=args.chaos_plan,
                          realtime=args.realtime)
    except (ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["fetch_scenario", "load_fleet_key", "main", "open_transport", "serve_cloud", "serve_edge"]
