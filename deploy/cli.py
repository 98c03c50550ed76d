"""`neurotwin`: the command line of the project (Typer).

Every command that takes a scenario accepts ``--scenario NAME`` (a built-in) or
``--scenario-file PATH`` (a TOML file) and ``--seed`` to override the scenario's seed. Bad input
gives a one-line message naming what is wrong and exit status 2, never a traceback.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from common import scenario as scenario_mod
from common.scenario import Scenario, ScenarioError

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

    console.print(
        f"min separation {m(f['min_separation_m'])} (violations {f['safety_violations']}), "
        f"obstacle clearance {m(f['min_obstacle_clearance_m'])}, formation error {f['formation_error_m']:.3f} m\n"
        f"utilization mean {100 * f['utilization_mean']:.2f} %, compute saving vs ANN "
        f"{100 * f['compute_saving_vs_ann']:.1f} %, bandwidth {bw['bytes']} B in {bw['msgs']} msgs "
        f"(baseline {bw['baseline_bytes']} B): saving {100 * bw['saving']:.1f} %; wall {report['wall_s']:.2f} s"
    )


@app.command()
def sim(
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    seed: Seed = None,
    steps: Steps = None,
    out: Out = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar or table.")] = False,
) -> None:
    """Run cloud and edge cores in one process (the reference run) and write report.json."""
    sc = load_scenario(scenario, scenario_file, seed, steps)
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from deploy.runs import build_report, new_run_dir, write_run
    from deploy.sim import baseline_sizes, run_sim

    t0 = time.perf_counter()
    if quiet:
        result = run_sim(sc)
    else:
        columns = (TextColumn("[bold]sim[/] {task.description}"), BarColumn(),
                   TextColumn("{task.completed}/{task.total} steps"), TimeElapsedColumn())
        with Progress(*columns, console=console, transient=True) as progress:
            task = progress.add_task(sc.name, total=sc.steps)
            result = run_sim(sc, on_batch=lambda done, rec: progress.update(task, completed=done))
    wall = time.perf_counter() - t0
    t_rep = time.perf_counter()
    ref_b, state_b = baseline_sizes(sc)
    c = result.counters
    report = build_report(sc, result.record, mode="sim", wall_s=wall, neurons=result.neurons,
                          weight_updates=result.weight_updates, snn_ops=result.snn_ops,
                          ann_ops_per_step=result.ann_ops_per_step, ref_msgs=c.ref_msgs, ref_bytes=c.ref_bytes,
                          state_msgs=c.state_msgs, state_bytes=c.state_bytes, baseline_ref_bytes=ref_b,
                          baseline_state_bytes=state_b, extra={"timings": result.timings})
    run_dir = new_run_dir(out, sc, "sim")
    report["timings"]["report_s"] = time.perf_counter() - t_rep
    path = write_run(run_dir, sc, result.record, result.raster, report)
    if not quiet:
        print_summary(report, f"{sc.name}: in-process sim, seed {sc.seed}, {sc.steps} steps")
    console.print(f"run folder: {run_dir}  (report: {path})")


def main() -> None:  # pragma: no cover - console-script entry
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
