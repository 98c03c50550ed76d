"""``neurotwin view``: watch a running fleet live in Foxglove (a read-only Zenoh client serving the
Foxglove WebSocket protocol on a loopback port)."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Annotated

import typer

from deploy.cli.options import (
    CONNECT_TIMEOUT_S,
    ConnectTimeout,
    Fleet,
    ScenarioFile,
    check_connect,
    console,
    fail,
    path_text,
    protocol_fleet_ok,
    zenoh_failures,
)

DEFAULT_PORT = 8765  # Foxglove's usual WebSocket port
ViewPort = Annotated[int, typer.Option("--port", "-p", min=0, max=65535,
                                       help="Loopback port of the Foxglove WebSocket server (0: any free one).")]


def port_free(port: int) -> bool:
    """Whether a loopback TCP port can be bound now (0: always)."""
    if port == 0:
        return True
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def view(
    connect: Annotated[str | None, typer.Option("--connect", "-c", help="Router endpoint, e.g. tcp/127.0.0.1:7447.")]
    = None,
    fleet: Fleet = "default",
    port: ViewPort = DEFAULT_PORT,
    zenoh_config: Annotated[Path | None, typer.Option(
        "--zenoh-config", help="Client json5 (the `monitor` role of `neurotwin certs`) for a secured router.")] = None,
    scenario_file: ScenarioFile = None,
    duration: Annotated[float | None, typer.Option("--duration", min=0.1, help="Stop after this many seconds.")]
    = None,
    stats: Annotated[Path | None, typer.Option("--stats", help="Write the messages served per channel (JSON) "
                                               "here at the end.")] = None,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Serve every N-th step of the per-step channels "
                                        "(poses, u/u_hat, spikes); the scene keeps its pace.")] = 1,
    nice: Annotated[int, typer.Option("--nice", min=0, max=19, help="Lower this process's CPU priority by N "
                                      "(the fleet first on a busy host).")] = 0,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT_S,
) -> None:
    """Serve a running fleet to Foxglove: poses, twin poses, u and u_hat, spikes, mode, the scene (targets,
    obstacles, walls, CVT cells), trajectories and faults; the channels of `neurotwin export --mcap`.

    Open Foxglove, "Open connection", Foxglove WebSocket, ws://127.0.0.1:PORT. Subscribes only: a
    lockstep fleet flies the same numbers with or without it. The scenario comes from the fleet's
    cloud, or --scenario-file."""
    from common.scenario import ScenarioError, load_file

    if connect is None and zenoh_config is None:
        fail("need --connect ENDPOINT or --zenoh-config FILE")
    check_connect(connect, zenoh_config=zenoh_config)
    try:
        protocol_fleet_ok(fleet)
        sc = load_file(scenario_file) if scenario_file is not None else None
    except (ValueError, ScenarioError, OSError) as exc:
        fail(str(exc))
    if not port_free(port):
        fail(f"port {port} on 127.0.0.1 is taken: choose another with --port")
    try:
        import foxglove  # noqa: F401
    except ImportError:
        fail("the live view needs the Foxglove SDK: pip install 'neurotwin[view]'")
    if nice:
        os.nice(nice)
    from deploy.tools.view import run_view

    try:
        with zenoh_failures("cannot reach the fleet: "):
            served = run_view([connect] if connect else [], fleet=fleet, port=port,
                              zenoh_config=path_text(zenoh_config), scenario=sc, duration_s=duration,
                              stats_path=stats, stride=stride, connect_timeout_s=connect_timeout, console=console)
    except ScenarioError as exc:
        fail(str(exc), code=1)
    except KeyboardInterrupt:
        return
    except typer.Exit:
        raise
    except Exception as exc:  # zenoh.ZError: no router there; the server cannot bind
        fail(f"cannot serve the view: {str(exc).split(' at /')[0].splitlines()[0][:200]}", code=1)
    topics = served["topics"]
    console.print(f"view: served {sum(t['messages'] for t in topics.values())} messages on {len(topics)} channels"
                  f" over {served['span_s']:.1f} s")
    if stats is None:
        console.print(json.dumps(served, indent=1)[:2000], highlight=False)
