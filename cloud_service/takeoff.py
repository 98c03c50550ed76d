"""Take-off from close pads: a staggered release, so UAVs whose pads are closer than r_s never
climb side by side.

Real take-off pads are often closer together than the safety range r_s. Released all at once,
eq. 9 would push every such pair apart at the same moment (before saturation, references of
thousands of m/s^2). Instead the pads are split into *waves* in which no two pads are closer
than r_s (greedy colouring of the "closer than r_s" graph, UAVs in id order: wave 0 gets every UAV
it can, then wave 1, ...). Wave 0 flies at once; wave w + 1 is released when every UAV already
flying is at least r_s from the climb column of every pad still occupied (the segment a released
UAV climbs, below), so a released UAV climbs clear of the flying ones. A UAV not yet released is
held on its pad (u = 0); the others avoid it like any neighbour. ``WAVE_TIMEOUT_S`` bounds a
wave's wait (a target right above a pad would otherwise hold the rest back forever).

A released UAV first *climbs*: straight up from its pad (horizontal velocity damped, eq. 7's
climb at half v_max, inside u_max) until it is `climb_height` above the floor, where the floor's
safety term leaves half the budget to the rest of the law, or at a lower target's altitude.
Only then does the full law (formation, eq. 8-9, walls) steer it, blended in over ``HANDOVER_S``.
UAVs of one wave climb side by side at their pads' horizontal distance (>= r_s), so they cannot
meet; a UAV flying past a climbing one avoids it like any neighbour. Without the climb a UAV on a pad near a wall or a
neighbour would be pushed sideways along the floor by a saturated safety term with no budget
left to leave it.

Pads at least r_s apart make a single wave; pads at or above ``climb_height`` need no climb.
The report says when take-off ended (the first step with every pair at least r_s apart).
"""

from __future__ import annotations

import math

import numpy as np

from common.scenario import Control, surface_range

_EPS = 1e-12

#: After a climb the full law takes over linearly within this time (s): the climb's braking
#: reference and the law's first one differ by up to ~1.5 u_max, too much for one step.
HANDOVER_S = 0.25

#: Longest wait (s) for the previous waves to clear the pads before the next wave goes anyway.
WAVE_TIMEOUT_S = 4.0


def waves(pads: np.ndarray, r_s: float) -> np.ndarray:
    """(n,) wave index per UAV: no two pads of one wave closer than ``r_s`` (greedy, id order)."""
    pads = np.asarray(pads, dtype=np.float64)
    n = pads.shape[0]
    wave = np.full(n, -1, dtype=np.int64)
    close = np.linalg.norm(pads[:, None, :] - pads[None, :, :], axis=-1) < r_s
    np.fill_diagonal(close, False)
    for i in range(n):
        taken = set(wave[close[i]].tolist())
        w = 0
        while w in taken:
            w += 1
        wave[i] = w
    return wave


def climb_height(control: Control) -> float:
    """Where a climb from the floor ends: the height at which the floor's safety term (eq. 9 at
    the floor, range r_o, shifted profile) is down to half the budget u_max,
    h = r_s + sqrt(kc1 / (u_max / 2 + kc1 / (r_o - r_s)^2)); r_s without a limit or a spring."""
    r_o = surface_range(control)
    if control.u_max <= 0 or control.kc1 <= 0:
        return control.r_s
    return control.r_s + math.sqrt(control.kc1 / (0.5 * control.u_max + control.kc1 / (r_o - control.r_s) ** 2))


def climb_reference(p: np.ndarray, v: np.ndarray, goal_z: np.ndarray, control: Control,
                    dt: float | None = None) -> np.ndarray:
    """The climb's acceleration (m, 3) for UAVs at ``p``, ``v`` (m, 3) toward the heights
    ``goal_z`` (m,): horizontal velocity damped (-Kv v_xy); vertically a speed profile
    v_z* = min(v_max / 2, sqrt(u_max (goal - z))) (up at half speed, braking at u_max / 2 near the
    goal), tracked with gain Kv_z plus the profile's own deceleration as feed-forward, so the UAV
    arrives nearly at rest; |u| <= u_max."""
    kv = np.asarray(control.kv)
    rest = np.maximum(goal_z - p[:, 2], 0.0)
    u = np.empty_like(p)
    u[:, 0] = -kv[0] * v[:, 0]
    u[:, 1] = -kv[1] * v[:, 1]
    if control.u_max > 0:
        v_up = np.minimum(0.5 * control.v_max, np.sqrt(control.u_max * rest))
        braking = v_up < 0.5 * control.v_max
        on = np.clip(v[:, 2] / np.maximum(v_up, _EPS), 0.0, 1.0)  # how far along the profile it flies
        u[:, 2] = kv[2] * (v_up - v[:, 2]) - np.where(braking, 0.5 * control.u_max * on, 0.0)
        if dt is not None:
            u[:, 2] = np.maximum(u[:, 2], -np.maximum(v[:, 2], 0.0) / dt)
        norm = np.linalg.norm(u, axis=1)
        over = norm > control.u_max
        u[over] *= (control.u_max / norm[over])[:, None]
    else:
        u[:, 2] = kv[2] * (rest - v[:, 2])
    return u


