"""``neurotwin sweep|bench|certs``: schedule sweeps, the benchmark and the security kit of a deployment."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from deploy.cli.options import ScenarioFile, ScenarioName, Seed, Steps, console, fail, load_scenario, uav_ids


def sweep_cmd(
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    seed: Seed = None,
    steps: Steps = None,
    schedule: Annotated[list[str] | None, typer.Option(
        "--schedule", help="KIND[:VALUE][,FIELD=VALUE...], e.g. paper, periodic:10, event:0.05,period=20 "
        "(repeatable; default: a built-in grid).")] = None,
    sync: Annotated[str, typer.Option("--sync", help="Twin sync: on, off or both.")] = "both",
    snn: Annotated[str, typer.Option("--snn", help="Network mode: predict, hold or both.")] = "both",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder (default runs/sweep-<scenario>-...).")] = None,
    workers: Annotated[int, typer.Option("--workers", min=1, max=2, help="Worker processes (spawn).")] = 2,
    no_plot: Annotated[bool, typer.Option("--no-plot", help="Skip sweep.png.")] = False,
) -> None:
    """Run a grid of reference schedules in-process; table, Pareto front and best schedule."""
    from deploy.launcher.runs import new_run_dir
    from deploy.tools.sweep import (
        DEFAULT_GRID,
        SNN_MODES,
        SpecError,
        best_by_tracking,
        best_schedule,
        markdown_table,
        run_sweep,
        write_sweep,
    )

    sc = load_scenario(scenario, scenario_file, seed, steps)
    syncs = {"on": (True,), "off": (False,), "both": (True, False)}.get(sync)
    if syncs is None:
        fail(f"--sync: must be on, off or both (got {sync!r})")
    modes = {"both": SNN_MODES}.get(snn, (snn,))
    if not set(modes) <= set(SNN_MODES):
        fail(f"--snn: must be predict, hold or both (got {snn!r})")
    try:
        rows = run_sweep(sc, schedule or list(DEFAULT_GRID), syncs, workers=workers, snn_modes=modes)
    except SpecError as exc:
        fail(str(exc))
    folder = new_run_dir(out, sc, "sweep")
    words = ["neurotwin sweep", f"--scenario-file {scenario_file}" if scenario_file else f"--scenario {sc.name}",
             f"--seed {seed}" if seed is not None else "", f"--steps {steps}" if steps else "",
             *(f"--schedule {x}" for x in schedule or []), f"--sync {sync}", f"--snn {snn}"]
    paths = write_sweep(folder, sc, rows, command=" ".join(w for w in words if w), plot=not no_plot)
    typer.echo(markdown_table(rows))
    for m in modes:
        for s in syncs:
            b = best_schedule(rows, s, snn=m)
            console.print(f"best ({m}, sync {'on' if s else 'off'}): " + (
                f"{b['schedule']} saving {100 * b['saving']:.2f} %, max dev {b['deviation_max_m']:.4g} m" if b
                else "none meets saving >= 95 % with max deviation <= paper's"))
    for s in syncs:
        b, ref = best_by_tracking(rows, s)
        if ref is not None:
            console.print(f"highest saving at RMSE <= paper/hold's {ref['tracking_rmse_settled']:.4f} (sync "
                          f"{'on' if s else 'off'}): " + (
                              f"{b['schedule']} ({b['snn']}) saving {100 * b['saving']:.2f} %, RMSE "
                              f"{b['tracking_rmse_settled']:.4f}, max dev {b['deviation_max_m']:.4g} m" if b
                              else "none"))
    console.print("written: " + ", ".join(str(p) for p in paths))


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
    from deploy.tools.bench import main as bench_main

    if quick and fleet_only:
        fail("--quick skips the fleets and --fleet-only measures only them: choose one")
    raise typer.Exit(bench_main(quick=quick, json_path=json_out, console=console,
                                agents_per_process=agents_per_process, fleet_only=fleet_only, repeat=repeat))


def certs(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the kit into (created, mode 0700).")],
    uavs: Annotated[str, typer.Option("--uavs", help="UAV ids: N (1..N, N >= 1), A-B or a comma list.")] = "6",
    router_host: Annotated[str, typer.Option("--router-host", help="Name or address the hosts reach the router "
                                             "by (in its certificate and the client configs).")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=1, max=65535)] = 7447,
    listen_host: Annotated[str, typer.Option("--listen-host", help="Router listen address.")] = "0.0.0.0",
    install_dir: Annotated[Path | None, typer.Option("--install-dir", help="Where the kit will live on the hosts "
                                                     "(paths in the configs); default OUT_DIR.")] = None,
    no_tls: Annotated[bool, typer.Option("--no-tls", help="tcp/ endpoints: user/password and ACL only.")] = False,
    days: Annotated[int, typer.Option("--days", min=1, help="Certificate validity.")] = 825,
    force: Annotated[bool, typer.Option("--force", help="Replace a kit already in OUT_DIR (a new CA and fleet key: "
                                        "every host needs the new files).")] = False,
    add: Annotated[str | None, typer.Option(
        "--add-uavs", help="Add these UAV ids (7, 7-9 or a comma list) to the kit in OUT_DIR with its CA; its "
                           "router endpoint, TLS and install folder stay.")] = None,
) -> None:
    """Make the security kit of a multi-host fleet: CA + certificates (mutual TLS), router credentials,
    router.json5 with access control, one client json5 per role and the fleet key (deploy/README.md)."""
    from deploy.tools.certs import add_uavs, kit_uavs, make_kit

    if add is not None:
        if force:
            fail("--add-uavs keeps the kit's CA and --force replaces it: choose one")
        try:
            ids = uav_ids(add, "--add-uavs", count=False)
            kit = add_uavs(out_dir, ids, days=days)
            every = kit_uavs(out_dir)
        except (ValueError, OSError) as exc:
            fail(str(exc))
        console.print(f"added UAVs {', '.join(map(str, ids))} to the kit in {out_dir} (it now has "
                      f"{len(every)} UAVs): copy edge-<i>.json5 + edge-<i>*.pem + ca.pem + fleet.key to each new edge "
                      "host, and the new router.json5 + credentials.txt to the router host, then restart the router.")
        return
    try:
        ids = uav_ids(uavs)
        kit = make_kit(out_dir, ids, router_host=router_host, port=port, listen_host=listen_host,
                       install_dir=install_dir, tls=not no_tls, days=days, force=force)
    except (ValueError, OSError) as exc:
        fail(str(exc))
    console.print(f"kit for UAVs {ids[0]}..{ids[-1]} in {out_dir} ({len(kit.files)} files; keys and configs "
                  "mode 0600): router.json5 + credentials.txt + router*.pem on the router host, cloud.json5 + "
                  "cloud*.pem + fleet.key on the cloud host, edge-<i>.json5 + edge-<i>*.pem + fleet.key on "
                  "edge host i, ca.pem everywhere; keep ca-key.pem offline.")
