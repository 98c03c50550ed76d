"""The cloud's algorithmic core, stepped explicitly: formation plan, virtual twin, control law
(eq. 7-10) and reference schedule. No I/O: the cloud service and the in-process sim both drive it.

Membership: the core controls the UAVs in ``active`` only. A UAV that leaves (its edge vanished)
is no longer controlled and the CVT is re-planned for the rest (`FormationPlan.replan`); its twin
is frozen where it was last seen and stays in the collision-avoidance term as a neighbour to keep
clear of (a UAV whose flight computer died hovers or lands there). A UAV that comes back is
re-anchored to its telemetry and taken back into the CVT.

Take-off (`cloud_service.takeoff`): UAVs whose pads are closer than r_s are released in waves;
one not yet released is held on its pad (u = 0) and avoided by the others.

Silent UAVs (`cloud_service.twin.EdgeModel`): when a UAV's telemetry stops, its twin flies what
the edge flies by the edge's own rules (hold, then the failsafe brake) instead of the cloud's
references; the reference is still computed and sent (it may get through).

Send-on-prediction-error (schedule ``predict``): the core mirrors every edge's network
(`cloud_service.mirror`) and its twins fly what those networks output, by the edge's rules, for
every UAV -- the twin is then the edge, bit for bit, while every reference arrives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cloud_service.control import control_law
from cloud_service.formation import FormationPlan
from cloud_service.mirror import EdgeMirror
from cloud_service.schedule import ReferenceSchedule
from cloud_service.takeoff import TakeoffPlan, climb_height, climb_reference
from cloud_service.twin import EdgeModel, VirtualTwin
from common.envelope import Envelope
from common.scenario import Scenario

_REF_STEPS_KEPT = 256  # reference seq -> step entries kept per UAV (telemetry acknowledges recent ones)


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
        pads = scenario.start_positions()
        self.twin = VirtualTwin(pads, Envelope.of(scenario))
        self.takeoff = TakeoffPlan(pads, scenario.control.r_s, scenario.dt, floor=scenario.room.floor,
                                   climb_height=climb_height(scenario.control))
        self.edges = EdgeModel(scenario.n_uavs, max(1, int(round(scenario.failsafe.silence_s / scenario.dt))),
                               scenario.failsafe.kv_hold)
        self.schedule = ReferenceSchedule(scenario.schedule, scenario.n_uavs)
        # send-on-prediction-error: the twin flies what the mirrored edge networks fly
        self.mirror = EdgeMirror(scenario) if scenario.schedule.kind == "predict" else None
        self.next_ref_seq = np.zeros(scenario.n_uavs, dtype=np.int64)
        self._ref_steps: list[dict[int, int]] = [{} for _ in range(scenario.n_uavs)]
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
        u = control_law(self.twin.p, self.twin.v, targets, v_ref, sc.control, sc.obstacles, sc.room)
        if not self._all_active:
            # a UAV that left stays in the law as a frozen neighbour (its last known position is
            # avoided like any other UAV), but is not controlled
            u[~self.active] = 0.0
        if not self.takeoff.done:
            u[~self.takeoff.update(self.twin.p, targets[:, 2])] = 0.0  # held on its pad until its wave goes
            climbing = self.takeoff.climbing & self.active
            blend = self.takeoff.handing_over & self.active
            if climbing.any() or blend.any():
                goal = np.broadcast_to(self.takeoff.goal(targets[:, 2]), (sc.n_uavs,))
                ramp = climbing | blend
                climb = climb_reference(self.twin.p[ramp], self.twin.v[ramp], goal[ramp], sc.control, sc.dt)
                w = np.where(climbing[ramp], 0.0, self.takeoff.law_weight[ramp])[:, None]
                u[ramp] = (1.0 - w) * climb + w * u[ramp]
        mirror = self.mirror
        send = self.schedule.select(step, u, self.active, None if mirror is None else mirror.u_hat)
        if mirror is None:
            flown = self.edges.apply(step, u, self.twin.v)
            if not self._all_active and flown is not u:
                flown[~self.active] = 0.0
        else:  # the edges it hears get their reference; each flies its network's output by its rules
            flown = mirror.step(u, send & ~self.edges.silent, self.twin.v)
            if not self._all_active:
                flown = np.where(self.active[:, None], flown, 0.0)
        self.twin.step(flown, sc.dt)
        return CloudStep(step=step, u=u, targets=targets, send=send)

    def take_ref_seq(self, index: int, step: int = -1) -> int:
        """The sequence number of the next reference to UAV row ``index`` (per-UAV counter from 0),
        remembered with the ``step`` it is for."""
        seq = int(self.next_ref_seq[index])
        self.next_ref_seq[index] += 1
        if step >= 0:
            steps = self._ref_steps[index]
            steps[seq] = step
            if len(steps) > _REF_STEPS_KEPT:
                del steps[min(steps)]
        return seq

    def heard(self, index: int, u_hat: np.ndarray, ref_seq: int, step: int) -> None:
        """Telemetry of UAV row ``index`` up to ``step`` arrived, acknowledging reference ``ref_seq``."""
        self.edges.heard(index, u_hat, self._ref_steps[index].get(ref_seq, step))

    def lost(self, index: int) -> None:
        """The telemetry expected from UAV row ``index`` did not arrive: model its edge as silent."""
        self.edges.lost(index)
