"""The cloud's collision-free formation control law (eq. 6-10, Table 2), pure and vectorised.

All functions take (n, 3) float arrays (positions ``p``, velocities ``v``, targets) and return new
arrays; nothing is mutated. The public functions run no Python loop over UAVs or UAV pairs:
neighbours come from a dense pairwise path or ``scipy.spatial.cKDTree.query_pairs`` and per-UAV
sums from ``np.bincount``; `control_law` evaluates a small fleet's pair terms in plain floats
instead, bit-identically (see Performance below).

    u_i  = u_f_i + u_c_i (+ u_o_i)                                     (10)
    u_f_i = -Kp (p_i - c_i) - Kv (v_i - v_ref)                         (7, with the authors' Kv term)
    u_c_i = sum_{j in N_i} -kc1 p_c + kc2 v_ij,   N_i = {j : |p_ij| < r_d}       (6, 8)
    p_c  = 1 / (|p_ij| - r_s)^2 * p_ij / |p_ij|,  p_ij = p_j - p_i, v_ij = v_j - v_i   (9)

Obstacles (Table 2): a UAV detects an obstacle when it is within ``radius + r_d`` of its centre
and the angle between the UAV's velocity and the direction to the centre is below ``fov_deg``.
While detected, the UAV's target c_i is replaced by an avoidance waypoint (`obstacle_waypoints`).
Table 2 alone is a guidance rule without a guarantee (closed loop in flock6 it left 0.14-0.16 m
to an obstacle surface, below r_s = 0.5), so `control_law` adds (when
``control.obstacle_repulsion``) the eq. 8-9 spring-damper against the obstacle surface
(`obstacle_repulsion`) -- our documented safety term. It acts only within
``r_o = r_s + 0.5 (r_d - r_s)`` of a surface: with the full r_d range it held UAVs in front of the
obstacles (a potential-field local minimum; final flock6 formation error 0.49 m instead of 0.24).
A UAV slower than ``MIN_SPEED`` looks along its target direction instead of its velocity
(`flight_direction`), so it cannot come to rest in front of an obstacle it does not "see".

Our choices, each documented where it is made:

* ``control.collision_profile = "literal"`` uses eq. 9 as printed: the repulsion jumps from
  kc1/(r_d-r_s)^2 to 0 when a neighbour leaves N_i. ``"shifted"`` subtracts that value so the
  magnitude kc1 (1/(d-r_s)^2 - 1/(r_d-r_s)^2) is continuous and 0 at r_d (no chattering at the
  r_d boundary). Default: ``"shifted"``. Measured on flock6's 10 s hover (CVT neighbours sit
  inside r_d, so both expand the formation): literal 0.278 m mean formation error, 0.29 m/s^2
  mean |u[k] - u[k-1]| per UAV and step, 245 neighbour-set changes; shifted 0.246 m,
  0.0044 m/s^2, none.
* Singularity guard: eq. 9 blows up at |p_ij| = r_s and, as printed, *decreases* again inside
  r_s. We evaluate it with the gap ``max(|p_ij| - r_s, gap_floor)``, ``gap_floor = 0.05 (r_d -
  r_s)``: the repulsion is monotone in distance, finite, and maximal (kc1/gap_floor^2) for every
  pair at or inside ``r_s + gap_floor``. Coincident UAVs (|p_ij| = 0) are pushed apart along +x.

Performance (issue 7). `control_law` is on the critical path of the sim and of the lockstep
fleet, so per-call overhead matters as much as asymptotics:

* Neighbour pairs (`neighbour_pairs`): for n <= ``DENSE_MAX_N`` an exact dense pairwise path (one
  (n, n, 3) difference array, no k-d tree construction); above it ``cKDTree.query_pairs``. Both
  return the same pairs in the same lexicographic (i, j) order with the same per-pair arithmetic,
  so the two paths give bit-identical u (`tests/test_perf_paths.py`). The per-UAV sums are then
  ``np.bincount`` over that order: u_i = (sum over j > i of f_ij) - (sum over k < i of f_ki), each
  in increasing index order. This canonical order differs from the k-d tree's traversal order the
  first version used, so u may differ from that version in the last bits (never more; the
  closed-loop tests and report metrics are unchanged); runs stay deterministic.
* Obstacles: their arrays are cached per obstacle tuple; the UAV-to-centre distances are computed
  once per call and shared by detection (Table 2) and the safety term; when no UAV is within
  ``radius + r_d`` of any obstacle (the usual case) both are skipped exactly (each would
  contribute nothing).
* Small fleets (n <= ``SCALAR_MAX_N``): numpy's ~1 us per call dominates on (n, 3) arrays, so
  `control_law` evaluates the pair terms -- neighbour pairs and eq. 8-9, Table 2's detection and
  waypoint iteration, the safety term -- in plain Python floats over the few UAV/UAV and
  UAV/obstacle pairs (`_control_law_scalar`; eq. 7 stays vectorised). Every operation and sum is
  the vectorised path's, in the same order, so u is bit-identical to composing the public
  functions (`tests/test_perf_paths.py`); the waypoint iteration stops at the first free
  waypoint. A fleet with more than ``SCALAR_MAX_PAIRS`` neighbour pairs takes the vectorised
  eq. 8-9 (a dense 12-16 UAV flock then pays ~10 us for the abandoned scalar search; measured:
  flock6's and deploy15's `CloudCore.step` 2.1x and 1.2x faster).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from common import geometry
from common.scenario import Control, Obstacle, Room, surface_range

#: Speed (m/s) below which the FOV looks along (target - p) instead of v (`flight_direction`).
MIN_SPEED = 1e-3
#: The singularity guard of eq. 9 as a fraction of (r_d - r_s) (see the module docstring).
GAP_FLOOR_FRACTION = 0.05
_EPS = 1e-12
#: The obstacle safety term acts within r_s + SAFETY_RANGE_FRACTION (r_d - r_s) of a surface.
SAFETY_RANGE_FRACTION = 0.5
#: Up to this many UAVs `neighbour_pairs` uses the exact dense pairwise path instead of a k-d tree.
DENSE_MAX_N = 40  # measured crossover with the k-d tree path: ~40-48 UAVs
_DENSE_3D_MAX_N = 16  # up to here the dense path uses one (n, n, 3) difference array (fewest calls)
#: The k-d tree is queried slightly beyond r_d, then pairs are filtered with our own distance, so
#: both paths decide |p_ij| < r_d from the same floating-point distance.
_TREE_SLACK = 1e-9


# ufunc reductions called directly: the ndarray methods (.sum, .min, .any) add a Python wrapper
# (~1 us a call); the results are the same (the methods call these reductions)
_SUM, _MIN, _ANY = np.add.reduce, np.minimum.reduce, np.logical_or.reduce


def _as_array(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


@functools.lru_cache(maxsize=256)
def _vec3(x: tuple[float, ...]) -> np.ndarray:
    """A gain tuple as a read-only float array (cached: a tuple -> array conversion costs ~1 us)."""
    a = np.array(x, dtype=np.float64)
    a.setflags(write=False)
    return a


def _gain(x: Sequence[float] | np.ndarray) -> np.ndarray:
    return _vec3(x) if isinstance(x, tuple) else _as_array(x)


@functools.lru_cache(maxsize=256)
def _neg_vec3(x: tuple[float, ...]) -> np.ndarray:
    """-`_vec3` (cached: one numpy call less per eq. 7; negation is exact)."""
    a = -_vec3(x)
    a.setflags(write=False)
    return a


def _neg_gain(x: Sequence[float] | np.ndarray) -> np.ndarray:
    return _neg_vec3(x) if isinstance(x, tuple) else -_as_array(x)


@functools.lru_cache(maxsize=64)
def _upper(n: int) -> np.ndarray:
    """(n, n) bool, True strictly above the diagonal (pairs i < j), read-only."""
    m = np.triu(np.ones((n, n), dtype=bool), k=1)
    m.setflags(write=False)
    return m


def _dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a . b along the last axis, summed as (a0 b0 + a2 b2) + a1 b1.

    That is the order ``np.einsum`` sums three products in (numpy 2.x, measured), which the first
    version used: results stay bit-identical to it, and the scalar path repeats it
    (`_scalar_in_fov` and the other plain-float dot products).
    """
    return (a[..., 0] * b[..., 0] + a[..., 2] * b[..., 2]) + a[..., 1] * b[..., 1]


