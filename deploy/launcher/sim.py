"""In-process reference run (`neurotwin sim`): the cloud and edge cores in one process.

The loop follows the lockstep batches of `common.clock.batch_plan` exactly as the distributed
fleet does, and every reference and state message goes through the real wire encoding, so the
sim's numbers (trajectories, spikes, bandwidth bytes) are the reference the fleet is checked
against.

Per batch ``(k0, n)``:
1. with twin sync, the cloud re-anchors each twin to the state its edge reported at step ``k0``;
2. for each step ``k`` of the batch the cloud computes eq. 10, sends the scheduled references
   (encoded, to count the bytes) and advances its twin; each edge steps its SNN and plant;
3. each edge reports its telemetry for the batch (`common.harness.telemetry`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cloud_service.core import CloudCore
from common import auth, protocol
from common.clock import batch_plan
from common.harness import telemetry
from common.records import MODE_CODES, FlightRecord, saturated_fraction
from common.scenario import Scenario
from edge_agent.agent import EdgeCore


@dataclass
class LinkCounters:
    """Control-link traffic per UAV: messages and payload bytes, by direction."""

    n: int
    ref_msgs: np.ndarray = field(init=False)
    ref_bytes: np.ndarray = field(init=False)
    state_msgs: np.ndarray = field(init=False)
    state_bytes: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.ref_msgs = np.zeros(self.n, dtype=np.int64)
        self.ref_bytes = np.zeros(self.n, dtype=np.int64)
        self.state_msgs = np.zeros(self.n, dtype=np.int64)
        self.state_bytes = np.zeros(self.n, dtype=np.int64)


def baseline_sizes(scenario: Scenario) -> tuple[int, int]:
    """Payload bytes of one reference and one single-step state message (continuous streaming)."""
    ref = protocol.Reference(uav=scenario.n_uavs, step=scenario.steps, seq=scenario.steps,
                             u=np.zeros(3), sender="cloud", mac=bytes(auth.MAC_BYTES)).encode()  # signed, as sent
    state = protocol.StateBatch(uav=scenario.n_uavs, seq=scenario.steps, step0=scenario.steps, n=1,
                                p=np.zeros((2, 3)), v=np.zeros((2, 3)), u_hat=np.zeros((1, 3)),
                                spikes=np.zeros(1, dtype=np.int64), weight_updates=0, mode="track",
                                ref_seq=scenario.steps, rejected=0).encode()
    return len(ref), len(state)


@dataclass
class SimResult:
    record: FlightRecord
    counters: LinkCounters
    raster: np.ndarray
    neurons: list[int]
    weight_updates: list[int]
    snn_ops: list[int]
    ann_ops_per_step: list[int]
    timings: dict[str, float]
    saturated_dendrites: list[float | None] = field(default_factory=list)  # per UAV, None: not known


def run_sim(scenario: Scenario, on_batch: Callable[[int, FlightRecord], None] | None = None, *,
            sign: bool = True) -> SimResult:
    """Run the whole scenario in-process. ``on_batch(steps_done, record)`` is called after each batch.

    ``sign``: references carry an HMAC under a fresh key (common.auth), as `neurotwin fleet up`'s do,
    so the sim's and the fleet's byte counts are the same.
    """
    t0 = time.perf_counter()
    fleet_key = auth.new_key() if sign else None
    n, steps, dt = scenario.n_uavs, scenario.steps, scenario.dt
    cloud = CloudCore(scenario)
    p0 = scenario.start_positions()
    edges = [EdgeCore(scenario, i + 1, p0[i]) for i in range(n)]
    record = FlightRecord(n=n, steps=steps, dt=dt)
    counters = LinkCounters(n)
    raster_rows: list[np.ndarray] = []
    last_ref_seq = np.full(n, -1, dtype=np.int64)
    state_seq = np.zeros(n, dtype=np.int64)
    reports: list[protocol.StateBatch | None] = [None] * n
    t_setup = time.perf_counter() - t0

    t1 = time.perf_counter()
    record.twin_p[0], record.twin_v[0] = cloud.twin.p, cloud.twin.v
    for i, edge in enumerate(edges):
        record.edge_p[0, i], record.edge_v[0, i] = edge.p, edge.v
    for k0, nb in batch_plan(scenario.schedule, steps):
        if scenario.twin.sync:
            for i, rep in enumerate(reports):
                if rep is not None:
                    cloud.twin.reanchor(i, rep.p[-1], rep.v[-1])
            record.twin_p[k0], record.twin_v[k0] = cloud.twin.p, cloud.twin.v
        for k in range(k0, k0 + nb):
            cs = cloud.step(k)
            record.u[k], record.targets[k], record.ref_sent[k] = cs.u, cs.targets, cs.send
            record.twin_p[k + 1], record.twin_v[k + 1] = cloud.twin.p, cloud.twin.v
            for i, edge in enumerate(edges):
                u_ref = None
                if cs.send[i]:
                    ref = protocol.Reference(uav=i + 1, step=k, seq=cloud.take_ref_seq(i, k), u=cs.u[i], sender="cloud")
                    payload = (auth.sign(ref, fleet_key) if fleet_key is not None else ref).encode()
                    counters.ref_msgs[i] += 1
                    counters.ref_bytes[i] += len(payload)
                    # the edge would decode exactly these float64 bits (tests/test_protocol.py)
                    last_ref_seq[i] = ref.seq
                    u_ref = ref.u
                es = edge.step(u_ref)
                record.u_hat[k, i] = es.u_hat
                record.spikes[k, i] = es.spikes
                record.mode[k, i] = MODE_CODES[es.mode]
                record.edge_p[k + 1, i], record.edge_v[k + 1, i] = edge.p, edge.v
                if es.spikes:
                    raster_rows.append(np.column_stack([np.full(len(es.fired), k), np.full(len(es.fired), i + 1),
                                                        es.fired]))
        end = k0 + nb
        for i, edge in enumerate(edges):
            tele = telemetry(i + 1, int(state_seq[i]), k0, record.edge_p[k0:end + 1, i], record.edge_v[k0:end + 1, i],
                             record.u_hat[k0:end, i], record.spikes[k0:end, i], weight_updates=edge.snn.weight_updates,
                             mode=edge.mode, ref_seq=int(last_ref_seq[i]), rejected=0)
            state_seq[i] += 1
            counters.state_msgs[i] += 1
            counters.state_bytes[i] += len(tele.encode())
            reports[i] = tele
        if on_batch is not None:
            on_batch(k0 + nb, record)
    t_step = time.perf_counter() - t1

    raster = np.concatenate(raster_rows) if raster_rows else np.zeros((0, 3), dtype=np.int64)
    return SimResult(
        record=record, counters=counters, raster=raster,
        neurons=[scenario.snn.neurons] * n,
        weight_updates=[e.snn.weight_updates for e in edges],
        snn_ops=[e.snn.ops_total for e in edges],
        ann_ops_per_step=[e.snn.dense_ann_ops_per_step() for e in edges],
        timings={"setup_s": t_setup, "stepping_s": t_step},
        saturated_dendrites=[saturated_fraction(e.snn.saturated_steps, e.snn.dendrite_steps) for e in edges],
    )
