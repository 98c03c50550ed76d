"""Write ``report.md`` and its PNG plots into a run folder (`neurotwin report`)."""

from __future__ import annotations

from pathlib import Path

from deploy.outputs.report import RunError, build_markdown, default_uav, load_run, snn_step_timing


def generate(run_dir: str | Path, uav: int | None = None, plots: bool = True, timing: bool = True,
             timing_repeats: int = 3) -> Path:
    """Write ``report.md`` and the PNGs into a run folder; returns the report.md path."""
    run = load_run(run_dir)
    chosen = default_uav(run.report) if uav is None else uav
    if not 1 <= chosen <= run.n:
        raise RunError(f"--uav {chosen}: this run has UAVs 1..{run.n}")
    figures: list[Path] = []
    if plots:
        try:
            from deploy.outputs.plots import write_plots
        except ImportError as exc:
            raise RunError(f"the plots need {exc.name or 'matplotlib'}: pip install 'neurotwin[plots]'") from None
        figures = write_plots(run, chosen)
    t = snn_step_timing(run.scenario, run.record, chosen, timing_repeats) if timing and run.scenario else None
    path = run.dir / "report.md"
    path.write_text(build_markdown(run, chosen, [str(f) for f in figures], t), encoding="utf-8")
    return path