def _sqnorm(x: np.ndarray) -> np.ndarray:
    """|x|^2 along the last axis; the same reduction for (P, 3) and (n, n, 3) inputs (bit-identical per row)."""
    return _SUM(x * x, axis=-1)


def neighbour_pairs(p: np.ndarray, r_d: float, method: str = "auto") -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                                np.ndarray]:
    """All pairs of eq. 6's neighbourhood, ``(i, j, p_ij, d)`` with i < j and d = |p_j - p_i| < r_d.

    Pairs are in lexicographic (i, j) order. ``method``: ``"dense"`` (all n^2 differences: one
    (n, n, 3) array up to 16 UAVs, then one (n, n) array per axis; fastest for small n), ``"tree"``
    (``cKDTree.query_pairs``; O(n log n) plus the pairs) or ``"auto"`` (dense for
    n <= ``DENSE_MAX_N``). All give identical arrays: the same subtractions p_j - p_i and the same
    (x^2 + y^2) + z^2 before the square root.
    """
    n = p.shape[0]
    if method == "auto":
        method = "dense" if n <= DENSE_MAX_N else "tree"
    if method == "dense" and n <= _DENSE_3D_MAX_N:
        diff = p[None, :, :] - p[:, None, :]  # diff[i, j] = p_j - p_i
        d_all = np.sqrt(_SUM(diff * diff, axis=-1))  # add.reduce of 3: (x^2 + y^2) + z^2, as below
        i, j = np.nonzero((d_all < r_d) & _upper(n))
        return i, j, diff[i, j], d_all[i, j]
    if method == "dense":
        # one (n, n) array per axis: past a few dozen UAVs an (n, n, 3) array's 3-long inner
        # loops cost ~10x more per element
        d2 = None
        for axis in range(3):
            c = p[:, axis]
            dc = c[None, :] - c[:, None]  # p_j - p_i along this axis, the same subtraction as below
            dc *= dc
            d2 = dc if d2 is None else d2 + dc
        d_all = np.sqrt(d2)
        i, j = np.nonzero((d_all < r_d) & _upper(n))
        return i, j, p[j] - p[i], d_all[i, j]
    if method != "tree":
        raise ValueError(f"neighbour_pairs: method must be 'auto', 'dense' or 'tree' (got {method!r})")
    pairs = cKDTree(p).query_pairs(r_d * (1.0 + _TREE_SLACK), output_type="ndarray")
    if pairs.size == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty, np.zeros((0, 3)), np.zeros(0)
    i, j = pairs[:, 0].astype(np.intp), pairs[:, 1].astype(np.intp)  # query_pairs gives i < j
    order = np.argsort(i * n + j, kind="stable")
    i, j = i[order], j[order]
    p_ij = p[j] - p[i]
    d = np.sqrt(_pair_sqnorm(p_ij))
    keep = d < r_d  # eq. 6 is strict
    return i[keep], j[keep], p_ij[keep], d[keep]


