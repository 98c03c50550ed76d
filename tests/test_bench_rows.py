"""`neurotwin bench`'s fleet rows: issue 3's targets judged from the numbers, and its options'
checks. Pure: no fleet is run (the numbers are made up here, the judging is what is tested)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from typer.testing import CliRunner

from deploy.cli.main import app
from deploy.tools import bench

SIM = {"stepping_s": 1.5}


def fleet(startup: float, stepping: float) -> dict[str, float]:
    return {"wall_s": startup + stepping + 1.0, "startup_s": startup, "stepping_s": stepping, "stop_s": 0.5,
            "report_s": 0.5, "sim_per_wall": 50 / stepping, "edge_rss_mb": 51.0}


def row(rows: list[bench.Row], what: str) -> bench.Row:
    found = [r for r in rows if r.what.startswith(what)]
    assert len(found) == 1, [r.what for r in rows]
    return found[0]


def test_flock6_targets_are_judged_at_one_process_per_uav() -> None:
    rows = bench.fleet_rows("flock6", fleet(1.9, 4.1), SIM, 5000)
    assert row(rows, "flock6 start-up").ok is True
    assert row(rows, "flock6 stepping").ok is False
    assert "<= 4" in row(rows, "flock6 stepping").goal
    rows = bench.fleet_rows("flock6", fleet(2.1, 3.9), SIM, 5000)
    assert row(rows, "flock6 start-up").ok is False
    assert row(rows, "flock6 stepping").ok is True


def test_deploy15_stepping_target_is_two_seconds() -> None:
    assert row(bench.fleet_rows("deploy15", fleet(1.0, 2.0), SIM, 1000), "deploy15 stepping").ok is True
    assert row(bench.fleet_rows("deploy15", fleet(1.0, 2.01), SIM, 1000), "deploy15 stepping").ok is False


def test_shared_processes_show_the_target_unjudged() -> None:
    rows = bench.fleet_rows("flock6", fleet(0.9, 3.0), SIM, 5000, agents_per_process=3)
    stepping = row(rows, "flock6 stepping")
    assert stepping.ok is None  # the target is for one process per UAV
    assert "3 agents a process" in stepping.what and "1 a process" in stepping.goal
    assert "3 agents a process" in row(rows, "flock6 start-up").what


def test_overhead_per_step_is_fleet_minus_sim_stepping() -> None:
    numbers = fleet(1.0, 5.5)
    rows = bench.fleet_rows("flock6", numbers, SIM, 5000)
    assert math.isclose(numbers["zenoh_overhead_us_per_step"], 1e6 * 4.0 / 5000)
    assert math.isclose(row(rows, "flock6 Zenoh overhead").value, 800.0)


def test_a_scenario_without_targets_gets_no_judgement() -> None:
    rows = bench.fleet_rows("swarm100", fleet(3.0, 30.0), SIM, 1000)
    assert all(r.ok is None for r in rows)


def test_repeated_runs_are_summarised_by_median_and_range() -> None:
    runs = [fleet(0.8, 4.4), fleet(1.2, 3.6), fleet(0.9, 3.9)]
    summary = bench.fleet_summary(runs)
    assert summary["runs"] == 3
    assert summary["stepping_s"] == 3.9 and summary["startup_s"] == 0.9  # medians, not means
    assert (summary["stepping_s_min"], summary["stepping_s_max"]) == (3.6, 4.4)
    assert (summary["startup_s_min"], summary["startup_s_max"]) == (0.8, 1.2)
    assert math.isclose(summary["wall_s"], float(np.median([r["wall_s"] for r in runs])))
    stepping = row(bench.fleet_rows("flock6", summary, SIM, 5000), "flock6 stepping")
    assert stepping.ok is True and stepping.value == 3.9  # judged on the median; the worst run missed
    assert "median of 3: 3.60-4.40" in stepping.what
    with pytest.raises(ValueError, match="no fleet runs"):
        bench.fleet_summary([])


def test_run_refuses_contradictory_or_bad_options() -> None:
    with pytest.raises(ValueError, match="choose one"):
        bench.run(quick=True, fleet_only=True)
    with pytest.raises(ValueError, match=">= 1"):
        bench.run(agents_per_process=0)
    with pytest.raises(ValueError, match="--repeat must be >= 1"):
        bench.run(repeat=0)


def test_cli_rejects_bad_options_before_measuring() -> None:
    runner = CliRunner()
    both = runner.invoke(app, ["bench", "--quick", "--fleet-only"])
    assert both.exit_code == 2 and "choose one" in both.output
    zero = runner.invoke(app, ["bench", "--agents-per-process", "0"])
    assert zero.exit_code == 2
    no_runs = runner.invoke(app, ["bench", "--repeat", "0"])
    assert no_runs.exit_code == 2 and "--repeat" in no_runs.output
