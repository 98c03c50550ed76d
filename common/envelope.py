"""The physical envelope every UAV flies in, applied by the edge's plant and the cloud's twin alike.

A small indoor quadrotor cannot pull more than ``u_max`` nor fly faster than ``v_max``, and it
cannot go through the floor. `limit` turns any commanded acceleration (a reference, the SNN's
output, the failsafe brake, a forged payload) into one the plant can fly:

1. |u| <= u_max: u is scaled down along its direction;
2. |v + dt u| <= v_max: if the step would end faster than v_max, the new velocity is projected on
   the ball of radius v_max and u becomes (v_projected - v) / dt. Projection onto a convex set
   is non-expansive, so this never raises |u| while |v| <= v_max; a UAV already too fast (a
   re-anchored state) brakes at u_max at most (step 1 is applied again).

`ground` is the floor's contact: a step that would end below or on the floor ends on it with no
downward velocity. Both functions come in a one-UAV form on Python floats (the edge's hot path)
and a fleet form on (n, 3) arrays (the twin) with the same IEEE operations in the same order, so
a UAV gets the same bits either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.dynamics import integrate
from common.scenario import Scenario

_EPS = 1e-12


@dataclass(frozen=True)
class Envelope:
    """Acceleration and speed limits (m/s^2, m/s) and the floor height (m)."""

    u_max: float
    v_max: float
    floor: float = 0.0

    @classmethod
    def of(cls, scenario: Scenario) -> Envelope:
        return cls(u_max=scenario.control.u_max, v_max=scenario.control.v_max, floor=scenario.room.floor)


def _scale(x: float, y: float, z: float, limit: float) -> tuple[float, float, float]:
    norm = math.sqrt((x * x + y * y) + z * z)
    if norm <= limit:
        return x, y, z
    if not math.isfinite(norm):  # a huge or non-finite command: the limit along its direction, or nothing
        x, y, z = _finite_direction(x, y, z)
        norm = math.sqrt((x * x + y * y) + z * z)
        if norm == 0.0:
            return 0.0, 0.0, 0.0
    f = limit / max(norm, _EPS)
    return x * f, y * f, z * f


def _finite_direction(x: float, y: float, z: float) -> tuple[float, float, float]:
    """A finite vector along (x, y, z): infinite components as +-1 and the rest 0; else the
    vector scaled down by its largest component; NaN anywhere: 0."""
    if math.isnan(x) or math.isnan(y) or math.isnan(z):
        return 0.0, 0.0, 0.0
    if math.isinf(x) or math.isinf(y) or math.isinf(z):
        return tuple(math.copysign(1.0, c) if math.isinf(c) else 0.0 for c in (x, y, z))  # type: ignore[return-value]
    m = max(abs(x), abs(y), abs(z))
    return x / m, y / m, z / m


def limit_one(u: np.ndarray, v: np.ndarray, dt: float, env: Envelope) -> np.ndarray:
    """`limit` for one UAV: ``u``, ``v`` (3,) -> the acceleration it flies (3,)."""
    ux, uy, uz = _scale(*u.tolist(), env.u_max)
    vx, vy, vz = v.tolist()
    nx, ny, nz = vx + dt * ux, vy + dt * uy, vz + dt * uz
    if math.sqrt((nx * nx + ny * ny) + nz * nz) > env.v_max:
        px, py, pz = _scale(nx, ny, nz, env.v_max)
        ux, uy, uz = _scale((px - vx) / dt, (py - vy) / dt, (pz - vz) / dt, env.u_max)
    return np.array([ux, uy, uz])


def _scale_rows(x: np.ndarray, limit: float) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        norm = np.sqrt((x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1]) + x[:, 2] * x[:, 2])
    over = ~(norm <= limit)  # NaN norms too
    if not over.any():
        return x
    out = x.copy()
    out[over] = x[over] * (limit / np.maximum(norm[over], _EPS))[:, None]
    bad = over & ~np.isfinite(norm)
    for i in np.flatnonzero(bad):  # as `_scale` does (rare: a huge or non-finite command)
        out[i] = _scale(*x[i].tolist(), limit)
    return out


def limit(u: np.ndarray, v: np.ndarray, dt: float, env: Envelope) -> np.ndarray:
    """The accelerations (n, 3) a fleet flies when commanded ``u`` at velocities ``v`` (n, 3)."""
    u = _scale_rows(np.asarray(u, dtype=np.float64), env.u_max)
    v = np.asarray(v, dtype=np.float64)
    new = v + dt * u
    norm = np.sqrt((new[:, 0] * new[:, 0] + new[:, 1] * new[:, 1]) + new[:, 2] * new[:, 2])
    fast = norm > env.v_max
    if fast.any():
        u = u.copy()
        u[fast] = _scale_rows((_scale_rows(new[fast], env.v_max) - v[fast]) / dt, env.u_max)
    return u


def ground(p: np.ndarray, v: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Floor contact after a step: a UAV below ``floor`` is put on it, and one on it moves with
    v_z >= 0 (new arrays only where something changed). Works on (3,) and (n, 3)."""
    below = p[..., 2] <= floor
    if not np.any(below):
        return p, v
    below = below & ((p[..., 2] < floor) | (v[..., 2] < 0.0))  # on the floor: only a downward v_z changes
    if not np.any(below):
        return p, v
    p, v = p.copy(), v.copy()
    p[..., 2] = np.where(below, floor, p[..., 2])
    v[..., 2] = np.where(below, np.maximum(v[..., 2], 0.0), v[..., 2])
    return p, v


def fly_one(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float, env: Envelope
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One UAV's step inside the envelope: (p, v after the step, the acceleration flown)."""
    flown = limit_one(u, v, dt, env)
    p, v = integrate(p, v, flown, dt)
    if p[2] <= env.floor:
        p, v = ground(p, v, env.floor)
    return p, v, flown


def fly(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float, env: Envelope
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A fleet's step inside the envelope: (p, v after the step, the accelerations flown)."""
    flown = limit(u, v, dt, env)
    p, v = integrate(p, v, flown, dt)
    p, v = ground(p, v, env.floor)
    return p, v, flown
