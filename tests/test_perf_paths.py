"""Fast paths against their plain forms (correctness only; no timing is asserted)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from cloud_service import control as C
from common.scenario import Obstacle, load_builtin

FLOCK = load_builtin("flock6")
CTRL = FLOCK.control


def _pairs_bruteforce(p: np.ndarray, r_d: float) -> set[tuple[int, int]]:
    n = len(p)
    return {(i, j) for i in range(n) for j in range(i + 1, n) if np.linalg.norm(p[j] - p[i]) < r_d}


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(2, 80), spread=st.floats(0.5, 6.0))
def test_dense_and_tree_pairs_are_identical(seed, n, spread):
    rng = np.random.default_rng(seed)
    p = rng.random((n, 3)) * spread
    dense = C.neighbour_pairs(p, 1.5, "dense")
    tree = C.neighbour_pairs(p, 1.5, "tree")
    for a, b in zip(dense, tree, strict=True):
        assert a.shape == b.shape and np.array_equal(a, b)
    i, j = dense[0], dense[1]
    assert set(zip(i.tolist(), j.tolist(), strict=True)) == _pairs_bruteforce(p, 1.5)
    assert np.all(np.diff(i * n + j) > 0)  # lexicographic order


def test_pairs_on_the_r_d_boundary_agree():
    """Pairs at exactly r_d (eq. 6 is strict) and one ulp inside: both paths decide alike."""
    r_d = 1.5
    p = np.array([[0.0, 0.0, 0.0], [r_d, 0.0, 0.0], [0.0, np.nextafter(r_d, 0.0), 0.0], [0.0, 0.0, 3.0]])
    dense = C.neighbour_pairs(p, r_d, "dense")
    tree = C.neighbour_pairs(p, r_d, "tree")
    assert list(zip(dense[0].tolist(), dense[1].tolist(), strict=True)) == [(0, 2)]
    for a, b in zip(dense, tree, strict=True):
        assert np.array_equal(a, b)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(2, 70), profile=st.sampled_from(["literal", "shifted"]))
def test_collision_dense_and_tree_bit_identical(seed, n, profile):
    rng = np.random.default_rng(seed)
    p = rng.random((n, 3)) * 4.0
    p[1] = p[0]  # a coincident pair (pushed apart along +x)
    v = rng.normal(size=(n, 3))
    a = C.collision_avoidance(p, v, 0.5, 1.5, 3.0, 1.0, profile, method="dense")
    b = C.collision_avoidance(p, v, 0.5, 1.5, 3.0, 1.0, profile, method="tree")
    assert np.array_equal(a, b)
    assert np.all(np.isfinite(a))


def test_auto_switches_at_dense_max():
    rng = np.random.default_rng(3)
    for n in (C.DENSE_MAX_N, C.DENSE_MAX_N + 1):
        p = rng.random((n, 3)) * 8.0
        v = rng.normal(size=(n, 3))
        auto = C.collision_avoidance(p, v, 0.5, 1.5, 3.0, 1.0, "shifted")
        assert np.array_equal(auto, C.collision_avoidance(p, v, 0.5, 1.5, 3.0, 1.0, "shifted", method="tree"))


def _plain_control_law(p, v, targets, v_ref, control, obstacles):
    """Eq. 10 composed from the public pieces, without the skip of far obstacles: the formation
    term toward Table 2's waypoints, the safety terms, saturated with the safety terms first."""
    use, _ = C.obstacle_waypoints(p, v, targets, obstacles, control)
    form = C.formation_control(p, v, use, v_ref, control.kp, control.kv)
    pairs = C.collision_avoidance(p, v, control.r_s, control.r_d, control.kc1, control.kc2,
                                  control.collision_profile, method="tree")
    surf = np.zeros_like(pairs)
    if obstacles and control.obstacle_repulsion:
        surf = surf + C.obstacle_repulsion(p, v, obstacles, control)
    return C.prioritised(pairs, surf, form, control.u_max)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(1, 12), near=st.booleans())
