"""Run folders: where a run writes ``report.json``, its flight record and a copy of its scenario."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from common.records import FlightRecord, build_report, save_record, write_json_atomic
from common.scenario import Scenario, dumps


def new_run_dir(out: Path | None, scenario: Scenario, mode: str) -> Path:
    """``out`` if given, else ``runs/<mode>-<scenario>-<timestamp>`` (made unique)."""
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{mode}-{scenario.name}-{stamp}"
        base, i = out, 1
        while out.exists():
            i += 1
            out = base.with_name(f"{base.name}-{i}")
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_run(run_dir: Path, scenario: Scenario, record: FlightRecord, raster: np.ndarray | None,
              report: dict[str, Any]) -> Path:
    """Write ``scenario.toml``, ``flight.npz`` and ``report.json``; returns the report path."""
    (run_dir / "scenario.toml").write_text(dumps(scenario), encoding="utf-8")
    save_record(record, run_dir / "flight.npz", raster)
    path = run_dir / "report.json"
    write_json_atomic(path, report)
    return path


def run_extras(scenario: Scenario, timings: dict[str, Any]) -> dict[str, Any]:
    """The report's extra top-level sections of a fleet result: ``timings``, and (when any were
    injected) ``runtime_faults`` -- each runtime chaos command with its time, target, parameters,
    the links' answers and its counters (`chaos.runtime.runtime_rows`)."""
    out: dict[str, Any] = {"timings": dict(timings)}
    entries = timings.get("runtime_faults")
    if entries:
        from chaos.commands import ChaosStats, merge_stats
        from chaos.runtime import runtime_rows

        stats = merge_stats([ChaosStats(**s) for s in timings.get("chaos_stats") or []])
        out["runtime_faults"] = runtime_rows(entries, scenario.dt, scenario.steps, stats["faults"])
    return out


__all__ = ["build_report", "new_run_dir", "run_extras", "write_run"]
