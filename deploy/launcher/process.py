"""Service processes: ``python -m deploy.launcher.process cloud|edge ...``.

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
import time
from pathlib import Path

from common import protocol
from common.endpoints import DEFAULT_CONNECT_TIMEOUT_S, ConnectError
from common.scenario import Scenario, ScenarioError, load_builtin, load_file, loads
from common.transport import Transport, ZenohTransport, zenoh_client_config, zenoh_peer_config
from deploy.launcher.ownership import OwnershipError, confirm_accepted, refuse_held

log = logging.getLogger("neurotwin")

# After the stop tick a service lingers this long (or until SIGTERM) before it closes its session:
# Zenoh drops puts still queued when a session closes, and the final summaries must arrive.
LINGER_S = 3.0


def _linger(stop: threading.Event, seconds: float = LINGER_S) -> None:
    """Wait ``seconds`` or until ``stop``, in short waits: Python runs a signal handler only in the
    main thread, and a SIGTERM the kernel delivered to another thread (Zenoh's, a callback's) does
    not interrupt a long wait there -- it was seen to keep an edge up for the whole linger."""
    deadline = time.monotonic() + seconds
    while not stop.is_set():
        left = deadline - time.monotonic()
        if left <= 0:
            return
        stop.wait(min(left, 0.1))


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    return stop


def open_transport(connect: list[str], lease_ms: int | None = None, zenoh_config: str | None = None,
                   direct_links: bool = False, connect_timeout_s: float | None = None) -> Transport:
    """The plain Zenoh transport, a client (a peer with ``direct_links``); the chaos layer wraps it when asked.

    ``zenoh_config``: a client json5 file (credentials, TLS; see deploy/zenoh/) to start from;
    ``connect`` (if not empty) replaces its endpoints. ``direct_links``: a peer on loopback that
    links directly to the other services (`common.transport.zenoh_peer_config`; one host only).
    ``connect_timeout_s``: `common.endpoints.ConnectError` when no router answers in that time
    (None: wait for one).
    """
    timeout_ms = -1 if connect_timeout_s is None else max(1, int(connect_timeout_s * 1000))
    if direct_links:
        if zenoh_config:
            raise ValueError("--direct-links cannot be combined with --zenoh-config (a peer listens on loopback)")
        config = zenoh_peer_config(connect, lease_ms=lease_ms)
        config.insert_json5("connect/timeout_ms", str(timeout_ms))
        return ZenohTransport(config)
    return ZenohTransport(zenoh_client_config(connect, lease_ms=lease_ms, config_file=zenoh_config or None,
                                              connect_timeout_ms=timeout_ms))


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
                chaos_plan: str | None = None, realtime: bool = False, direct_links: bool = False,
                connect_timeout_s: float | None = None) -> int:
    from cloud_service.service import CloudService

    stop = stop or _stop_on_signals()
    plain = open_transport(connect, lease_ms, zenoh_config, direct_links, connect_timeout_s)
    try:
        token = [protocol.cloud_alive_key(fleet)]
        refuse_held(plain, fleet, token, grace_s=_grace_s(lease_ms))
        transport = with_chaos(plain, chaos_plan, "cloud", fleet, scenario.dt, realtime)
    except BaseException:
        plain.close()
        raise
    try:
        service = CloudService(transport, scenario, fleet, fleet_key=fleet_key)
        if not direct_links:  # a peer's token also reaches its peers straight: no router to ask
            confirm_accepted(plain, token)
        log.info("cloud up: fleet %s, scenario %s, %d UAVs", fleet, scenario.name, scenario.n_uavs)
        try:
            (service.run_realtime if realtime else service.run_lockstep)(stop)
            _linger(stop)
        finally:
            service.close()
    finally:
        transport.close()
        plain.close()
    return 0


def _grace_s(lease_ms: int | None) -> float:
    """How long a start waits for a predecessor's token to go: the fleet's lease and a second more
    (a killed process's link closes at once; a frozen one's token lasts its lease), else 3 s."""
    return lease_ms / 1000 + 1.0 if lease_ms is not None else 3.0


def parse_uavs(spec: str) -> list[int]:
    """``"3"``, ``"1-50"`` or ``"1-5,7,9-10"`` -> sorted UAV ids; ValueError with a clear message."""
    ids: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        lo, _, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"--uav {spec!r}: expected ids like 3, 1-50 or 1-5,7") from None
        if first < 1 or last < first:
            raise ValueError(f"--uav {spec!r}: {part!r} is not a range of ids >= 1")
        ids.update(range(first, last + 1))
    return sorted(ids)


def serve_edge(uav: int | list[int], connect: list[str], fleet: str = "default", scenario: Scenario | None = None,
               stop: threading.Event | None = None, lease_ms: int | None = None, fleet_key: bytes | None = None,
               zenoh_config: str | None = None, checkpoint_dir: str | None = None, chaos_plan: str | None = None,
               realtime: bool = False, direct_links: bool = False, connect_timeout_s: float | None = None) -> int:
    """Run one edge agent, or several in one host process (one session, one thread per agent)."""
    from edge_agent.service import EdgeService

    uavs = [uav] if isinstance(uav, int) else list(uav)
    stop = stop or _stop_on_signals()
    plain = open_transport(connect, lease_ms, zenoh_config, direct_links, connect_timeout_s)
    services: list[EdgeService] = []
    try:
        scenario = scenario or fetch_scenario(plain, fleet)
        bad = [u for u in uavs if not 1 <= u <= scenario.n_uavs]
        if bad:
            raise ScenarioError(f"--uav {bad[0]}: scenario {scenario.name} has UAVs 1..{scenario.n_uavs}")
        tokens = [protocol.uav_alive_key(fleet, u) for u in uavs]
        refuse_held(plain, fleet, tokens, grace_s=_grace_s(lease_ms))
        for u in uavs:
            transport = with_chaos(plain, chaos_plan, f"edge{u}", fleet, scenario.dt, realtime)
            ckpt = Path(checkpoint_dir) / f"edge{u}.npz" if checkpoint_dir else None
            services.append(EdgeService(transport, scenario, u, fleet, fleet_key=fleet_key, checkpoint=ckpt))
        if not direct_links:
            confirm_accepted(plain, tokens)
        log.info("edge %s up: fleet %s, scenario %s", ",".join(map(str, uavs)), fleet, scenario.name)
        threads = [threading.Thread(target=(s.run_realtime if realtime else s.run_lockstep), args=(stop,),
                                    name=f"edge{s.uav}", daemon=True) for s in services]
        for th in threads:
            th.start()
        while any(th.is_alive() for th in threads) and not stop.is_set():
            for th in threads:
                th.join(timeout=0.2)
        _linger(stop)
    finally:
        for service in services:
            service.close()
            if service.t is not plain:
                service.t.close()
        plain.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.launcher.process", description="Run one NeuroTwin service.")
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
    parser.add_argument("--uav", default=None, help="edge: UAV id, or ids for one host process (1-50, 1-5,7)")
    parser.add_argument("--lease-ms", type=int, default=None)
    parser.add_argument("--connect-timeout", type=float, default=DEFAULT_CONNECT_TIMEOUT_S,
                        help="seconds to wait for the router at start (exit 1 if none answers)")
    parser.add_argument("--log-level", default="WARNING")
    parser.add_argument("--realtime", action="store_true", help="pace on the wall clock (default: lockstep)")
    parser.add_argument("--checkpoint-dir", default=None,
                        help="edge: folder of checkpoints edge<id>.npz (resumed from if they exist)")
    parser.add_argument("--chaos-plan", default=None, help="chaos plan TOML: wrap the transport in the chaos layer")
    parser.add_argument("--direct-links", action="store_true",
                        help="a Zenoh peer on loopback, linked straight to the other services (one host only)")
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
                               zenoh_config=args.zenoh_config, chaos_plan=args.chaos_plan, realtime=args.realtime,
                               direct_links=args.direct_links, connect_timeout_s=args.connect_timeout)
        if args.uav is None:
            raise ScenarioError("an edge needs --uav ID (or a range, 1-50)")
        uavs = parse_uavs(args.uav)
        if scenario is not None and not all(1 <= u <= scenario.n_uavs for u in uavs):
            raise ScenarioError(f"--uav {args.uav}: scenario {scenario.name} has UAVs 1..{scenario.n_uavs}")
        return serve_edge(uavs, args.connect, args.fleet, scenario, lease_ms=args.lease_ms, fleet_key=key,
                          zenoh_config=args.zenoh_config, checkpoint_dir=args.checkpoint_dir,
                          chaos_plan=args.chaos_plan, realtime=args.realtime, direct_links=args.direct_links,
                          connect_timeout_s=args.connect_timeout)
    except (ScenarioError, ValueError) as exc:  # EndpointError is a ValueError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (ConnectError, OwnershipError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["fetch_scenario", "load_fleet_key", "main", "open_transport", "serve_cloud", "serve_edge"]
