"""common.envelope: |u| <= u_max, |v| <= v_max after the step, never below the floor, for any
command; the one-UAV and fleet forms give the same bits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.envelope import Envelope, fly, fly_one, ground, limit, limit_one
from common.scenario import load_builtin

ENV = Envelope(u_max=5.0, v_max=2.0, floor=0.0)
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
TOL = 1e-12  # relative rounding allowed on a limit

# commands of every size, from tiny to forged (|u| up to 1e300: its square overflows)
big = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)
small = st.floats(-50.0, 50.0, allow_nan=False)
comp = st.one_of(big, small, st.sampled_from([0.0, -0.0, 5.0, -5.0]))
vec = st.tuples(comp, comp, comp)
# velocities inside the envelope (|v| <= v_max) and beyond it (a re-anchored, too fast state)
vel = st.tuples(*[st.floats(-2.0, 2.0)] * 3)
fast_vel = st.tuples(*[st.floats(-30.0, 30.0)] * 3)
dts = st.sampled_from([0.001, 0.01, 0.02, 0.05, 0.1])
envs = st.builds(Envelope, u_max=st.floats(0.5, 20.0), v_max=st.floats(0.2, 10.0), floor=st.floats(-2.0, 2.0))


def _norm(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.atleast_2d(x), axis=-1)


def _inside(v: tuple, env: Envelope) -> np.ndarray:
    v = np.array(v)
    n = float(np.linalg.norm(v))
    return v if n <= env.v_max else v * (env.v_max / n)


@settings(max_examples=150, deadline=None)
@given(u=vec, v=vel, dt=dts, env=envs)
def test_limit_keeps_u_and_the_next_velocity_inside(u, v, dt, env):
    u, v = np.array(u), _inside(v, env)
    for flown in (limit_one(u, v, dt, env), limit(u[None], v[None], dt, env)[0]):
        assert np.all(np.isfinite(flown))
        assert _norm(flown)[0] <= env.u_max * (1 + TOL)
        assert _norm(v + dt * flown)[0] <= env.v_max * (1 + TOL)


@settings(max_examples=200, deadline=None)
@given(u=vec, v=fast_vel, dt=dts, env=envs)
def test_a_too_fast_uav_brakes_at_most_u_max_and_never_speeds_up(u, v, dt, env):
    u, v = np.array(u), np.array(v)
    speed = float(np.linalg.norm(v))
    flown = limit_one(u, v, dt, env)
    assert _norm(flown)[0] <= env.u_max * (1 + TOL)
    after = float(np.linalg.norm(v + dt * flown))
    assert after <= max(speed, env.v_max) * (1 + TOL) + 1e-12
    if speed > env.v_max:
        assert after < speed or speed == 0.0


def test_hand_computed_limits():
    dt = 0.01
    # a plain command inside both limits is flown as is
    np.testing.assert_array_equal(limit_one(np.array([3.0, 0.0, 4.0]), np.zeros(3), dt, ENV), [3.0, 0.0, 4.0])
    # too strong: scaled along its direction to u_max
    np.testing.assert_allclose(limit_one(np.array([30.0, 0.0, 40.0]), np.zeros(3), dt, ENV), [3.0, 0.0, 4.0])
    # at v_max, pushing on: the step would end faster, so the velocity is held at v_max
    np.testing.assert_allclose(limit_one(np.array([5.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]), dt, ENV), 0.0,
                               atol=1e-9)
    # at v_max, pushing sideways: the new velocity is projected on the ball, |v| stays v_max
    flown = limit_one(np.array([0.0, 5.0, 0.0]), np.array([2.0, 0.0, 0.0]), dt, ENV)
    assert np.linalg.norm(np.array([2.0, 0.0, 0.0]) + dt * flown) == pytest.approx(2.0, abs=1e-12)
    assert flown[1] > 0 and flown[0] < 0
    # 3 m/s with v_max 2: brakes at exactly u_max whatever it is commanded (here a forged push on)
    for u in ([0.0, 0.0, 0.0], [1e6, 0.0, 0.0], [-1.0, 0.0, 0.0]):
        np.testing.assert_allclose(limit_one(np.array(u), np.array([3.0, 0.0, 0.0]), dt, ENV), [-5.0, 0.0, 0.0])


def test_a_huge_command_keeps_its_direction():
    flown = limit_one(np.array([1e200, 0.0, 0.0]), np.zeros(3), 0.01, ENV)
    np.testing.assert_allclose(flown, [ENV.u_max, 0.0, 0.0])


def test_a_non_finite_command_is_flown_finite():
    for u in ([math.inf, 0.0, 0.0], [math.nan, 1.0, 0.0]):
        flown = limit_one(np.array(u), np.zeros(3), 0.01, ENV)
        assert np.all(np.isfinite(flown)) and np.linalg.norm(flown) <= ENV.u_max


@st.composite
def fleets(draw):
    n = draw(st.integers(1, 6))
    env = draw(envs)
    p = np.array(draw(st.lists(st.tuples(*[st.floats(-10.0, 10.0)] * 3), min_size=n, max_size=n)))
    p[:, 2] = np.maximum(p[:, 2], env.floor)
    v = np.array(draw(st.lists(st.one_of(vel, fast_vel), min_size=n, max_size=n)))
    u = np.array(draw(st.lists(vec, min_size=n, max_size=n)))
    return p, v, u, draw(dts), env


@settings(max_examples=100, deadline=None)
@given(case=fleets())
def test_fly_and_fly_one_give_the_same_bits(case):
    p, v, u, dt, env = case
    fp, fv, fu = fly(p, v, u, dt, env)
    for i in range(len(p)):
        op, ov, ou = fly_one(p[i].copy(), v[i].copy(), u[i].copy(), dt, env)
        assert op.tobytes() == fp[i].tobytes()
        assert ov.tobytes() == fv[i].tobytes()
        assert ou.tobytes() == fu[i].tobytes()


@settings(max_examples=100, deadline=None)
@given(case=fleets())
def test_fly_never_ends_below_the_floor(case):
    p, v, u, dt, env = case
    p2, v2, flown = fly(p, v, u, dt, env)
    assert np.all(p2[:, 2] >= env.floor)
    on_floor = p2[:, 2] == env.floor
    assert np.all(v2[on_floor, 2] >= 0.0)
    assert np.all(_norm(flown) <= env.u_max * (1 + TOL))


def test_pressed_into_the_floor_for_many_steps():
    """A UAV driven down hard lands on the floor and stays there with no downward velocity."""
    env = Envelope(u_max=5.0, v_max=2.0, floor=0.5)
    p, v = np.array([0.0, 0.0, 1.0]), np.array([0.3, 0.0, -2.0])
    for _ in range(200):
        p, v, flown = fly_one(p, v, np.array([0.0, 0.0, -1e9]), 0.01, env)
        assert p[2] >= env.floor and np.linalg.norm(flown) <= env.u_max * (1 + TOL)
        assert np.linalg.norm(v) <= env.v_max * (1 + TOL)
    assert p[2] == env.floor and v[2] == 0.0


def test_ground_puts_a_uav_back_on_the_floor():
    p = np.array([[0.0, 0.0, -0.2], [1.0, 1.0, 0.3], [2.0, 2.0, -0.1]])
    v = np.array([[1.0, 0.0, -3.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.5]])
    gp, gv = ground(p, v, 0.0)
    np.testing.assert_array_equal(gp, [[0.0, 0.0, 0.0], [1.0, 1.0, 0.3], [2.0, 2.0, 0.0]])
    np.testing.assert_array_equal(gv, [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.5]])
    assert p[0, 2] == -0.2 and v[0, 2] == -3.0  # inputs untouched
    above, down = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
    same_p, same_v = ground(above, down, 0.0)
    assert same_p is above and same_v is down  # nothing to do: the same arrays back
    on, up = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    same_p, same_v = ground(on, up, 0.0)
    assert same_p is on and same_v is up
    one_p, one_v = ground(np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, -1.0]), 0.0)
    np.testing.assert_array_equal(one_p, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(one_v, [0.0, 0.0, 0.0])


def test_a_step_ending_exactly_on_the_floor_keeps_no_downward_velocity():
    """0.01 m above the floor at 1 m/s down: the step ends exactly on it (0.01 - 0.01 * 1 == 0)."""
    env = Envelope(u_max=5.0, v_max=2.0, floor=0.0)
    for step in (lambda p, v: fly_one(p, v, np.zeros(3), 0.01, env),
                 lambda p, v: tuple(x[0] for x in fly(p[None], v[None], np.zeros((1, 3)), 0.01, env))):
        p, v, _ = step(np.array([0.0, 0.0, 0.01]), np.array([0.0, 0.0, -1.0]))
        assert p[2] == 0.0 and v[2] == 0.0


def test_envelope_of_a_scenario():
    sc = load_builtin("flock6")
    assert Envelope.of(sc) == Envelope(u_max=sc.control.u_max, v_max=sc.control.v_max, floor=sc.room.floor)
