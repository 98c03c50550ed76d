"""`neurotwin`: the command line of the project (Typer).

Every command that takes a scenario accepts ``--scenario NAME`` (a built-in) or
``--scenario-file PATH`` (a TOML file) and ``--seed`` to override the scenario's seed. Bad input
gives a one-line message naming what is wrong and exit status 2, never a traceback.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from common import scenario as scenario_mod
from common.scenario import Scenario, ScenarioError
from deploy.loud import SAFETY_EXIT, print_violations

app = typer.Typer(
    help="NeuroTwin: neuromorphic digital-twin control of UAV fleets (cloud twin + spiking edge agents over Zenoh).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
scenarios_app = typer.Typer(help="List and show the built-in scenarios.", no_args_is_help=True)
app.add_typer(scenarios_app, name="scenarios")

console = Console()
err_console = Console(stderr=True)

ScenarioName = Annotated[
    str | None, typer.Option("--scenario", "-s", help="Built-in scenario name (see `neurotwin scenarios list`).")
]
ScenarioFile = Annotated[Path | None, typer.Option("--scenario-file", "-f", help="Scenario TOML file.")]
Seed = Annotated[int | None, typer.Option("--seed", min=0, help="Override the scenario's seed.")]
Steps = Annotated[int | None, typer.Option("--steps", min=1, help="Run only the first N steps (quick runs).")]
Out = Annotated[Path | None, typer.Option("--out", "-o", help="Run folder (default runs/<mode>-<scenario>-<time>).")]
NoReport = Annotated[bool, typer.Option("--no-report", help="Skip report.md and the plots (report.json is kept).")]


def fail(message: str, code: int = 2) -> None:
    """Print a clear error and exit non-zero."""
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


def load_scenario(name: str | None, path: Path | None, seed: int | None, steps: int | None = None) -> Scenario:
    try:
        return scenario_mod.resolve(name, path, seed).with_steps(steps)
    except ScenarioError as exc:
        fail(str(exc))
        raise  # unreachable, for type checkers


# --------------------------------------------------------------------------- scenarios


@scenarios_app.command("list")
def scenarios_list() -> None:
    """List the built-in scenarios."""
    table = Table("name", "UAVs", "duration", "steps", "description")
    for name in scenario_mod.builtin_names():
        sc = scenario_mod.load_builtin(name)
        table.add_row(name, str(sc.n_uavs), f"{sc.duration_s:g} s", str(sc.steps), sc.description)
    console.print(table)


@scenarios_app.command("show")
def scenarios_show(name: Annotated[str, typer.Argument(help="Built-in scenario name.")]) -> None:
    """Print a built-in scenario's TOML (copy it to make your own `--scenario-file`)."""
    try:
        text = scenario_mod.builtin_text(name)
    except ScenarioError as exc:
        fail(str(exc))
    typer.echo(text, nl=False)


# --------------------------------------------------------------------------- sim


