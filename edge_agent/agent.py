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
from edge_agent.snn import SpikeCodingNetwork

MODES = ("track", "hold", "failsafe")
SENSED = 3  # the SNN's input currents (predict mode): the UAV's velocity / v_max


class EdgeStep(NamedTuple):
    """One step's result (immutable; a NamedTuple is built ~3x faster than a frozen dataclass)."""

    u_hat: np.ndarray  # the SNN output this step
    u_applied: np.ndarray  # what the plant flew on (u_hat or the failsafe brake, inside the envelope)
    spikes: int
    fired: np.ndarray
    mode: str


def snn_seed(scenario: Scenario, uav_id: int) -> list[int]:
    """The SNN's seed: a function of the scenario seed and the UAV id only (same in sim and fleet)."""
    return [scenario.seed, 3, uav_id]


def edge_snn(scenario: Scenario, uav_id: int) -> SpikeCodingNetwork:
    """UAV ``uav_id``'s network: its seed, the envelope's u_max as the dendrites' scale and, in
    predict mode, `SENSED` input currents (`sensed`)."""
    return SpikeCodingNetwork(scenario.snn, scenario.dt, n_out=3, seed=snn_seed(scenario, uav_id), n_in=SENSED,
                              u_scale=scenario.control.u_max)


def sensed(scenario: Scenario, v: np.ndarray) -> np.ndarray:
    """The SNN's input currents from what the UAV senses: its velocity / v_max."""
    return v * (1.0 / scenario.control.v_max)


class EdgeCore:
    """One UAV: SNN + double integrator + link-loss modes."""

    def __init__(self, scenario: Scenario, uav_id: int, p0: np.ndarray, v0: np.ndarray | None = None):
        self.scenario = scenario
        self.uav_id = uav_id
        self.dt = scenario.dt
        self.snn = edge_snn(scenario, uav_id)
        self._inv_vmax = 1.0 / scenario.control.v_max
        self.p = np.array(p0, dtype=float)
        self.v = np.zeros(3) if v0 is None else np.array(v0, dtype=float)
        sched = scenario.schedule
        self.track_gap = sched.max_silence if sched.kind == "event" else sched.period
        self.failsafe_after = max(1, int(round(scenario.failsafe.silence_s / scenario.dt)))
        self.silent_steps = 0
        self.mode = "track"
        self.envelope = Envelope.of(scenario)

    def step(self, u_ref: np.ndarray | None) -> EdgeStep:
        """One step: feed the reference (or nothing) to the SNN, fly the plant on its output."""
        silent = self.silent_steps = 0 if u_ref is not None else self.silent_steps + 1
        snn = self.snn
        u_hat = snn.step(u_ref, self.v * self._inv_vmax)  # = sensed(scenario, v), without the call
        if silent > self.failsafe_after:
            mode = "failsafe"
            u_applied = -self.scenario.failsafe.kv_hold * self.v
        else:
            mode = "track" if silent <= self.track_gap else "hold"
            u_applied = u_hat
        self.mode = mode
        self.p, self.v, u_applied = fly_one(self.p, self.v, u_applied, self.dt, self.envelope)
        return EdgeStep(u_hat, u_applied, snn.spikes_last_step, snn.fired_last_step, mode)
