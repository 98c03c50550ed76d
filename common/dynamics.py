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

_F64 = np.dtype(np.float64)
_ONE_UAV = ((3,), (3,), (3,), _F64, _F64, _F64)


def integrate(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One exact ZOH step of eq. 4-5. Works on one UAV (3,) or a fleet (n, 3); returns new arrays."""
    h = 0.5 * dt * dt
    if type(p) is type(v) is type(u) is np.ndarray and (
            (p.shape, v.shape, u.shape, p.dtype, v.dtype, u.dtype) == _ONE_UAV):
        # the same float64 operations on Python floats: one UAV costs ~2x less than in 5 numpy calls
        p0, p1, p2 = p.tolist()
        v0, v1, v2 = v.tolist()
        u0, u1, u2 = u.tolist()
        return (np.array([p0 + dt * v0 + h * u0, p1 + dt * v1 + h * u1, p2 + dt * v2 + h * u2]),
                np.array([v0 + dt * u0, v1 + dt * u1, v2 + dt * u2]))
    p_next = p + dt * v + h * u
    v_next = v + dt * u
    return p_next, v_next
