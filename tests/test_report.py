"""`neurotwin report`: every plot written, report.md tables equal report.json, chaos section tolerated."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from common.scenario import load_builtin
from deploy.cli.main import app
from deploy.launcher.runs import write_run
from deploy.launcher.sim import run_sim
from deploy.outputs import report as R
from deploy.outputs.paper_tables import TABLE_4, TABLE_6, for_scenario
from deploy.outputs.render import generate
from deploy.tools.sweep import report_of

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FAULTS = [{"kind": "drop", "start_s": 0.5, "end_s": 1.2, "target": "uav/2/ref"},
          {"kind": "partition", "start_s": 1.5, "end_s": 2.0, "target": [1, 3]},
          {"kind": "delay", "start_s": 2.2, "end_s": None}]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    sc = load_builtin("flock6").with_steps(300)
    res = run_sim(sc)
    d = tmp_path_factory.mktemp("run")
    write_run(d, sc, res.record, res.raster, report_of(sc, res, 1.0))
    return d


@pytest.fixture(scope="module")
def chaos_dir(run_dir, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("chaos")
    for name in ("flight.npz", "scenario.toml"):
        shutil.copy(run_dir / name, d / name)
    rep = json.loads((run_dir / "report.json").read_text())
    rep["mode"] = "chaos"
    rep["chaos"] = {"faults": FAULTS}
    (d / "report.json").write_text(json.dumps(rep))
    return d


def _pngs(d: Path) -> list[Path]:
    return sorted(d.glob("*.png"))


def test_every_plot_written_and_linked(run_dir):
    md_path = generate(run_dir, uav=2, timing=False)
    pngs = _pngs(run_dir)
    names = {p.name for p in pngs}
    assert {"cvt.png", "trajectories_top.png", "trajectories_3d.png", "control_uav2.png", "raster_uav2.png",
            "raster_fleet.png", "spikes_per_uav.png", "safety.png", "bandwidth.png"} <= names
    for p in pngs:
        assert p.stat().st_size > 5000 and p.read_bytes()[:8] == PNG_MAGIC
    md = md_path.read_text()
    for name in names:
        assert f"]({name})" in md


def _close(cell: str, value: float | None, scale: float, fmt: str) -> bool:
    if value is None:
        return cell == "-"
    x, v = float(cell), value * scale
    if fmt == "d":
        return x == round(v)
    if fmt.endswith("f"):
        return abs(x - v) <= 0.5 * 10 ** -int(fmt[1:-1]) + 1e-12
    return math.isclose(x, v, rel_tol=5 * 10 ** -int(fmt[1:-1]), abs_tol=1e-300)


def test_markdown_tables_match_report_json(run_dir):
    generate(run_dir, uav=1, plots=False, timing=False)
    rep = json.loads((run_dir / "report.json").read_text())
    tables = R.parse_markdown_tables((run_dir / "report.md").read_text())

    per_uav = tables["Per-UAV"]
    assert len(per_uav) == rep["n_uavs"]
    for row, u in zip(per_uav, rep["uavs"], strict=True):
        for header, key, scale, fmt in R.UAV_COLUMNS:
            assert _close(row[header], u[key], scale, fmt), (header, row[header], u[key])

    fleet = {r["metric"]: r["value"] for r in tables["Fleet"]}
    for label, key, scale, fmt in R.FLEET_ROWS:
        assert _close(fleet[label], R.dotted(rep["fleet"], key), scale, fmt), label

    bw = rep["fleet"]["bandwidth"]
    band = {r["traffic"]: r for r in tables["Bandwidth"]}
    for label, m, b in R.BANDWIDTH_ROWS:
        assert int(band[label]["messages"]) == bw[m] and int(band[label]["bytes"]) == bw[b]

    paper = tables["Paper comparison"]
    for row, u in zip(paper[:-1], rep["uavs"], strict=True):
        assert int(row["spikes (ours)"]) == u["spikes"]
        assert int(row["spikes (Table 6)"]) == TABLE_6.spikes(u["id"])
        assert float(row["utilization % (Table 6)"]) == TABLE_6.utilization_pct(u["id"])
    assert "Chaos faults" not in tables


def test_chaos_run_fault_timeline(chaos_dir):
    md_path = generate(chaos_dir, timing=False)
    tables = R.parse_markdown_tables(md_path.read_text())
    faults = tables["Chaos faults"]
    assert [f["kind"] for f in faults] == ["drop", "partition", "delay"]
    assert faults[1]["target"] == "1,3" and faults[2]["end s"] == "3"  # open end = end of run (300 x 0.01)
    assert (chaos_dir / "safety.png").stat().st_size > 5000


def test_faults_tolerates_missing_or_malformed():
    assert R.faults({}) == []
    assert R.faults({"chaos": None}) == []
    assert R.faults({"chaos": {"faults": "x"}}) == []
    got = R.faults({"steps": 100, "dt": 0.1, "chaos": {"faults": [1, {"kind": "drop", "start_s": "bad"},
                                                                  {"start_s": 2, "end_s": 1}]}})
    assert got == [R.Fault(kind="fault", start_s=2.0, end_s=2.0, target="all")]


def test_link_series_totals_equal_report(run_dir):
    run = R.load_run(run_dir)
    s = R.link_series(run)
    bw = run.report["fleet"]["bandwidth"]
    assert s.ref_msgs[-1] == pytest.approx(bw["ref_msgs"]) and s.state_msgs[-1] == pytest.approx(bw["state_msgs"])
    assert s.bytes[-1] == pytest.approx(bw["bytes"])
    assert s.baseline_bytes[-1] == pytest.approx(bw["baseline_bytes"])
    assert np.all(np.diff(s.bytes) >= 0)


def test_nearest_neighbour_and_clearance(run_dir):
    run = R.load_run(run_dir)
    nn = R.nearest_neighbour_distance(run.record.edge_p)
    assert nn.min() == pytest.approx(run.report["fleet"]["min_separation_m"])
    clr = R.obstacle_clearance(run.record.edge_p, run.scenario)
    assert clr is not None and clr.min() == pytest.approx(run.report["fleet"]["min_obstacle_clearance_m"])


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 4), st.floats(0, 2)), min_size=1, max_size=8, unique=True))
def test_cvt_cells_are_nearest_site(points):
    sites = np.array([[x, y, 5.0] for x, y in points])
    xs, ys, labels = R.cvt_cells((0, 0, 5), (4, 2, 5), sites, resolution=40)
    gx, gy = np.meshgrid(xs, ys)
    d = np.hypot(gx[..., None] - sites[:, 0], gy[..., None] - sites[:, 1])
    chosen = np.take_along_axis(d, labels[..., None], axis=2)[..., 0]
    assert np.allclose(chosen, d.min(axis=2))


def test_paper_tables():
    assert for_scenario("deploy15") is TABLE_4 and for_scenario("flock6") is TABLE_6 and for_scenario("x") is None
    for t in (TABLE_4, TABLE_6):
        for _, spikes, util in t.rows:  # the printed utilization is spikes / available, rounded
            assert abs(100 * spikes / t.available_spikes - util) <= 0.051
    fake = {"scenario": "other", "uavs": [{"id": 1, "spikes": 3, "utilization": 0.1}]}
    assert R.paper_table(fake) is None


def test_cli_report_and_no_report(run_dir, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["report", str(run_dir), "--uav", "3", "--no-timing"])
    assert res.exit_code == 0, res.output
    assert (run_dir / "control_uav3.png").is_file()
    res = runner.invoke(app, ["report", str(run_dir), "--uav", "9"])
    assert res.exit_code == 2
    res = runner.invoke(app, ["report", str(tmp_path)])
    assert res.exit_code == 2 and "report.json" in res.output
    out = tmp_path / "sim"
    res = runner.invoke(app, ["sim", "--scenario", "deploy15", "--steps", "40", "--out", str(out), "-q",
                              "--no-report"])
    assert res.exit_code == 0, res.output
    assert (out / "report.json").is_file() and not (out / "report.md").exists() and not _pngs(out)


def test_sim_writes_report_with_timing(tmp_path):
    out = tmp_path / "sim"
    res = CliRunner().invoke(app, ["sim", "--scenario", "deploy15", "--steps", "60", "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    md = (out / "report.md").read_text()
    assert "SNN time per step" in md and "Table 4" in md
    assert len(_pngs(out)) >= 9