def print_summary(report: dict, title: str) -> None:
    """The per-UAV table (spikes, utilization, tracking, deviation, messages) and the fleet line."""
    table = Table(title=title)
    for col in ("UAV", "spikes", "util %", "w-upd", "rmse>1s", "floor", "max>1s", "floor max", "dev max m",
                "refs", "states"):
        table.add_column(col, justify="right")
    for u in report["uavs"]:
        table.add_row(str(u["id"]), str(u["spikes"]), f"{100 * u['utilization']:.2f}", str(u["weight_updates"]),
                      f"{u['tracking_rmse_settled']:.4f}", f"{u['floor_rmse_settled']:.4f}",
                      f"{u['tracking_max_settled']:.3f}", f"{u['floor_max_settled']:.3f}",
                      f"{u['deviation_max_m']:.3f}", str(u["ref_msgs"]), str(u["state_msgs"]))
    console.print(table)
    f = report["fleet"]
    bw = f["bandwidth"]

    def m(x: float | None) -> str:
        return "none" if x is None else f"{x:.3f} m"

    takeoff = f.get("takeoff_end_s")
    console.print(
        f"take-off ended at {'never' if takeoff is None else f'{takeoff:.2f} s'} "
        f"({f.get('pad_pairs_below_r_s', 0)} pad pairs below r_s); min separation after it "
        f"{m(f.get('min_separation_after_takeoff_m'))} (violations {f['safety_violations']}); clearance: "
        f"obstacles {m(f['min_obstacle_clearance_m'])}, walls {m(f.get('min_wall_clearance_m'))}, floor "
        f"{m(f.get('min_floor_clearance_m'))}; max |u| {f.get('max_u_cloud', 0):.2f} (cloud) / "
        f"{f.get('max_u_edge', 0):.2f} (edge) of {f.get('u_max', 0):g} m/s^2, max speed "
        f"{f.get('max_speed', 0):.2f} of {f.get('v_max', 0):g} m/s\n"
        f"formation error {f['formation_error_m']:.3f} m, "
        f"utilization mean {100 * f['utilization_mean']:.2f} %, compute saving vs ANN "
        f"{100 * f['compute_saving_vs_ann']:.1f} %, bandwidth {bw['bytes']} B in {bw['msgs']} msgs "
        f"(baseline {bw['baseline_bytes']} B): saving {100 * bw['saving']:.1f} %; wall {report['wall_s']:.2f} s"
    )


def finish_run(sc: Scenario, result, mode: str, wall: float, out: Path | None, quiet: bool,
               run_dir: Path | None = None, make_report: bool = False, exit_on_violation: bool = True) -> dict:
    """Build ``report.json`` from a sim or fleet result, write the run folder, print the summary;
    with ``make_report`` also report.md and the plots (`render_report`). A safety violation is
    printed in red and (``exit_on_violation``) ends the command with exit status 3 (deploy.loud)."""
    from deploy.runs import build_report, new_run_dir, write_run
    from deploy.sim import baseline_sizes

    t_rep = time.perf_counter()
    ref_b, state_b = baseline_sizes(sc)
    c = result.counters
    report = build_report(sc, result.record, mode=mode, wall_s=wall, neurons=result.neurons,
                          weight_updates=result.weight_updates, snn_ops=result.snn_ops,
                          ann_ops_per_step=result.ann_ops_per_step, ref_msgs=c.ref_msgs, ref_bytes=c.ref_bytes,
                          state_msgs=c.state_msgs, state_bytes=c.state_bytes, baseline_ref_bytes=ref_b,
                          baseline_state_bytes=state_b, extra={"timings": dict(result.timings)},
                          saturated_dendrites=result.saturated_dendrites)
    run_dir = run_dir or new_run_dir(out, sc, mode)
    report["timings"]["report_s"] = time.perf_counter() - t_rep
    path = write_run(run_dir, sc, result.record, result.raster, report)
    if not quiet:
        print_summary(report, f"{sc.name}: {mode}, seed {sc.seed}, {sc.steps} steps")
    console.print(f"run folder: {run_dir}  (report: {path})")
    if make_report:
        render_report(run_dir)
    if print_violations(err_console, report) and exit_on_violation:
        raise typer.Exit(SAFETY_EXIT)
    return report


def render_report(run_dir: Path, uav: int | None = None, timing: bool = True) -> Path | None:
    """Write report.md and the PNGs of a run folder; a failure is a warning, never a lost run."""
    from deploy.report import RunError, generate

    try:
        path = generate(run_dir, uav=uav, timing=timing)
    except (RunError, ImportError, OSError, ValueError) as exc:
        err_console.print(f"[yellow]warning:[/] no report.md for {run_dir}: {exc}")
        return None
    console.print(f"report: {path} (+ plots)")
    return path