def _pair_sqnorm(p_ij: np.ndarray) -> np.ndarray:
    """(x^2 + y^2) + z^2 per row, in that order (the dense path's per-axis sums)."""
    x, y, z = p_ij[:, 0], p_ij[:, 1], p_ij[:, 2]
    return (x * x + y * y) + z * z


def _pair_sums(i: np.ndarray, j: np.ndarray, f: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) u with u_i = sum_{pairs (i, j)} f - sum_{pairs (k, i)} f, summed in pair order (bincount)."""
    axes = np.arange(3)
    i3 = (3 * i)[:, None] + axes
    j3 = (3 * j)[:, None] + axes
    flat = f.ravel()
    return (np.bincount(i3.ravel(), weights=flat, minlength=3 * n)
            - np.bincount(j3.ravel(), weights=flat, minlength=3 * n)).reshape(n, 3)


def formation_control(
    p: np.ndarray,
    v: np.ndarray,
    targets: np.ndarray,
    v_ref: np.ndarray,
    kp: Sequence[float] | np.ndarray,
    kv: Sequence[float] | np.ndarray,
) -> np.ndarray:
    """Eq. 7 with the authors' damping term: u_f = -Kp (p - c) - Kv (v - v_ref); Kp, Kv diagonal (3,)."""
    p, v, targets, v_ref = _as_array(p), _as_array(v), _as_array(targets), _as_array(v_ref)
    return _neg_gain(kp) * (p - targets) - _gain(kv) * (v - v_ref)


def _repulsion_magnitude(d: np.ndarray, r_s: float, r_d: float, kc1: float, profile: str) -> np.ndarray:
    """kc1 / gap^2 (eq. 9, guarded gap), optionally shifted to vanish at d = r_d."""
    gap_floor = GAP_FLOOR_FRACTION * (r_d - r_s)
    gap = np.maximum(d - r_s, gap_floor)
    mag = kc1 / (gap * gap)
    if profile == "shifted":
        mag = mag - kc1 / (r_d - r_s) ** 2
    elif profile != "literal":
        raise ValueError(f"collision profile must be 'literal' or 'shifted' (got {profile!r})")
    return mag


