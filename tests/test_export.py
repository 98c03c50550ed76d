"""`neurotwin export --mcap`: the MCAP file reads back with the mcap reader and matches the run."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from common.scenario import load_builtin
from deploy.cli.main import app
from deploy.launcher.runs import write_run
from deploy.launcher.sim import run_sim
from deploy.outputs.export import export_mcap
from deploy.tools.sweep import report_of

STEPS = 120


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    sc = load_builtin("flock6").with_steps(STEPS)
    res = run_sim(sc)
    d = tmp_path_factory.mktemp("run")
    write_run(d, sc, res.record, res.raster, report_of(sc, res, 1.0))
    return d


def _read(path: Path):
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        msgs = [(ch.topic, sch.name, sch.encoding, ch.message_encoding, m.log_time, json.loads(m.data))
                for sch, ch, m in reader.iter_messages()]
    return summary, msgs


def test_mcap_reads_back(run_dir):
    from deploy.outputs.report import load_run

    path = export_mcap(run_dir)
    run = load_run(run_dir)
    rec = run.record
    summary, msgs = _read(path)
    schemas = {s.name: s for s in summary.schemas.values()}
    assert {"foxglove.PoseInFrame", "foxglove.PosesInFrame", "foxglove.SceneUpdate"} <= set(schemas)
    assert all(s.encoding == "jsonschema" and json.loads(s.data)["title"] == s.name for s in schemas.values())
    assert all(m[3] == "json" for m in msgs)

    counts = Counter(m[0] for m in msgs)
    for i in range(1, rec.n + 1):
        assert counts[f"/uav/{i}/twin_pose"] == counts[f"/uav/{i}/edge_pose"] == STEPS + 1
        assert counts[f"/uav/{i}/control"] == counts[f"/uav/{i}/spikes"] == STEPS
    assert counts["/fleet/edge_poses"] == STEPS + 1

    by_topic = defaultdict(list)
    for topic, *_rest, log_time, data in msgs:
        by_topic[topic].append((log_time, data))
    k = 77
    t_ns, pose = sorted(by_topic["/uav/3/edge_pose"], key=lambda x: x[0])[k]
    assert t_ns == round(k * rec.dt * 1e9)
    p = pose["pose"]["position"]
    assert np.allclose([p["x"], p["y"], p["z"]], rec.edge_p[k, 2])
    q = pose["pose"]["orientation"]
    assert q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0)

    ctrl = sorted(by_topic["/uav/2/control"], key=lambda x: x[0])
    assert np.allclose([[c["u"][a] for a in "xyz"] for _, c in ctrl], rec.u[:, 1])
    assert [c["ref_sent"] for _, c in ctrl] == rec.ref_sent[:, 1].tolist()

    for i in range(1, rec.n + 1):
        spikes = [d for _, d in by_topic[f"/uav/{i}/spikes"]]
        assert sum(d["count"] for d in spikes) == rec.spikes[:, i - 1].sum()
        assert sum(len(d["neurons"]) for d in spikes) == rec.spikes[:, i - 1].sum()

    first_scene = min(by_topic["/scene"], key=lambda x: x[0])[1]
    ents = {e["id"]: e for e in first_scene["entities"]}
    assert len(ents["obstacles"]["spheres"]) == len(run.scenario.obstacles)
    assert ents["obstacles"]["spheres"][0]["size"]["x"] == pytest.approx(2 * run.scenario.obstacles[0].radius)
    assert len(ents["targets"]["spheres"]) == rec.n


def test_cli_export(run_dir, tmp_path):
    out = tmp_path / "x.mcap"
    runner = CliRunner()
    res = runner.invoke(app, ["export", str(run_dir), "--mcap", "--out", str(out), "--stride", "10"])
    assert res.exit_code == 0, res.output
    _, msgs = _read(out)
    assert sum(1 for m in msgs if m[0] == "/uav/1/edge_pose") == STEPS // 10 + 1
    assert runner.invoke(app, ["export", str(run_dir)]).exit_code == 2