def _progress(label: str):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn(f"[bold]{label}[/] {{task.description}}"), BarColumn(),
               TextColumn("{task.completed}/{task.total} steps"), TimeElapsedColumn(),
               TextColumn("{task.fields[info]}"))
    return Progress(*columns, console=console, transient=True)


@app.command()
def sim(
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    seed: Seed = None,
    steps: Steps = None,
    out: Out = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar or table.")] = False,
    no_report: NoReport = False,
) -> None:
    """Run cloud and edge cores in one process (the reference run); write report.json, report.md, plots."""
    sc = load_scenario(scenario, scenario_file, seed, steps)
    from deploy.sim import run_sim

    t0 = time.perf_counter()
    if quiet:
        result = run_sim(sc)
    else:
        with _progress("sim") as progress:
            task = progress.add_task(sc.name, total=sc.steps, info="")
            result = run_sim(sc, on_batch=lambda done, rec: progress.update(task, completed=done))
    finish_run(sc, result, "sim", time.perf_counter() - t0, out, quiet, make_report=not no_report)


fleet_app = typer.Typer(help="Launch and inspect a fleet of separate services over Zenoh.", no_args_is_help=True)
app.add_typer(fleet_app, name="fleet")
Connect = Annotated[str | None, typer.Option("--connect", "-c", help="Router endpoint, e.g. tcp/127.0.0.1:7447.")]
Fleet = Annotated[str, typer.Option("--fleet", help="Fleet name: key expressions live under neurotwin/<fleet>/.")]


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
) -> None:
    """Start a router (unless --connect), the cloud and one edge process per UAV, and fly the scenario.

    Lockstep by default: a clock steps every service over Zenoh, so the run is reproducible and gives
    the same numbers as `neurotwin sim`. Writes report.json (mode "fleet"), the flight record and every
    process's log into the run folder, then prints the summary.
    """
    sc = load_scenario(scenario, scenario_file, seed, steps)
    from deploy.fleet import FleetError, run_fleet
    from deploy.runs import new_run_dir

    try:
        protocol_fleet_ok(fleet)
    except ValueError as exc:
        fail(str(exc))
    if direct_links and connect:
        fail("--direct-links needs the embedded router (its peers listen on loopback): drop --connect")
    run_dir = new_run_dir(out, sc, "fleet")
    t0 = time.perf_counter()
    try:
        options = {"connect": connect, "fleet": fleet, "log_level": log_level, "realtime": realtime, "speed": speed,
                   "agents_per_process": agents_per_process, "fork_services": fork, "direct_links": direct_links}
        if quiet:
            result = run_fleet(sc, run_dir, **options)
        else:
            with _progress("fleet") as progress:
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
) -> None:
    """A live table of the cloud and every UAV, from liveliness and telemetry (Ctrl-C to stop)."""
    from deploy.status import run_status

    if connect is None and zenoh_config is None:
        fail("need --connect ENDPOINT or --zenoh-config FILE")
    try:
        protocol_fleet_ok(fleet)
        ok = run_status([connect] if connect else [], fleet=fleet, zenoh_config=_path(zenoh_config),
                        duration_s=duration if once else None, expect=expect, console=console)
    except ValueError as exc:
        fail(str(exc))
    except Exception as exc:  # zenoh.ZError: no router there
        fail(f"cannot reach the fleet: {exc}", code=1)
    if expect and not ok:
        raise typer.Exit(1)


