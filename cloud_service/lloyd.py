"""Formation targets: the probabilistic generalized Lloyd CVT (Table 1) and the target assignment.

`lloyd_cvt` follows Table 1 of the paper step by step, vectorised over generators:

1. start from ``init`` or ``n`` uniform points in Q; counters ``j_i = 1``;
2. draw ``S_num`` uniform samples ``y_r`` in Q (density rho uniform);
3. each sample goes to its nearest generator (``scipy.spatial.cKDTree``), giving the sample
   Voronoi sets ``W_i``; for every non-empty ``W_i`` with mean ``u_i``::

       x_i <- ((a1 j_i + b1) / (j_i + 1)) x_i + ((a2 j_i + b2) / (j_i + 1)) u_i,   j_i <- j_i + 1

   (empty ``W_i``: nothing changes);
4. repeat ``params.iterations`` times (the stopping criterion is the iteration count).

Cost: one k-d tree build on the n generators (O(n log n)) and one exact nearest-generator query of
the S_num samples (O(S_num log n), threaded for large S_num) per iteration. With the update
weights of the paper (a1 = b1 = 0.01, a2 = b2 = 0.99) the update is x <- 0.01 x + 0.99 u_i, so the
generators carry the sampling noise of the cell means: S_num / n samples per cell set the final
accuracy (~0.29 cell / sqrt(S_num / n) per axis), hence the swarm scenarios' 100 per cell.

A plane region (``lo_z == hi_z``, a "hypersurface" in Table 1) is handled in 2D: samples and
generators live in the (x, y) rectangle and z is fixed at the plane's height, which is exactly
"project x_i onto Q". A box region is sampled in 3D.

`assign_targets` gives each UAV one generator by the linear assignment that minimises the total
Euclidean travel distance; with straight-line motion no two assigned paths cross (uncrossing two
crossing segments strictly shortens the total, by the triangle inequality).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from common.scenario import Lloyd, Region

#: ``free(points (m, 3)) -> (m,) bool``: where the density rho of Table 1 is non-zero
FreeMask = Callable[[np.ndarray], np.ndarray]

#: Sample sets at least this large are assigned to generators with every core (``workers=-1``).
PARALLEL_SAMPLES = 20_000


def _region_arrays(region: Region) -> tuple[np.ndarray, np.ndarray, int]:
    """(lo, hi, dims) of the sampling domain: 2 dims for a plane region, else 3."""
    lo = np.asarray(region.lo, dtype=np.float64)
    hi = np.asarray(region.hi, dtype=np.float64)
    dims = 2 if region.is_plane else 3
    return lo[:dims], hi[:dims], dims


def sample_region(region: Region, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` uniform samples of Q (Table 1, step 2), as (count, 3) points (z fixed on a plane)."""
    lo, hi, dims = _region_arrays(region)
    out = np.empty((count, 3), dtype=np.float64)
    out[:, :dims] = lo + (hi - lo) * rng.random((count, dims))
    if dims == 2:
        out[:, 2] = region.lo[2]
    return out


def lloyd_cvt(
    region: Region,
    n: int,
    params: Lloyd,
    rng: np.random.Generator,
    init: np.ndarray | None = None,
    free: FreeMask | None = None,
) -> np.ndarray:
    """Probabilistic generalized Lloyd's method (Table 1): (n, 3) CVT generators of ``region``.

    ``free`` restricts the density rho to the free space (our extension for rooms with
    obstacles): samples where it is False are dropped, and at the end a generator that is not
    free (the mean of a cell wrapped around an obstacle can fall inside it) moves to the free
    sample of its last cell nearest to it. Without obstacles near Q it keeps every sample, so
    the generators are the same as without it.

    ``init`` (n, 3) optionally gives the initial generators (projected onto Q); otherwise they are
    ``n`` uniform samples of Q drawn from ``rng``. Deterministic for a given ``rng`` state. Each
    iteration is one k-d tree query plus ``np.bincount`` sums: no Python loop over generators.
    """
    if n < 1:
        raise ValueError(f"lloyd_cvt: n must be >= 1 (got {n})")
    lo, hi, dims = _region_arrays(region)
    if init is None:
        x = lo + (hi - lo) * rng.random((n, dims))
    else:
        init = np.asarray(init, dtype=np.float64)
        if init.shape != (n, 3):
            raise ValueError(f"lloyd_cvt: init must have shape ({n}, 3) (got {init.shape})")
        x = np.clip(init[:, :dims], lo, hi)  # "project onto Q"
    j = np.ones(n, dtype=np.float64)
    a1, b1, a2, b2 = params.alpha1, params.beta1, params.alpha2, params.beta2
    # the nearest-generator query is exact, so threads do not change the result; they pay off
    # only for large sample sets (1000 cells need ~100 samples each: 100,000 per iteration)
    workers = -1 if params.samples >= PARALLEL_SAMPLES else 1
    y3 = np.empty((params.samples, 3))
    y3[:, 2] = region.lo[2]
    for _ in range(params.iterations):
        y = lo + (hi - lo) * rng.random((params.samples, dims))
        if free is not None:
            y3[:, :dims] = y
            keep = free(y3)
            if not keep.all():
                y = y[keep]
                if len(y) == 0:
                    continue
        _, nearest = cKDTree(x).query(y, workers=workers)
        counts = np.bincount(nearest, minlength=n).astype(np.float64)
        sums = np.stack([np.bincount(nearest, weights=y[:, d], minlength=n) for d in range(dims)], axis=1)
        hit = counts > 0
        u = sums[hit] / counts[hit, None]
        jh = j[hit]
        x[hit] = ((a1 * jh + b1) / (jh + 1))[:, None] * x[hit] + ((a2 * jh + b2) / (jh + 1))[:, None] * u
        j[hit] += 1.0
    out = np.empty((n, 3), dtype=np.float64)
    out[:, :dims] = x
    if dims == 2:
        out[:, 2] = region.lo[2]
    if free is not None:
        stuck = ~free(out)
        if stuck.any():
            out[stuck] = _nearest_free(out[stuck], region, free, rng)
    return out


def _nearest_free(points: np.ndarray, region: Region, free: FreeMask, rng: np.random.Generator) -> np.ndarray:
    """For each point, the nearest of a fresh set of free samples of Q (2000 per point, at least)."""
    candidates = sample_region(region, max(2000, 2000 * len(points)), rng)
    candidates = candidates[free(candidates)]
    if len(candidates) == 0:
        return points
    _, idx = cKDTree(candidates).query(points)
    return candidates[idx]


def assign_targets(positions: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Targets reordered so row i is UAV i's target (eq. 7's c_v_i for UAV i).

    Minimum total Euclidean distance assignment (``scipy.optimize.linear_sum_assignment``), hence
    no two straight paths cross. Inputs are not modified; a new (n, 3) array is returned.
    """
    positions = np.asarray(positions, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    if positions.shape != targets.shape or positions.ndim != 2:
        raise ValueError(f"assign_targets: shapes differ ({positions.shape} vs {targets.shape})")
    cost = cdist(positions, targets)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty_like(targets)
    out[rows] = targets[cols]
    return out
