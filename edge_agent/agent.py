"""The edge agent's core: one UAV's SNN (eq. 1-3) and its own plant (eq. 4-5), stepped explicitly.

The edge flies on the SNN's output ``u_hat``. Modes, decided from how long the cloud has been
silent (no reference):

- ``track``: references arrive as the schedule promises (silence <= the schedule's gap);
- ``hold``: the cloud is silent; the UAV keeps flying on its SNN, which runs on its own dynamics;
- ``failsafe``: silent for longer than ``failsafe.silence_s``: like an autopilot's link-loss
  failsafe the UAV stops following the SNN and brakes to a hover, ``u = -kv_hold * v``.

A reference ends ``hold``/``failsafe`` at once. Whatever the mode, the plant flies inside the
physical envelope (`common.envelope`): |u| <= u_max, |v| <= v_max, never below the floor, so no
reference (forged, buggy or a spike burst) can make the UAV pull more than it can.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.envelope import Envelope, fly_one
from common.scenario import Scenario
from common.snn import edge_network, reference_gap, snn_seed

MODES = ("track", "hold", "failsafe")
__all__ = ["MODES", "EdgeCore", "EdgeStep", "snn_seed"]


class EdgeStep(NamedTuple):
    """One step's result (immutable; a NamedTuple is built ~3x faster than a frozen dataclass)."""

    u_hat: np.ndarray  # the SNN output this step
    u_applied: np.ndarray  # what the plant flew on (u_hat or the failsafe brake, inside the envelope)
    spikes: int
    fired: np.ndarray
    mode: str


class EdgeCore:
    """One UAV: SNN + double integrator + link-loss modes."""

    def __init__(self, scenario: Scenario, uav_id: int, p0: np.ndarray, v0: np.ndarray | None = None):
        self.scenario = scenario
        self.uav_id = uav_id
        self.dt = scenario.dt
        self.snn = edge_network(scenario, uav_id)
        self._inv_vmax = 1.0 / scenario.control.v_max
        self.p = np.array(p0, dtype=float)
        self.v = np.zeros(3) if v0 is None else np.array(v0, dtype=float)
        self.track_gap = reference_gap(scenario.schedule)
        self.failsafe_after = max(1, int(round(scenario.failsafe.silence_s / scenario.dt)))
        self.silent_steps = 0
        self.mode = "track"
        self.envelope = Envelope.of(scenario)

    def step(self, u_ref: np.ndarray | None) -> EdgeStep:
        """One step: feed the reference (or nothing) to the SNN, fly the plant on its output."""
        silent = self.silent_steps = 0 if u_ref is not None else self.silent_steps + 1
        snn = self.snn
        # predict mode: the network predicts within the reference gap it learned on, then holds
        # (`common.snn.edge_inputs`, written out: this is the hot path)
        u_hat = snn.step(u_ref, self.v * self._inv_vmax, silent <= self.track_gap)
        if silent > self.failsafe_after:
            mode = "failsafe"
            u_applied = -self.scenario.failsafe.kv_hold * self.v
        else:
            mode = "track" if silent <= self.track_gap else "hold"
            u_applied = u_hat
        self.mode = mode
        self.p, self.v, u_applied = fly_one(self.p, self.v, u_applied, self.dt, self.envelope)
        return EdgeStep(u_hat, u_applied, snn.spikes_last_step, snn.fired_last_step, mode)