@app.command()
def certs(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the kit into (created, mode 0700).")],
    uavs: Annotated[str, typer.Option("--uavs", help="UAV ids: N (1..N), A-B or a comma list.")] = "6",
    router_host: Annotated[str, typer.Option("--router-host", help="Name or address the hosts reach the router "
                                             "by (in its certificate and the client configs).")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=1, max=65535)] = 7447,
    listen_host: Annotated[str, typer.Option("--listen-host", help="Router listen address.")] = "0.0.0.0",
    install_dir: Annotated[Path | None, typer.Option("--install-dir", help="Where the kit will live on the hosts "
                                                     "(paths in the configs); default OUT_DIR.")] = None,
    no_tls: Annotated[bool, typer.Option("--no-tls", help="tcp/ endpoints: user/password and ACL only.")] = False,
    days: Annotated[int, typer.Option("--days", min=1, help="Certificate validity.")] = 825,
) -> None:
    """Make the security kit of a multi-host fleet: CA + certificates (mutual TLS), router credentials,
    router.json5 with access control, one client json5 per role and the fleet key (deploy/README.md)."""
    from deploy.certs import make_kit

    try:
        ids = _uav_ids(uavs)
        kit = make_kit(out_dir, ids, router_host=router_host, port=port, listen_host=listen_host,
                       install_dir=install_dir, tls=not no_tls, days=days)
    except (ValueError, OSError) as exc:
        fail(str(exc))
    console.print(f"kit for UAVs {ids[0]}..{ids[-1]} in {out_dir} ({len(kit.files)} files; keys and configs "
                  "mode 0600): router.json5 + credentials.txt + router*.pem on the router host, cloud.json5 + "
                  "cloud*.pem + fleet.key on the cloud host, edge-<i>.json5 + edge-<i>*.pem + fleet.key on "
                  "edge host i, ca.pem everywhere; keep ca-key.pem offline.")


def _uav_ids(spec: str) -> list[int]:
    spec = spec.strip()
    if spec.isdigit():
        return list(range(1, int(spec) + 1))
    ids: list[int] = []
    for part in spec.split(","):
        a, _, b = part.strip().partition("-")
        if not a.isdigit() or (b and not b.isdigit()):
            raise ValueError(f"--uavs {spec!r}: use N, A-B or a comma list of ids")
        ids += list(range(int(a), int(b) + 1)) if b else [int(a)]
    if not ids or min(ids) < 1:
        raise ValueError(f"--uavs {spec!r}: no UAV ids (ids start at 1)")
    return sorted(set(ids))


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


def protocol_fleet_ok(fleet: str) -> None:
    from common.protocol import validate_fleet

    validate_fleet(fleet)


@app.command()
def router(
    listen: Annotated[list[str] | None, typer.Option("--listen", "-l", help="Listen endpoint (repeatable).")] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", help="Peer router (repeatable).")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="Zenoh router json5, as for `zenohd -c` "
                                                "(deploy/zenoh/router.json5: access control, TLS); "
                                                "--listen replaces its endpoints.")] = None,
) -> None:
    """Run a Zenoh router (a Zenoh session in router mode); the official zenohd works as a drop-in."""
    from deploy.router import _listening, run_router

    endpoints = listen or ([] if config else ["tcp/127.0.0.1:7447"])
    shown = endpoints or _listening(str(config))
    console.print(f"router listening on {', '.join(shown)}{f' with {config}' if config else ''} (Ctrl-C to stop)")
    try:
        run_router(endpoints, connect=connect or [], config_file=str(config) if config else None)
    except Exception as exc:  # zenoh.ZError: a bad config file, a taken port
        fail(f"router: {exc}", code=1)


@app.command()
def cloud(
    connect: Annotated[str, typer.Option("--connect", "-c", help="Router endpoint.")] = "tcp/127.0.0.1:7447",
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    seed: Seed = None,
    fleet: Fleet = "default",
    fleet_key_file: FleetKeyFile = None,
    zenoh_config: ZenohConfig = None,
) -> None:
    """Run the cloud service: virtual twin, CVT and control law; publishes uav/<id>/ref (signed with the fleet key)."""
    import logging

    from deploy.process import serve_cloud

    sc = load_scenario(scenario, scenario_file, seed)
    logging.basicConfig(level="INFO")
    key = _fleet_key(fleet_key_file)
    raise typer.Exit(serve_cloud(sc, _endpoints(connect, zenoh_config), fleet, fleet_key=key,
                                 zenoh_config=_path(zenoh_config)))


