"""``neurotwin router|cloud|edge``: run one service of a fleet by hand (one host each in a deployment)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer

from common.scenario import ScenarioError
from deploy.cli.options import (
    CONNECT_TIMEOUT_S,
    ConnectTimeout,
    Fleet,
    FleetKeyFile,
    ScenarioFile,
    ScenarioName,
    Seed,
    Steps,
    ZenohConfig,
    check_connect,
    console,
    endpoints,
    fail,
    fleet_key,
    load_scenario,
    path_text,
    zenoh_failures,
)


@contextlib.contextmanager
def owner_failures() -> Iterator[None]:
    """A token someone else holds, or one the router refuses: one line, exit 1."""
    from deploy.launcher.ownership import OwnershipError

    try:
        yield
    except OwnershipError as exc:
        fail(str(exc), code=1)


Realtime = Annotated[bool, typer.Option("--realtime", help="Pace on the wall clock (a fleet started with "
                                        "--realtime; default: lockstep, stepped by the clock).")]


def router(
    listen: Annotated[list[str] | None, typer.Option("--listen", "-l", help="Listen endpoint (repeatable).")] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", help="Peer router (repeatable).")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="Zenoh router json5, as for `zenohd -c` "
                                                "(deploy/zenoh/router.json5: access control, TLS); "
                                                "--listen replaces its endpoints.")] = None,
) -> None:
    """Run a Zenoh router (a Zenoh session in router mode); the official zenohd works as a drop-in.
    Says "listening" once it listens; a taken port or a bad endpoint or config is one line, non-zero."""
    from common.endpoints import EndpointError, check_endpoint, load_config
    from deploy.launcher.router import _listening, run_router

    endpoints = listen or ([] if config else ["tcp/127.0.0.1:7447"])
    try:
        for option, values in (("--listen", listen), ("--connect", connect)):
            for value in values or []:
                check_endpoint(value, listen=option == "--listen")
        option = "--config"
        if config is not None:
            load_config(config, section="listen")
    except EndpointError as exc:
        fail(f"{option}: {exc}")

    def ready(session) -> None:
        shown = endpoints or _listening(str(config))
        console.print(f"router listening on {', '.join(shown)}{f' with {config}' if config else ''} (Ctrl-C to stop)")

    with zenoh_failures("router: "):
        run_router(endpoints, connect=connect or [], config_file=str(config) if config else None, on_ready=ready)


def cloud(
    connect: Annotated[str, typer.Option("--connect", "-c", help="Router endpoint.")] = "tcp/127.0.0.1:7447",
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    seed: Seed = None,
    steps: Steps = None,
    fleet: Fleet = "default",
    fleet_key_file: FleetKeyFile = None,
    zenoh_config: ZenohConfig = None,
    realtime: Realtime = False,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT_S,
) -> None:
    """Run the cloud service: virtual twin, CVT and control law; publishes uav/<id>/ref (signed with the fleet key)."""
    import logging

    from deploy.launcher.process import serve_cloud

    check_connect(connect, zenoh_config=zenoh_config)
    sc = load_scenario(scenario, scenario_file, seed, steps)
    logging.basicConfig(level="INFO")
    key = fleet_key(fleet_key_file)
    with zenoh_failures("cloud: "), owner_failures():
        code = serve_cloud(sc, endpoints(connect, zenoh_config), fleet, fleet_key=key,
                           zenoh_config=path_text(zenoh_config), realtime=realtime, connect_timeout_s=connect_timeout)
    raise typer.Exit(code)


def edge(
    uav: Annotated[str, typer.Option("--uav", "-u", help="UAV id (1-based), or several for one host process: "
                                     "1-50 or 1-5,7.")],
    connect: Annotated[str, typer.Option("--connect", "-c", help="Router endpoint.")] = "tcp/127.0.0.1:7447",
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    fleet: Fleet = "default",
    fleet_key_file: FleetKeyFile = None,
    zenoh_config: ZenohConfig = None,
    checkpoint_dir: Annotated[Path | None, typer.Option(help="Folder for SNN checkpoints (resumed from).")] = None,
    realtime: Realtime = False,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT_S,
) -> None:
    """Run one edge agent (or several in one process): SNN and plant; gets the scenario from the cloud
    unless given one."""
    import logging

    from deploy.launcher.process import parse_uavs, serve_edge

    check_connect(connect, zenoh_config=zenoh_config)
    try:
        uavs = parse_uavs(uav)
    except ValueError as exc:
        fail(str(exc))
    sc = load_scenario(scenario, scenario_file, None) if (scenario or scenario_file) else None
    if sc is not None and max(uavs) > sc.n_uavs:
        fail(f"--uav {uav}: scenario {sc.name} has UAVs 1..{sc.n_uavs}")
    logging.basicConfig(level="INFO")
    key = fleet_key(fleet_key_file)
    try:
        with zenoh_failures("edge: "), owner_failures():
            code = serve_edge(uavs, endpoints(connect, zenoh_config), fleet, sc, fleet_key=key,
                              zenoh_config=path_text(zenoh_config), checkpoint_dir=path_text(checkpoint_dir),
                              realtime=realtime, connect_timeout_s=connect_timeout)
    except ScenarioError as exc:
        fail(str(exc))
    raise typer.Exit(code)
