"""Double-integrator UAV dynamics (eq. 4-5), the one integrator shared by the twin and the edge.

    p' = v        (4)
    v' = u        (5)

Discretisation (our choice; the paper does not give one): zero-order hold on u over one step,
which integrates eq. 4-5 *exactly* for a control held constant during the step:

    p[k+1] = p[k] + dt v[k] + dt^2/2 u[k]
    v[k+1] = v[k] + dt u[k]

The cloud's virtual twin and every edge call this same function, so with the same inputs both
produce bit-identical trajectories.
"""

from __future__ import annotations

import numpy as np


def integrate(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One exact ZOH step of eq. 4-5. Works on one UAV (3,) or a fleet (n, 3); returns new arrays."""
    p_next = p + dt * v + (0.5 * dt * dt) * u
    v_next = v + dt * u
    return p_next, v_next
