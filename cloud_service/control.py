"""The cloud's collision-free formation control law (eq. 6-10, Table 2), pure and vectorised.

All functions take (n, 3) float arrays (positions ``p``, velocities ``v``, targets) and return new
arrays; nothing is mutated. No Python loop runs over UAVs or UAV pairs: neighbours come from
``scipy.spatial.cKDTree.query_pairs`` and per-UAV sums from ``np.bincount``.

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
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from common.scenario import Control, Obstacle

#: Speed (m/s) below which the FOV looks along (target - p) instead of v (`flight_direction`).
MIN_SPEED = 1e-3
#: The singularity guard of eq. 9 as a fraction of (r_d - r_s) (see the module docstring).
GAP_FLOOR_FRACTION = 0.05
_EPS = 1e-12
#: The obstacle safety term acts within r_s + SAFETY_RANGE_FRACTION (r_d - r_s) of a surface.
SAFETY_RANGE_FRACTION = 0.5


def _as_array(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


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
    return -_as_array(kp) * (p - targets) - _as_array(kv) * (v - v_ref)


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
) -> np.ndarray:
    """Eq. 8-9 summed over the neighbours N_i of eq. 6 (|p_ij| < r_d): (n, 3) u_c.

    u_c_i = sum_j [-kc1 / (|p_ij| - r_s)^2 * p_ij / |p_ij| + kc2 v_ij]; pairs come from
    ``cKDTree.query_pairs(r_d)``. The gap is guarded (module docstring); ``profile="shifted"``
    makes the repulsion continuous (0 at r_d).
    """
    p, v = _as_array(p), _as_array(v)
    n = p.shape[0]
    u = np.zeros((n, 3))
    if n < 2:
        return u
    pairs = cKDTree(p).query_pairs(r_d, output_type="ndarray")
    if pairs.size == 0:
        return u
    i, j = pairs[:, 0], pairs[:, 1]
    p_ij = p[j] - p[i]
    d = np.sqrt(np.einsum("ij,ij->i", p_ij, p_ij))
    keep = d < r_d  # eq. 6 is strict; query_pairs includes d == r_d
    i, j, p_ij, d = i[keep], j[keep], p_ij[keep], d[keep]
    if i.size == 0:
        return u
    unit = np.empty_like(p_ij)
    ok = d > _EPS
    unit[ok] = p_ij[ok] / d[ok, None]
    unit[~ok] = (1.0, 0.0, 0.0)
    mag = _repulsion_magnitude(d, r_s, r_d, kc1, profile)
    f = -mag[:, None] * unit + kc2 * (v[j] - v[i])  # u_c_ij acting on i; on j it is -f
    for axis in range(3):
        u[:, axis] = np.bincount(i, weights=f[:, axis], minlength=n) - np.bincount(
            j, weights=f[:, axis], minlength=n
        )
    return u


def _obstacle_arrays(obstacles: Sequence[Obstacle]) -> tuple[np.ndarray, np.ndarray]:
    centers = np.array([o.center for o in obstacles], dtype=np.float64).reshape(-1, 3)
    radii = np.array([o.radius for o in obstacles], dtype=np.float64)
    return centers, radii


def detect_obstacles(
    p: np.ndarray, v: np.ndarray, obstacles: Sequence[Obstacle], r_d: float, fov_deg: float
) -> np.ndarray:
    """Table 2's detection test: (n, K) bool, True where obstacle k is in UAV i's range and FOV.

    Range: |p_i - c_k| < radius_k + r_d. FOV: the angle between v_i and c_k - p_i is < fov_deg
    (``v`` with |v| <= ``MIN_SPEED`` detects nothing; `obstacle_waypoints` passes the
    `flight_direction` here).
    """
    p, v = _as_array(p), _as_array(v)
    centers, radii = _obstacle_arrays(obstacles)
    if centers.shape[0] == 0:
        return np.zeros((p.shape[0], 0), dtype=bool)
    to_obs = centers[None, :, :] - p[:, None, :]  # (n, K, 3)
    dist = np.linalg.norm(to_obs, axis=-1)
    speed = np.linalg.norm(v, axis=-1)
    in_range = dist < radii[None, :] + r_d
    dot = np.einsum("nkc,nc->nk", to_obs, v)
    cos_fov = math.cos(math.radians(fov_deg))
    # angle < fov  <=>  cos(angle) > cos(fov); written without division
    in_fov = dot > cos_fov * dist * speed[:, None]
    moving = (speed > MIN_SPEED)[:, None]
    return in_range & in_fov & moving


def flight_direction(p: np.ndarray, v: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(n, 3) the direction the FOV looks along: v_i, or (target_i - p_i) for a UAV slower than
    ``MIN_SPEED`` (our choice: a hovering UAV looks where it is about to fly, so it cannot rest in
    front of an obstacle it does not see)."""
    p, v, targets = _as_array(p), _as_array(v), _as_array(targets)
    slow = np.linalg.norm(v, axis=1) <= MIN_SPEED
    return np.where(slow[:, None], targets - p, v)