def test_control_law_equals_its_plain_composition(seed, n, near):
    """The fused control_law (dense pairs, shared obstacle distances, far-obstacle skip) is
    bit-identical to composing the public functions with the k-d tree path."""
    rng = np.random.default_rng(seed)
    centre = np.array(FLOCK.obstacles[0].center) if near else np.array([0.0, 0.0, 5.0])
    p = centre + rng.normal(0.0, 1.2, (n, 3))
    v = rng.normal(0.0, 0.5, (n, 3))
    v[0] = 0.0  # a hovering UAV looks along its target direction
    targets = p + rng.normal(0.0, 1.0, (n, 3))
    v_ref = np.array([0.3, 0.0, 0.0])
    fast = C.control_law(p, v, targets, v_ref, CTRL, FLOCK.obstacles)
    assert np.array_equal(fast, _plain_control_law(p, v, targets, v_ref, CTRL, FLOCK.obstacles))


def test_control_law_scaled_fleet_matches_plain():
    rng = np.random.default_rng(9)
    n = 300
    p = np.c_[rng.random((n, 2)) * 40.0, np.full(n, 5.0)]
    v = rng.normal(0.0, 0.3, (n, 3))
    tg = p + rng.normal(0.0, 0.5, (n, 3))
    assert np.array_equal(C.control_law(p, v, tg, np.zeros(3), CTRL, FLOCK.obstacles),
                          _plain_control_law(p, v, tg, np.zeros(3), CTRL, FLOCK.obstacles))


@pytest.mark.parametrize("n", [2, 5, 16, 17, 40, 41, 200])
def test_min_pair_distance_paths(n):
    rng = np.random.default_rng(n)
    p = rng.random((n, 3)) * 10.0
    d, _ = cKDTree(p).query(p, k=2)
    assert C.min_pair_distance(p) == pytest.approx(float(d[:, 1].min()), rel=1e-12)


def _random_case(rng: np.random.Generator, n: int):
    """UAVs around several obstacles: some inside detection/safety range or inside an obstacle,
    a coincident pair, hovering and barely moving UAVs (|v| <= MIN_SPEED), targets all around."""
    k = int(rng.integers(1, 5))
    centres = rng.normal(0.0, 1.5, (k, 3)) + [0.0, 0.0, 5.0]
    obstacles = tuple(Obstacle(tuple(c.tolist()), float(r)) for c, r in zip(centres, rng.uniform(0.1, 0.6, k),
                                                                           strict=True))
    p = centres[rng.integers(0, k, n)] + rng.normal(0.0, 1.0, (n, 3)) * rng.uniform(0.2, 1.5)
    if n >= 3:
        p[2] = p[1]  # coincident UAVs
    if n >= 4:
        p[3] = centres[0]  # at an obstacle's centre
    v = rng.normal(0.0, 0.6, (n, 3))
    v[0] = 0.0  # hovering: looks along its target direction
    if n >= 2:
        v[1] = rng.normal(size=3) * (C.MIN_SPEED / 4.0)  # slow, not zero
    if n >= 5:
        v[4, 2] = 0.0  # purely horizontal flight
    targets = p + rng.normal(0.0, 1.0, (n, 3))
    if n >= 6:
        targets[5] = p[5]  # hovering on its target would look nowhere
        v[5] = 0.0
    return p, v, targets, obstacles


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, C.SCALAR_MAX_N), profile=st.sampled_from(["literal", "shifted"]),
       repulsion=st.booleans(), per_uav_vref=st.booleans())
