"""Fast paths of issue 7 against their plain forms (correctness only; no timing is asserted)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from cloud_service import control as C
from common.scenario import load_builtin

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
    """Eq. 10 composed from the public pieces, without the skip of far obstacles."""
    use, _ = C.obstacle_waypoints(p, v, targets, obstacles, control)
    u = C.formation_control(p, v, use, v_ref, control.kp, control.kv)
    u = u + C.collision_avoidance(p, v, control.r_s, control.r_d, control.kc1, control.kc2,
                                  control.collision_profile, method="tree")
    if obstacles and control.obstacle_repulsion:
        u = u + C.obstacle_repulsion(p, v, obstacles, control)
    return C.saturate(u, control.u_max)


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
