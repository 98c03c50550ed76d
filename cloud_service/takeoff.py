"""Take-off from close pads: a staggered release, so UAVs whose pads are closer than r_s never
climb side by side.

Real take-off pads are often closer together than the safety range r_s. Released all at once,
eq. 9 would push every such pair apart at the same moment (before saturation, references of
thousands of m/s^2). Instead the pads are split into *waves* in which no two pads are closer
than r_s (greedy colouring of the "closer than r_s" graph, UAVs in id order: wave 0 gets every UAV
it can, then wave 1, ...). Wave 0 flies at once; wave w + 1 is released when every UAV already
flying is at least r_s from every pad still occupied, so a released UAV always starts clear of the
flying ones. A UAV not yet released is held on its pad (u = 0); the others avoid it like any
neighbour. ``WAVE_TIMEOUT_S`` bounds a wave's wait (a target right above a pad would otherwise
hold the rest back forever).

Pads at least r_s apart make a single wave: everything flies at step 0, as without this module.
The report says when take-off ended (the first step with every pair at least r_s apart).
"""

from __future__ import annotations

import numpy as np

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


class TakeoffPlan:
    """Which UAVs may fly at each step; stepped by the cloud with its twin's positions."""

    def __init__(self, pads: np.ndarray, r_s: float, dt: float):
        self.pads = np.asarray(pads, dtype=np.float64)
        self.r_s = r_s
        self.wave = waves(self.pads, r_s)
        self.n_waves = int(self.wave.max()) + 1 if self.wave.size else 0
        self.current = 0  # the highest wave released
        self.released = self.wave == 0
        self._timeout_steps = max(1, int(round(WAVE_TIMEOUT_S / dt)))
        self._since = 0

    @property
    def done(self) -> bool:
        return self.current >= self.n_waves - 1

    def release_all(self) -> None:
        """Every wave flies (a cloud that resumes a run mid-flight)."""
        self.current = max(self.n_waves - 1, 0)
        self.released = np.ones_like(self.released)

    def update(self, positions: np.ndarray) -> np.ndarray:
        """Release the next wave when the flying UAVs are clear of the occupied pads (or its wait
        timed out); returns ``released`` (n,) bool (read it, do not modify it)."""
        if self.done:
            return self.released
        self._since += 1
        waiting = ~self.released
        flying = np.flatnonzero(self.released)
        gap = np.linalg.norm(positions[flying][:, None, :] - self.pads[waiting][None, :, :], axis=-1)
        if gap.size == 0 or gap.min() >= self.r_s or self._since >= self._timeout_steps:
            self.current += 1
            self.released = self.wave <= self.current
            self._since = 0
        return self.released