class TakeoffPlan:
    """Which UAVs may fly at each step, and which are still climbing from their pads; stepped by
    the cloud with its twin's positions and velocities."""

    def __init__(self, pads: np.ndarray, r_s: float, dt: float, floor: float = 0.0,
                 climb_height: float = 0.0):
        self.pads = np.asarray(pads, dtype=np.float64)
        self.r_s = r_s
        self.wave = waves(self.pads, r_s)
        self.n_waves = int(self.wave.max()) + 1 if self.wave.size else 0
        self.current = 0  # the highest wave released
        self.released = self.wave == 0
        self._timeout_steps = max(1, int(round(WAVE_TIMEOUT_S / dt)))
        self._since = 0
        self.floor = floor
        self.climb_height = climb_height
        self._to_climb = self.pads[:, 2] - floor < climb_height  # (n,) still to climb or climbing
        self._climbing = self._to_climb & self.released
        # (n,) the full law's weight after a climb: 0 when the climb ends, 1 after HANDOVER_S
        self.law_weight = np.where(self._to_climb, 0.0, 1.0)
        self._weight_step = min(1.0, dt / HANDOVER_S)

    @property
    def done(self) -> bool:
        return self.current >= self.n_waves - 1 and not self._to_climb.any() and bool(np.all(self.law_weight >= 1.0))

    @property
    def handing_over(self) -> np.ndarray:
        """(n,) bool: climbed, and the full law not yet at full weight (`law_weight`)."""
        return ~self._to_climb & (self.law_weight < 1.0)

    def _column_gaps(self, flying: np.ndarray, pads: np.ndarray) -> np.ndarray:
        """(f, w) distances from flying UAVs to the climb columns of waiting pads: the vertical
        segments from each pad up to `climb_height` above the floor (the pad itself when it is
        higher), where a released UAV will climb without looking around."""
        horizontal = np.linalg.norm(flying[:, None, :2] - pads[None, :, :2], axis=-1)
        bottom = pads[None, :, 2]
        top = np.maximum(bottom, self.floor + self.climb_height)
        z = flying[:, None, 2]
        dz = np.maximum(np.maximum(bottom - z, z - top), 0.0)
        return np.hypot(horizontal, dz)

    def goal(self, target_z: np.ndarray | None) -> np.ndarray | float:
        """The height (m, absolute) each climb ends at: `climb_height` above the floor, or the
        target's altitude ``target_z`` (n,) when that is lower."""
        top = self.floor + self.climb_height
        return top if target_z is None else np.minimum(top, target_z)

    @property
    def climbing(self) -> np.ndarray:
        """(n,) bool: released and climbing (read it, do not modify it)."""
        return self._climbing

    def release_all(self) -> None:
        """Every wave flies and nobody climbs (a cloud that resumes a run mid-flight)."""
        self.current = max(self.n_waves - 1, 0)
        self.released = np.ones_like(self.released)
        self._to_climb = np.zeros_like(self._to_climb)
        self._climbing = self._to_climb
        self.law_weight = np.ones_like(self.law_weight)

    def update(self, positions: np.ndarray, target_z: np.ndarray | None = None) -> np.ndarray:
        """Release the next wave when the flying UAVs are clear of the occupied pads (or its wait
        timed out), end the climbs that reached their `goal` (``target_z`` (n,): the targets'
        altitudes); returns ``released`` (n,) bool (read it, do not
        modify it)."""
        over = ~self._to_climb & (self.law_weight < 1.0)
        if over.any():
            self.law_weight[over] = np.minimum(1.0, self.law_weight[over] + self._weight_step)
        if self._to_climb.any():
            height = positions[:, 2] - self.floor
            self._to_climb = self._to_climb & ~(self.released & (height >= self.goal(target_z) - self.floor - 1e-3))
        if self.current < self.n_waves - 1:
            self._since += 1
            gap = self._column_gaps(positions[self.released], self.pads[~self.released])
            if gap.size == 0 or gap.min() >= self.r_s or self._since >= self._timeout_steps:
                self.current += 1
                self.released = self.wave <= self.current
                self._since = 0
        self._climbing = self._to_climb & self.released
        return self.released