def collision_avoidance(
    p: np.ndarray,
    v: np.ndarray,
    r_s: float,
    r_d: float,
    kc1: float,
    kc2: float,
    profile: str = "literal",
    method: str = "auto",
) -> np.ndarray:
    """Eq. 8-9 summed over the neighbours N_i of eq. 6 (|p_ij| < r_d): (n, 3) u_c.

    u_c_i = sum_j [-kc1 / (|p_ij| - r_s)^2 * p_ij / |p_ij| + kc2 v_ij]; pairs come from
    `neighbour_pairs` (dense for small n, else ``cKDTree.query_pairs``; ``method`` forces one).
    The gap is guarded (module docstring); ``profile="shifted"`` makes the repulsion continuous
    (0 at r_d).
    """
    p, v = _as_array(p), _as_array(v)
    n = p.shape[0]
    if n < 2:
        return np.zeros((n, 3))
    i, j, p_ij, d = neighbour_pairs(p, r_d, method)
    if i.size == 0:
        return np.zeros((n, 3))
    if _MIN(d) > _EPS:
        unit = p_ij / d[:, None]
    else:
        unit = np.empty_like(p_ij)
        ok = d > _EPS
        unit[ok] = p_ij[ok] / d[ok, None]
        unit[~ok] = (1.0, 0.0, 0.0)
    mag = _repulsion_magnitude(d, r_s, r_d, kc1, profile)
    f = -mag[:, None] * unit + kc2 * (v[j] - v[i])  # u_c_ij acting on i; on j it is -f
    return _pair_sums(i, j, f, n)


def _norm_rows(x: np.ndarray) -> np.ndarray:
    """|x| along the last axis (the same values as ``np.linalg.norm(x, axis=-1)``, fewer calls)."""
    return np.sqrt(_sqnorm(x))


_HORIZONTAL = np.array([1.0, 1.0, 0.0])
_HORIZONTAL.setflags(write=False)


