"""A finished sim, fleet or chaos run on disk and on screen: report.json and the run folder, the
per-UAV summary table, and (optionally) report.md with its plots."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape

from common.scenario import Scenario
from deploy.outputs.loud import SAFETY_EXIT, print_violations
from deploy.outputs.terminal import console, err_console, print_table


def print_summary(report: dict, title: str) -> None:
    """The per-UAV table (spikes, utilization, tracking, deviation, messages; never cut, see
    `print_table`) and the fleet lines."""
    headers = ("UAV", "spikes", "util %", "w-upd", "rmse>1s", "floor", "max>1s", "floor max", "dev max m",
               "refs", "states")
    rows = [(str(u["id"]), str(u["spikes"]), f"{100 * u['utilization']:.2f}", str(u["weight_updates"]),
             f"{u['tracking_rmse_settled']:.4f}", f"{u['floor_rmse_settled']:.4f}", f"{u['tracking_max_settled']:.3f}",
             f"{u['floor_max_settled']:.3f}", f"{u['deviation_max_m']:.3f}", str(u["ref_msgs"]), str(u["state_msgs"]))
            for u in report["uavs"]]
    print_table(console, headers, rows, title)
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


def version() -> str:
    """The installed package's version (``unknown`` when run from a source tree without metadata)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("neurotwin")
    except PackageNotFoundError:
        return "unknown"


def run_info(wall: float, timings: dict[str, Any]) -> dict[str, Any]:
    """The ``run`` section of report.json: the wall-clock time of step 0 (now minus the run's wall time
    plus its start-up), the command line and the version; a flight log's header."""
    setup = float(timings.get("startup_s", timings.get("setup_s", 0.0)) or 0.0)
    return {"started_unix": time.time() - wall + setup, "command": list(sys.argv), "version": version()}


def finish_run(sc: Scenario, result, mode: str, wall: float, out: Path | None, quiet: bool,
               run_dir: Path | None = None, make_report: bool = False, exit_on_violation: bool = True) -> dict:
    """Build ``report.json`` from a sim or fleet result, write the run folder, print the summary;
    with ``make_report`` also report.md and the plots (`render_report`). A safety violation is
    printed in red and (``exit_on_violation``) ends the command with exit status 3
    (`deploy.outputs.loud`)."""
    from deploy.launcher.runs import build_report, new_run_dir, write_run
    from deploy.launcher.sim import baseline_sizes

    t_rep = time.perf_counter()
    ref_b, state_b = baseline_sizes(sc)
    c = result.counters
    report = build_report(sc, result.record, mode=mode, wall_s=wall, neurons=result.neurons,
                          weight_updates=result.weight_updates, snn_ops=result.snn_ops,
                          ann_ops_per_step=result.ann_ops_per_step, ref_msgs=c.ref_msgs, ref_bytes=c.ref_bytes,
                          state_msgs=c.state_msgs, state_bytes=c.state_bytes, baseline_ref_bytes=ref_b,
                          baseline_state_bytes=state_b, extra={"timings": dict(result.timings),
                                                               "run": run_info(wall, result.timings)},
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
    from deploy.outputs.render import generate
    from deploy.outputs.report import RunError

    try:
        path = generate(run_dir, uav=uav, timing=timing)
    except (RunError, ImportError, OSError, ValueError) as exc:
        err_console.print(f"[yellow]warning:[/] no report.md for {escape(f'{run_dir}: {exc}')}")
        return None
    console.print(f"report: {path} (+ plots)")
    return path