def test_scalar_control_law_bit_identical_to_vectorised(seed, n, profile, repulsion, per_uav_vref):
    """`control_law` on small fleets (eq. 8-9 in plain floats) against the vectorised composition
    of the public functions: bit-identical, with several obstacles near and inside range."""
    rng = np.random.default_rng(seed)
    p, v, targets, obstacles = _random_case(rng, n)
    control = dataclasses.replace(CTRL, collision_profile=profile, obstacle_repulsion=repulsion,
                                  fov_deg=float(rng.uniform(20.0, 120.0)))
    v_ref = rng.normal(0.0, 0.3, (n, 3)) if per_uav_vref else np.array([0.3, 0.0, 0.0])
    fast = C.control_law(p, v, targets, v_ref, control, obstacles)
    assert np.array_equal(fast, _plain_control_law(p, v, targets, v_ref, control, obstacles))


def test_scalar_path_covers_detection_repulsion_and_many_pairs(monkeypatch):
    """The random cases above really exercise waypoints, the safety term and the many-pair fallback,
    and the vectorised `control_law` (scalar path off) agrees with the scalar one."""
    rng = np.random.default_rng(11)
    seen = {"detected": 0, "near": 0, "many_pairs": 0}
    cases = []
    for _ in range(150):
        n = int(rng.integers(2, C.SCALAR_MAX_N + 1))
        p, v, targets, obstacles = _random_case(rng, n)
        if rng.random() < 0.3:
            p = p * 0.3  # a dense fleet: more than SCALAR_MAX_PAIRS neighbour pairs
        cases.append((p, v, targets, obstacles))
        seen["detected"] += bool(C.obstacle_waypoints(p, v, targets, obstacles, CTRL)[1].any())
        seen["near"] += bool(C.obstacle_repulsion(p, v, obstacles, CTRL).any())
        seen["many_pairs"] += C.neighbour_pairs(p, CTRL.r_d)[0].size > C.SCALAR_MAX_PAIRS
    assert min(seen.values()) >= 10, seen
    fast = [C.control_law(p, v, t, np.zeros(3), CTRL, obs) for p, v, t, obs in cases]
    monkeypatch.setattr(C, "SCALAR_MAX_N", 0)
    for u, (p, v, t, obs) in zip(fast, cases, strict=True):
        assert np.array_equal(u, C.control_law(p, v, t, np.zeros(3), CTRL, obs))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 30), spread=st.floats(0.1, 12.0))
def test_scalar_pairs_equal_neighbour_pairs(seed, n, spread):
    """The scalar pair search (pruned along x) gives `neighbour_pairs`' pairs, order and floats."""
    rng = np.random.default_rng(seed)
    p = rng.random((n, 3)) * spread
    if n >= 2:
        p[1] = p[0]
    if n >= 4:
        p[3] = p[2] + [1.5, 0.0, 0.0]  # |dx| exactly r_d: pruned, and not a pair either
    i, j, p_ij, d = C.neighbour_pairs(p, 1.5, "tree")
    expect = [(a, b, x, y, z, e) for a, b, (x, y, z), e in zip(i.tolist(), j.tolist(), p_ij.tolist(), d.tolist(),
                                                                  strict=True)]
    assert C._scalar_pairs(p.tolist(), 1.5, n * n) == expect
    assert C._scalar_pairs(p.tolist(), 1.5, len(expect)) == expect
    if expect:
        assert C._scalar_pairs(p.tolist(), 1.5, len(expect) - 1) is None  # more than max_pairs


def test_scalar_pairs_boundary_and_nan():
    r_d = 1.5
    below = float(np.nextafter(r_d, 0.0))
    p = [[0.0, 0.0, 0.0], [r_d, 0.0, 0.0], [0.0, below, 0.0], [below, 0.0, 0.0]]
    assert [(a, b) for a, b, *_ in C._scalar_pairs(p, r_d, 10)] == [(0, 2), (0, 3), (1, 3)]  # eq. 6 is strict
    q = [[5.0, 0.0, 0.0], [0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0], [1.0, 0.0, 0.0]]  # NaN: never a pair
    assert [(a, b) for a, b, *_ in C._scalar_pairs(q, r_d, 10)] == [(1, 3)]
    i, j, _, _ = C.neighbour_pairs(np.array(q), r_d)
    assert list(zip(i.tolist(), j.tolist(), strict=True)) == [(1, 3)]


