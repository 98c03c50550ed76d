"""The virtual twin: the cloud's model of every UAV, a double-integrator fleet (eq. 4-5).

The twin integrates the cloud's own control ``u`` with the integrator shared with the edge
(`common.dynamics.integrate`). With twin synchronisation on, the cloud re-anchors a UAV's twin to
the state its edge reported, so the next references are computed from where the real UAV is.
"""

from __future__ import annotations

import numpy as np

from common.dynamics import integrate


class VirtualTwin:
    """Positions and velocities (n, 3) of the twin fleet, stepped explicitly."""

    def __init__(self, p0: np.ndarray, v0: np.ndarray | None = None):
        self.p = np.array(p0, dtype=float)
        self.v = np.zeros_like(self.p) if v0 is None else np.array(v0, dtype=float)

    def step(self, u: np.ndarray, dt: float) -> None:
        """Advance every twin by one step under ``u`` (n, 3)."""
        self.p, self.v = integrate(self.p, self.v, u, dt)

    def reanchor(self, index: int, p: np.ndarray, v: np.ndarray) -> None:
        """Replace twin ``index``'s state by the state its edge reported."""
        self.p[index] = p
        self.v[index] = v