def flight_direction(p: np.ndarray, v: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(n, 3) the direction the FOV looks along: v_i, or (target_i - p_i) for a UAV slower than
    ``MIN_SPEED`` (our choice: a hovering UAV looks where it is about to fly, so it cannot rest in
    front of an obstacle it does not see)."""
    p, v, targets = _as_array(p), _as_array(v), _as_array(targets)
    slow = _norm_rows(v) <= MIN_SPEED
    if not _ANY(slow, axis=None):
        return v
    return np.where(slow[:, None], targets - p, v)


def _seen(d: np.ndarray, normal: np.ndarray, heading: np.ndarray, r_d: float, fov_deg: float) -> np.ndarray:
    """Table 2's test for surface distances ``d`` (...,) and outward normals (..., 3) seen from a
    heading (..., 3): in range (d < r_d, i.e. |p - c| < radius + r_d for a sphere) and in the FOV
    (the angle between the heading and the direction to the nearest surface point, -normal, is
    below fov_deg); a heading slower than ``MIN_SPEED`` sees nothing."""
    speed = _norm_rows(heading)
    cos_fov = math.cos(math.radians(fov_deg))
    # angle < fov  <=>  cos(angle) > cos(fov); written without division
    return (d < r_d) & (-_dot_rows(normal, heading) > cos_fov * speed) & (speed > MIN_SPEED)


def detect_obstacles(
    p: np.ndarray, v: np.ndarray, obstacles: Sequence[Obstacle], r_d: float, fov_deg: float
) -> np.ndarray:
    """Table 2's detection test: (n, K) bool, True where obstacle k is in UAV i's range and FOV.

    Range: the surface is closer than r_d (a sphere: |p_i - c_k| < radius_k + r_d). FOV: the
    angle between v_i and the direction to the nearest surface point (a sphere: c_k - p_i) is
    < fov_deg (``v`` with |v| <= ``MIN_SPEED`` detects nothing; `obstacle_waypoints` passes the
    `flight_direction` here)."""
    p, v = _as_array(p), _as_array(v)
    if not obstacles:
        return np.zeros((p.shape[0], 0), dtype=bool)
    d, normal = geometry.obstacle_surface(p, obstacles)
    return _seen(d, normal, v[:, None, :], r_d, fov_deg)


def _waypoints(p: np.ndarray, v: np.ndarray, targets: np.ndarray, d: np.ndarray, normal: np.ndarray,
               obstacles: Sequence[Obstacle], control: Control) -> tuple[np.ndarray, np.ndarray]:
    """`obstacle_waypoints` from precomputed surface distances ``d`` (n, K) and normals (n, K, 3)."""
    n = p.shape[0]
    heading = flight_direction(p, v, targets)
    det = _seen(d, normal, heading[:, None, :], control.r_d, control.fov_deg)
    if not _ANY(det, axis=None):
        return targets, np.zeros(n, dtype=bool)
    ui, ok = np.nonzero(det)  # detected pairs
    vu = heading[ui]
    # horizontal flight direction f and sideways direction s (away from the obstacle's side)
    fh = vu * _HORIZONTAL
    fn = _norm_rows(fh)[:, None]
    f = np.where(fn > MIN_SPEED, fh / np.maximum(fn, _EPS), 0.0)
    away = normal[ui, ok] * _HORIZONTAL
    away = away - _dot_rows(away, f)[:, None] * f
    an = _norm_rows(away)[:, None]
    right = f[:, [1, 0, 2]] * np.array([1.0, -1.0, 0.0])  # f x e_z = (f_y, -f_x, 0)
    right[_norm_rows(right) < 0.5] = (0.0, -1.0, 0.0)  # no flight direction: -y
    s = np.where(an > 1e-9, away / np.maximum(an, _EPS), right)
    step = control.obstacle_step_m
    disp_dir = step * (s - f)  # (m, 3)
    total = np.zeros((n, 3))
    for k_ob in np.unique(ok):
        rows = np.flatnonzero(ok == k_ob)
        ob = obstacles[int(k_ob)]
        lo, hi = ob.bounds()
        extent = float(np.max(hi[:2] - lo[:2]))  # the search moves horizontally (s - f has no z)
        k_max = int(math.ceil(2.0 * (extent + control.r_d) / step)) + 1
        kk = np.arange(1, k_max + 1, dtype=np.float64)
        cand = p[ui[rows]][:, None, :] + kk[None, :, None] * disp_dir[rows][:, None, :]  # (m, K, 3)
        dw, nw = geometry.surface(cand.reshape(-1, 3), ob)
        still = _seen(dw.reshape(len(rows), k_max), nw.reshape(len(rows), k_max, 3), vu[rows][:, None, :],
                      control.r_d, control.fov_deg)
        free = ~still
        first = np.where(free.any(axis=1), free.argmax(axis=1), k_max - 1)
        np.add.at(total, ui[rows], (first + 1.0)[:, None] * disp_dir[rows])
    detected = det.any(axis=1)
    out = np.array(targets, dtype=np.float64, copy=True)
    out[detected] = p[detected] + total[detected]
    return out, detected


def obstacle_waypoints(
    p: np.ndarray,
    v: np.ndarray,
    targets: np.ndarray,
    obstacles: Sequence[Obstacle],
    control: Control,
) -> tuple[np.ndarray, np.ndarray]:
    """Table 2 in 3D for any obstacle shape: (targets to use (n, 3), detected (n,) bool).

    For every detected UAV/obstacle pair, a waypoint starts at the UAV's position and moves by
    ``control.obstacle_step_m`` per iteration backwards along the horizontal flight direction
    (Table 2's "reduce p_x") and by the same step sideways, horizontally away from the
    obstacle's side (Table 2's "increase/reduce p_y": along the horizontal part of the surface
    normal; a UAV exactly in line, or above a box, goes to its right, the ELSE branch), z kept,
    until the waypoint no longer detects the obstacle (same velocity, range and FOV test). All
    iterations are evaluated at once, bounded by ``ceil(2 (extent + r_d) / step) + 1`` steps
    (enough to leave the detection range). A UAV that detects several obstacles adds up the
    displacements (Table 2 applies them one after another). Detected UAVs get the waypoint as
    target; the others keep ``targets``.
    """
    p, v, targets = _as_array(p), _as_array(v), _as_array(targets)
    n = p.shape[0]
    if not obstacles:
        return np.array(targets, copy=True), np.zeros(n, dtype=bool)
    d, normal = geometry.obstacle_surface(p, obstacles)
    out, det = _waypoints(p, v, targets, d, normal, obstacles, control)
    return (np.array(out, copy=True) if out is targets else out), det


def _surface_push(v: np.ndarray, d: np.ndarray, normal: np.ndarray, control: Control) -> np.ndarray:
    """Eq. 8-9 against surfaces: distances ``d`` (n, S), outward normals (n, S, 3) -> (n, 3)."""
    n = d.shape[0]
    r_o = surface_range(control)
    near = d < r_o
    if not _ANY(near, axis=None):
        return np.zeros((n, 3))
    ui, ok = np.nonzero(near)
    unit = normal[ui, ok]
    mag = _repulsion_magnitude(d[ui, ok], control.r_s, r_o, control.kc1, control.collision_profile)
    closing = np.maximum(-_dot_rows(v[ui], unit), 0.0)
    f = (mag + control.kc2 * closing)[:, None] * unit
    return np.bincount(((3 * ui)[:, None] + np.arange(3)).ravel(), weights=f.ravel(),
                       minlength=3 * n).reshape(n, 3)


def obstacle_repulsion(
    p: np.ndarray,
    v: np.ndarray,
    obstacles: Sequence[Obstacle],
    control: Control,
) -> np.ndarray:
    """Our safety term: eq. 8-9 against the nearest point of each obstacle surface (n, 3).

    For an obstacle whose surface is closer than ``r_o = r_s + (r_d - r_s) / 2``
    (`common.scenario.surface_range`; d the signed surface distance), the nearest surface point
    acts as a static neighbour: kc1 / gap^2 along the outward normal (eq. 9 with |p_ij| = d and
    r_o in place of r_d; same guard and profile as `collision_avoidance`, so a UAV inside an
    obstacle is pushed out at the guard's maximum) plus the kc2 damper on the approaching part of
    the velocity only (kc2 v_ij with v_j = 0 would also brake motion along the surface).
    """
    p, v = _as_array(p), _as_array(v)
    if not obstacles:
        return np.zeros((p.shape[0], 3))
    d, normal = geometry.obstacle_surface(p, obstacles)
    return _surface_push(v, d, normal, control)


def wall_repulsion(p: np.ndarray, v: np.ndarray, room: Room, control: Control) -> np.ndarray:
    """The geofence: `obstacle_repulsion`'s spring-damper against each face of the room (walls,
    floor, ceiling), with the face's inward normal; (n, 3), zero for UAVs farther than r_o from
    every face."""
    p, v = _as_array(p), _as_array(v)
    d = geometry.face_distances(p, room)
    if not _ANY(d < surface_range(control), axis=None):
        return np.zeros((p.shape[0], 3))
    return _surface_push(v, d, np.broadcast_to(geometry.FACE_NORMALS, (p.shape[0], 6, 3)), control)


def saturate(u: np.ndarray, u_max: float) -> np.ndarray:
    """Scale each row down to |u_i| <= u_max (no-op when u_max <= 0)."""
    u = _as_array(u)
    if u_max <= 0:
        return u
    norm = np.linalg.norm(u, axis=1, keepdims=True)
    return u * np.minimum(1.0, u_max / np.maximum(norm, _EPS))


# --------------------------------------------------------------------------- scalar path
# For a small fleet the vectorised functions above are dominated by per-call numpy overhead on
# (n, 3) arrays. `_control_law_scalar` evaluates the same equations in plain Python floats: the
# same IEEE operations in the same order and the same sums (each from 0.0, in pair order), so it
# is bit-identical to composing the vectorised functions (tests/test_perf_paths.py).

#: Up to this many UAVs `control_law` takes the scalar path.
SCALAR_MAX_N = 16
#: Above this many neighbour pairs the scalar path sums eq. 8-9 vectorised (`collision_avoidance`):
#: ~1 us a pair in plain floats against ~12 us for the vectorised pair search and sums (measured).
SCALAR_MAX_PAIRS = 12


def _profile_shift(kc1: float, r_s: float, r_d: float, profile: str) -> float:
    """What `_repulsion_magnitude` subtracts from kc1 / gap^2: kc1 / (r_d - r_s)^2 or 0 (x - 0.0 == x)."""
    if profile == "shifted":
        return kc1 / (r_d - r_s) ** 2
    if profile != "literal":
        raise ValueError(f"collision profile must be 'literal' or 'shifted' (got {profile!r})")
    return 0.0


def _scalar_pairs(pl: list[list[float]], r_d: float,
                  max_pairs: int) -> list[tuple[int, int, float, float, float, float]] | None:
    """`neighbour_pairs` on a list of rows: [(i, j, p_ij x, y, z, d)] with i < j, d < r_d, lexicographic;
    None as soon as there are more than ``max_pairs``.

    The per-pair arithmetic is `neighbour_pairs`' (p_j - p_i, then (x^2 + y^2) + z^2). A pair with
    |dx| >= r_d is skipped before the rest: exact, since in floating point too
    d >= sqrt(fl(dx^2)) = |dx| (the sum of squares only grows and sqrt is monotone).
    """
    out = []
    n = len(pl)
    for i in range(n):
        xi, yi, zi = pl[i]
        for j in range(i + 1, n):
            xj, yj, zj = pl[j]
            dx = xj - xi
            if dx >= r_d or dx <= -r_d:
                continue
            dy, dz = yj - yi, zj - zi
            d = math.sqrt((dx * dx + dy * dy) + dz * dz)
            if d < r_d:
                if len(out) == max_pairs:
                    return None
                out.append((i, j, dx, dy, dz, d))
    return out


def _scalar_pair_forces(pairs: list[tuple[int, int, float, float, float, float]], vl: list[list[float]],
                        control: Control) -> np.ndarray:
    """`collision_avoidance`'s (n, 3) sums (eq. 8-9) over the pairs of `_scalar_pairs` (at least one)."""
    r_s, r_d, kc1, kc2 = control.r_s, control.r_d, control.kc1, control.kc2
    shift = _profile_shift(kc1, r_s, r_d, control.collision_profile)
    floor = GAP_FLOOR_FRACTION * (r_d - r_s)
    eps = _EPS
    n = len(vl)
    pos = [[0.0, 0.0, 0.0] for _ in range(n)]  # `_pair_sums`: f acting on i, summed in pair order,
    neg = [[0.0, 0.0, 0.0] for _ in range(n)]  # minus the reactions on j, summed in pair order
    for i, j, dx, dy, dz, d in pairs:
        if d > eps:
            ux, uy, uz = dx / d, dy / d, dz / d
        else:
            ux, uy, uz = 1.0, 0.0, 0.0  # coincident UAVs: pushed apart along +x
        gap = max(d - r_s, floor)
        m = -(kc1 / (gap * gap) - shift)  # -mag (eq. 9, guarded; shifted or literal)
        (vix, viy, viz), (vjx, vjy, vjz) = vl[i], vl[j]
        fx = m * ux + kc2 * (vjx - vix)
        fy = m * uy + kc2 * (vjy - viy)
        fz = m * uz + kc2 * (vjz - viz)
        pi, nj = pos[i], neg[j]
        pi[0] += fx
        pi[1] += fy
        pi[2] += fz
        nj[0] += fx
        nj[1] += fy
        nj[2] += fz
    return np.array([[a[0] - b[0], a[1] - b[1], a[2] - b[2]] for a, b in zip(pos, neg, strict=True)])


def _pair_terms(p: np.ndarray, v: np.ndarray, control: Control) -> np.ndarray:
    """Eq. 8-9 over N_i: in plain floats for a small fleet with few pairs (bit-identical to
    `collision_avoidance`, see Performance), else vectorised."""
    n = p.shape[0]
    if n <= SCALAR_MAX_N and p.shape == v.shape == (n, 3):
        pl = p.tolist()
        pairs = _scalar_pairs(pl, control.r_d, SCALAR_MAX_PAIRS) if n >= 2 else []
        if pairs is not None:
            return _scalar_pair_forces(pairs, v.tolist(), control) if pairs else np.zeros((n, 3))
    return collision_avoidance(p, v, control.r_s, control.r_d, control.kc1, control.kc2, control.collision_profile)


def control_terms(
    p: np.ndarray,
    v: np.ndarray,
    targets: np.ndarray,
    v_ref: np.ndarray,
    control: Control,
    obstacles: Sequence[Obstacle] = (),
    room: Room | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u_form, u_pairs, u_surfaces), each (n, 3): eq. 7 toward the targets (Table 2's waypoints
    replacing the targets of UAVs that detect an obstacle), eq. 8-9 between UAVs, and our eq. 8-9
    against obstacle surfaces (``control.obstacle_repulsion``) and the room's faces (``room``; the
    geofence)."""
    p, v = _as_array(p), _as_array(v)
    use_targets = _as_array(targets)
    u_pairs = _pair_terms(p, v, control)
    u_surf = np.zeros_like(u_pairs)
    if obstacles:
        d, normal = geometry.obstacle_surface(p, obstacles)
        # detection needs d < r_d and the safety term d < r_o < r_d: when no UAV is that close to
        # any obstacle, both contribute exactly nothing
        if _ANY(d < control.r_d, axis=None):
            use_targets, _ = _waypoints(p, v, use_targets, d, normal, obstacles, control)
            if control.obstacle_repulsion:
                u_surf = _surface_push(v, d, normal, control)
    if room is not None:
        u_surf = u_surf + wall_repulsion(p, v, room, control)
    return formation_control(p, v, use_targets, v_ref, control.kp, control.kv), u_pairs, u_surf


def _busy(x: np.ndarray, u_max: float) -> np.ndarray:
    """How hard a saturated safety term works, (m,) in [0, 1]: 0 up to half the budget, 1 at it."""
    return np.clip(2.0 * np.sqrt(_sqnorm(x)) / u_max - 1.0, 0.0, 1.0)


def _without_pull_against(f: np.ndarray, x: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``f`` less ``weight`` times its part against the direction of ``x`` (row-wise)."""
    x2 = _sqnorm(x)
    against = np.minimum(_dot_rows(f, x), 0.0)
    return f - (weight * against / np.maximum(x2, _EPS))[:, None] * x