FleetKeyFile = Annotated[Path | None, typer.Option(
    "--fleet-key-file", envvar="NEUROTWIN_FLEET_KEY_FILE",
    help="Fleet key (hex, mode 0600; `neurotwin certs` makes one): the cloud signs every reference, edges "
         "reject unsigned, forged and replayed ones. Without it references are not authenticated.")]
ZenohConfig = Annotated[Path | None, typer.Option(
    "--zenoh-config", help="Zenoh client json5 (credentials, TLS), e.g. from `neurotwin certs`.")]


def _path(p: Path | None) -> str | None:
    return str(p) if p is not None else None


def _endpoints(connect: str, zenoh_config: Path | None) -> list[str]:
    """``--connect``, except that the default endpoint gives way to a ``--zenoh-config``'s own."""
    return [] if zenoh_config is not None and connect == "tcp/127.0.0.1:7447" else [connect]


def _fleet_key(path: Path | None) -> bytes | None:
    from deploy.process import load_fleet_key

    try:
        return load_fleet_key(_path(path))
    except ValueError as exc:
        fail(str(exc))
        raise


@app.command()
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
    realtime: Annotated[bool, typer.Option("--realtime", help="Pace on the wall clock (fleet started with "
                                           "--realtime).")] = False,
) -> None:
    """Run one edge agent (or several in one process): SNN and plant; gets the scenario from the cloud
    unless given one."""
    import logging

    from deploy.process import parse_uavs, serve_edge

    try:
        uavs = parse_uavs(uav)
    except ValueError as exc:
        fail(str(exc))
    sc = load_scenario(scenario, scenario_file, None) if (scenario or scenario_file) else None
    if sc is not None and max(uavs) > sc.n_uavs:
        fail(f"--uav {uav}: scenario {sc.name} has UAVs 1..{sc.n_uavs}")
    logging.basicConfig(level="INFO")
    key = _fleet_key(fleet_key_file)
    try:
        code = serve_edge(uavs, _endpoints(connect, zenoh_config), fleet, sc, fleet_key=key,
                          zenoh_config=_path(zenoh_config), checkpoint_dir=_path(checkpoint_dir), realtime=realtime)
    except ScenarioError as exc:
        fail(str(exc))
    raise typer.Exit(code)


# --------------------------------------------------------------------------- report, export, sweep

RunDir = Annotated[Path, typer.Argument(help="Run folder (with report.json and flight.npz).")]


@app.command("report")
def report_cmd(
    run_dir: RunDir,
    uav: Annotated[int | None, typer.Option("--uav", "-u", min=1, help="UAV of the single-UAV figures "
                                            "(default: the one with the most spikes).")] = None,
    no_timing: Annotated[bool, typer.Option("--no-timing", help="Skip timing the SNN per step.")] = False,
) -> None:
    """Write report.md and PNG plots beside a run's report.json (sim, fleet or chaos run)."""
    from deploy.report import RunError, generate

    try:
        path = generate(run_dir, uav=uav, timing=not no_timing)
    except RunError as exc:
        fail(str(exc))
    console.print(f"report: {path} (+ plots in {run_dir})")


@app.command("export")
def export_cmd(
    run_dir: RunDir,
    mcap: Annotated[bool, typer.Option("--mcap", help="Write MCAP (Foxglove JSON schemas).")] = False,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output file (default RUN_DIR/run.mcap).")] = None,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Export every N-th step.")] = 1,
) -> None:
    """Export a run folder for viewers: `--mcap` writes poses, u, û, spikes and obstacles as MCAP."""
    from deploy.export import export_mcap
    from deploy.report import RunError

    if not mcap:
        fail("choose a format: --mcap")
    try:
        path = export_mcap(run_dir, out, stride=stride)
    except RunError as exc:
        fail(str(exc))
    console.print(f"mcap: {path}")


