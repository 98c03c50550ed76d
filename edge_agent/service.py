"""The edge agent service: one UAV's `EdgeCore` behind a transport.

It subscribes to its own ``uav/<id>/ref``, publishes ``uav/<id>/state`` telemetry, holds the
liveliness token ``uav/<id>/alive`` and, in lockstep, follows the clock's ticks on ``sim/tick``.
Every payload is validated; an invalid one is counted and logged, never raised in a callback.

Lockstep, per tick ``(seq, step0, n)``: wait for the cloud's manifest of that tick (which steps
carry a reference for this UAV) and for those references, step the batch, publish one
telemetry `StateBatch` on the control link (the last step of the batch; it is also the
acknowledgement). The full per-step flight log goes to ``sim/edge/<id>/log`` in chunks of
``LOG_CHUNK_STEPS`` steps and at the stop tick. If the cloud is gone (its liveliness token vanished)
the edge does not wait for it: it steps on its SNN alone (``hold``, later ``failsafe``).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

import numpy as np

from common import auth, harness, protocol
from common.protocol import DecodeStats, Reference, StateBatch
from common.records import MODE_CODES
from common.scenario import Scenario
from common.transport import Transport
from edge_agent.agent import EdgeCore

log = logging.getLogger("neurotwin.edge")

LOG_CHUNK_STEPS = 250  # flight-log chunk size (harness traffic, sent to the recorder)
WAIT_S = 10.0  # longest wait for a message the harness says must come (then step without it)


class EdgeService:
    """One UAV on the wire. Construct, then `run_lockstep` (blocks) or `run_realtime`."""

    def __init__(self, transport: Transport, scenario: Scenario, uav_id: int, fleet: str = "default",
                 core: EdgeCore | None = None, fleet_key: bytes | None = None):
        if not 1 <= uav_id <= scenario.n_uavs:
            raise ValueError(f"--uav {uav_id}: the scenario has UAVs 1..{scenario.n_uavs}")
        self.t = transport
        self.scenario = scenario
        self.uav = uav_id
        self.fleet = fleet
        self.core = core or EdgeCore(scenario, uav_id, scenario.start_positions()[uav_id - 1])
        self.stats = DecodeStats()
        self.fleet_key = fleet_key  # None: references are not authenticated (no MAC/replay check)
        self._replay = auth.ReplayGuard()
        self._cond = threading.Condition()
        self._refs: dict[int, Reference] = {}  # step -> reference
        self._manifests: dict[int, harness.CloudManifest] = {}
        self._ticks: queue.Queue[protocol.Tick] = queue.Queue()
        self._cloud_gone = False  # set when the cloud's token vanishes (not before it was first seen)
        self._last_ref_seq = -1
        self._state_seq = 0
        self._step = 0
        steps = scenario.steps
        self._log_p = np.zeros((steps + 1, 3))
        self._log_v = np.zeros((steps + 1, 3))
        self._log_u_hat = np.zeros((steps, 3))
        self._log_spikes = np.zeros(steps, dtype=np.int64)
        self._log_from = 0  # first step not yet sent in a flight-log chunk
        self._log_seq = 0
        self._raster_steps: list[np.ndarray] = []
        self._raster_neurons: list[np.ndarray] = []
        self._subs = [
            transport.subscribe(protocol.ref_key(fleet, uav_id), self._on_ref),
            transport.subscribe(protocol.tick_key(fleet), self._on_tick),
            transport.subscribe(harness.manifest_key(fleet), self._on_manifest),
            transport.watch_liveliness(protocol.cloud_alive_key(fleet), self._on_cloud),
        ]
        self._token = transport.declare_token(protocol.uav_alive_key(fleet, uav_id))

    # ------------------------------------------------------------------ callbacks (tiny)

    def _on_ref(self, key: str, payload: bytes) -> None:
        ref = self.stats.decode(protocol.decode_reference, payload, uav=self.uav)
        if ref is None:
            log.warning("uav %d: rejected reference: %s", self.uav, self.stats.last_error)
            return
        if self.fleet_key is not None:  # common.auth: only the cloud's signed, fresh references command us
            if not auth.verify(ref, self.fleet_key):
                self.stats.reject(protocol.ProtocolError("missing or invalid HMAC (forged?)", "mac"))
                log.warning("uav %d: rejected reference seq %d step %d: bad MAC", self.uav, ref.seq, ref.step)
                return
            why = self._replay.check(ref.seq, ref.step)
            if why is not None:
                self.stats.reject(protocol.ProtocolError(why, "replay"))
                log.warning("uav %d: rejected reference: %s", self.uav, why)
                return
        with self._cond:
            if ref.step < self._step:
                self.stats.reject(protocol.ProtocolError("reference for a past step", "step"))
                return
            self._refs[ref.step] = ref
            self._cond.notify_all()

    def _on_tick(self, key: str, payload: bytes) -> None:
        tick = self.stats.decode(protocol.decode_tick, payload)
        if tick is not None:
            self._ticks.put(tick)

    def _on_manifest(self, key: str, payload: bytes) -> None:
        manifest = self.stats.decode(harness.decode_manifest, payload)
        if manifest is not None:
            with self._cond:
                self._manifests[manifest.tick_seq] = manifest
                self._cond.notify_all()

    def _on_cloud(self, key: str, alive: bool) -> None:
        with self._cond:
            self._cloud_gone = not alive
            self._cond.notify_all()

    # ------------------------------------------------------------------ stepping

    def _wait(self, ready: Callable[[], bool], timeout: float) -> bool:
        """Wait until ``ready()`` or the cloud is gone or the timeout; True when ready."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not ready():
                left = deadline - time.monotonic()
                if left <= 0 or self._cloud_gone:
                    return ready()
                self._cond.wait(min(left, 0.5))
            return True

    def step_batch(self, tick_seq: int, step0: int, n: int) -> StateBatch:
        """Step ``n`` steps from ``step0`` with the references the cloud announced, publish telemetry."""
        manifest_ok = self._wait(lambda: tick_seq in self._manifests, WAIT_S)
        with self._cond:
            manifest = self._manifests.pop(tick_seq, None)
        wanted = manifest.ref_steps.get(self.uav, ()) if manifest else ()
        if wanted:
            self._wait(lambda: all(s in self._refs for s in wanted), WAIT_S)
        elif not manifest_ok:
            log.info("uav %d: no manifest for tick %d (cloud silent), flying on the SNN", self.uav, tick_seq)
        core = self.core
        p = np.empty((n + 1, 3))
        v = np.empty((n + 1, 3))
        u_hat = np.empty((n, 3))
        spikes = np.zeros(n, dtype=np.int64)
        p[0], v[0] = core.p, core.v
        modes = []
        for j in range(n):
            k = step0 + j
            with self._cond:
                self._step = k
                ref = self._refs.pop(k, None)
                for old in [s for s in self._refs if s < k]:
                    del self._refs[old]
            u = None
            if ref is not None:
                u = ref.u
                self._last_ref_seq = ref.seq
            es = core.step(u)
            p[j + 1], v[j + 1], u_hat[j] = core.p, core.v, es.u_hat
            spikes[j] = es.spikes
            modes.append(es.mode)
            if es.spikes:
                self._raster_steps.append(np.full(len(es.fired), k, dtype=np.int32))
                self._raster_neurons.append(np.asarray(es.fired, dtype=np.int32))
        with self._cond:
            self._step = step0 + n
        mode = max(modes, key=lambda m: MODE_CODES[m]) if modes else core.mode
        batch = StateBatch(uav=self.uav, seq=self._state_seq, step0=step0, n=n, p=p, v=v, u_hat=u_hat,
                           spikes=spikes, weight_updates=core.snn.weight_updates, mode=mode,
                           ref_seq=self._last_ref_seq, rejected=self.stats.rejected_total)
        self._state_seq += 1
        self.t.put(protocol.state_key(self.fleet, self.uav), harness.telemetry_of(batch).encode())
        end = step0 + n
        if step0 >= 0 and end <= self.scenario.steps:
            self._log_p[step0:end + 1], self._log_v[step0:end + 1] = p, v
            self._log_u_hat[step0:end], self._log_spikes[step0:end] = u_hat, spikes
            if end - self._log_from >= LOG_CHUNK_STEPS:
                self.flush_log(end)
        return batch

    def flush_log(self, end: int) -> None:
        """Send the flight log of steps ``[log_from, end)`` as one chunk (harness traffic)."""
        k0 = self._log_from
        if end <= k0:
            return
        chunk = StateBatch(uav=self.uav, seq=self._log_seq, step0=k0, n=end - k0, p=self._log_p[k0:end + 1],
                           v=self._log_v[k0:end + 1], u_hat=self._log_u_hat[k0:end], spikes=self._log_spikes[k0:end],
                           weight_updates=self.core.snn.weight_updates, mode=self.core.mode,
                           ref_seq=self._last_ref_seq, rejected=self.stats.rejected_total)
        self.t.put(harness.flight_log_key(self.fleet, self.uav), chunk.encode())
        self._log_seq += 1
        self._log_from = end

    def summary(self) -> harness.EdgeSummary:
        snn = self.core.snn
        steps = np.concatenate(self._raster_steps) if self._raster_steps else np.zeros(0, np.int32)
        neurons = np.concatenate(self._raster_neurons) if self._raster_neurons else np.zeros(0, np.int32)
        return harness.EdgeSummary(
            uav=self.uav, neurons=self.scenario.snn.neurons, spikes=snn.spikes_total,
            weight_updates=snn.weight_updates, snn_ops=snn.ops_total, ann_ops_per_step=snn.dense_ann_ops_per_step(),
            rejected=self.stats.rejected_total, raster_steps=steps, raster_neurons=neurons,
            stats={f"rejected.{k}": v for k, v in self.stats.rejected.items()} | {"accepted": self.stats.accepted})

    def run_lockstep(self, stop: threading.Event) -> None:
        """Follow the clock until a stop tick or ``stop``; publish the summary at a stop tick."""
        while not stop.is_set():
            try:
                tick = self._ticks.get(timeout=0.2)
            except queue.Empty:
                continue
            if tick.stop:
                with self._cond:
                    done = self._step
                self.flush_log(done)
                self.t.put(harness.edge_summary_key(self.fleet, self.uav), self.summary().encode())
                return
            self.step_batch(tick.seq, tick.step0, tick.n)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._token.undeclare()
