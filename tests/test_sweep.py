"""`neurotwin sweep`: spec syntax, the Pareto front (pure), best schedule, a tiny real sweep."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from common.scenario import load_builtin
from deploy.cli.main import app
from deploy.tools.sweep import (
    DEFAULT_GRID,
    SpecError,
    best_by_tracking,
    best_schedule,
    mark_front,
    pareto_front,
    parse_spec,
    run_sweep,
    spec_label,
)


def test_parse_spec():
    assert parse_spec("paper") == {"kind": "paper"}
    assert parse_spec("periodic:10") == {"kind": "periodic", "period": 10}
    assert parse_spec("event:0.05") == {"kind": "event", "threshold": 0.05}
    assert parse_spec(" event:0.02, period=40 ,max_silence=100") == {
        "kind": "event", "threshold": 0.02, "period": 40, "max_silence": 100}
    assert parse_spec("paper:5,continuous_steps=0") == {"kind": "paper", "period": 5, "continuous_steps": 0}
    for bad in ("", "burst", "periodic:x", "periodic:0", "event:-1", "event:0.1,foo=2", "event,period",
                "periodic:2.5", "event:nan"):
        with pytest.raises(SpecError):
            parse_spec(bad)
    for spec in DEFAULT_GRID:
        assert parse_spec(spec_label(parse_spec(spec))) == parse_spec(spec)


def test_pareto_front_known():
    saving = [0.79, 0.90, 0.95, 0.95, 0.97, 0.80, 0.97]
    dev = [0.5, 0.4, 0.6, 0.3, 0.3, 0.5, 0.9]
    # (0.95, 0.3) beats 0..3 except itself; (0.97, 0.3) beats it too and everything else
    assert pareto_front(saving, dev) == [False, False, False, False, True, False, False]
    assert pareto_front([0.9, 0.8, 0.7], [3.0, 2.0, 1.0]) == [True, True, True]
    assert pareto_front([0.9, 0.9], [1.0, 1.0]) == [True, True]  # equal points both stay
    assert pareto_front([0.9, float("nan")], [1.0, 0.1]) == [True, False]
    assert pareto_front([], []) == []


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10), st.integers(0, 10)), min_size=1, max_size=25))
def test_pareto_front_definition(points):
    s, d = [p[0] / 10 for p in points], [float(p[1]) for p in points]
    front = pareto_front(s, d)

    def dominates(j: int, i: int) -> bool:
        return s[j] >= s[i] and d[j] <= d[i] and (s[j] > s[i] or d[j] < d[i])

    for i in range(len(s)):
        assert front[i] == (not any(dominates(j, i) for j in range(len(s))))
    assert any(front)


def _row(schedule, sync, saving, dev):
    return {"schedule": schedule, "sync": sync, "saving": saving, "deviation_max_m": dev, "utilization_mean": 0.01}


def test_best_schedule():
    rows = [_row("paper", False, 0.79, 4.9), _row("periodic:20", False, 0.951, 31.0),
            _row("event:0.01", False, 0.958, 2.5), _row("event:0.02", False, 0.96, 2.5),
            _row("event:0.5", False, 0.99, 4.0), _row("paper", True, 0.79, 0.0007),
            _row("periodic:20", True, 0.95, 0.03)]
    assert best_schedule(rows, False)["schedule"] == "event:0.02"  # tie on deviation -> higher saving
    assert best_schedule(rows, True) is None
    assert best_schedule([_row("event:0.01", True, 0.99, 0.0)], True) is None  # no paper row to compare
    mark_front(rows)
    assert [r["pareto"] for r in rows if not r["sync"]] == [False, False, False, True, True]


def test_tiny_sweep_and_cli(tmp_path):
    sc = load_builtin("flock6").with_steps(80)
    rows = run_sweep(sc, ["paper", "periodic:10", "event:0.05,period=20"], syncs=(True, False), workers=2,
                     snn_modes=("predict",))
    assert [(r["schedule"], r["sync"]) for r in rows] == [
        ("paper", True), ("periodic:10", True), ("event:0.05,period=20", True),
        ("paper", False), ("periodic:10", False), ("event:0.05,period=20", False)]
    for r in rows:
        assert 0 < r["saving"] < 1 and r["deviation_max_m"] >= 0 and isinstance(r["pareto"], bool)
    # the schedules really changed: periodic:10 sends 8 references per UAV in 80 steps
    assert rows[1]["ref_msgs"] == 6 * 8
    res = CliRunner().invoke(app, ["sweep", "--scenario", "flock6", "--steps", "60", "--schedule", "paper",
                                   "--schedule", "periodic:5", "--sync", "on", "--snn", "hold", "--workers", "1",
                                   "--out", str(tmp_path / "sw")])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "sw" / "sweep.json").read_text())
    assert len(data["rows"]) == 2 and data["command"].startswith("neurotwin sweep")
    assert (tmp_path / "sw" / "sweep.png").stat().st_size > 5000
    assert "| paper | hold | on |" in (tmp_path / "sw" / "sweep.md").read_text()
    bad = CliRunner().invoke(app, ["sweep", "--steps", "10", "--schedule", "burst"])
    assert bad.exit_code == 2


def test_best_by_tracking_compares_with_paper_on_the_hold_network() -> None:
    def row(schedule: str, snn: str, saving: float, rmse: float, violations: int = 0) -> dict:
        return {"schedule": schedule, "snn": snn, "sync": True, "saving": saving, "tracking_rmse_settled": rmse,
                "safety_violations": violations, "deviation_max_m": 0.0}

    rows = [row("paper", "hold", 0.79, 0.060), row("paper", "predict", 0.79, 0.058),
            row("predict:0.1", "predict", 0.987, 0.057), row("predict:0.2", "predict", 0.99, 0.11),
            row("event:0.05", "hold", 0.995, 0.05, violations=1)]
    best, ref = best_by_tracking(rows, True)
    assert ref["snn"] == "hold" and best["schedule"] == "predict:0.1"  # 0.2 tracks worse, event is unsafe
    assert best_by_tracking(rows[1:], True) == (None, None)  # no paper/hold row to compare with


def test_predict_kind_parses_and_runs() -> None:
    assert parse_spec("predict:0.1,period=200,max_silence=200") == {
        "kind": "predict", "threshold": 0.1, "period": 200, "max_silence": 200}
    assert spec_label(parse_spec("predict:0.1,period=200")) == "predict:0.1,period=200"
    sc = load_builtin("flock6").with_steps(120)
    rows = run_sweep(sc, ["predict:0.1,period=20,max_silence=40"], syncs=(True,), workers=1)
    assert [r["snn"] for r in rows] == ["predict", "hold"]
    assert all(r["deviation_max_m"] == 0.0 for r in rows)  # the twin mirrors the edge: no deviation at all
