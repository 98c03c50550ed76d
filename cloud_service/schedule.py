"""Reference schedules: at which steps the cloud sends a UAV its control reference.

- ``paper``: every step for the first ``continuous_steps`` steps (the learning phase), then every
  ``period``-th step (the paper, Sec. II.A: 50 continuous steps, then every 5).
- ``periodic``: every ``period``-th step from step 0.
- ``event``: send-on-delta: a UAV gets a reference when its ``u`` differs from the last one sent to
  it by more than ``threshold`` (Euclidean norm), or after ``max_silence`` steps as a heartbeat;
  the first step always sends.
- ``predict``: send-on-prediction-error: as ``event``, but against what the edge flies now -- its
  network's output, which the cloud knows from its mirror of that network (`cloud_service.mirror`)
  -- instead of the last ``u`` sent: a reference goes out only when the edge's own prediction has
  drifted from the law by more than ``threshold``.

`ReferenceSchedule.select` is the only stateful part (the event schedule remembers what it sent);
the cloud calls it once per step, in step order.
"""

from __future__ import annotations

import numpy as np

from common.clock import is_fixed_send_step
from common.scenario import Schedule


class ReferenceSchedule:
    """Decides, step by step, which UAVs are sent a reference."""

    def __init__(self, schedule: Schedule, n_uavs: int):
        self.schedule = schedule
        self.n = n_uavs
        self._last_u = np.full((n_uavs, 3), np.nan)
        self._last_step = np.full(n_uavs, -(10**9), dtype=np.int64)

    def select(self, step: int, u: np.ndarray, allowed: np.ndarray | None = None,
               predicted: np.ndarray | None = None) -> np.ndarray:
        """Boolean mask (n,) of the UAVs that get ``u[i]`` sent at ``step`` (only ``allowed`` ones);
        records the sends. ``predicted`` (n, 3): for ``predict``, what each edge flies now."""
        if self.schedule.kind in ("paper", "periodic"):
            if not is_fixed_send_step(self.schedule, step):
                return np.zeros(self.n, dtype=bool)  # nothing sent, nothing to record
            mask = np.ones(self.n, dtype=bool)
        else:
            ref = predicted if self.schedule.kind == "predict" and step > 0 else self._last_u
            delta = np.linalg.norm(u - ref, axis=1)
            stale = (step - self._last_step) >= self.schedule.max_silence
            mask = ~(delta <= self.schedule.threshold) | stale  # NaN (never sent) -> send
        if allowed is not None:
            mask &= allowed
        if mask.all():  # the usual send step: plain copies instead of boolean indexing
            self._last_u[...] = u
            self._last_step[...] = step
        else:
            self._last_u[mask] = u[mask]
            self._last_step[mask] = step
        return mask