def obstacle_waypoints(
    p: np.ndarray,
    v: np.ndarray,
    targets: np.ndarray,
    obstacles: Sequence[Obstacle],
    control: Control,
) -> tuple[np.ndarray, np.ndarray]:
    """Table 2 in 3D: (targets to use (n, 3), detected (n,) bool).

    For every detected UAV/obstacle pair, a waypoint starts at the UAV's position and moves by
    ``control.obstacle_step_m`` per iteration backwards along the horizontal flight direction
    (Table 2's "reduce p_x") and by the same step sideways, horizontally away from the
    obstacle's side (Table 2's "increase/reduce p_y"; a UAV exactly in line goes to its right, the
    ELSE branch), z kept, until the waypoint no longer detects the obstacle (same velocity,
    range and FOV test). All iterations are evaluated at once, bounded by
    ``ceil(2 (radius + r_d) / step) + 1`` steps (enough to leave the detection range). A UAV that
    detects several obstacles adds up the displacements (Table 2 applies them one after another).
    Detected UAVs get the waypoint as target; the others keep ``targets``.
    """
    p, v, targets = _as_array(p), _as_array(v), _as_array(targets)
    out = np.array(targets, dtype=np.float64, copy=True)
    n = p.shape[0]
    if not obstacles:
        return out, np.zeros(n, dtype=bool)
    centers, radii = _obstacle_arrays(obstacles)
    heading = flight_direction(p, v, targets)
    det = detect_obstacles(p, heading, obstacles, control.r_d, control.fov_deg)
    if not det.any():
        return out, np.zeros(n, dtype=bool)
    ui, ok = np.nonzero(det)  # detected pairs
    pu, vu, c, rad = p[ui], heading[ui], centers[ok], radii[ok]
    # horizontal flight direction f and sideways direction s (away from the obstacle)
    fh = vu * np.array([1.0, 1.0, 0.0])
    fn = np.linalg.norm(fh, axis=1, keepdims=True)
    f = np.where(fn > MIN_SPEED, fh / np.maximum(fn, _EPS), 0.0)
    away = (pu - c) * np.array([1.0, 1.0, 0.0])
    away = away - np.einsum("ij,ij->i", away, f)[:, None] * f
    an = np.linalg.norm(away, axis=1, keepdims=True)
    right = np.cross(f, np.array([0.0, 0.0, 1.0]))
    right[np.linalg.norm(right, axis=1) < 0.5] = (0.0, -1.0, 0.0)  # no flight direction: -y
    s = np.where(an > 1e-9, away / np.maximum(an, _EPS), right)
    step = control.obstacle_step_m
    k_max = int(math.ceil(2.0 * (float(radii.max()) + control.r_d) / step)) + 1
    k = np.arange(1, k_max + 1, dtype=np.float64)
    disp_dir = step * (s - f)  # (m, 3)
    w = pu[:, None, :] + k[None, :, None] * disp_dir[:, None, :]  # (m, K, 3) candidate waypoints
    to_obs = c[:, None, :] - w
    dist = np.linalg.norm(to_obs, axis=-1)
    speed = np.linalg.norm(vu, axis=1)
    dot = np.einsum("mkc,mc->mk", to_obs, vu)
    cos_fov = math.cos(math.radians(control.fov_deg))
    still = (dist < (rad + control.r_d)[:, None]) & (dot > cos_fov * dist * speed[:, None])
    free = ~still
    first = np.where(free.any(axis=1), free.argmax(axis=1), k_max - 1)
    disp = (first + 1.0)[:, None] * disp_dir
    total = np.zeros((n, 3))
    for axis in range(3):
        total[:, axis] = np.bincount(ui, weights=disp[:, axis], minlength=n)
    detected = det.any(axis=1)
    out[detected] = p[detected] + total[detected]
    return out, detected


