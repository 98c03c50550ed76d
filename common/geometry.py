"""Distances to the room and its obstacles, pure and vectorised.

Every surface a UAV keeps clear of -- an obstacle (sphere, vertical cylinder, axis-aligned box)
or a face of the room (walls, floor, ceiling) -- is described by the signed distance ``d`` from a
point to it (negative inside an obstacle or outside the room) and the nearest surface point
``q``. The cloud's control law (Table 2's detection and the eq. 8-9 safety terms), the scenario
checks and the run report all use these functions, so "clearance" means one thing everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common.scenario import Obstacle, Region, Room

_EPS = 1e-12
#: Outward normals of the room's faces as seen from inside (the direction a face pushes a UAV):
#: x-lo wall, x-hi wall, y-lo wall, y-hi wall, floor, ceiling.
FACE_NORMALS = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]])
FACE_NORMALS.setflags(write=False)
FACE_NAMES = ("wall x-", "wall x+", "wall y-", "wall y+", "floor", "ceiling")


def obstacle_surface(p: np.ndarray, obstacles: Sequence[Obstacle], room: Room) -> tuple[np.ndarray, np.ndarray]:
    """(d (n, K), q (n, K, 3)): signed distance from each point of ``p`` (n, 3) to each obstacle's
    surface and the nearest surface point. A cylinder spans the room's floor to its ceiling."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    n, k = p.shape[0], len(obstacles)
    d = np.empty((n, k))
    q = np.empty((n, k, 3))
    for j, ob in enumerate(obstacles):
        d[:, j], q[:, j] = _surface(p, ob, room)
    return d, q


def _surface(p: np.ndarray, ob: Obstacle, room: Room) -> tuple[np.ndarray, np.ndarray]:
    if ob.shape == "box":
        lo, hi = np.array(ob.lo), np.array(ob.hi)
        return _box_surface(p, lo, hi)
    c = np.array(ob.center)
    rel = p - c
    if ob.shape == "cylinder":
        rel[:, 2] = 0.0
    dist = np.sqrt(np.sum(rel * rel, axis=1))
    unit = np.where(dist[:, None] > _EPS, rel / np.maximum(dist, _EPS)[:, None], np.array([1.0, 0.0, 0.0]))
    q = p - rel + ob.radius * unit  # on a cylinder: the point at the UAV's height
    return dist - ob.radius, q


def _box_surface(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    clipped = np.clip(p, lo, hi)
    out = p - clipped
    dist_out = np.sqrt(np.sum(out * out, axis=1))
    inside = dist_out <= 0.0
    d = dist_out.copy()
    q = clipped.copy()
    if np.any(inside):
        pi = p[inside]
        faces = np.concatenate([pi - lo, hi - pi], axis=1)  # (m, 6) depth below each face
        f = np.argmin(faces, axis=1)
        d[inside] = -faces[np.arange(len(f)), f]
        qi = pi.copy()
        axis = f % 3
        qi[np.arange(len(f)), axis] = np.where(f < 3, lo[axis], hi[axis])
        q[inside] = qi
    return d, q


def obstacle_distances(p: np.ndarray, obstacles: Sequence[Obstacle], room: Room) -> np.ndarray:
    """(n, K) signed distances to the obstacle surfaces (negative inside)."""
    return obstacle_surface(p, obstacles, room)[0]


def face_distances(p: np.ndarray, room: Room) -> np.ndarray:
    """(n, 6) signed distance to each face of the room (`FACE_NAMES` order; negative outside,
    inf for a missing ceiling)."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    lo, hi = np.array(room.lo), np.array(room.hi)
    d = np.empty((p.shape[0], 6))
    d[:, 0], d[:, 1] = p[:, 0] - lo[0], hi[0] - p[:, 0]
    d[:, 2], d[:, 3] = p[:, 1] - lo[1], hi[1] - p[:, 1]
    d[:, 4] = p[:, 2] - lo[2]
    d[:, 5] = hi[2] - p[:, 2] if math.isfinite(hi[2]) else np.inf
    return d


def clearance_series(p: np.ndarray, obstacles: Sequence[Obstacle], room: Room) -> tuple[np.ndarray, np.ndarray]:
    """Per step of ``p`` (T, n, 3): (smallest distance to an obstacle surface (inf without
    obstacles), smallest distance to a face of the room). NaN rows (a UAV down) are skipped."""
    p = np.asarray(p, dtype=np.float64)
    T, n, _ = p.shape
    flat = p.reshape(-1, 3)
    ok = np.all(np.isfinite(flat), axis=1)
    obs = np.full(T * n, np.inf)
    faces = np.full(T * n, np.inf)
    if np.any(ok):
        if obstacles:
            obs[ok] = obstacle_distances(flat[ok], obstacles, room).min(axis=1)
        faces[ok] = face_distances(flat[ok], room).min(axis=1)
    return obs.reshape(T, n).min(axis=1), faces.reshape(T, n).min(axis=1)


def free_mask(points: np.ndarray, obstacles: Sequence[Obstacle], room: Room, margin: float) -> np.ndarray:
    """(m,) True where a point is at least ``margin`` from every obstacle surface and room face."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ok = face_distances(points, room).min(axis=1) >= margin
    if obstacles:
        ok &= obstacle_distances(points, obstacles, room).min(axis=1) >= margin
    return ok


def free_fraction(region: Region, obstacles: Sequence[Obstacle], room: Room, margin: float,
                  per_axis: int = 24) -> float:
    """The fraction of a regular grid over ``region`` that `free_mask` keeps."""
    axes = [np.linspace(lo, hi, per_axis if hi > lo else 1) for lo, hi in zip(region.lo, region.hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return float(free_mask(grid, obstacles, room, margin).mean())
