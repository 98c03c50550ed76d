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
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: common.scenario checks layouts with these functions
    from common.scenario import Obstacle, Region, Room

_EPS = 1e-12
#: Outward normals of the room's faces as seen from inside (the direction a face pushes a UAV):
#: x-lo wall, x-hi wall, y-lo wall, y-hi wall, floor, ceiling.
FACE_NORMALS = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]])
FACE_NORMALS.setflags(write=False)
FACE_NAMES = ("wall x-", "wall x+", "wall y-", "wall y+", "floor", "ceiling")


def obstacle_surface(p: np.ndarray, obstacles: Sequence[Obstacle]) -> tuple[np.ndarray, np.ndarray]:
    """(d (n, K), normal (n, K, 3)): signed distance from each point of ``p`` (n, 3) to each
    obstacle's surface (negative inside) and the outward unit normal at the nearest surface point
    ``q = p - d * normal``. A cylinder is vertical and unbounded in z (it spans the room)."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    n, k = p.shape[0], len(obstacles)
    d = np.empty((n, k))
    normal = np.empty((n, k, 3))
    for j, ob in enumerate(obstacles):
        d[:, j], normal[:, j] = surface(p, ob)
    return d, normal


def surface(p: np.ndarray, ob: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    """(d (m,), outward normal (m, 3)) of one obstacle for points ``p`` (m, 3)."""
    if ob.shape == "box":
        return _box_surface(p, np.array(ob.lo), np.array(ob.hi))
    rel = p - np.array(ob.center)
    if ob.shape == "cylinder":
        rel[:, 2] = 0.0
    dist = np.sqrt((rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1]) + rel[:, 2] * rel[:, 2])
    unit = np.where(dist[:, None] > _EPS, rel / np.maximum(dist, _EPS)[:, None], np.array([1.0, 0.0, 0.0]))
    return dist - ob.radius, unit


def _box_surface(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    out = p - np.clip(p, lo, hi)
    dist = np.sqrt((out[:, 0] * out[:, 0] + out[:, 1] * out[:, 1]) + out[:, 2] * out[:, 2])
    inside = dist <= _EPS
    d = dist.copy()
    normal = out / np.maximum(dist, _EPS)[:, None]
    if np.any(inside):
        pi = p[inside]
        depth = np.concatenate([pi - lo, hi - pi], axis=1)  # (m, 6) depth below each face
        f = np.argmin(depth, axis=1)
        d[inside] = -depth[np.arange(len(f)), f]
        ni = np.zeros((len(f), 3))
        ni[np.arange(len(f)), f % 3] = np.where(f < 3, -1.0, 1.0)
        normal[inside] = ni
    return d, normal


def obstacle_distances(p: np.ndarray, obstacles: Sequence[Obstacle]) -> np.ndarray:
    """(n, K) signed distances to the obstacle surfaces (negative inside)."""
    return obstacle_surface(p, obstacles)[0]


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
            obs[ok] = obstacle_distances(flat[ok], obstacles).min(axis=1)
        faces[ok] = face_distances(flat[ok], room).min(axis=1)
    return obs.reshape(T, n).min(axis=1), faces.reshape(T, n).min(axis=1)


def free_mask(points: np.ndarray, *, obstacles: Sequence[Obstacle], room: Room, margin: float) -> np.ndarray:
    """(m,) True where a point is at least ``margin`` from every obstacle surface and room face."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ok = face_distances(points, room).min(axis=1) >= margin
    if obstacles:
        ok &= obstacle_distances(points, obstacles).min(axis=1) >= margin
    return ok


def free_fraction(region: Region, obstacles: Sequence[Obstacle], room: Room, margin: float,
                  per_axis: int = 24) -> float:
    """The fraction of a regular grid over ``region`` that `free_mask` keeps."""
    axes = [np.linspace(lo, hi, per_axis if hi > lo else 1) for lo, hi in zip(region.lo, region.hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return float(free_mask(grid, obstacles=obstacles, room=room, margin=margin).mean())