def obstacle_repulsion(
    p: np.ndarray,
    v: np.ndarray,
    obstacles: Sequence[Obstacle],
    control: Control,
) -> np.ndarray:
    """Our safety term: eq. 8-9 against the nearest obstacle surface point (n, 3).

    For an obstacle whose surface is closer than ``r_o = r_s + SAFETY_RANGE_FRACTION (r_d - r_s)``
    (distance d = |p - c| - radius), the nearest surface point acts as a static neighbour:
    -kc1 p_c (eq. 9 with |p_ij| = d and r_o in place of r_d; same guard and profile as
    `collision_avoidance`) plus the kc2 damper on the approaching part of the velocity only
    (kc2 v_ij with v_j = 0 would also brake motion along the surface).
    """
    p, v = _as_array(p), _as_array(v)
    n = p.shape[0]
    if not obstacles:
        return np.zeros((n, 3))
    centers, radii = _obstacle_arrays(obstacles)
    rel = centers[None, :, :] - p[:, None, :]  # (n, K, 3) towards the centre
    dc = np.linalg.norm(rel, axis=-1)
    d = dc - radii[None, :]
    r_o = control.r_s + SAFETY_RANGE_FRACTION * (control.r_d - control.r_s)
    near = d < r_o
    if not near.any():
        return np.zeros((n, 3))
    ui, ok = np.nonzero(near)
    unit = np.empty((ui.size, 3))
    has_dir = dc[ui, ok] > _EPS
    unit[has_dir] = rel[ui, ok][has_dir] / dc[ui, ok][has_dir, None]
    unit[~has_dir] = (1.0, 0.0, 0.0)
    mag = _repulsion_magnitude(d[ui, ok], control.r_s, r_o, control.kc1, control.collision_profile)
    closing = np.maximum(np.einsum("ij,ij->i", v[ui], unit), 0.0)
    f = -mag[:, None] * unit - control.kc2 * closing[:, None] * unit
    u = np.zeros((n, 3))
    for axis in range(3):
        u[:, axis] = np.bincount(ui, weights=f[:, axis], minlength=n)
    return u


def saturate(u: np.ndarray, u_max: float) -> np.ndarray:
    """Scale each row down to |u_i| <= u_max (no-op when u_max <= 0)."""
    u = _as_array(u)
    if u_max <= 0:
        return u
    norm = np.linalg.norm(u, axis=1, keepdims=True)
    return u * np.minimum(1.0, u_max / np.maximum(norm, _EPS))


def control_law(
    p: np.ndarray,
    v: np.ndarray,
    targets: np.ndarray,
    v_ref: np.ndarray,
    control: Control,
    obstacles: Sequence[Obstacle] = (),
) -> np.ndarray:
    """Eq. 10: u = u_f + u_c (+ our obstacle safety term), with Table 2's waypoints; (n, 3).

    ``targets`` are the formation targets c_v (eq. 7), ``v_ref`` the flock velocity ((3,) or
    (n, 3)). Detected obstacles replace targets by avoidance waypoints; ``control.u_max > 0``
    saturates |u_i|.
    """
    p, v = _as_array(p), _as_array(v)
    use_targets, _ = obstacle_waypoints(p, v, targets, obstacles, control)
    u = formation_control(p, v, use_targets, v_ref, control.kp, control.kv)
    u = u + collision_avoidance(
        p, v, control.r_s, control.r_d, control.kc1, control.kc2, control.collision_profile
    )
    if obstacles and control.obstacle_repulsion:
        u = u + obstacle_repulsion(p, v, obstacles, control)
    return saturate(u, control.u_max)


def min_pair_distance(p: np.ndarray) -> float:
    """Smallest distance between two UAVs (inf for fewer than two)."""
    p = _as_array(p)
    if p.shape[0] < 2:
        return math.inf
    d, _ = cKDTree(p).query(p, k=2)
    return float(d[:, 1].min())


def obstacle_clearance(p: np.ndarray, obstacles: Sequence[Obstacle]) -> float:
    """Smallest distance from a UAV to an obstacle surface (|p - c| - radius); inf if no obstacles."""
    if not obstacles:
        return math.inf
    p = _as_array(p)
    centers, radii = _obstacle_arrays(obstacles)
    d = np.linalg.norm(p[:, None, :] - centers[None, :, :], axis=-1) - radii[None, :]
    return float(d.min())