@pytest.mark.parametrize("case", ["in_line_horizontal", "vertical_flight", "inside_obstacle", "centre"])
def test_waypoint_special_directions(case):
    """Table 2's ELSE branch (exactly in line: to the right) and a flight direction without a
    horizontal part (then -y), a UAV inside an obstacle and one at its centre."""
    c = np.array([2.0, 1.0, 5.0])
    p, v = {
        "in_line_horizontal": (c - [1.0, 0.0, 0.0], [0.4, 0.0, 0.0]),
        "vertical_flight": (c - [0.0, 0.0, 1.0], [0.0, 0.0, 0.5]),
        "inside_obstacle": (c - [0.1, 0.05, 0.0], [0.3, 0.1, 0.0]),
        "centre": (c, [0.3, 0.0, 0.0]),
    }[case]
    p = np.array([p, p + [0.0, 3.0, 0.0]])
    v = np.array([v, v])
    obstacles = (Obstacle(tuple(c.tolist()), 0.3),)
    targets = p + [1.0, 0.5, 0.0]
    fast = C.control_law(p, v, targets, np.zeros(3), CTRL, obstacles)
    assert np.array_equal(fast, _plain_control_law(p, v, targets, np.zeros(3), CTRL, obstacles))
    if case != "centre":  # at the centre the FOV angle is undefined (dot 0): not detected
        assert C.obstacle_waypoints(p, v, targets, obstacles, CTRL)[1][0]


@pytest.mark.parametrize("kind", ["paper", "periodic", "event"])
def test_schedule_select_fast_paths_match_boolean_indexing(kind):
    """`ReferenceSchedule.select`'s shortcuts (no send step, everyone sent) against the plain
    boolean-mask bookkeeping, with UAVs leaving and coming back."""
    from cloud_service.schedule import ReferenceSchedule
    from common.clock import is_fixed_send_step
    from common.scenario import Schedule

    sched = Schedule(kind=kind, continuous_steps=7, period=3, threshold=0.4, max_silence=6)
    n = 5
    fast = ReferenceSchedule(sched, n)
    last_u, last_step = np.full((n, 3), np.nan), np.full(n, -(10**9), dtype=np.int64)
    rng = np.random.default_rng(1)
    for step in range(80):
        u = rng.normal(0.0, 0.5, (n, 3))
        allowed = rng.random(n) > 0.2 if step % 4 else None
        if kind == "event":
            mask = ~(np.linalg.norm(u - last_u, axis=1) <= sched.threshold) | ((step - last_step) >= sched.max_silence)
        else:
            mask = np.full(n, is_fixed_send_step(sched, step))
        if allowed is not None:
            mask &= allowed
        last_u[mask], last_step[mask] = u[mask], step
        got = fast.select(step, u, allowed)
        assert got.dtype == bool and np.array_equal(got, mask)
        assert np.array_equal(fast._last_u, last_u, equal_nan=True) and np.array_equal(fast._last_step, last_step)


def test_core_membership_flag_follows_set_active():
    """`CloudCore.step` checks a cached "everyone is active" flag; `active` is read-only so the
    flag cannot go stale, and a UAV that left is not controlled."""
    from cloud_service.core import CloudCore

    sc = FLOCK.with_steps(20)
    core = CloudCore(sc)
    assert core.step(0).u.any(axis=1).all()
    with pytest.raises(ValueError):
        core.active[2] = False
    active = np.ones(sc.n_uavs, dtype=bool)
    active[2] = False
    assert core.set_active(active, 1)
    u = core.step(1).u
    assert not u[2].any() and u[[0, 1, 3, 4, 5]].any(axis=1).all()
    assert core.set_active(np.ones(sc.n_uavs, dtype=bool), 2)
    assert core.step(2).u.any(axis=1).all()