@app.command("sweep")
def sweep_cmd(
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    seed: Seed = None,
    steps: Steps = None,
    schedule: Annotated[list[str] | None, typer.Option(
        "--schedule", help="KIND[:VALUE][,FIELD=VALUE...], e.g. paper, periodic:10, event:0.05,period=20 "
        "(repeatable; default: a built-in grid).")] = None,
    sync: Annotated[str, typer.Option("--sync", help="Twin sync: on, off or both.")] = "both",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder (default runs/sweep-<scenario>-...).")] = None,
    workers: Annotated[int, typer.Option("--workers", min=1, max=2, help="Worker processes (spawn).")] = 2,
    no_plot: Annotated[bool, typer.Option("--no-plot", help="Skip sweep.png.")] = False,
) -> None:
    """Run a grid of reference schedules in-process; table, Pareto front and best schedule."""
    from deploy.runs import new_run_dir
    from deploy.sweep import DEFAULT_GRID, SpecError, best_schedule, markdown_table, run_sweep, write_sweep

    sc = load_scenario(scenario, scenario_file, seed, steps)
    syncs = {"on": (True,), "off": (False,), "both": (True, False)}.get(sync)
    if syncs is None:
        fail(f"--sync: must be on, off or both (got {sync!r})")
    try:
        rows = run_sweep(sc, schedule or list(DEFAULT_GRID), syncs, workers=workers)
    except SpecError as exc:
        fail(str(exc))
    folder = new_run_dir(out, sc, "sweep")
    words = ["neurotwin sweep", f"--scenario-file {scenario_file}" if scenario_file else f"--scenario {sc.name}",
             f"--seed {seed}" if seed is not None else "", f"--steps {steps}" if steps else "",
             *(f"--schedule {x}" for x in schedule or []), f"--sync {sync}"]
    paths = write_sweep(folder, sc, rows, command=" ".join(w for w in words if w), plot=not no_plot)
    typer.echo(markdown_table(rows))
    for s in syncs:
        b = best_schedule(rows, s)
        console.print(f"best (sync {'on' if s else 'off'}): " + (
            f"{b['schedule']} saving {100 * b['saving']:.2f} %, max dev {b['deviation_max_m']:.4g} m" if b
            else "none meets saving >= 95 % with max deviation <= paper's"))
    console.print("written: " + ", ".join(str(p) for p in paths))


@app.command()
def bench(
    quick: Annotated[bool, typer.Option("--quick", help="Skip the slow rows (1000 UAVs, N=1000, the fleets).")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also save every number to this JSON file.")] = None,
    fleet_only: Annotated[bool, typer.Option("--fleet-only", help="Measure only the in-process sims and the "
                                             "fleets (a few minutes less).")] = False,
    agents_per_process: Annotated[int, typer.Option(
        "--agents-per-process", min=1,
        help="Edge agents hosted in each fleet edge process (1: one process per UAV, as issue 3's "
             "targets assume).")] = 1,
    repeat: Annotated[int, typer.Option(
        "--repeat", min=1,
        help="Runs of each fleet (flock6 and deploy15 take turns); the rows show medians, start-up "
             "and stepping also their range, and the targets are judged on the medians.")] = 3,
) -> None:
    """Measure SNN, cloud, sim and fleet costs and print them against their goals (issues 3, 7)."""
    from deploy.bench import main as bench_main

    if quick and fleet_only:
        fail("--quick skips the fleets and --fleet-only measures only them: choose one")
    raise typer.Exit(bench_main(quick=quick, json_path=json_out, console=console,
                                agents_per_process=agents_per_process, fleet_only=fleet_only, repeat=repeat))


from deploy.chaos_cli import chaos_app  # noqa: E402 - the chaos sub-app (issue 4)

app.add_typer(chaos_app, name="chaos")


def main() -> None:  # pragma: no cover - console-script entry
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
