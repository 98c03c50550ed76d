"""``neurotwin fleet up|status``: launch a fleet of separate services over Zenoh, and watch one."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from common.endpoints import ConnectError, EndpointError
from common.scenario import Scenario
from deploy.cli.options import (
    CONNECT_TIMEOUT_S,
    Connect,
    ConnectTimeout,
    Fleet,
    NoReport,
    Out,
    ScenarioFile,
    ScenarioName,
    Seed,
    Steps,
    ZenohConfig,
    check_connect,
    console,
    fail,
    load_scenario,
    path_text,
    progress_bar,
    protocol_fleet_ok,
    zenoh_failures,
)
from deploy.outputs.summary import finish_run

fleet_app = typer.Typer(help="Launch and inspect a fleet of separate services over Zenoh.", no_args_is_help=True)


@fleet_app.command("up")
def fleet_up(
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    seed: Seed = None,
    steps: Steps = None,
    out: Out = None,
    connect: Connect = None,
    fleet: Fleet = "default",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No live progress or table.")] = False,
    log_level: Annotated[str, typer.Option(help="Log level of the service processes.")] = "WARNING",
    no_report: NoReport = False,
    realtime: Annotated[bool, typer.Option("--realtime", help="Pace every service on the wall clock "
                                           "(default: lockstep, reproducible from the seed).")] = False,
    speed: Annotated[float, typer.Option("--speed", min=0.01, max=1000,
                                         help="With --realtime: simulated seconds per wall second.")] = 1.0,
    agents_per_process: Annotated[int, typer.Option("--agents-per-process", min=1,
                                                    help="Edge agents hosted by one OS process.")] = 1,
    fork: Annotated[bool, typer.Option("--fork/--no-fork", help="Fork the cloud and edge processes from one "
                                       "preloaded interpreter (start-up ~2x faster), or start each as a fresh "
                                       "interpreter.")] = True,
    direct_links: Annotated[bool, typer.Option("--direct-links", help="Link the cloud and edges straight to each "
                                               "other as Zenoh peers on loopback (stepping ~10 % faster); the router "
                                               "then only introduces them, and a router fault no longer cuts the "
                                               "control link. Embedded router only.")] = False,
    zenoh_config: ZenohConfig = None,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT_S,
    view: Annotated[bool, typer.Option("--view", help="Also serve the fleet live to Foxglove (`neurotwin view`) "
                                       "on 127.0.0.1:--view-port; subscribe-only, the numbers stay the same.")] = False,
    view_port: Annotated[int, typer.Option("--view-port", min=1, max=65535,
                                           help="Port of the live view's Foxglove WebSocket server.")] = 8765,
    view_stride: Annotated[int, typer.Option("--view-stride", min=1, help="The live view serves every N-th step.")]
    = 1,
) -> None:
    """Start a router (unless --connect or --zenoh-config), the cloud and one edge process per UAV, and fly
    the scenario.

    With --zenoh-config (a kit's launcher.json5) the fleet uses the router that file names; the cloud and
    edges it starts use the role files beside it (cloud.json5, edge-<id>.json5) when they are there.

    Lockstep by default: a clock steps every service over Zenoh, so the run is reproducible and gives
    the same numbers as `neurotwin sim`. Writes report.json (mode "fleet"), the flight record and every
    process's log into the run folder, then prints the summary.
    """
    sc = load_scenario(scenario, scenario_file, seed, steps)
    from deploy.launcher.fleet import FleetError, run_fleet
    from deploy.launcher.runs import new_run_dir

    try:
        protocol_fleet_ok(fleet)
    except ValueError as exc:
        fail(str(exc))
    if direct_links and (connect or zenoh_config):
        fail("--direct-links needs the embedded router (its peers listen on loopback): drop --connect/--zenoh-config")
    check_connect(connect, zenoh_config=zenoh_config)
    if zenoh_config is not None:
        from deploy.launcher.fleet import kit_role_configs

        with zenoh_failures():
            roles = kit_role_configs(zenoh_config, sc.uav_ids)
        if roles and agents_per_process > 1:
            fail(f"--agents-per-process {agents_per_process}: the kit of {zenoh_config} has one edge identity "
                 "per UAV (edge-<id>.json5); use 1")
    if view:
        from deploy.cli.view import port_free

        if not port_free(view_port):
            fail(f"port {view_port} on 127.0.0.1 is taken: choose another with --view-port")
        try:
            import foxglove  # noqa: F401
        except ImportError:
            fail("the live view needs the Foxglove SDK: pip install 'neurotwin[view]'")
    run_dir = new_run_dir(out, sc, "fleet")
    t0 = time.perf_counter()
    try:
        options = {"connect": connect, "fleet": fleet, "log_level": log_level, "realtime": realtime, "speed": speed,
                   "agents_per_process": agents_per_process, "fork_services": fork, "direct_links": direct_links,
                   "zenoh_config": zenoh_config, "connect_timeout_s": connect_timeout,
                   "view_port": view_port if view else None, "view_stride": view_stride}
        if quiet:
            result = run_fleet(sc, run_dir, **options)
        else:
            if view:
                console.print(f"view: ws://127.0.0.1:{view_port} (Foxglove: Open connection > Foxglove WebSocket)")
            with progress_bar("fleet") as progress:
                task = progress.add_task(sc.name, total=sc.steps, info="starting services")
                last = [0.0]

                def update(done: int, rec) -> None:
                    now = time.monotonic()
                    if now - last[0] < 0.2 and done < sc.steps:
                        return
                    last[0] = now
                    progress.update(task, completed=done, info=live_line(sc, rec, done))

                result = run_fleet(sc, run_dir, on_batch=update, **options)
    except FleetError as exc:
        fail(f"{exc}\n(logs in {run_dir / 'logs'})", code=1)
    except EndpointError as exc:
        fail(str(exc))
    except ConnectError as exc:
        fail(str(exc), code=1)
    except KeyboardInterrupt:
        fail("interrupted; every process was stopped", code=130)
    finish_run(sc, result, "fleet", time.perf_counter() - t0, out, quiet, run_dir=run_dir,
               make_report=not no_report)


@fleet_app.command("status")
def fleet_status(
    connect: Annotated[str | None, typer.Option("--connect", "-c", help="Router endpoint, e.g. tls/host:7447.")] = None,
    fleet: Fleet = "default",
    zenoh_config: Annotated[Path | None, typer.Option(
        "--zenoh-config", help="Client json5 (the `monitor` role of `neurotwin certs`) for a secured router.")] = None,
    once: Annotated[bool, typer.Option("--once", help="Print one snapshot after --duration seconds and exit.")] = False,
    duration: Annotated[float, typer.Option("--duration", min=0.1, help="Seconds to listen before --once.")] = 2.0,
    expect: Annotated[int, typer.Option("--expect", min=0, help="UAVs 1..N must be up (exit 1 if not).")] = 0,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT_S,
) -> None:
    """A live table of the cloud and every UAV, from liveliness and telemetry (Ctrl-C to stop)."""
    from deploy.tools.status import run_status

    if connect is None and zenoh_config is None:
        fail("need --connect ENDPOINT or --zenoh-config FILE")
    check_connect(connect, zenoh_config=zenoh_config)
    try:
        protocol_fleet_ok(fleet)
        with zenoh_failures("cannot reach the fleet: "):
            ok = run_status([connect] if connect else [], fleet=fleet, zenoh_config=path_text(zenoh_config),
                            duration_s=duration if once else None, expect=expect, console=console,
                            connect_timeout_s=connect_timeout)
    except ValueError as exc:
        fail(str(exc))
    if expect and not ok:
        raise typer.Exit(1)


def live_line(sc: Scenario, rec, done: int) -> str:
    """The live progress line of a fleet: spikes, utilization, messages and deviation so far (from
    the flight-log chunks and control-link counters the recorder has received)."""
    with rec.cond:
        spikes = int(rec.record.spikes[:done].sum())
        msgs = int(rec.counters.ref_msgs.sum() + rec.counters.state_msgs.sum())
        dev = np.linalg.norm(rec.record.edge_p[:done + 1] - rec.record.twin_p[:done + 1], axis=2)
    finite = dev[np.isfinite(dev)]
    util = 100 * spikes / (sc.snn.neurons * sc.n_uavs * max(done, 1))
    dev_text = f"{finite.max():.3f} m" if finite.size else "-"
    return f"spikes {spikes}  util {util:.2f} %  msgs {msgs}  dev {dev_text}"
