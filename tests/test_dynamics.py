"""The double integrator (common/dynamics.py, eq. 4-5): the one-UAV fast path equals the array form."""

from __future__ import annotations

import numpy as np

from common.dynamics import integrate


def _array_form(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    return p + dt * v + (0.5 * dt * dt) * u, v + dt * u  # the array form, as written before the fast path


def test_one_uav_fast_path_is_bit_identical() -> None:
    rng = np.random.default_rng(0)
    special = [0.0, -0.0, 1e-310, -1e-310, 1e300, -1e300, 1.0, -1.0]
    for trial in range(2000):
        p, v, u = (rng.standard_normal(3) * 10.0 ** rng.integers(-8, 8, 3) for _ in range(3))
        if trial % 4 == 0:
            p, v, u = (rng.choice(special, 3) for _ in range(3))
        dt = float(rng.choice([0.01, 0.02, 1e-3, 0.1]))
        got, want = integrate(p, v, u, dt), _array_form(p, v, u, dt)
        for g, w in zip(got, want, strict=True):
            assert g.dtype == w.dtype and g.shape == w.shape
            assert g.tobytes() == w.tobytes(), (p, v, u, dt)  # bits, signed zeros included


def test_other_shapes_and_dtypes_take_the_array_form() -> None:
    rng = np.random.default_rng(1)
    cases = [
        (rng.standard_normal((5, 3)), rng.standard_normal((5, 3)), rng.standard_normal((5, 3))),  # a fleet
        (rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal(3).astype(np.float32)),
        (rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal(1)),  # broadcast u
        (rng.standard_normal(2), rng.standard_normal(2), rng.standard_normal(2)),
        ([0.5, -1.0, 2.0], rng.standard_normal(3), rng.standard_normal(3)),  # a list broadcasts, as before
    ]
    for p, v, u in cases:
        for g, w in zip(integrate(p, v, u, 0.01), _array_form(p, v, u, 0.01), strict=True):
            assert g.dtype == w.dtype and g.shape == w.shape and g.tobytes() == w.tobytes()
