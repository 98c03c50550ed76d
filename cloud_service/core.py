"""The cloud's algorithmic core, stepped explicitly: formation plan, virtual twin, control law
(eq. 7-10) and reference schedule. No I/O: the cloud service and the in-process sim both drive it.

Membership: the core controls the UAVs in ``active`` only. A UAV that leaves (its edge vanished)
is no longer controlled and the CVT is re-planned for the rest (`FormationPlan.replan`); its twin
is frozen where it was last seen and stays in the collision-avoidance term as a neighbour to keep
clear of (a UAV whose flight computer died hovers or lands there). A UAV that comes back is
re-anchored to its telemetry and taken back into the CVT.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cloud_service.control import control_law
from cloud_service.formation import FormationPlan
from cloud_service.schedule import ReferenceSchedule
from cloud_service.twin import VirtualTwin
from common.scenario import Scenario


@dataclass(frozen=True)
class CloudStep:
    """What one cloud step produced: the control ``u`` (n, 3) of every twin (zero for inactive
    UAVs), the targets it steered to, and which UAVs are sent their reference this step."""

    step: int
    u: np.ndarray
    targets: np.ndarray
    send: np.ndarray


class CloudCore:
    """Plan + twin + control law + schedule for one fleet."""

    def __init__(self, scenario: Scenario, plan: FormationPlan | None = None):
        self.scenario = scenario
        self.plan = plan or FormationPlan.build(scenario)
        self.twin = VirtualTwin(scenario.start_positions())
        self.schedule = ReferenceSchedule(scenario.schedule, scenario.n_uavs)
        self.next_ref_seq = np.zeros(scenario.n_uavs, dtype=np.int64)
        self._set_members(np.ones(scenario.n_uavs, dtype=bool))
        self.replans = 0

    def _set_members(self, active: np.ndarray) -> None:
        """``active`` (read-only: `set_active` is the only way to change it) and whether it is everyone."""
        self.active = active.copy()
        self.active.setflags(write=False)
        self._all_active = bool(self.active.all())  # checked every step

    def set_active(self, active: np.ndarray, step: int) -> bool:
        """Change the controlled set; re-plan the CVT when it changed. Returns True on a re-plan."""
        active = np.asarray(active, dtype=bool)
        if np.array_equal(active, self.active):
            return False
        left = self.active & ~active
        self.twin.v[left] = 0.0  # a UAV that left is frozen where it was last seen
        self._set_members(active)
        self.plan = self.plan.replan(self.twin.p, active, self.scenario, t=step * self.scenario.dt)
        self.replans += 1
        return True

    def step(self, step: int) -> CloudStep:
        """Compute eq. 10 for every active twin at ``step``, choose the references, advance the twin."""
        sc = self.scenario
        t = step * sc.dt
        targets = self.plan.targets(t)
        v_ref = self.plan.velocity(t)
        u = control_law(self.twin.p, self.twin.v, targets, v_ref, sc.control, sc.obstacles)
        if not self._all_active:
            # a UAV that left stays in the law as a frozen neighbour (its last known position is
            # avoided like any other UAV), but is not controlled
            u[~self.active] = 0.0
        send = self.schedule.select(step, u, self.active)
        self.twin.step(u, sc.dt)
        return CloudStep(step=step, u=u, targets=targets, send=send)

    def take_ref_seq(self, index: int) -> int:
        """The sequence number of the next reference to UAV row ``index`` (per-UAV counter from 0)."""
        seq = int(self.next_ref_seq[index])
        self.next_ref_seq[index] += 1
        return seq
