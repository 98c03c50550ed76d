"""`neurotwin export --mcap`: the MCAP file reads back with the mcap reader as a flight log and matches
the run's record: metadata, log times from the run's wall-clock start, the channel set, message counts."""

from __future__ import annotations

import json
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from deploy.cli.main import app
from deploy.outputs import channels as C
from deploy.outputs.export import export_mcap, fault_events, layout_path
from deploy.outputs.report import Fault, load_run

STEPS = 120


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("run") / "flock6"
    t0 = time.time()
    res = CliRunner().invoke(app, ["sim", "--scenario", "flock6", "--steps", str(STEPS), "--out", str(d),
                                   "--quiet", "--no-report"])
    assert res.exit_code == 0, res.output
    report = json.loads((d / "report.json").read_text())
    assert t0 - 1 <= report["run"]["started_unix"] <= time.time()
    return d


def _read(path: Path):
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        msgs = [(ch.topic, sch.name, sch.encoding, ch.message_encoding, m.log_time, json.loads(m.data))
                for sch, ch, m in reader.iter_messages()]
    return summary, metadata, msgs


def test_mcap_reads_back_as_a_flight_log(run_dir):
    path = export_mcap(run_dir, scene_every=25)
    run = load_run(run_dir)
    rec, report = run.record, run.report
    summary, metadata, msgs = _read(path)

    meta = metadata["neurotwin"]
    assert meta["scenario"] == "flock6" and meta["mode"] == "sim" and meta["seed"] == str(report["seed"])
    assert meta["scenario_toml"] == (run_dir / "scenario.toml").read_text()
    assert meta["command"] == " ".join(report["run"]["command"]) != ""
    assert meta["version"] == report["run"]["version"] != ""
    start_ns = round(report["run"]["started_unix"] * 1e9)
    assert int(meta["started_unix_ns"]) == start_ns

    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == set(C.SCHEMAS)
    assert all(s.encoding == "jsonschema" and json.loads(s.data)["title"] == s.name for s in schemas.values())
    topics = {ch.topic: schemas_by_id for ch in summary.channels.values()
              for schemas_by_id in [summary.schemas[ch.schema_id].name]}
    assert topics == dict(C.channel_table(range(1, rec.n + 1)))
    assert all(m[3] == "json" for m in msgs)

    counts = Counter(m[0] for m in msgs)
    for i in range(1, rec.n + 1):
        assert counts[f"/uav/{i}/twin_pose"] == counts[f"/uav/{i}/edge_pose"] == STEPS + 1
        assert counts[f"/uav/{i}/control"] == counts[f"/uav/{i}/spikes"] == STEPS
    assert counts["/fleet/edge_poses"] == counts["/fleet/twin_poses"] == STEPS + 1
    assert counts["/scene"] == 1 + len(range(0, STEPS + 1, 25))  # the static scene, then the formation
    assert counts["/fleet/tracks"] == len(range(0, STEPS + 1, 25)) + (STEPS % 25 != 0)
    assert counts["/faults"] == 0  # a sim run has no faults
    assert summary.statistics.message_count == len(msgs)

    # log times: the run's wall-clock start plus simulation time; the header stamps agree
    times = [m[4] for m in msgs]
    assert times == sorted(times)
    assert min(times) == start_ns and max(times) == start_ns + round(STEPS * rec.dt * 1e9)
    by_topic = defaultdict(list)
    for topic, *_rest, log_time, data in msgs:
        by_topic[topic].append((log_time, data))
    k = 77
    t_ns, pose = by_topic["/uav/3/edge_pose"][k]
    assert t_ns == start_ns + round(k * rec.dt * 1e9)
    assert pose["timestamp"]["sec"] * 10**9 + pose["timestamp"]["nsec"] == t_ns
    p = pose["pose"]["position"]
    assert np.allclose([p["x"], p["y"], p["z"]], rec.edge_p[k, 2])
    q = pose["pose"]["orientation"]
    assert q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0)

    ctrl = [c for _, c in by_topic["/uav/2/control"]]
    assert np.allclose([[c["u"][a] for a in "xyz"] for c in ctrl], rec.u[:, 1])
    assert np.allclose([[c["u_hat"][a] for a in "xyz"] for c in ctrl], rec.u_hat[:, 1])
    assert [c["ref_sent"] for c in ctrl] == rec.ref_sent[:, 1].tolist()
    for i in range(1, rec.n + 1):
        spikes = [d for _, d in by_topic[f"/uav/{i}/spikes"]]
        assert sum(d["count"] for d in spikes) == rec.spikes[:, i - 1].sum()
        assert sum(len(d["neurons"]) for d in spikes) == rec.spikes[:, i - 1].sum()

    static = {e["id"]: e for e in by_topic["/scene"][0][1]["entities"]}
    assert len(static["obstacles"]["spheres"]) == len(run.scenario.obstacles)
    assert static["obstacles"]["spheres"][0]["size"]["x"] == pytest.approx(2 * run.scenario.obstacles[0].radius)
    assert len(static["walls"]["lines"][0]["points"]) == 24
    formation = {e["id"]: e for e in by_topic["/scene"][1][1]["entities"]}
    assert len(formation["targets"]["spheres"]) == rec.n
    cells = formation["cvt_cells"]["lines"]
    assert len(cells) == rec.n and all(c["type"] == 1 and len(c["points"]) >= 3 for c in cells)

    last_tracks = {e["id"]: e for e in by_topic["/fleet/tracks"][-1][1]["entities"]}
    assert set(last_tracks) == {f"uav/{i}" for i in range(1, rec.n + 1)}
    t3 = last_tracks["uav/3"]
    assert t3["texts"][0]["text"] == "UAV 3"
    end = t3["lines"][0]["points"][-1]
    assert np.allclose([end[a] for a in "xyz"], rec.edge_p[STEPS, 2])
    assert len(t3["lines"][0]["points"]) == STEPS // 5 + 1  # a sample every 25 // 5 steps

    layout = json.loads(layout_path(path).read_text())
    text = json.dumps(layout)
    assert "ThreeDee" in text and "/uav/1/control.u_hat.x" in text and "/uav/1/spikes.neurons[:]" in text


