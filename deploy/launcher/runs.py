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


__all__ = ["build_report", "new_run_dir", "write_run"]
