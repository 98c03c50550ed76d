"""The formation plan: CVT targets (Table 1) assigned to UAVs, moved with the flock.

``targets(t)`` gives every UAV's ``c_v_i`` of eq. 7: the assigned CVT generator, translated by
``flock.velocity * (t - flock.start_s)`` once the flock has started moving; ``velocity(t)`` is
the matching reference velocity used by the Kv term of the control law.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from cloud_service.lloyd import FreeMask, assign_targets, lloyd_cvt
from common import geometry
from common.scenario import Flock, Scenario, surface_range


def free_space(scenario: Scenario) -> FreeMask:
    """Where a formation target may lie: at least r_o (`surface_range`) from every obstacle
    surface and room face, so no surface's spring-damper acts on a UAV at its target."""
    margin = surface_range(scenario.control)
    return functools.partial(geometry.free_mask, obstacles=scenario.obstacles, room=scenario.room, margin=margin)


@dataclass(frozen=True)
class FormationPlan:
    """Assigned CVT targets ``base_targets`` (n, 3; row i = UAV id i + 1) and the flock motion."""

    base_targets: np.ndarray
    flock: Flock

    @classmethod
    def build(cls, scenario: Scenario) -> FormationPlan:
        """Lloyd (Table 1) seeded from ``default_rng([seed, 2])``, assigned from the start positions."""
        rng = np.random.default_rng([scenario.seed, 2])
        generators = lloyd_cvt(scenario.region, scenario.n_uavs, scenario.lloyd, rng, free=free_space(scenario))
        base = assign_targets(scenario.start_positions(), generators)
        base.setflags(write=False)
        return cls(base_targets=base, flock=scenario.flock)

    @functools.cached_property
    def _flock_velocity(self) -> np.ndarray:
        """``flock.velocity`` as a read-only (3,) array (cached: `offset` runs every step)."""
        v = np.array(self.flock.velocity, dtype=np.float64)
        v.setflags(write=False)
        return v

    def offset(self, t: float) -> np.ndarray:
        """(3,) translation of the formation at time t: v_flock * max(0, t - start_s)."""
        if math.isinf(self.flock.start_s) or t <= self.flock.start_s:
            return np.zeros(3)
        return self._flock_velocity * (t - self.flock.start_s)

    def targets(self, t: float) -> np.ndarray:
        """(n, 3) formation targets c_v(t) of eq. 7 at time t (a new array)."""
        return self.base_targets + self.offset(t)

    def velocity(self, t: float) -> np.ndarray:
        """(3,) the flock's reference velocity v_flock(t): zero before ``start_s``."""
        if math.isinf(self.flock.start_s) or t < self.flock.start_s:
            return np.zeros(3)
        return np.asarray(self.flock.velocity, dtype=np.float64)

    def replan(
        self,
        positions: np.ndarray,
        active: np.ndarray,
        scenario: Scenario,
        t: float | None = None,
    ) -> FormationPlan:
        """A new plan whose CVT covers Q with the ``active`` UAVs only (e.g. one dropped out).

        Lloyd is warm-started from the active UAVs' old targets and seeded from
        ``default_rng([seed, 3, *active ids])``, so a replan is deterministic. The new generators
        are assigned to the active UAVs from their current ``positions`` brought back to the
        formation frame (minus ``offset(t)``; if ``t`` is None, minus the active UAVs' mean
        offset from their old targets). Inactive rows keep their old targets.
        """
        active = np.asarray(active, dtype=bool)
        positions = np.asarray(positions, dtype=np.float64)
        n = self.base_targets.shape[0]
        if active.shape != (n,) or positions.shape != (n, 3):
            raise ValueError(f"replan: need positions ({n}, 3) and active ({n},)")
        base = np.array(self.base_targets, dtype=np.float64)
        idx = np.flatnonzero(active)
        if idx.size == 0:
            out = base
        else:
            rng = np.random.default_rng([scenario.seed, 3, *(int(i) + 1 for i in idx)])
            generators = lloyd_cvt(scenario.region, idx.size, scenario.lloyd, rng, init=base[idx],
                                   free=free_space(scenario))
            shift = (positions[idx] - base[idx]).mean(axis=0) if t is None else self.offset(t)
            base[idx] = assign_targets(positions[idx] - shift, generators)
            out = base
        out.setflags(write=False)
        return FormationPlan(base_targets=out, flock=self.flock)