def prioritised(u_pairs: np.ndarray, u_surf: np.ndarray, u_form: np.ndarray, u_max: float) -> np.ndarray:
    """The three terms inside u_max with the safety terms first; continuous in its inputs (no
    jump for the edges' networks to chase); plain eq. 10 while the sum fits and neither safety
    term uses more than half the budget, and with no limit.

    Each safety term is saturated on its own, P = sat(u_pairs) (eq. 8-9 between UAVs) and
    S = sat(u_surf) (obstacles, walls, floor, ceiling), and they act together, s = sat(P + S): a UAV
    squeezed between a neighbour and a wall is held between them. The formation loses the part of
    its pull against P and against S in proportion to how hard each works (`_busy`: none below
    half the budget, all of it at the limit), and gets the largest share alpha in [0, 1] of what
    is left with |s + alpha f'| <= u_max:
    alpha = (-s.f' + sqrt((s.f')^2 - |f'|^2 (|s|^2 - u_max^2))) / |f'|^2.
    """
    total = u_pairs + u_surf + u_form
    if u_max <= 0:
        return total
    P = saturate(u_pairs, u_max)
    S = saturate(u_surf, u_max)
    wp, ws = _busy(P, u_max), _busy(S, u_max)
    rows = (_sqnorm(total) > u_max * u_max) | (wp > 0.0) | (ws > 0.0)
    if not _ANY(rows, axis=None):
        return total
    P, S, wp, ws = P[rows], S[rows], wp[rows], ws[rows]
    s = saturate(P + S, u_max)
    f = _without_pull_against(_without_pull_against(u_form[rows], P, wp), S, ws)
    a = _sqnorm(f)
    b = _dot_rows(s, f)
    c = _sqnorm(s) - u_max * u_max  # <= 0
    alpha = np.clip((-b + np.sqrt(np.maximum(b * b - a * c, 0.0))) / np.maximum(a, _EPS), 0.0, 1.0)
    out = total.copy()
    out[rows] = s + alpha[:, None] * f
    return saturate(out, u_max)  # rounding: never a hair above u_max


