"""``neurotwin sim``: the cloud and edge cores in one process (the reference run)."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from deploy.cli.options import NoReport, Out, ScenarioFile, ScenarioName, Seed, Steps, load_scenario, progress_bar
from deploy.outputs.summary import finish_run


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
    from deploy.launcher.sim import run_sim

    t0 = time.perf_counter()
    if quiet:
        result = run_sim(sc)
    else:
        with progress_bar("sim") as progress:
            task = progress.add_task(sc.name, total=sc.steps, info="")
            result = run_sim(sc, on_batch=lambda done, rec: progress.update(task, completed=done))
    finish_run(sc, result, "sim", time.perf_counter() - t0, out, quiet, make_report=not no_report)
