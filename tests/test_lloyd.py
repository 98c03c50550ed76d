"""Lloyd CVT (Table 1), target assignment and the formation plan."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from cloud_service.formation import FormationPlan
from cloud_service.lloyd import assign_targets, lloyd_cvt, sample_region
from common.scenario import Lloyd, Region, load_builtin


def _centroids(region: Region, generators: np.ndarray, samples: int = 400_000) -> np.ndarray:
    """Monte-Carlo centroids of the Voronoi cells of ``generators`` restricted to ``region``."""
    y = sample_region(region, samples, np.random.default_rng(12345))
    idx = cKDTree(generators).query(y)[1]
    counts = np.bincount(idx, minlength=len(generators))
    assert counts.min() > 0
    return np.stack([np.bincount(idx, weights=y[:, d], minlength=len(generators)) / counts
                     for d in range(3)], axis=1)


def _cell_size(region: Region, n: int) -> float:
    ext = np.subtract(region.hi, region.lo)
    return float(np.sqrt(ext[0] * ext[1] / n)) if region.is_plane else float(np.cbrt(np.prod(ext) / n))


@pytest.mark.parametrize("name", ["flock6", "deploy15"])
def test_generators_are_centroids_of_their_cells(name):
    sc = load_builtin(name)
    g = lloyd_cvt(sc.region, sc.n_uavs, sc.lloyd, np.random.default_rng([sc.seed, 2]))
    c = _centroids(sc.region, g)
    # Table 1 with 2000 samples per iteration is noisy (~130 samples per deploy15 cell); 10 % of a cell
    err = np.linalg.norm(g - c, axis=1).max()
    assert err < 0.1 * _cell_size(sc.region, sc.n_uavs), err
    # ... and a random configuration is far from that (the check can fail)
    r = sample_region(sc.region, sc.n_uavs, np.random.default_rng(3))
    assert np.linalg.norm(r - _centroids(sc.region, r), axis=1).max() > 0.1 * _cell_size(sc.region, sc.n_uavs)


def test_cvt_is_close_to_a_fixed_point_of_lloyds_map():
    region = Region((0.0, 0.0, 5.0), (2.0, 4.0, 5.0))
    g = lloyd_cvt(region, 6, Lloyd(samples=20_000, iterations=150), np.random.default_rng(0))
    # one exact (many-sample) Lloyd step x <- centroid barely moves the generators
    moved = np.linalg.norm(_centroids(region, g) - g, axis=1).max()
    assert moved < 0.02
    # the CVT of a 2 x 4 rectangle with 6 generators is the 2 x 3 grid (cells 1 x 1.33)
    expected = np.array([[x, y, 5.0] for x in (0.5, 1.5) for y in (2 / 3, 2.0, 10 / 3)])
    cost = np.linalg.norm(assign_targets(expected, g) - expected, axis=1)
    assert cost.max() < 0.2


def test_plane_region_stays_in_plane_and_box_is_3d():
    plane = Region((0.0, 0.0, 2.0), (5.0, 3.0, 2.0))
    g = lloyd_cvt(plane, 7, Lloyd(iterations=50), np.random.default_rng(1))
    assert g.shape == (7, 3) and g.dtype == np.float64
    assert np.all(g[:, 2] == 2.0)
    assert np.all(g[:, :2] >= 0) and np.all(g[:, :2] <= [5.0, 3.0])
    box = Region((0.0, 0.0, 0.0), (2.0, 2.0, 2.0))
    g3 = lloyd_cvt(box, 8, Lloyd(samples=4000, iterations=100), np.random.default_rng(1))
    assert np.all(g3 >= 0) and np.all(g3 <= 2.0)
    assert np.ptp(g3[:, 2]) > 0.5  # really uses the third dimension (the CVT is a 2 x 2 x 2 grid)
    assert np.linalg.norm(g3 - _centroids(box, g3), axis=1).max() < 0.1 * _cell_size(box, 8)


def test_plane_init_is_projected():
    plane = Region((0.0, 0.0, 2.0), (4.0, 4.0, 2.0))
    init = np.array([[1.0, 1.0, 7.0], [3.0, 3.0, -1.0], [9.0, 1.0, 2.0]])
    g = lloyd_cvt(plane, 3, Lloyd(iterations=1, samples=10), np.random.default_rng(0), init=init)
    assert np.all(g[:, 2] == 2.0) and np.all(g[:, 0] <= 4.0)
    assert init[0, 2] == 7.0  # input untouched


def test_seeded_lloyd_is_reproducible():
    region = Region((0.0, 0.0, 5.0), (2.0, 4.0, 5.0))
    a = lloyd_cvt(region, 6, Lloyd(), np.random.default_rng([6, 2]))
    b = lloyd_cvt(region, 6, Lloyd(), np.random.default_rng([6, 2]))
    c = lloyd_cvt(region, 6, Lloyd(), np.random.default_rng([7, 2]))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_empty_cells_are_left_alone():
    """Table 1: a generator whose sample set W_i is empty does not move."""
    region = Region((0.0, 0.0, 0.0), (1.0, 1.0, 0.0))
    init = np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0]])  # a duplicate never wins a sample
    g = lloyd_cvt(region, 2, Lloyd(samples=500, iterations=1), np.random.default_rng(0), init=init)
    assert np.array_equal(g[1], init[1])
    assert not np.array_equal(g[0], init[0])


def test_update_rule_matches_table_1_on_one_iteration():
    region = Region((0.0, 0.0, 0.0), (1.0, 1.0, 0.0))
    init = np.array([[0.2, 0.2, 0.0], [0.8, 0.7, 0.0]])
    params = Lloyd(samples=50, iterations=1, alpha1=0.3, beta1=0.6, alpha2=0.7, beta2=0.4)
    g = lloyd_cvt(region, 2, params, np.random.default_rng(5), init=init)
    y = np.random.default_rng(5).random((50, 2))  # the same draw lloyd_cvt makes (init given)
    idx = np.argmin(np.linalg.norm(y[:, None] - init[None, :, :2], axis=-1), axis=1)
    j = 1.0
    for i in range(2):
        u = y[idx == i].mean(axis=0)
        expect = (0.3 * j + 0.6) / (j + 1) * init[i, :2] + (0.7 * j + 0.4) / (j + 1) * u
        assert np.allclose(g[i, :2], expect)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 6), seed=st.integers(0, 10_000))
def test_assignment_is_an_optimal_permutation(n, seed):
    rng = np.random.default_rng(seed)
    pos, tgt = rng.normal(size=(n, 3)) * 3, rng.normal(size=(n, 3)) * 3
    out = assign_targets(pos, tgt)
    assert sorted(map(tuple, out)) == sorted(map(tuple, tgt))  # a permutation of the rows
    total = np.linalg.norm(out - pos, axis=1).sum()
    best = min(np.linalg.norm(tgt[list(perm)] - pos, axis=1).sum() for perm in itertools.permutations(range(n)))
    assert total <= best + 1e-9


def _segments_cross(a0, a1, b0, b1) -> bool:
    def orient(p, q, r):
        return np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))
    return (orient(a0, a1, b0) * orient(a0, a1, b1) < 0) and (orient(b0, b1, a0) * orient(b0, b1, a1) < 0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_assigned_straight_paths_do_not_cross(seed):
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.random((8, 2)) * 10, np.zeros(8)]
    tgt = np.c_[rng.random((8, 2)) * 10, np.zeros(8)]
    out = assign_targets(pos, tgt)
    for i, j in itertools.combinations(range(8), 2):
        assert not _segments_cross(pos[i], out[i], pos[j], out[j])


def test_formation_plan_build_targets_velocity():
    sc = load_builtin("flock6")
    plan = FormationPlan.build(sc)
    again = FormationPlan.build(sc)
    assert np.array_equal(plan.base_targets, again.base_targets)
    assert plan.base_targets.shape == (6, 3)
    assert np.all(plan.base_targets[:, 2] == 5.0)
    t0 = sc.flock.start_s
    assert np.array_equal(plan.targets(0.0), plan.base_targets)
    assert np.array_equal(plan.targets(t0), plan.base_targets)
    assert np.allclose(plan.targets(t0 + 10.0) - plan.base_targets, np.array(sc.flock.velocity) * 10.0)
    assert np.array_equal(plan.velocity(t0 - 1.0), np.zeros(3))
    assert np.array_equal(plan.velocity(t0 + 1.0), np.array(sc.flock.velocity))
    # row i is UAV i's target: the minimum-distance assignment from the start pads
    start = sc.start_positions()
    assert np.allclose(assign_targets(start, plan.base_targets[::-1]), plan.base_targets)
    with pytest.raises(ValueError):
        plan.base_targets[0, 0] = 1.0  # read-only
    static = FormationPlan.build(load_builtin("deploy15"))
    assert math.isinf(static.flock.start_s)
    assert np.array_equal(static.targets(1e6), static.base_targets)
    assert np.array_equal(static.velocity(1e6), np.zeros(3))


def test_replan_covers_region_with_active_subset():
    sc = load_builtin("flock6")
    plan = FormationPlan.build(sc)
    t = sc.flock.start_s + 5.0
    positions = plan.targets(t)
    active = np.array([True, True, False, True, True, True])
    new = plan.replan(positions, active, sc, t=t)
    assert np.array_equal(new.base_targets[2], plan.base_targets[2])  # inactive row kept
    assert not np.allclose(new.base_targets[active], plan.base_targets[active])
    again = plan.replan(positions, active, sc, t=t)
    assert np.array_equal(new.base_targets, again.base_targets)  # deterministic
    # the 5 active targets are a CVT of Q
    g = new.base_targets[active]
    assert np.linalg.norm(g - _centroids(sc.region, g), axis=1).max() < 0.1 * _cell_size(sc.region, 5)
    # without t the formation offset is estimated from the positions: same result here
    assert np.allclose(plan.replan(positions, active, sc).base_targets, new.base_targets)
    assert np.array_equal(plan.targets(t), positions)  # inputs and the old plan untouched