def control_law(
    p: np.ndarray,
    v: np.ndarray,
    targets: np.ndarray,
    v_ref: np.ndarray,
    control: Control,
    obstacles: Sequence[Obstacle] = (),
    room: Room | None = None,
) -> np.ndarray:
    """Eq. 10 inside the envelope: u = u_f + u_c (+ our obstacle and wall terms), (n, 3), with
    |u_i| <= ``control.u_max`` and the safety terms first (`prioritised`).

    ``targets`` are the formation targets c_v (eq. 7), ``v_ref`` the flock velocity ((3,) or
    (n, 3)). Detected obstacles replace targets by avoidance waypoints (Table 2).
    """
    u_form, u_pairs, u_surf = control_terms(p, v, targets, v_ref, control, obstacles, room)
    return prioritised(u_pairs, u_surf, u_form, control.u_max)


def min_pair_distance(p: np.ndarray) -> float:
    """Smallest distance between two UAVs (inf for fewer than two)."""
    p = _as_array(p)
    n = p.shape[0]
    if n < 2:
        return math.inf
    if n <= DENSE_MAX_N:
        diff = p[None, :, :] - p[:, None, :]
        return float(np.sqrt(_sqnorm(diff)[_upper(n)].min()))
    d, _ = cKDTree(p).query(p, k=2)
    return float(d[:, 1].min())


def obstacle_clearance(p: np.ndarray, obstacles: Sequence[Obstacle]) -> float:
    """Smallest signed distance from a UAV to an obstacle surface; inf if no obstacles."""
    if not obstacles:
        return math.inf
    return float(geometry.obstacle_distances(_as_array(p), obstacles).min())
