"""common.safety: take-off, violations (separation, obstacle, wall, ceiling, floor after lift-off)
and envelope peaks of hand-built trajectories in flock6's room."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.records import min_separation_series
from common.safety import envelope_peaks, safety_events, takeoff_end
from common.scenario import load_builtin

SC = load_builtin("flock6")  # room x -4..18, y -2..6, z 0..7; r_s 0.5; spheres r 0.3 at (6, .86, 5), (7.5, 3.15, 5)
DT = 0.01
T = 120


def _clean() -> np.ndarray:
    """Three UAVs: 1 and 2 take off from pads 0.3 m apart and separate (0.03 m a step) while
    climbing 0.05 m a step to 3 m; UAV 3 climbs alone at (3, 3)."""
    k = np.arange(T)
    z = np.minimum(0.05 * k, 3.0)
    p = np.zeros((T, 3, 3))
    p[:, 0] = np.column_stack([np.zeros(T), np.zeros(T), z])
    p[:, 1] = np.column_stack([0.3 + np.minimum(0.03 * k, 1.7), np.zeros(T), z])
    p[:, 2] = np.column_stack([np.full(T, 3.0), np.full(T, 3.0), z])
    return p


def _events(p: np.ndarray) -> dict:
    return safety_events(SC, p, DT, min_separation_series(p))


def test_takeoff_end():
    assert takeoff_end(np.array([0.3, 0.4, 0.6, 0.2, 0.7]), 0.5) == 2  # the first clear step, not the last
    assert takeoff_end(np.array([0.5, 0.1]), 0.5) == 0  # exactly r_s is clear
    assert takeoff_end(np.array([0.1, 0.2, 0.3]), 0.5) == 3  # never
    assert takeoff_end(np.array([np.inf, np.inf]), 0.5) == 0  # a single UAV


def test_a_clean_take_off_from_close_pads():
    p = _clean()
    ev = _events(p)
    assert ev["violations"] == [] and ev["safety_violations"] == 0 and ev["surface_violations"] == 0
    assert ev["takeoff_end_s"] == pytest.approx(0.07)  # 0.3 + 0.03 k >= 0.5 from k = 7
    assert ev["pad_pairs_below_r_s"] == 1  # UAVs 1 and 2 on their pads, reported apart
    assert ev["min_separation_after_takeoff_m"] == pytest.approx(0.51)
    z = p[:, 0, 2]
    assert ev["min_floor_clearance_m"] == pytest.approx(z[z >= SC.control.r_s].min())  # from lift-off on
    assert ev["min_wall_clearance_m"] == pytest.approx(2.0)  # UAVs 1 and 2 at y = 0, wall y- at -2
    assert ev["min_ceiling_clearance_m"] == pytest.approx(4.0)
    centres = np.array([ob.center for ob in SC.obstacles])
    d = np.linalg.norm(p.reshape(-1, 3)[:, None] - centres[None], axis=-1) - 0.3
    assert ev["min_obstacle_clearance_m"] == pytest.approx(d.min())


def test_pads_that_never_clear_leave_no_take_off_end():
    p = _clean()
    p[:, 1, 0] = 0.3  # UAV 2 stays 0.3 m from UAV 1 the whole run
    ev = _events(p)
    assert ev["takeoff_end_s"] is None and ev["safety_violations"] == 0 and ev["pad_pairs_below_r_s"] == 1
    assert math.isinf(ev["min_separation_after_takeoff_m"])


def test_a_separation_violation_is_one_event_per_interval_and_one_pair():
    p = _clean()
    gaps = 0.25 + 0.03 * np.abs(np.arange(50, 60) - 55)  # 0.4 .. 0.25 (at step 55) .. 0.37
    p[50:60, 2] = p[50:60, 0] + np.column_stack([gaps, np.zeros(10), np.zeros(10)])
    p[80:83, 2] = p[80:83, 0] + [0.45, 0.0, 0.0]  # the same pair again, later
    ev = _events(p)
    seps = [e for e in ev["violations"] if e["kind"] == "separation"]
    assert seps == [
        {"kind": "separation", "t_s": 0.5, "until_s": 0.6, "uavs": [1, 3], "distance_m": pytest.approx(0.25)},
        {"kind": "separation", "t_s": 0.8, "until_s": 0.83, "uavs": [1, 3], "distance_m": pytest.approx(0.45)},
    ]
    assert ev["safety_violations"] == 1  # pairs, not intervals
    assert ev["min_separation_after_takeoff_m"] == pytest.approx(0.25)
    assert ev["surface_violations"] == 0


@pytest.mark.parametrize("case", ["obstacle", "wall", "ceiling", "floor"])
def test_surface_entries(case):
    p = _clean()
    if case == "obstacle":
        p[90:95, 1] = np.array(SC.obstacles[1].center) + [0.1, 0.0, 0.0]  # 0.2 m deep into obstacle 1
        expect = {"kind": "obstacle", "t_s": 0.9, "until_s": 0.95, "uav": 2, "obstacle": 1, "distance_m": -0.2}
    elif case == "wall":
        p[100:102, 2, 0] = -4.1
        expect = {"kind": "wall", "t_s": 1.0, "until_s": 1.02, "uav": 3, "face": "wall x-", "distance_m": -0.1}
    elif case == "ceiling":
        p[110, 0, 2] = 7.2
        expect = {"kind": "ceiling", "t_s": 1.1, "until_s": 1.11, "uav": 1, "face": "ceiling", "distance_m": -0.2}
    else:  # back on the floor after lift-off, to the end of the run
        p[115:, 1, 2] = 0.0
        expect = {"kind": "floor", "t_s": 1.15, "until_s": 1.2, "uav": 2, "face": "floor", "distance_m": 0.0}
    ev = _events(p)
    assert len(ev["violations"]) == 1
    got = ev["violations"][0]
    assert got == {**expect, "distance_m": pytest.approx(expect["distance_m"], abs=1e-9)}
    assert ev["surface_violations"] == 1 and ev["safety_violations"] == 0
    key = {"obstacle": "min_obstacle_clearance_m", "wall": "min_wall_clearance_m",
           "ceiling": "min_ceiling_clearance_m", "floor": "min_floor_clearance_m"}[case]
    assert ev[key] == pytest.approx(expect["distance_m"], abs=1e-9)


def test_the_floor_before_lift_off_is_no_violation_but_below_it_is():
    p = _clean()
    p[:30, 2, 2] = 0.0  # UAV 3 waits on its pad for 30 steps: fine
    p[:, 1, 2] = np.minimum(p[:, 1, 2], 0.4)  # UAV 2 hovers low, never lifting off (r_s above the floor)
    p[60:62, 1, 2] = 0.0  # ... and touches down: it never lifted off, so no crash
    assert _events(p)["violations"] == []
    p[70, 1, 2] = -0.05  # below the floor counts whenever it happens
    ev = _events(p)
    assert [(e["kind"], e["uav"], e["t_s"]) for e in ev["violations"]] == [("floor", 2, 0.7)]
    assert ev["violations"][0]["distance_m"] == pytest.approx(-0.05)


def test_violations_are_sorted_and_down_uavs_skipped():
    p = _clean()
    p[40:50, 0] = np.nan  # UAV 1 down for a while: no event, no crash
    p[100, 2, 0] = -4.5  # wall at 1.0 s
    p[20, 0, 2] = 7.5  # ceiling at 0.2 s
    p[90:95, 1] = np.array(SC.obstacles[0].center)  # obstacle 0 at 0.9 s, 0.3 deep
    ev = _events(p)
    assert [(e["kind"], e["t_s"]) for e in ev["violations"]] == [("ceiling", 0.2), ("obstacle", 0.9), ("wall", 1.0)]
    assert ev["violations"][1]["obstacle"] == 0 and ev["surface_violations"] == 3


def test_envelope_peaks():
    u = np.array([[[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]], [[np.nan] * 3, [1.0, 0.0, 0.0]]])
    v = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                  [[0.01, 0.0, 0.0], [0.0, 0.0, 0.0]],
                  [[0.03, 0.0, 0.0], [np.nan] * 3]])
    peaks = envelope_peaks(u, v, DT)
    assert peaks["max_u_cloud"] == pytest.approx(5.0)
    assert peaks["max_u_edge"] == pytest.approx(2.0)  # (0.03 - 0.01) / 0.01
    assert peaks["max_speed"] == pytest.approx(0.03)
    down = envelope_peaks(np.full((2, 1, 3), np.nan), np.full((3, 1, 3), np.nan), DT)
    assert down == {"max_u_cloud": 0.0, "max_u_edge": 0.0, "max_speed": 0.0}
