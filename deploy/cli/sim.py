"""``neurotwin sim``: the cloud and edge cores in one process (the reference run)."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from common.scenario import SNN_MODES
from deploy.cli.options import NoReport, Out, ScenarioFile, ScenarioName, Seed, Steps, fail, load_scenario, progress_bar
from deploy.outputs.summary import finish_run


def sim(
    scenario: ScenarioName = None,
    scenario_file: ScenarioFile = None,
    seed: Seed = None,
    steps: Steps = None,
    out: Out = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar or table.")] = False,
    no_report: NoReport = False,
    snn_mode: Annotated[str | None, typer.Option(
        "--snn-mode", help="Override the scenario's [snn] mode: predict (the network learns how u evolves "
        "between references) or hold (the earlier network, which holds its output).")] = None,
) -> None:
    """Run cloud and edge cores in one process (the reference run); write report.json, report.md, plots."""
    sc = load_scenario(scenario, scenario_file, seed, steps)
    if snn_mode is not None:
        if snn_mode not in SNN_MODES:
            fail(f"--snn-mode: must be one of {', '.join(SNN_MODES)} (got {snn_mode!r})")
        sc = sc.with_overrides(snn={"mode": snn_mode})
    from deploy.launcher.sim import run_sim

    t0 = time.perf_counter()
    if quiet:
        result = run_sim(sc)
    else:
        with progress_bar("sim") as progress:
            task = progress.add_task(sc.name, total=sc.steps, info="")
            result = run_sim(sc, on_batch=lambda done, rec: progress.update(task, completed=done))
    finish_run(sc, result, "sim", time.perf_counter() - t0, out, quiet, make_report=not no_report)
