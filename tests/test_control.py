"""Control law (eq. 6-10, Table 2) and closed-loop safety of both built-in scenarios (twin only)."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloud_service.control import (
    GAP_FLOOR_FRACTION,
    collision_avoidance,
    control_law,
    detect_obstacles,
    formation_control,
    min_pair_distance,
    obstacle_clearance,
    obstacle_waypoints,
    prioritised,
    saturate,
)
from cloud_service.formation import FormationPlan
from common.dynamics import integrate
from common.envelope import Envelope, fly
from common.scenario import Obstacle, load_builtin

FLOCK = load_builtin("flock6")
CTRL = FLOCK.control  # r_d 1.5, r_s 0.5, kc1 3, kc2 1, fov 60


def _reference_collision(p, v, r_s, r_d, kc1, kc2, profile):
    """Eq. 8-9 with an explicit double loop (the slow, obvious reading)."""
    n = len(p)
    u = np.zeros((n, 3))
    floor = GAP_FLOOR_FRACTION * (r_d - r_s)
    for i in range(n):
        for j in range(n):
            p_ij = p[j] - p[i]
            d = np.linalg.norm(p_ij)
            if i == j or d >= r_d:
                continue
            mag = kc1 / max(d - r_s, floor) ** 2 - (kc1 / (r_d - r_s) ** 2 if profile == "shifted" else 0.0)
            u[i] += -mag * p_ij / d + kc2 * (v[j] - v[i])
    return u


def test_formation_control_is_eq7_with_kv():
    rng = np.random.default_rng(0)
    p, v, c = rng.normal(size=(3, 4, 3))
    v_ref = np.array([0.3, 0.0, 0.0])
    kp, kv = (1.0, 2.0, 3.0), (2.0, 2.0, 3.5)
    u = formation_control(p, v, c, v_ref, kp, kv)
    assert np.allclose(u, -np.array(kp) * (p - c) - np.array(kv) * (v - v_ref))
    assert np.allclose(formation_control(c, np.tile(v_ref, (4, 1)), c, v_ref, kp, kv), 0.0)


@pytest.mark.parametrize("profile", ["literal", "shifted"])
def test_eq8_9_two_uavs_direction_and_magnitude(profile):
    r_s, r_d, kc1, kc2 = 0.5, 1.5, 3.0, 1.0
    d = 1.0
    p = np.array([[0.0, 0.0, 5.0], [d, 0.0, 5.0]])
    v = np.zeros((2, 3))
    u = collision_avoidance(p, v, r_s, r_d, kc1, kc2, profile)
    mag = kc1 / (d - r_s) ** 2 - (kc1 / (r_d - r_s) ** 2 if profile == "shifted" else 0.0)
    assert np.allclose(u[0], [-mag, 0, 0])  # pushed away from the neighbour, along -p_ij
    assert np.allclose(u[1], [mag, 0, 0])
    assert mag == pytest.approx(12.0 if profile == "literal" else 9.0)
    # the kc2 term: v_ij = v_j - v_i pulls i towards its neighbour's velocity
    v2 = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    u2 = collision_avoidance(p, v2, r_s, r_d, kc1, kc2, profile)
    assert np.allclose(u2 - u, [[0, kc2, 0], [0, -kc2, 0]])
    # N_i is strict (eq. 6): nothing at or beyond r_d
    for far in (r_d, r_d + 0.01):
        q = np.array([[0.0, 0.0, 0.0], [far, 0.0, 0.0]])
        assert np.all(collision_avoidance(q, v2, r_s, r_d, kc1, kc2, profile) == 0.0)


def test_shifted_is_continuous_and_literal_jumps_at_r_d():
    r_s, r_d, kc1 = 0.5, 1.5, 3.0
    v = np.zeros((2, 3))
    inside = np.array([[0.0, 0.0, 0.0], [r_d - 1e-9, 0.0, 0.0]])
    lit = collision_avoidance(inside, v, r_s, r_d, kc1, 1.0, "literal")
    sh = collision_avoidance(inside, v, r_s, r_d, kc1, 1.0, "shifted")
    assert abs(lit[0, 0]) == pytest.approx(kc1 / (r_d - r_s) ** 2, rel=1e-6)
    assert abs(sh[0, 0]) < 1e-6


@settings(max_examples=60, deadline=None)
@given(d=st.floats(0.0, 1.49), e=st.floats(0.0, 0.5))
def test_singularity_guard_is_finite_and_monotone(d, e):
    """At and inside r_s the guarded repulsion stays finite, maximal, and never decreases as UAVs close."""
    def push(dist):
        p = np.array([[0.0, 0.0, 0.0], [dist, 0.0, 0.0]])
        return -collision_avoidance(p, np.zeros((2, 3)), 0.5, 1.5, 3.0, 1.0, "literal")[0, 0]
    near, nearer = push(d), push(max(d - e, 0.0))
    assert np.isfinite(near) and near > 0
    assert nearer >= near - 1e-9
    assert near <= 3.0 / (GAP_FLOOR_FRACTION * 1.0) ** 2 + 1e-9


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(2, 12), profile=st.sampled_from(["literal", "shifted"]))
def test_vectorised_collision_matches_double_loop(seed, n, profile):
    rng = np.random.default_rng(seed)
    p = rng.random((n, 3)) * 3.0
    v = rng.normal(size=(n, 3))
    p0, v0 = p.copy(), v.copy()
    u = collision_avoidance(p, v, 0.5, 1.5, 3.0, 1.0, profile)
    assert np.allclose(u, _reference_collision(p, v, 0.5, 1.5, 3.0, 1.0, profile))
    assert np.allclose(u.sum(axis=0), 0.0, atol=1e-8)  # action = reaction
    assert np.array_equal(p, p0) and np.array_equal(v, v0)  # pure


def test_detection_respects_range_and_fov():
    obs = (Obstacle((0.0, 0.0, 5.0), 0.3),)
    r_d, fov = 1.5, 60.0
    v = np.array([[1.0, 0.0, 0.0]])

    def seen(dist, angle_deg):
        a = math.radians(angle_deg)
        p = np.array([[-dist * math.cos(a), -dist * math.sin(a), 5.0]])  # obstacle at angle a off v
        return bool(detect_obstacles(p, v, obs, r_d, fov)[0, 0])

    assert seen(1.0, 0.0) and seen(1.79, 0.0) and seen(1.0, 59.0) and seen(1.0, -59.0)
    assert not seen(1.81, 0.0)  # beyond radius + r_d
    assert not seen(1.0, 61.0) and not seen(1.0, 120.0) and not seen(1.0, 180.0)  # outside the FOV
    # the FOV is a cone in 3D: the same angle upwards counts too
    p_up = np.array([[-math.cos(math.radians(50)), 0.0, 5.0 - math.sin(math.radians(50))]])
    assert detect_obstacles(p_up, v, obs, r_d, fov)[0, 0]
    # a hovering UAV detects nothing by velocity
    assert not detect_obstacles(np.array([[-1.0, 0.0, 5.0]]), np.zeros((1, 3)), obs, r_d, fov).any()


def test_waypoint_moves_back_and_away_until_undetected():
    obs = (Obstacle((2.0, 0.0, 5.0), 0.3),)
    p = np.array([[1.0, 0.2, 5.0], [1.0, -0.2, 5.0], [1.0, 0.0, 5.0], [-5.0, 0.0, 5.0]])
    v = np.tile([0.3, 0.0, 0.0], (4, 1))
    targets = p + [3.0, 0.0, 0.0]
    p0, t0 = p.copy(), targets.copy()
    out, det = obstacle_waypoints(p, v, targets, obs, CTRL)
    assert det.tolist() == [True, True, True, False]
    assert np.array_equal(out[3], targets[3])  # far UAV keeps its formation target
    assert np.all(out[:3, 0] < p[:3, 0])  # backwards along the flight direction
    assert out[0, 1] > p[0, 1] and out[1, 1] < p[1, 1]  # sideways, away from the obstacle's side
    assert out[2, 1] < p[2, 1]  # exactly in line: Table 2's ELSE branch (to the right of +x)
    assert np.all(out[:3, 2] == 5.0)  # z kept
    # displacements are whole steps of obstacle_step_m on each horizontal axis
    steps = np.abs(out[:3, :2] - p[:3, :2]) / CTRL.obstacle_step_m
    assert np.allclose(steps, np.round(steps)) and np.allclose(steps[:, 0], steps[:, 1])
    # the waypoint no longer detects the obstacle, one step less still does
    assert not detect_obstacles(out[:3], v[:3], obs, CTRL.r_d, CTRL.fov_deg).any()
    back = out[:3] - np.sign(out[:3] - p[:3]) * [CTRL.obstacle_step_m, CTRL.obstacle_step_m, 0.0]
    assert detect_obstacles(back, v[:3], obs, CTRL.r_d, CTRL.fov_deg).all()
    assert np.array_equal(p, p0) and np.array_equal(targets, t0)


def test_no_obstacles_no_change():
    p = np.zeros((2, 3))
    out, det = obstacle_waypoints(p, np.ones((2, 3)), p + 1, (), CTRL)
    assert np.array_equal(out, p + 1) and not det.any()
    assert obstacle_clearance(p, ()) == math.inf


def test_control_law_is_eq10_without_a_limit_and_saturates_with_one():
    rng = np.random.default_rng(1)
    p = rng.random((10, 3)) * 2
    v = rng.normal(size=(10, 3))
    tg = p + rng.normal(size=(10, 3)) * 5
    unlimited = dataclasses.replace(CTRL, u_max=0.0)
    free = control_law(p, v, tg, np.zeros(3), unlimited, ())
    expect = formation_control(p, v, tg, np.zeros(3), CTRL.kp, CTRL.kv) + collision_avoidance(
        p, v, CTRL.r_s, CTRL.r_d, CTRL.kc1, CTRL.kc2, CTRL.collision_profile)
    assert np.allclose(free, expect)  # eq. 10
    capped = control_law(p, v, tg, np.zeros(3), dataclasses.replace(CTRL, u_max=2.0), ())
    norms = np.linalg.norm(capped, axis=1)
    assert norms.max() <= 2.0 + 1e-12 and np.linalg.norm(free, axis=1).max() > 2.0
    keep = np.linalg.norm(free, axis=1) <= 2.0
    assert np.allclose(capped[keep], free[keep])


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.1, 20.0))
def test_saturation_gives_the_safety_terms_priority(seed, u_max):
    rng = np.random.default_rng(seed)
    pairs, surf, form = rng.normal(0.0, 10.0, (3, 8, 3)) * rng.uniform(0.01, 1.0, (3, 8, 1))
    form[0] = -2.0 * pairs[0]  # a formation pull straight against the pairs' term
    surf[0] = 0.0
    u = prioritised(pairs, surf, form, u_max)
    norms = np.linalg.norm(u, axis=1)
    assert (norms <= u_max * (1 + 1e-12)).all()
    quiet = (np.linalg.norm(pairs, axis=1) <= u_max / 2) & (np.linalg.norm(surf, axis=1) <= u_max / 2)
    fits = quiet & (np.linalg.norm(pairs + surf + form, axis=1) <= u_max)
    assert np.allclose(u[fits], (pairs + surf + form)[fits])  # eq. 10 where the envelope allows it
    # a pairs' term at the limit, alone: the UAV gets it in full, the formation only across it
    at_limit = (np.linalg.norm(pairs, axis=1) >= u_max) & ~np.any(surf, axis=1)
    s = saturate(pairs, u_max)[at_limit]
    hat = s / np.linalg.norm(s, axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", u[at_limit], hat) >= u_max * (1 - 1e-9)).all()
    # squeezed: both terms at the limit, opposite: neither pushes the UAV into the other's side
    squeezed = prioritised(np.array([[3 * u_max, 0.0, 0.0]]), np.array([[-3 * u_max, 0.0, 0.0]]),
                           np.array([[10 * u_max, 0.0, 0.0]]), u_max)
    assert np.allclose(squeezed, 0.0)


def test_priority_is_continuous():
    """No jump for the edges' networks to chase: along a path through the saturation boundary
    (the terms scaled by t), the largest change between neighbouring samples shrinks as the
    sampling gets finer (a jump would stay; the share's square root at a tangent shrinks too)."""
    rng = np.random.default_rng(3)
    u_max = 5.0

    def largest_step(pairs, surf, form, n):
        us = np.array([prioritised(t * pairs, t * surf, t * form, u_max)[0] for t in np.linspace(0.0, 4.0, n)])
        return float(np.linalg.norm(np.diff(us, axis=0), axis=1).max())

    for _ in range(40):
        terms = rng.normal(0.0, 3.0, (3, 1, 3))
        coarse, fine = largest_step(*terms, 1001), largest_step(*terms, 16001)
        assert fine <= 0.6 * coarse or fine < 1e-3, (coarse, fine)


def test_metrics():
    p = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert min_pair_distance(p) == pytest.approx(1.0)
    assert min_pair_distance(p[:1]) == math.inf
    obs = (Obstacle((0.0, 0.0, 2.0), 0.5), Obstacle((10.0, 0.0, 0.0), 1.0))
    assert obstacle_clearance(p, obs) == pytest.approx(1.5)


@pytest.mark.parametrize("y0", [0.0, 0.1])
def test_single_uav_passes_an_obstacle_head_on(y0):
    """No local minimum in front of an obstacle on the straight line to the target (flown inside
    the envelope: at v_max the UAV stops within the safety terms' range)."""
    obs = (Obstacle((5.0, 0.0, 5.0), 0.3),)
    p, v = np.array([[0.0, y0, 5.0]]), np.zeros((1, 3))
    target = np.array([[10.0, 0.0, 5.0]])
    clearance = math.inf
    env = Envelope(CTRL.u_max, CTRL.v_max)
    for _ in range(3000):
        p, v, _ = fly(p, v, control_law(p, v, target, np.zeros(3), CTRL, obs), 0.01, env)
        clearance = min(clearance, obstacle_clearance(p, obs))
    assert clearance >= CTRL.r_s
    assert np.linalg.norm(p - target) < 0.05


def _closed_loop(name: str) -> dict:
    sc = load_builtin(name)
    plan = FormationPlan.build(sc)
    p, v = sc.start_positions(), np.zeros((sc.n_uavs, 3))
    sep, clr, u_abs = math.inf, math.inf, 0.0
    detected = np.zeros(sc.n_uavs, dtype=int)
    lanes = None
    for k in range(sc.steps):
        t = k * sc.dt
        if lanes is None and t >= sc.flock.start_s:
            lanes = p.copy()
        targets = plan.targets(t)
        u = control_law(p, v, targets, plan.velocity(t), sc.control, sc.obstacles)
        detected += obstacle_waypoints(p, v, targets, sc.obstacles, sc.control)[1]
        u_abs = max(u_abs, float(np.linalg.norm(u, axis=1).max()))
        p, v = integrate(p, v, u, sc.dt)
        sep = min(sep, min_pair_distance(p))
        clr = min(clr, obstacle_clearance(p, sc.obstacles))
    err = float(np.linalg.norm(p - plan.targets(sc.steps * sc.dt), axis=1).mean())
    return dict(sc=sc, sep=sep, clr=clr, err=err, u_max=u_abs, detected=detected, lanes=lanes)


@pytest.fixture(scope="module")
def flock_run():
    return _closed_loop("flock6")


def test_flock6_closed_loop_is_safe_and_reforms(flock_run):
    r = flock_run
    sc = r["sc"]
    assert r["sep"] >= sc.control.r_s  # measured 1.37 m
    assert r["clr"] >= sc.control.r_s  # measured 0.96 m (> 0 is the hard requirement)
    assert r["err"] < 0.35  # measured 0.24 m: eq. 9 keeps CVT neighbours (~1.2 m) near r_d = 1.5
    assert r["u_max"] < 50.0


def test_flock6_obstacles_lie_on_the_paths_of_uavs_2_and_4(flock_run):
    """Each obstacle is on exactly one UAV's straight +x lane (lateral offset < radius)."""
    r = flock_run
    lanes = r["lanes"]  # closed-loop positions when the flock starts moving
    on_path = set()
    for ob in r["sc"].obstacles:
        assert ob.center[0] > lanes[:, 0].max() + ob.radius + r["sc"].control.r_d  # downstream
        offset = np.hypot(lanes[:, 1] - ob.center[1], lanes[:, 2] - ob.center[2])
        hits = np.flatnonzero(offset < ob.radius) + 1
        assert len(hits) == 1
        on_path.add(int(hits[0]))
    assert on_path == {2, 4}
    assert r["detected"][1] > 0 and r["detected"][3] > 0


def test_deploy15_closed_loop_is_safe_and_deploys():
    r = _closed_loop("deploy15")
    sc = r["sc"]
    assert r["sep"] >= sc.control.r_s  # measured 2.12 m
    assert r["clr"] == math.inf
    assert r["err"] < 0.1  # measured 0.072 m, all of it the slow z climb (Kv_z = 3.5, paper)


def test_flock6_literal_profile_is_also_safe():
    sc = load_builtin("flock6")
    sc = dataclasses.replace(sc, control=dataclasses.replace(sc.control, collision_profile="literal"),
                             duration_s=12.0)
    plan = FormationPlan.build(sc)
    p, v = sc.start_positions(), np.zeros((6, 3))
    for k in range(sc.steps):
        t = k * sc.dt
        p, v = integrate(p, v, control_law(p, v, plan.targets(t), plan.velocity(t), sc.control, ()), sc.dt)
        assert min_pair_distance(p) >= sc.control.r_s


def test_control_law_scales_to_1000_uavs():
    rng = np.random.default_rng(0)
    n = 1000
    p = np.c_[rng.random((n, 2)) * 50.0, np.full(n, 5.0)]
    v = rng.normal(0.0, 0.3, (n, 3))
    tg = p + rng.normal(0.0, 0.5, (n, 3))
    control_law(p, v, tg, np.zeros(3), CTRL, FLOCK.obstacles)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        control_law(p, v, tg, np.zeros(3), CTRL, FLOCK.obstacles)
        times.append(time.perf_counter() - t0)
    assert min(times) < 0.010  # measured ~1 ms
