"""Integration: chaos experiments on real fleets (router, cloud, edge processes on loopback).

Short flock6 runs (900 steps, 9 s of flight) of the three faults the issue names -- a partition,
a cloud kill and an edge kill, each healed -- through `neurotwin chaos run`, which exits 1 when the
experiment's hypothesis (separation >= r_s, bounded steady deviation and tracking, recovery time,
every process alive at the end) does not hold.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from common.records import MODE_CODES, load_record
from tests.helpers import processes_mentioning

pytestmark = pytest.mark.integration

HYPOTHESIS = """
[hypothesis]
min_separation_m = "r_s"
max_deviation_m = 0.05
max_tracking_error = 1.5
max_recovery_s = 3.0
alive_at_end = true
"""

EXPERIMENTS = {
    "partition": """
        [method]
        seed = 5
        [[method.faults]]
        id = "cut3"
        kind = "partition"
        uav = 3
        direction = "both"
        start = 3.0
        duration = 2.0
    """,
    "cloud_kill": """
        [[method.processes]]
        at = 3.0
        action = "kill"
        target = "cloud"
        [[method.processes]]
        at = 4.5
        action = "restart"
        target = "cloud"
    """,
    "edge_kill": """
        [[method.processes]]
        at = 3.0
        action = "kill"
        target = "edge:3"
        [[method.processes]]
        at = 4.0
        action = "restart"
        target = "edge:3"
    """,
}


def run_experiment(name: str, body: str, tmp_path: Path) -> tuple[subprocess.CompletedProcess, dict]:
    toml = tmp_path / f"{name}.toml"
    toml.write_text(f'name = "{name}"\nscenario = "flock6"\nsteps = 900\nunits = "seconds"\n{HYPOTHESIS}'
                    + textwrap.dedent(body))
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "chaos", "run", str(toml), "--out", str(out),
                           "--no-report", "--quiet"], capture_output=True, text=True, timeout=240)
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
    return proc, report


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_fleet_survives_and_recovers(name, tmp_path):
    proc, report = run_experiment(name, EXPERIMENTS[name], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert report["mode"] == "chaos"
    fleet = report["fleet"]
    assert fleet["safety_violations"] == 0 and fleet["min_separation_m"] >= 0.5
    chaos = report["chaos"]
    assert chaos["verdict"] == "held" and chaos["ok"] is True
    assert chaos["recovery"] and all(h["recovery_s"] is not None and h["recovery_s"] <= 3.0 for h in chaos["recovery"])
    assert all(chaos["checks"][i]["ok"] for i in range(len(chaos["checks"])))
    assert not processes_mentioning(str(tmp_path))
    if name == "partition":  # the edges' logged modes: UAV 3 held position while cut off (3-5 s), no other did
        record, _ = load_record(tmp_path / "run" / "flight.npz")
        held = record.mode == MODE_CODES["hold"]
        assert held[300:500, 2].any() and not held[:300].any() and not np.delete(held, 2, axis=1).any()


def test_a_hypothesis_that_does_not_hold_exits_1(tmp_path):
    # the 2 s partition makes UAV 3's twin drift from its edge by far more than 1 mm
    strict = EXPERIMENTS["partition"]
    toml = tmp_path / "strict.toml"
    toml.write_text('name = "strict"\nscenario = "flock6"\nsteps = 900\nunits = "seconds"\n'
                    + HYPOTHESIS.replace("max_deviation_m = 0.05", "max_deviation_m = 0.001")
                    .replace("max_recovery_s = 3.0", "max_recovery_s = 0.0") + textwrap.dedent(strict))
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "chaos", "run", str(toml), "--out", str(out),
                           "--no-report", "--quiet"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["chaos"]["verdict"] == "deviated" and report["chaos"]["ok"] is False


def test_long_partition_then_heal_in_the_flock_stays_inside_the_envelope(tmp_path):
    """The built-in partition_heal: UAV 3 cut off for 7 s while the flock moves; its twin follows
    what its edge does (hold, failsafe), so at the heal nothing jumps: no violation, |u| <= u_max."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "chaos", "run", "partition_heal", "--out",
                           str(out), "--no-report", "--quiet"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    checks = {c["name"]: c for c in report["chaos"]["checks"]}
    assert checks["max_u"]["ok"] and checks["max_violations"]["ok"] and checks["max_recovery_s"]["ok"]
    fleet = report["fleet"]
    assert fleet["violations"] == [] and max(fleet["max_u_cloud"], fleet["max_u_edge"]) <= fleet["u_max"]
    record, _ = load_record(out / "flight.npz")
    cut = slice(int(14.0 / record.dt), int(21.0 / record.dt))  # the twin stayed with the silent UAV
    assert np.linalg.norm(record.twin_p[cut, 2] - record.edge_p[cut, 2], axis=-1).max() < 0.05
    assert not processes_mentioning(str(tmp_path))