def test_fault_timeline_as_log_messages(run_dir, tmp_path):
    """A chaos run's faults come out as foxglove.Log lines at their start and end times."""
    import shutil

    d = tmp_path / "chaos"
    shutil.copytree(run_dir, d)
    report = json.loads((d / "report.json").read_text())
    report["chaos"] = {"faults": [{"kind": "partition", "target": "uav 3", "start_s": 0.3, "end_s": 0.6},
                                  {"kind": "kill", "target": "edge-2", "start_s": 0.5, "end_s": None}]}
    (d / "report.json").write_text(json.dumps(report))
    _, _, msgs = _read(export_mcap(d))
    logs = [(t, m) for topic, _s, _e, _me, t, m in msgs if topic == "/faults"]
    start_ns = round(report["run"]["started_unix"] * 1e9)
    assert [(t - start_ns, m["level"]) for t, m in logs] == [(300_000_000, 3), (500_000_000, 3), (600_000_000, 2)]
    assert "partition on uav 3" in logs[0][1]["message"] and "ends" in logs[2][1]["message"]


def test_fault_events_order_and_open_end():
    ev = fault_events([Fault("b", 2.0, 5.0, "x"), Fault("a", 1.0, 3.0, "y")], duration_s=5.0)
    assert [(e.t_s, e.text.split(":")[0]) for e in ev] == [(1.0, "a on y"), (2.0, "b on x"), (3.0, "a on y")]


def test_voronoi_cells_tile_the_region():
    rng = np.random.default_rng(4)
    sites = rng.uniform([0, 0], [4, 3], size=(7, 2))
    cells = C.voronoi_cells(sites, (0, 0), (4, 3))

    def area(poly):
        x, y = poly[:, 0], poly[:, 1]
        return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))

    assert sum(area(c) for c in cells) == pytest.approx(12.0)
    for s, c in zip(sites, cells, strict=True):
        centre = c.mean(axis=0)  # a convex cell's vertex mean is inside it: nearest to its own site
        assert np.argmin(np.linalg.norm(sites - centre, axis=1)) == np.argmin(np.linalg.norm(sites - s, axis=1))


def test_cli_export(run_dir, tmp_path):
    out = tmp_path / "x.mcap"
    runner = CliRunner()
    res = runner.invoke(app, ["export", str(run_dir), "--mcap", "--out", str(out), "--stride", "10"])
    assert res.exit_code == 0, res.output
    assert layout_path(out).is_file()
    _, _, msgs = _read(out)
    assert sum(1 for m in msgs if m[0] == "/uav/1/edge_pose") == STEPS // 10 + 1
    assert runner.invoke(app, ["export", str(run_dir)]).exit_code == 2
