"""deploy.tools.invariants on hand-made flight records: each invariant fails exactly when it is broken,
with its worst value and where."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from common.records import FlightRecord
from common.scenario import from_dict
from deploy.launcher.sim import LinkCounters
from deploy.tools.invariants import INVARIANTS, cell_spacing, failures, measure

R_S, R_D, U_MAX, V_MAX = 0.5, 1.5, 5.0, 2.0
STEPS, DT = 300, 0.01


def scenario(**extra):
    data = {
        "name": "inv", "seed": 1, "n_uavs": 2, "duration_s": STEPS * DT, "dt": DT,
        "region": {"lo": [2.0, 2.0, 2.0], "hi": [6.0, 4.0, 2.0]},
        "room": {"lo": [0.0, 0.0, 0.0], "hi": [8.0, 6.0, 4.0]},
        "start": {"kind": "explicit", "positions": [[2.0, 3.0, 0.0], [6.0, 3.0, 0.0]]},
        "control": {"r_d": R_D, "r_s": R_S, "kp": [1, 1, 1], "kv": [2, 2, 2], "kc1": 3.0, "kc2": 1.0,
                    "fov_deg": 60.0, "u_max": U_MAX, "v_max": V_MAX},
        "snn": {"neurons": 100, "dendrites": 30, "mu": 1e-3, "lam": 5e-3, "nu": 1e-3, "k": 500.0, "eta": 1e-3},
        "obstacles": [{"shape": "sphere", "center": [4.0, 1.0, 2.0], "radius": 0.3}],
        **extra,
    }
    return from_dict(data)


def clean_run(sc):
    """Two UAVs hovering 4 m apart at their targets, tracking perfectly, no spikes."""
    rec = FlightRecord(n=2, steps=STEPS, dt=DT)
    p = np.array([[2.0, 3.0, 2.0], [6.0, 3.0, 2.0]])
    rec.edge_p[:] = p
    rec.twin_p[:] = p
    rec.edge_v[:] = 0.0
    rec.twin_v[:] = 0.0
    rec.u[:] = 0.0
    rec.u_hat[:] = 0.0
    rec.targets[:] = p
    rec.ref_sent[:] = True
    return SimpleNamespace(record=rec, counters=LinkCounters(2), neurons=[100, 100], weight_updates=[0, 0],
                           snn_ops=[0, 0], ann_ops_per_step=[1, 1])


def failed(sc, run, arrives=True) -> dict[str, float]:
    return {m.name: m.value for m in failures(measure(sc, run, arrives=arrives))}


def test_a_clean_run_passes_every_invariant() -> None:
    sc = scenario()
    m = measure(sc, clean_run(sc), arrives=True)
    assert list(m) == list(INVARIANTS)
    assert failures(m) == []
    assert m["separation"].value == pytest.approx(4.0) and m["formation"].applies
    assert m["obstacle"].value == pytest.approx(math.hypot(2.0, 2.0) - 0.3)


def test_separation_after_takeoff_fails_with_the_closest_distance() -> None:
    sc = scenario()
    run = clean_run(sc)
    run.record.edge_p[200:210, 1] = [2.3, 3.0, 2.0]  # 0.3 m < r_s from UAV 1
    run.record.edge_p[205, 1] = [2.2, 3.0, 2.0]
    f = measure(sc, run)["separation"]
    assert not f.ok and f.value == pytest.approx(0.2) and "UAVs [1, 2]" in f.where


def test_pads_closer_than_r_s_are_take_off_not_a_failure() -> None:
    sc = scenario()
    run = clean_run(sc)
    run.record.edge_p[:20, 1] = [2.3, 3.0, 2.0]  # close at the start only: take-off
    assert "separation" not in failed(sc, run)


@pytest.mark.parametrize(("index", "point", "name", "depth"), [
    (0, [4.0, 1.1, 2.0], "obstacle", -0.2),    # 0.1 m from the sphere's centre, r = 0.3
    (1, [8.25, 3.0, 2.0], "wall", -0.25),       # beyond the x+ wall
    (0, [3.0, 3.0, -0.1], "floor_ceiling", -0.1),  # below the floor
    (1, [6.0, 3.0, 4.4], "floor_ceiling", -0.4),   # above the ceiling
])
def test_entering_a_surface_fails_with_its_depth(index, point, name, depth) -> None:
    sc = scenario()
    run = clean_run(sc)
    run.record.edge_p[150, index] = point
    f = measure(sc, run)[name]
    assert not f.ok and f.value == pytest.approx(depth) and f"UAV {index + 1}" in f.where
    assert "step 150" in f.where or "1.50 s" in f.where


def test_a_touch_down_after_lift_off_is_a_floor_failure() -> None:
    """The plant stops a UAV on the floor, so touching it in flight is the crash (common.safety)."""
    sc = scenario()
    run = clean_run(sc)
    run.record.edge_p[200:, 0, 2] = 0.0  # flying at 2 m, then on the floor: never below it
    f = measure(sc, run)["floor_ceiling"]
    assert not f.ok and f.value == 0.0 and f.violations == 1 and "UAV 1 floor at 2.00 s" in f.where


def test_envelope_limits_on_cloud_u_flown_u_and_speeds() -> None:
    sc = scenario()
    run = clean_run(sc)
    run.record.u[40, 0] = [0.0, 6.0, 0.0]
    assert failed(sc, run) == {"cloud_u": pytest.approx(6.0)}
    run = clean_run(sc)
    run.record.edge_v[100:, 1] = [0.0, 0.0, 0.08]  # a 0.08 m/s jump in one step: 8 m/s^2 flown
    assert failed(sc, run) == {"edge_u": pytest.approx(8.0)}
    run = clean_run(sc)
    run.record.edge_v[100, 1] = [2.1, 0.0, 0.0]
    assert set(failed(sc, run)) == {"edge_u", "edge_v"}
    run = clean_run(sc)
    run.record.twin_v[100, 0] = [0.0, -2.5, 0.0]
    assert failed(sc, run) == {"twin_v": pytest.approx(2.5)}
    run = clean_run(sc)
    run.record.u[40, 0] = [0.0, U_MAX * (1 + 1e-12), 0.0]  # u_max up to rounding: saturated, not over
    assert failed(sc, run) == {}


def test_snn_budget_and_tracking_against_the_hold_coder() -> None:
    sc = scenario()
    run = clean_run(sc)
    run.record.spikes[:, 1] = 4  # 4 / 100 neurons a step: 4 %
    assert failed(sc, run) == {"utilization": pytest.approx(0.04)}
    run = clean_run(sc)
    k = np.arange(STEPS)
    run.record.u[:, 0, 0] = np.sin(0.05 * k)  # a smooth u, sent every 5th step: the hold floor
    run.record.ref_sent[:, 0] = k % 5 == 0
    run.record.u_hat[:, 0, 0] = np.sin(0.05 * k) + 0.4  # 0.4 off everywhere; the floor is <= 0.2
    f = failed(sc, run)
    assert set(f) == {"tracking_rmse", "tracking_max"} and f["tracking_rmse"] > 1.5
    run.record.u_hat[:, 0, 0] = run.record.u[:, 0, 0]  # exact tracking: ratio 0
    assert failed(sc, run) == {}


def test_formation_is_judged_only_when_arrived_and_cells_r_d_apart() -> None:
    sc = scenario()
    run = clean_run(sc)
    run.record.edge_p[-1, 0] = [2.0, 3.3, 2.0]  # 0.3 m off at the end: mean error 0.15 m
    assert failed(sc, run) == {"formation": pytest.approx(0.15)}
    assert failed(sc, run, arrives=False) == {}
    close = clean_run(sc)
    close.record.targets[:, 1] = close.record.edge_p[:, 1] = [3.0, 3.0, 2.0]  # cells 1 m < r_d apart
    close.record.edge_p[-1, 0] = [2.0, 3.3, 2.0]
    m = measure(sc, close, arrives=True)["formation"]
    assert not m.applies and m.ok
    assert cell_spacing(close.record.targets[-1]) == pytest.approx(1.0)
