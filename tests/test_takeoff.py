"""cloud_service.takeoff: waves of pads at least r_s apart, their release, the climb from the
floor, and a closed loop through the cloud's core from close pads beside a wall."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloud_service.control import wall_repulsion
from cloud_service.core import CloudCore
from cloud_service.takeoff import HANDOVER_S, WAVE_TIMEOUT_S, TakeoffPlan, climb_height, climb_reference, waves
from common import scenario as sm
from common.envelope import Envelope, fly
from common.records import min_separation_series
from common.safety import safety_events
from common.scenario import Room, surface_range

DEPLOY = sm.load_builtin("deploy15")  # r_s 1, r_d 3, kc1 10, kv_z 3.5; room 0 .. 4.5 m high
FLOCK = sm.load_builtin("flock6")  # r_s 0.5, r_d 1.5, kc1 3, kv_z 2
BIG_ROOM = Room(lo=(-100.0, -100.0, 0.0), hi=(100.0, 100.0, 100.0))


# --------------------------------------------------------------------------- waves


@settings(max_examples=80, deadline=None)
@given(pads=st.lists(st.tuples(st.floats(0, 3), st.floats(0, 3), st.floats(0, 0.5)), min_size=1, max_size=14),
       r_s=st.floats(0.2, 1.5))
def test_no_two_pads_of_a_wave_closer_than_r_s(pads, r_s):
    pads = np.array(pads)
    w = waves(pads, r_s)
    assert w.shape == (len(pads),) and w.min() == 0
    d = np.linalg.norm(pads[:, None] - pads[None], axis=-1)
    for i in range(len(pads)):
        for j in range(len(pads)):
            if i != j and w[i] == w[j]:
                assert d[i, j] >= r_s
        # greedy in id order: a UAV is in wave k only because every earlier wave has a close pad
        # of a lower id
        for k in range(w[i]):
            assert any(w[j] == k and d[i, j] < r_s for j in range(i))
    assert set(w.tolist()) == set(range(w.max() + 1))  # no empty wave


def test_waves_hand_computed():
    line = np.array([[0.0, 0, 0], [0.25, 0, 0], [0.5, 0, 0], [0.75, 0, 0]])
    np.testing.assert_array_equal(waves(line, 0.3), [0, 1, 0, 1])  # 0.5 apart is far enough
    np.testing.assert_array_equal(waves(line, 0.6), [0, 1, 2, 0])
    np.testing.assert_array_equal(waves(line, 0.25), [0, 0, 0, 0])  # exactly r_s apart: not closer
    assert waves(np.zeros((0, 3)), 1.0).shape == (0,)


# --------------------------------------------------------------------------- the release


def test_release_waits_for_the_pads_to_clear_then_for_the_timeout():
    dt = 0.1
    pads = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [5.0, 0.0, 0.0]])
    plan = TakeoffPlan(pads, r_s=1.0, dt=dt)
    np.testing.assert_array_equal(plan.wave, [0, 1, 0])
    np.testing.assert_array_equal(plan.released, [True, False, True])
    near = np.array([[0.0, 0.0, 0.9], [0.3, 0.0, 0.0], [5.0, 0.0, 3.0]])  # UAV 1 still 0.95 m from pad 2
    assert not plan.update(near)[1]
    clear = near + [0.0, 0.0, 0.2]  # now sqrt(0.3^2 + 1.1^2) > 1 from pad 2
    assert plan.update(clear)[1] and plan.done
    # a flying UAV that hovers over a waiting pad: the wave goes after WAVE_TIMEOUT_S anyway
    plan = TakeoffPlan(pads, r_s=1.0, dt=dt)
    timeout = int(round(WAVE_TIMEOUT_S / dt))
    for _ in range(timeout - 1):
        assert not plan.update(near)[1]
    assert plan.update(near)[1]


@pytest.mark.parametrize("seed", range(6))
def test_a_wave_is_released_only_when_the_flying_uavs_are_clear_of_the_occupied_pads(seed):
    rng = np.random.default_rng(seed)
    n, r_s, dt = 9, 1.0, 0.05
    pads = np.column_stack([rng.uniform(0, 2.5, n), rng.uniform(0, 2.5, n), np.zeros(n)])
    plan = TakeoffPlan(pads, r_s=r_s, dt=dt)
    timeout = int(round(WAVE_TIMEOUT_S / dt))
    released, waited = plan.released.copy(), 0
    assert plan.n_waves > 2  # the layout is dense enough to test several waves
    for _ in range(20 * timeout):
        # each flying UAV hovers on its pad, a little above it, or far away, at random
        pos = pads.copy()
        pos[:, 2] = rng.choice([0.0, 0.5, 3.0], size=n, p=[0.2, 0.6, 0.2])
        gap = np.linalg.norm(pos[released][:, None] - pads[~released][None], axis=-1)
        clear = bool(gap.size == 0 or gap.min() >= r_s)
        now = plan.update(pos).copy()
        assert np.all(now[released])  # nobody is taken back
        new = now & ~released
        if new.any():
            assert clear or waited + 1 >= timeout
            assert len(set(plan.wave[new].tolist())) == 1  # one wave at a time, in order
            assert plan.wave[new][0] == plan.wave[released].max() + 1
            waited = 0
        else:
            assert now.all() or (not clear and waited + 1 < timeout)
            waited += 1
        released = now
    assert released.all()


def test_climbs_end_at_their_goal():
    pads = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [4.0, 0.0, 1.5]])  # the third pad is above the climb
    plan = TakeoffPlan(pads, r_s=1.0, dt=0.01, floor=0.0, climb_height=1.0)
    np.testing.assert_array_equal(plan.climbing, [True, False, False])  # UAV 2 waits for its wave
    assert plan.goal(None) == 1.0
    np.testing.assert_array_equal(plan.goal(np.array([2.0, 0.6, 2.0])), [1.0, 0.6, 1.0])
    pos = pads.copy()
    pos[0, 2] = 0.5  # climbing, 0.5 m from pad 2's climb column (x = 0.5, z 0 .. 1)
    plan.update(pos)
    np.testing.assert_array_equal(plan.climbing, [True, False, False])
    pos[0, 2] = 0.9991  # within 1 mm of its goal: the full law takes over; still beside pad 2's column
    plan.update(pos)
    np.testing.assert_array_equal(plan.climbing, [False, False, False])
    assert not plan.released[1] and not plan.done
    pos[0, 0] = -0.4  # 0.9 m from the column: still too close
    plan.update(pos)
    assert not plan.released[1]
    pos[0, 0], pos[0, 2] = 0.2, 2.05  # above the column's top by 1.05 m: clear, UAV 2 goes and climbs
    plan.update(pos)
    np.testing.assert_array_equal(plan.climbing, [False, True, False])
    assert not plan.done
    pos[1, 2] = 0.6
    plan.update(pos, target_z=np.array([2.0, 0.6, 2.0]))  # a target below the climb height ends it there
    assert not plan.climbing.any() and not plan.done and plan.handing_over[1]
    handover = int(np.ceil(HANDOVER_S / 0.01))  # the full law blended in, then take-off is over
    weights = []
    for _ in range(handover):
        plan.update(pos, target_z=np.array([2.0, 0.6, 2.0]))
        weights.append(plan.law_weight[1])
    assert np.all(np.diff(weights) > 0) and weights[-1] == 1.0 and plan.done and not plan.handing_over.any()
    late = TakeoffPlan(pads, r_s=1.0, dt=0.01, climb_height=1.0)
    late.release_all()
    assert late.released.all() and not late.climbing.any() and late.done


# --------------------------------------------------------------------------- the climb


def _controls():
    out = [DEPLOY.control, FLOCK.control]
    for kc1, u_max, r_d in ((1.0, 5.0, 3.0), (30.0, 5.0, 3.0), (10.0, 2.0, 4.0), (3.0, 12.0, 2.0)):
        out.append(dataclasses.replace(DEPLOY.control, kc1=kc1, u_max=u_max, r_d=r_d))
    return out


@pytest.mark.parametrize("control", _controls())
def test_climb_height_is_where_the_floors_term_is_half_the_budget(control):
    h = climb_height(control)
    assert control.r_s < h < surface_range(control)

    def floor_push(z):
        return wall_repulsion(np.array([[0.0, 0.0, z]]), np.zeros((1, 3)), BIG_ROOM, control)[0]

    at = floor_push(h)
    assert at[2] == pytest.approx(0.5 * control.u_max, rel=1e-9)
    np.testing.assert_array_equal(at[:2], 0.0)
    assert floor_push(h - 1e-3)[2] > 0.5 * control.u_max > floor_push(h + 1e-3)[2]


def test_climb_height_without_a_limit_or_a_spring():
    assert climb_height(dataclasses.replace(DEPLOY.control, kc1=0.0)) == DEPLOY.control.r_s
    assert climb_height(dataclasses.replace(DEPLOY.control, u_max=0.0)) == DEPLOY.control.r_s


@settings(max_examples=200, deadline=None)
@given(p=st.tuples(*[st.floats(-5, 5)] * 3), v=st.tuples(*[st.floats(-20, 20)] * 3), goal=st.floats(-1, 6),
       which=st.integers(0, 5))
def test_climb_reference_stays_within_u_max(p, v, goal, which):
    control = _controls()[which]
    u = climb_reference(np.array([p]), np.array([v]), np.array([goal]), control)
    assert np.linalg.norm(u[0]) <= control.u_max * (1 + 1e-12)
    # the horizontal part only damps: it never points along the horizontal velocity
    assert np.dot(u[0, :2], v[:2]) <= 0.0


def _climb(scenario, p0, v0, steps=1500):
    """A lone UAV flying `climb_reference` toward the climb height inside its envelope."""
    env = Envelope.of(scenario)
    goal = np.array([scenario.room.floor + climb_height(scenario.control)])
    p, v = np.array([p0], dtype=float), np.array([v0], dtype=float)
    ps, vs = [p[0]], [v[0]]
    for _ in range(steps):
        p, v, _ = fly(p, v, climb_reference(p, v, goal, scenario.control, scenario.dt), scenario.dt, env)
        ps.append(p[0])
        vs.append(v[0])
    return np.array(ps), np.array(vs), goal[0]


@pytest.mark.parametrize("scenario", [DEPLOY, FLOCK], ids=["deploy15", "flock6"])
def test_a_climb_from_rest_goes_straight_up_at_half_speed(scenario):
    ps, vs, goal = _climb(scenario, [1.0, 2.0, scenario.room.floor], [0.0, 0.0, 0.0])
    assert np.all(ps[:, :2] == [1.0, 2.0])  # no horizontal motion at all
    assert np.all(np.diff(ps[:, 2]) >= 0.0)  # only up
    assert np.all(vs[:, 2] <= 0.5 * scenario.control.v_max * (1 + 1e-12))
    assert ps[-1, 2] >= goal - 1e-3  # it gets there
    assert abs(vs[-1, 2]) < 1e-6  # and comes to rest


def test_a_climb_damps_horizontal_motion():
    ps, vs, _ = _climb(DEPLOY, [1.0, 2.0, 0.0], [1.2, -0.9, 0.0], steps=400)
    speed = np.linalg.norm(vs[:, :2], axis=1)
    assert np.all(np.diff(speed) <= 1e-12) and speed[-1] < 0.01 * speed[0]


@pytest.mark.parametrize("scenario", [DEPLOY, FLOCK], ids=["deploy15", "flock6"])
def test_a_climb_arrives_at_rest(scenario):
    ps, vs, goal = _climb(scenario, [1.0, 2.0, scenario.room.floor], [0.0, 0.0, 0.0])
    k = int(np.argmax(ps[:, 2] >= goal - 1e-3))  # where TakeoffPlan hands it to the full law
    # 1 mm short of the goal the braking profile itself is at sqrt(u_max * 1 mm): at most twice that
    assert vs[k, 2] <= 2.0 * np.sqrt(scenario.control.u_max * 1e-3)
    assert ps[:, 2].max() - goal <= 0.01 * goal  # no overshoot worth the name


# --------------------------------------------------------------------------- closed loop


LAYOUTS = {
    # three pads 0.5-0.6 m apart 1 m (r_s) from wall x-, a pair 0.4 m apart 1 m from wall y-, one alone
    "walls_at_r_s": ((-1.0, 5.0, 0.0), (-1.0, 5.6, 0.0), (-0.5, 5.3, 0.0), (6.0, -1.0, 0.0), (6.4, -1.0, 0.0),
                     (10.0, 10.0, 0.0)),
    # two pads 0.58 m apart, one 0.5 m (r_s / 2) from wall x-
    "wall_inside_r_s": ((-1.5, 5.6, 0.0), (-1.0, 5.3, 0.0)),
    # three pads 0.3 m apart in the middle of the room
    "cluster": ((8.0, 6.0, 0.0), (8.3, 6.0, 0.0), (8.15, 6.3, 0.0)),
}


@functools.cache
def _closed_loop(layout: str):
    pads = LAYOUTS[layout]
    sc = dataclasses.replace(DEPLOY, n_uavs=len(pads), start=sm.Start(kind="explicit", positions=pads),
                             duration_s=10.0, lloyd=dataclasses.replace(DEPLOY.lloyd, samples=500, iterations=30))
    sc = sm.from_dict(sm.to_dict(sc), source=layout)  # validated like a scenario file
    core = CloudCore(sc)
    ps, us, held = [core.twin.p.copy()], [], []
    for k in range(sc.steps):
        out = core.step(k)
        held.append(core.takeoff.climbing | ~core.takeoff.released)  # what step k flew: climb or pad
        us.append(out.u)
        ps.append(core.twin.p.copy())
    return sc, core, np.array(ps), np.array(us), np.array(held)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_take_off_from_close_pads(layout):
    sc, core, ps, us, held = _closed_loop(layout)
    pads = sc.start_positions()
    assert core.takeoff.n_waves > 1 and core.takeoff.done
    assert held.any(axis=0).all()  # every UAV was held or climbed
    # on its pad or climbing, a UAV does not move horizontally
    for i in range(sc.n_uavs):
        steps = np.flatnonzero(held[:, i])
        assert np.all(ps[steps + 1, i, :2] == pads[i, :2])
    # none back on the floor after it left it
    left = np.maximum.accumulate(ps[:, :, 2] > sc.room.floor, axis=0)
    assert not np.any(left & (ps[:, :, 2] <= sc.room.floor))
    assert np.all(np.linalg.norm(us, axis=-1) <= sc.control.u_max * (1 + 1e-12))
    report = safety_events(sc, ps, sc.dt, min_separation_series(ps))
    assert report["pad_pairs_below_r_s"] >= 1 and report["takeoff_end_s"] is not None
    assert report["safety_violations"] == 0
    assert report["min_separation_after_takeoff_m"] >= sc.control.r_s
    assert not [e for e in report["violations"] if e["kind"] == "floor"]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_take_off_from_close_pads_stays_in_the_room(layout):
    sc, _, ps, _, _ = _closed_loop(layout)
    report = safety_events(sc, ps, sc.dt, min_separation_series(ps))
    assert report["surface_violations"] == 0, report["violations"]
    assert report["min_wall_clearance_m"] > 0 and report["min_ceiling_clearance_m"] > 0
