"""Same seed, same run -- through process kills. Every built-in experiment with a process fault
runs twice on real fleets (router, cloud, edge processes; `neurotwin chaos replay`): the two
report.json agree but for wall times, and the two flight records bit for bit. Process faults
happen at a defined point of the lockstep protocol (`deploy.launcher.fault_barrier`), so the
outcome never depends on whether the edges had a step's reference before the SIGKILL."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

from chaos.experiment import builtin_names, load_experiment
from chaos.replay import comparable, record_differences, report_differences
from common.records import FlightRecord

WITH_PROCESS_FAULTS = [n for n in builtin_names() if load_experiment(n).processes]


def test_the_built_ins_with_process_faults_are_the_three_restarts():
    assert WITH_PROCESS_FAULTS == ["cloud_restart", "edge_restart", "router_restart"]


@pytest.mark.integration
@pytest.mark.parametrize("name", WITH_PROCESS_FAULTS)
def test_a_builtin_with_process_faults_replays_exactly(name, tmp_path):
    out = tmp_path / "replay"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "chaos", "replay", name, "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "replay.json").read_text())["points"][name]
    assert summary["identical"] and summary["verdict"] == "held"
    a, b = (json.loads((out / name / f"run{i}" / "report.json").read_text()) for i in (1, 2))
    assert a["timings"]["process_faults"] and a["chaos"]["replay"]["match"]
    assert comparable(a) == comparable(b) and a["timings"]["stepping_s"] != b["timings"]["stepping_s"]


def test_differences_name_what_differs_and_ignore_wall_times():
    a = {"wall_s": 1.0, "timings": {"stepping_s": 2.0, "process_faults": [{"step": 5, "t_s": 1e9}]},
         "fleet": {"min_separation_m": 1.5, "x": [1.0, float("nan")]}}
    b = copy.deepcopy(a)
    b["wall_s"], b["timings"]["stepping_s"], b["timings"]["process_faults"][0]["t_s"] = 9.0, 8.0, 2e9
    assert report_differences(a, b) == []  # wall times only, NaN equals NaN
    b["fleet"]["min_separation_m"] = 1.5000000000000002  # one ulp
    b["timings"]["process_faults"][0]["step"] = 10
    assert report_differences(a, b) == ["fleet.min_separation_m: 1.5 vs 1.5000000000000002",
                                        "timings.process_faults[0].step: 5 vs 10"]
    r1 = FlightRecord(n=2, steps=10, dt=0.01)
    r2 = FlightRecord(n=2, steps=10, dt=0.01)
    assert record_differences(r1, r2) == []  # NaN where NaN
    r2.edge_p[3, 1, 0] = 0.0
    r2.ref_seq[4, 0] = 7
    r2.u[2, 0, 0] = -0.0
    r1.u[2, 0, 0] = 0.0  # equal as numbers, not as bits
    assert record_differences(r1, r2) == ["edge_p: 1 of 66 entries differ", "u: 1 of 60 entries differ",
                                          "ref_seq: 1 of 20 entries differ"]
    assert np.isnan(r1.edge_p[3, 1, 0])
