"""``neurotwin report|export``: report.md and plots of a run folder, and its MCAP export."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from deploy.cli.options import console, fail

RunDir = Annotated[Path, typer.Argument(help="Run folder (with report.json and flight.npz).")]


def report_cmd(
    run_dir: RunDir,
    uav: Annotated[int | None, typer.Option("--uav", "-u", min=1, help="UAV of the single-UAV figures "
                                            "(default: the one with the most spikes).")] = None,
    no_timing: Annotated[bool, typer.Option("--no-timing", help="Skip timing the SNN per step.")] = False,
) -> None:
    """Write report.md and PNG plots beside a run's report.json (sim, fleet or chaos run)."""
    from deploy.outputs.render import generate
    from deploy.outputs.report import RunError

    try:
        path = generate(run_dir, uav=uav, timing=not no_timing)
    except RunError as exc:
        fail(str(exc))
    console.print(f"report: {path} (+ plots in {run_dir})")


def export_cmd(
    run_dir: RunDir,
    mcap: Annotated[bool, typer.Option("--mcap", help="Write MCAP (Foxglove JSON schemas).")] = False,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output file (default RUN_DIR/run.mcap).")] = None,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Export every N-th step.")] = 1,
    scene_every: Annotated[int, typer.Option("--scene-every", min=1, help="Steps between scene and track "
                                             "updates (targets, CVT cells, trajectory lines).")] = 50,
    trail: Annotated[int, typer.Option("--trail", min=2, help="Samples in each UAV's trajectory line.")] = 200,
) -> None:
    """Export a run folder for viewers: `--mcap` writes a flight log for Foxglove (poses, u, û, spikes,
    scene, trajectories, faults, run metadata) and a Foxglove layout next to it."""
    from deploy.outputs.export import export_mcap, layout_path
    from deploy.outputs.report import RunError

    if not mcap:
        fail("choose a format: --mcap")
    try:
        path = export_mcap(run_dir, out, stride=stride, scene_every=scene_every, trail=trail)
    except RunError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"cannot write the export: {exc}")
    console.print(f"mcap: {path}")
    if layout_path(path).is_file():
        console.print(f"layout: {layout_path(path)} (Foxglove: Layouts > Import from file)")
