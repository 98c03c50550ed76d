"""The cloud's mirror of every edge's network, for the send-on-prediction-error schedule.

An edge's SNN is a deterministic function of its seed and its inputs (`common.snn`): the references
it gets, its velocity, and how long it has heard nothing (`common.snn.edge_inputs`). The cloud
holds the same networks (`common.snn_batch.SpikeCodingNetworkBatch`, bit-identical to the edge's
`SpikeCodingNetwork` s, the same seeds) and steps them with the references it sends to the UAVs it
hears and with its twin's velocities. With the twin flying what the mirror outputs (by the edge's
rules: its output, the failsafe brake after ``failsafe.silence_s``), twin and edge receive the same
inputs and stay identical bit for bit as long as every reference arrives; so the cloud knows what
each edge will fly and sends a reference only when that drifts from the law by more than the
schedule's bound (`cloud_service.schedule`). When references are lost the mirror drifts from its
edge until the next references pull both back to u; telemetry re-anchors the twin's plant.
"""

from __future__ import annotations

import numpy as np

from common.scenario import Scenario
from common.snn import SENSED, reference_gap, snn_seed
from common.snn_batch import SpikeCodingNetworkBatch


class EdgeMirror:
    """The edges' networks and link-loss counters, stepped with the cloud's view of their inputs."""

    def __init__(self, scenario: Scenario):
        sc = scenario
        n = sc.n_uavs
        self.batch = SpikeCodingNetworkBatch(sc.snn, sc.dt, [snn_seed(sc, i + 1) for i in range(n)], n_in=SENSED,
                                             u_scale=sc.control.u_max)
        self.gap = reference_gap(sc.schedule)
        self.failsafe_steps = max(1, int(round(sc.failsafe.silence_s / sc.dt)))
        self.kv_hold = sc.failsafe.kv_hold
        self.inv_vmax = 1.0 / sc.control.v_max
        self.silent = np.zeros(n, dtype=np.int64)  # steps since each edge's last (mirrored) reference
        self.u_hat = np.zeros((n, 3))  # each edge's output of its last step

    def step(self, u: np.ndarray, delivered: np.ndarray, v: np.ndarray) -> np.ndarray:
        """One step of every edge: ``u`` (n, 3) the references, ``delivered`` (n,) which edges get
        theirs, ``v`` (n, 3) their velocities. Returns what each edge flies (its output, or the
        failsafe brake), before the envelope (the twin's plant applies it, as the edge's does)."""
        self.silent = np.where(delivered, 0, self.silent + 1)
        self.u_hat = self.batch.step(u, delivered, v * self.inv_vmax, self.silent <= self.gap)
        brake = self.silent > self.failsafe_steps
        if not brake.any():
            return self.u_hat
        out = self.u_hat.copy()
        out[brake] = -self.kv_hold * v[brake]
        return out
