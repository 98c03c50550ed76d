"""Edge checkpoints (edge_agent/checkpoint.py): snapshots written atomically on a background thread."""

from __future__ import annotations

import logging

import numpy as np

from common.scenario import load_builtin
from edge_agent.agent import EdgeCore
from edge_agent.checkpoint import CheckpointWriter, PlantFile, load_checkpoint, snapshot


def _flown(steps: int) -> EdgeCore:
    sc = load_builtin("flock6")
    core = EdgeCore(sc, 2, sc.start_positions()[1])
    for k in range(steps):
        core.step(np.array([0.3, -0.1, 0.05]) if k % 5 == 0 else None)
    return core


def test_a_snapshot_is_a_copy_and_restores_the_core(tmp_path):
    core = _flown(40)
    snap = snapshot(core, 40, 7)
    core.step(np.array([1.0, 1.0, 1.0]))  # the core flies on; the snapshot must not move with it
    writer = CheckpointWriter(tmp_path / "edge2.npz")
    writer.submit(snap)
    writer.close()
    fresh = EdgeCore(load_builtin("flock6"), 2, np.zeros(3))
    info = load_checkpoint(tmp_path / "edge2.npz", fresh, keep_velocity=True)
    assert info == {"step": 40, "last_ref_seq": 7}
    again = _flown(40)
    np.testing.assert_array_equal(fresh.p, again.p)
    np.testing.assert_array_equal(fresh.v, again.v)
    for k, v in again.snn.state_dict().items():
        np.testing.assert_array_equal(np.asarray(fresh.snn.state_dict()[k]), np.asarray(v), err_msg=k)


def test_the_newest_snapshot_wins_and_close_writes_it(tmp_path):
    core = _flown(10)
    writer = CheckpointWriter(tmp_path / "e.npz")
    for step in range(10, 60, 10):
        writer.submit(snapshot(core, step, step))
    writer.close()
    assert load_checkpoint(tmp_path / "e.npz", EdgeCore(load_builtin("flock6"), 2, np.zeros(3)))["step"] == 50
    assert 1 <= writer.written <= 5
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind


def test_a_failed_write_is_logged_not_raised(tmp_path, caplog):
    writer = CheckpointWriter(tmp_path / "missing-folder" / "e.npz")
    with caplog.at_level(logging.ERROR, logger="neurotwin.edge"):
        writer.submit(snapshot(_flown(5), 5, 0))
        writer.close()
    assert writer.written == 0 and "not written" in caplog.text


def test_the_plant_file_follows_every_save_and_restores_the_position_hovering(tmp_path):
    path = tmp_path / "uav2.ckpt.plant"
    core = _flown(20)
    plant = PlantFile(path)
    plant.save(core)
    first = core.p.copy()
    core.step(np.array([1.0, 0.0, 0.0]))
    plant.save(core)  # in place, the same mapping
    assert path.stat().st_size == 48
    np.testing.assert_array_equal(np.fromfile(path, "<f8"), np.concatenate([core.p, core.v]))
    fresh = EdgeCore(load_builtin("flock6"), 2, np.zeros(3))
    fresh.v = np.ones(3)
    assert PlantFile(path).load(fresh)
    np.testing.assert_array_equal(fresh.p, core.p)
    assert not np.array_equal(fresh.p, first)
    np.testing.assert_array_equal(fresh.v, np.zeros(3))  # hovering


def test_a_plant_file_of_the_wrong_size_or_not_finite_is_not_loaded_and_is_rewritten(tmp_path):
    path = tmp_path / "uav2.ckpt.plant"
    path.write_bytes(b"\x00" * 20)
    fresh = EdgeCore(load_builtin("flock6"), 2, np.zeros(3))
    assert not PlantFile(path).load(fresh)
    np.full(6, np.nan).astype("<f8").tofile(path)
    assert not PlantFile(path).load(fresh)
    core = _flown(5)
    PlantFile(path).save(core)  # an existing file is reused, at the right size
    assert PlantFile(path).load(fresh)
    np.testing.assert_array_equal(fresh.p, core.p)
    path.write_bytes(b"\x01" * 100)
    PlantFile(path).save(core)
    assert path.stat().st_size == 48 and PlantFile(path).load(fresh)
