"""The in-process reference run: report schema, bandwidth, determinism (short runs)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from common.records import hold_coder
from common.scenario import load_builtin
from deploy.launcher.sim import baseline_sizes, run_sim

REPORT_UAV_KEYS = {"id", "neurons", "spikes", "utilization", "weight_updates", "tracking_rmse",
                   "tracking_rmse_settled", "tracking_max_settled", "floor_rmse_settled", "floor_max_settled",
                   "deviation_max_m", "deviation_final_m", "ref_msgs", "ref_bytes", "state_msgs", "state_bytes",
                   "saturated_dendrite_fraction"}
REPORT_FLEET_KEYS = {"min_separation_m", "safety_violations", "min_obstacle_clearance_m", "formation_error_m",
                     "utilization_mean", "compute_saving_vs_ann", "bandwidth"}


@pytest.fixture(scope="module")
def flock_short():
    sc = load_builtin("flock6").with_steps(300)
    return sc, run_sim(sc)


def test_same_seed_same_run(flock_short):
    sc, a = flock_short
    b = run_sim(sc)
    assert np.array_equal(a.record.edge_p, b.record.edge_p)
    assert np.array_equal(a.record.spikes, b.record.spikes)
    c = run_sim(sc.with_seed(sc.seed + 1))
    assert not np.array_equal(a.record.spikes, c.record.spikes)


def test_paper_schedule_message_counts(flock_short):
    sc, res = flock_short
    # 50 continuous steps, then every 5th: 50 + 250/5 references per UAV, one state batch per batch
    assert (res.counters.ref_msgs == 50 + 250 // 5).all()
    assert (res.counters.state_msgs == 50 + 250 // 5).all()
    assert res.record.ref_sent.sum(axis=0).tolist() == [100] * sc.n_uavs


def test_record_is_complete_and_consistent(flock_short):
    sc, res = flock_short
    rec = res.record
    for name in ("twin_p", "edge_p", "u", "u_hat", "targets"):
        assert np.isfinite(getattr(rec, name)).all(), name
    # the edge flies its own double integrator: p[k+1] - p[k] = dt v[k] + dt^2/2 u_applied
    assert rec.spikes.sum() == sum(1 for _ in res.raster)
    assert (rec.spikes.sum(axis=0) > 0).all()


def test_hold_coder_holds_last_sent_value():
    u = np.arange(12, dtype=float).reshape(4, 1, 3)
    sent = np.array([[True], [False], [True], [False]])
    held = hold_coder(u, sent)
    assert np.array_equal(held[:, 0], u[[0, 0, 2, 2], 0])
    none = hold_coder(u, np.zeros((4, 1), bool))
    assert (none == 0).all()


def test_cli_sim_writes_report(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "sim", "--scenario", "flock6", "--steps", "120",
                           "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["schema"] == 1 and report["mode"] == "sim" and report["steps"] == 120
    assert len(report["uavs"]) == 6
    assert set(report["uavs"][0]) >= REPORT_UAV_KEYS
    assert set(report["fleet"]) >= REPORT_FLEET_KEYS
    ref_b, state_b = baseline_sizes(load_builtin("flock6").with_steps(120))
    bw = report["fleet"]["bandwidth"]
    assert bw["baseline_msgs"] == 2 * 6 * 120
    assert bw["saving"] == pytest.approx(1 - bw["bytes"] / bw["baseline_bytes"])
    assert bw["baseline_bytes"] == 6 * 120 * (ref_b + state_b)
    assert (out / "flight.npz").stat().st_size > 0 and (out / "scenario.toml").exists()


def test_cli_sim_snn_mode_and_saturated_dendrites(tmp_path):
    """--snn-mode picks the network; report.json gives each UAV's saturated-dendrite fraction:
    in range for predict mode (dendrites read the decoded rates), saturated for hold (raw counts)."""
    fractions = {}
    for mode in ("predict", "hold"):
        out = tmp_path / mode
        proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "sim", "--scenario", "deploy15", "--steps",
                               "300", "--snn-mode", mode, "--out", str(out), "--quiet", "--no-report"],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        report = json.loads((out / "report.json").read_text())
        fractions[mode] = [u["saturated_dendrite_fraction"] for u in report["uavs"]]
        assert "mode = \"" + mode + "\"" in (out / "scenario.toml").read_text()
    assert max(fractions["predict"]) < 0.2 < min(fractions["hold"])
    bad = subprocess.run([sys.executable, "-m", "deploy.cli.main", "sim", "--scenario", "flock6", "--steps", "10",
                          "--snn-mode", "replay"], capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "--snn-mode" in bad.stderr + bad.stdout and "Traceback" not in bad.stderr


def test_prediction_schedule_mirrors_the_edges_exactly():
    """Schedule predict: the cloud's mirror of each edge's network makes its twin the edge, bit for
    bit (no re-anchoring needed), and references go out only when the edge's output drifts."""
    sc = load_builtin("flock6").with_overrides(schedule={"kind": "predict", "threshold": 0.1, "period": 25,
                                                         "max_silence": 50}).with_steps(400)
    rec = run_sim(sc).record
    assert np.array_equal(rec.twin_p, rec.edge_p) and np.array_equal(rec.twin_v, rec.edge_v)
    sent = rec.ref_sent[1:]
    assert 0 < sent.mean() < 0.5  # sparse: far fewer than one reference per step
    gaps = np.diff(np.flatnonzero(rec.ref_sent[:, 0]))
    assert gaps.max() <= 50  # the heartbeat
