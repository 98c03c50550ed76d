"""The cloud's algorithmic core, stepped explicitly: formation plan, virtual twin, control law
(eq. 7-10) and reference schedule. No I/O: the cloud service and the in-process sim both drive it.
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
    """What one cloud step produced: the control ``u`` (n, 3) of every twin, the targets it steered
    to, and which UAVs are sent their reference this step."""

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

    def step(self, step: int) -> CloudStep:
        """Compute eq. 10 for every twin at ``step``, choose the references to send, advance the twin."""
        sc = self.scenario
        t = step * sc.dt
        targets = self.plan.targets(t)
        u = control_law(self.twin.p, self.twin.v, targets, self.plan.velocity(t), sc.control, sc.obstacles)
        send = self.schedule.select(step, u)
        self.twin.step(u, sc.dt)
        return CloudStep(step=step, u=u, targets=targets, send=send)

    def take_ref_seq(self, index: int) -> int:
        """The sequence number of the next reference to UAV row ``index`` (per-UAV counter from 0)."""
        seq = int(self.next_ref_seq[index])
        self.next_ref_seq[index] += 1
        return seq
