"""The virtual twin: the cloud's model of every UAV, a double-integrator fleet (eq. 4-5) inside
the physical envelope (`common.envelope`), the same the edge's plant flies in.

With twin synchronisation on, the cloud re-anchors a UAV's twin to the state its edge reported,
so the next references are computed from where the real UAV is. When a UAV's telemetry stops
(a partition, a loss burst) the twin does not fly on with the cloud's references, which the edge
may not be getting: it follows what that edge does by the edge's own rules (edge_agent/agent.py):

- ``hold``: the edge flies on its SNN, whose output holds what it last reproduced; the twin flies
  the last ``u_hat`` the edge reported;
- ``failsafe``: once the edge has heard no reference for more than ``failsafe.silence_s`` (counted
  from the last reference its telemetry acknowledged), it brakes to a hover, ``u = -kv_hold v``;
  so does the twin.

So the cloud steers the other UAVs around where the silent UAV really is, and at the heal the
re-anchored state is close to the twin's.
"""

from __future__ import annotations

import numpy as np

from common.envelope import Envelope, fly


class VirtualTwin:
    """Positions and velocities (n, 3) of the twin fleet, stepped explicitly."""

    def __init__(self, p0: np.ndarray, env: Envelope, v0: np.ndarray | None = None):
        self.p = np.array(p0, dtype=float)
        self.v = np.zeros_like(self.p) if v0 is None else np.array(v0, dtype=float)
        self.env = env

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Advance every twin by one step under ``u`` (n, 3); returns the accelerations flown."""
        self.p, self.v, flown = fly(self.p, self.v, u, dt, self.env)
        return flown

    def reanchor(self, index: int, p: np.ndarray, v: np.ndarray) -> None:
        """Replace twin ``index``'s state by the state its edge reported."""
        self.p[index] = p
        self.v[index] = v


class EdgeModel:
    """What the cloud knows of each edge's link-loss mode: which UAVs are silent (no telemetry),
    the last ``u_hat`` each reported and the step of the last reference each acknowledged."""

    def __init__(self, n: int, failsafe_steps: int, kv_hold: float):
        self.silent = np.zeros(n, dtype=bool)
        self.u_hat = np.zeros((n, 3))
        self.last_ref_step = np.zeros(n, dtype=np.int64)
        self.failsafe_steps = failsafe_steps
        self.kv_hold = kv_hold

    def heard(self, index: int, u_hat: np.ndarray, last_ref_step: int) -> None:
        """Telemetry arrived: the edge is tracking; remember its last output and reference."""
        self.silent[index] = False
        self.u_hat[index] = u_hat
        self.last_ref_step[index] = last_ref_step

    def lost(self, index: int) -> None:
        """The telemetry the cloud expected did not come: model the edge as hearing nothing."""
        self.silent[index] = True

    def apply(self, step: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``u`` with each silent UAV's row replaced by what its edge flies at ``step`` (hold on
        its last output, or the failsafe brake after ``failsafe_steps`` without a reference)."""
        if not self.silent.any():
            return u
        out = u.copy()
        idx = np.flatnonzero(self.silent)
        brake = step - self.last_ref_step[idx] > self.failsafe_steps
        out[idx] = np.where(brake[:, None], -self.kv_hold * v[idx], self.u_hat[idx])
        return out
