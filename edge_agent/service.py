"""The edge agent service: one UAV's `EdgeCore` behind a transport.

It subscribes to its own ``uav/<id>/ref``, publishes ``uav/<id>/state`` telemetry, holds the
liveliness token ``uav/<id>/alive`` and, in lockstep, follows the clock's ticks on ``sim/tick``.
Every payload is validated; an invalid one is counted and logged, never raised in a callback.

Lockstep, per tick ``(seq, step0, n)`` (ticks come in bundles): unless the tick says the cloud is
down, wait for the references of the batch -- known from the step-0 reference itself under a fixed
(paper, periodic) schedule, else from the cloud's manifest for this edge on
``sim/edge/<id>/batch`` -- and for those references (a chaos fate note, `common.harness.FateNote`,
on a reference also ends the wait; a *delayed* reference is waited for, and applied, at its
release step), then step the batch and
publish one telemetry `StateBatch` on the control link (the last step of the batch, with the
tick's seq; it is also the acknowledgement). The full per-step flight log goes to
``sim/edge/<id>/log`` in chunks of ``LOG_CHUNK_STEPS`` steps and at the stop tick.

Resilience: a tick seen again (the clock re-sends ticks after a loss) makes the edge re-send its
telemetry for it; when the cloud's token (re)appears the edge re-sends the telemetry it keeps
(``CACHE_TICKS`` ticks; a restarted cloud resumes from it); with a checkpoint path the edge saves
its SNN and plant state atomically every ``CHECKPOINT_EVERY`` steps and a restarted edge resumes
from it (the plant from where the physical UAV is: a small plant-state file written every batch).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common import auth, harness, protocol
from common.clock import batch_plan, is_fixed_send_step
from common.protocol import Reference, StateBatch
from common.records import MODE_CODES
from common.scenario import Scenario
from common.shell import ServiceShell
from common.transport import Transport
from edge_agent.agent import EdgeCore
from edge_agent.checkpoint import CheckpointWriter, PlantFile, load_checkpoint, snapshot

log = logging.getLogger("neurotwin.edge")

LOG_CHUNK_STEPS = 250  # flight-log chunk size (harness traffic, sent to the recorder)
CHECKPOINT_EVERY = 250  # steps between checkpoints (2.5 s of flight at dt = 0.01; each costs ~1.5 ms of CPU)
WAIT_S = 10.0  # longest wait for a message the harness says must come (then step without it)
CACHE_TICKS = 16  # telemetry kept for re-sending


class EdgeService(ServiceShell):
    """One UAV on the wire. Construct, then `run_lockstep` or `run_realtime` (both block)."""

    def __init__(self, transport: Transport, scenario: Scenario, uav_id: int, fleet: str = "default",
                 core: EdgeCore | None = None, checkpoint: Path | None = None, fleet_key: bytes | None = None):
        if not 1 <= uav_id <= scenario.n_uavs:
            raise ValueError(f"--uav {uav_id}: the scenario has UAVs 1..{scenario.n_uavs}")
        super().__init__(transport, fleet)
        self.scenario = scenario
        self.uav = uav_id
        self.core = core or EdgeCore(scenario, uav_id, scenario.start_positions()[uav_id - 1])
        self.checkpoint = checkpoint
        self.resumed_from: int | None = None
        self.fleet_key = fleet_key  # None: references are not authenticated (no MAC/replay check)
        self._replay = auth.ReplayGuard()
        self._refused: set[int] = set()  # seqs of authentic references refused as replays (settles waits)
        self._refused_steps: set[int] = set()  # and their steps
        self._refs: dict[int, Reference] = {}  # step -> on-time reference
        self._late: dict[int, Reference] = {}  # seq -> reference that arrived after its step
        self._fates: dict[int, harness.FateNote] = {}  # ref seq -> fate note
        self._fate_steps: dict[int, harness.FateNote] = {}  # ref step -> fate note
        self._manifests: dict[int, harness.CloudManifest] = {}
        self._fixed = scenario.schedule.kind in ("paper", "periodic")  # references only at fixed steps
        self._cloud_gone = False  # set when the cloud's token vanishes (not before it was first seen)
        self._cloud_epoch = 0  # appearances of the cloud's token seen (`protocol.Tick.cloud_epoch`)
        self._last_ref_seq = -1
        self._last_tick = -1
        self._done_tick = -1  # the seq of the last batch stepped, whose telemetry is out (lockstep: its tick)
        self._tele_msgs = 0  # control-link telemetry put since the last flight-log chunk
        self._tele_bytes = 0
        self._tele: OrderedDict[int, bytes] = OrderedDict()  # tick seq -> telemetry payload
        self._step = 0
        steps = scenario.steps
        self._log_p = np.zeros((steps + 1, 3))
        self._log_v = np.zeros((steps + 1, 3))
        self._log_u_hat = np.zeros((steps, 3))
        self._log_spikes = np.zeros(steps, dtype=np.int64)
        self._log_modes = np.zeros(steps, dtype=np.uint8)
        self._log_from = 0  # first step not yet sent in a flight-log chunk
        self._log_seq = 0
        self._raster_steps: list[tuple[int, int]] = []  # (step, spikes) of every step with spikes
        self._raster_neurons: list[np.ndarray] = []
        self._plant = PlantFile(f"{checkpoint}.plant") if checkpoint is not None else None
        self._writer: CheckpointWriter | None = None
        if checkpoint is not None and Path(checkpoint).exists():
            info = load_checkpoint(checkpoint, self.core)
            self.resumed_from = info["step"]
            self._last_ref_seq = info["last_ref_seq"]
            where = "where the UAV is" if self._plant.load(self.core) else "the checkpointed position"
            log.warning("uav %d: resumed the SNN from its checkpoint of step %d, the plant from %s", uav_id,
                        info["step"], where)
        self._subs = [
            transport.subscribe(protocol.ref_key(fleet, uav_id), self._on_ref),
            transport.subscribe(protocol.tick_key(fleet), self._on_tick),
            transport.subscribe(harness.edge_manifest_key(fleet, uav_id), self._on_manifest),
            transport.subscribe(harness.fate_key(fleet), self._on_fate),
            transport.subscribe(harness.start_key(fleet), self._on_start),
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
                with self._cond:
                    self._refused.add(ref.seq)
                    self._refused_steps.add(ref.step)
                    self._cond.notify_all()
                self._pump()  # a refused reference settles a wait too
                return
        with self._cond:
            note = self._fates.get(ref.seq)
            if ref.step < self._step or (note is not None and note.fate == "delayed"):
                if ref.seq <= self._last_ref_seq:
                    self.stats.reject(protocol.ProtocolError("old reference (seq not newer)", "seq"))
                    self._refused.add(ref.seq)  # a lockstep wait for this (delayed) reference is over
                    self._refused_steps.add(ref.step)
                else:
                    self._late[ref.seq] = ref  # delayed: applied at its release step (lockstep), next step (realtime)
            else:
                self._refs[ref.step] = ref
            self._cond.notify_all()
        self._pump()

    def _on_manifest(self, key: str, payload: bytes) -> None:
        manifest = self.stats.decode(harness.decode_manifest, payload)
        if manifest is not None:
            with self._cond:
                self._manifests[manifest.tick_seq] = manifest
                self._cond.notify_all()
            self._pump()

    def _on_fate(self, key: str, payload: bytes) -> None:
        note = self.stats.decode(harness.decode_fate, payload)
        if note is not None and note.uav == self.uav and note.kind == "ref":
            with self._cond:
                self._fates[note.seq] = note
                self._fate_steps[note.step] = note
                self._cond.notify_all()
            self._pump()

    def _on_cloud(self, key: str, alive: bool) -> None:
        with self._cond:
            back = alive and self._cloud_gone  # a cloud that was gone is back (restart, router restart)
            if alive and (back or self._cloud_epoch == 0):
                self._cloud_epoch += 1
            self._cloud_gone = not alive
            cached = list(self._tele.values()) if back else []
            self._cond.notify_all()
        # a (re)started cloud resumes from our telemetry: all we keep, oldest first, not only the latest --
        # it resumes at the tick the clock names, and while it was down we may have stepped past that
        # tick's predecessor, whose telemetry it then waits for (for WAIT_S, and the fleet with it)
        for payload in cached:
            self._put_state(payload)
        if not alive:  # the clock now follows the edges' acks: say how far we got
            self._ack(self._done_tick)
        self._pump()

    def _put_state(self, payload: bytes) -> None:
        """Put telemetry on the control link, counted for the flight log's bandwidth figures."""
        with self._cond:
            self._tele_msgs += 1
            self._tele_bytes += len(payload)
        self.t.put(protocol.state_key(self.fleet, self.uav), payload)

    def _ack(self, tick_seq: int) -> None:
        """Tell the clock we finished tick ``tick_seq`` (harness traffic, sent only while the cloud
        is down: then no manifest of the cloud's marks the fleet's progress)."""
        if tick_seq >= 0:
            self.t.put(harness.edge_ack_key(self.fleet, self.uav),
                       protocol.Ack(name=harness.edge_ack_name(self.uav), tick_seq=tick_seq).encode())

    # ------------------------------------------------------------------ lockstep: is a tick ready

    def _cloud_gone_for(self, tick: protocol.Tick) -> bool:
        """The cloud that served ``tick`` when the clock issued it is gone: no wait for it. Not when
        the clock had seen a later cloud than we have (a restart whose token is not here yet): then
        the tick's references will come, and flying on without them would leave that cloud
        resuming from telemetry we stepped past. Our epoch is the appearances of the token we saw,
        or the clock's count in the ticks we stepped while we saw the cloud, whichever is higher
        (an edge started after a cloud restart counts one appearance only). Call with ``_cond`` held."""
        return self._cloud_gone and tick.cloud_epoch <= self._cloud_epoch

    def _ready(self, tick: protocol.Tick) -> bool:
        """Whether `handle_tick` would not wait for ``tick`` (call with ``_cond`` held)."""
        if tick.stop or tick.seq <= self._last_tick or (tick.active and self.uav not in tick.active):
            return True
        if tick.cloud_up and not self._cloud_gone_for(tick):
            manifest = self._manifests.get(tick.seq)
            if manifest is None:
                if not (self._fixed and is_fixed_send_step(self.scenario.schedule, tick.step0)
                        and self._ref_settled(tick.step0)):
                    return False
            elif not all(self._ref_settled(s) for s in manifest.ref_steps.get(self.uav, ())):
                return False
        if self._fates:  # references the chaos layer delayed into this batch must be here
            for k in range(tick.step0, tick.step0 + tick.n):
                if not all(s in self._late or s in self._refused for s in self._delayed_due(k)):
                    return False
        return True

    # ------------------------------------------------------------------ stepping

    def _wait(self, ready: Callable[[], bool], timeout: float, what: str = "",
              tick: protocol.Tick | None = None) -> bool:
        """Wait until ``ready()`` or the cloud is gone (the one that served ``tick``, if given) or
        the timeout; True when ready."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not ready():
                left = deadline - time.monotonic()
                if left <= 0 or (self._cloud_gone if tick is None else self._cloud_gone_for(tick)):
                    if left <= 0:
                        log.warning("uav %d: gave up waiting %g s for %s", self.uav, timeout, what or "a message")
                    return ready()
                self._cond.wait(min(left, 0.5))
            return True

    def _delayed_due(self, step: int) -> list[int]:
        """Seqs of references the chaos layer delayed until ``step``."""
        return [seq for seq, note in self._fates.items() if note.fate == "delayed" and note.release_step == step]

    def _ref_settled(self, step: int) -> bool:
        """The reference for ``step`` is here, or its fate note is (lockstep)."""
        return step in self._refs or step in self._fate_steps or step in self._refused_steps

    def step_batch(self, tick: protocol.Tick) -> StateBatch:
        """Step the tick's batch with the references the cloud announced, publish telemetry.

        The tick's references are known from the cloud's manifest for this edge, or -- with a fixed
        schedule, whose batches carry references only at step0 -- from the step0 reference itself
        (or its fate note): the cloud sends the manifest only to the UAVs it sent none."""
        step0, n = tick.step0, tick.n
        wanted: tuple[int, ...] = ()
        if tick.cloud_up:
            fixed = self._fixed and is_fixed_send_step(self.scenario.schedule, step0)
            manifest_ok = self._wait(lambda: tick.seq in self._manifests or (fixed and self._ref_settled(step0)),
                                     WAIT_S, f"the references of tick {tick.seq}", tick)
            with self._cond:
                manifest = self._manifests.pop(tick.seq, None)
                settled = fixed and self._ref_settled(step0)
                for old in [s for s in self._manifests if s < tick.seq]:
                    del self._manifests[old]
            wanted = manifest.ref_steps.get(self.uav, ()) if manifest else ((step0,) if settled else ())
            if wanted:
                self._wait(lambda: all(self._ref_settled(s) for s in wanted), WAIT_S,
                           f"references for steps {list(wanted)}", tick)
            elif not manifest_ok:
                log.info("uav %d: no manifest for tick %d (cloud silent), flying on the SNN", self.uav, tick.seq)
        return self.run_steps(tick.seq, step0, n, self._lockstep_refs)

    def _lockstep_refs(self, k: int) -> list[Reference]:
        """Lockstep: the reference for step ``k`` and any delayed ones released at ``k``."""
        due = self._delayed_due(k)
        if due:  # a delayed reference is released at this step: wait for it to arrive
            self._wait(lambda: all(s in self._late or s in self._refused for s in due), WAIT_S,
                       f"delayed references {due} due at step {k}")
        with self._cond:
            on_time = self._refs.pop(k, None)
            if on_time is not None and on_time.seq in self._fates and self._fates[on_time.seq].fate == "delayed":
                self._late[on_time.seq] = on_time  # its note came after it: it belongs to its release step
                on_time = None
            found = [r for r in (on_time, *(self._late.pop(s, None) for s in due)) if r]
            for old in [s for s in self._refs if s < k]:
                del self._refs[old]
        return found

    def _realtime_refs(self, k: int) -> list[Reference]:
        """Realtime: every reference that has arrived for a step <= ``k`` (the newest wins)."""
        with self._cond:
            found = [self._refs.pop(s) for s in [s for s in self._refs if s <= k]]
            found += list(self._late.values())
            self._late.clear()
        return found

    def run_steps(self, seq: int, step0: int, n: int, refs_for: Callable[[int], list[Reference]],
                  pace: Callable[[int], None] | None = None) -> StateBatch:
        """Step ``n`` steps from ``step0`` taking references from ``refs_for(k)`` (after
        ``pace(k)``, realtime); publish telemetry with ``seq``, log, checkpoint. Returns the telemetry."""
        core = self.core
        p = np.empty((n + 1, 3))
        v = np.empty((n + 1, 3))
        u_hat = np.empty((n, 3))
        spikes = np.zeros(n, dtype=np.int64)
        p[0], v[0] = core.p, core.v
        modes = []
        for j in range(n):
            k = step0 + j
            if pace is not None:
                pace(k)
            # one atomic store (no lock): a callback reading it under _cond sees k or k - 1 either way
            self._step = k
            candidates = refs_for(k)
            ref = max(candidates, key=lambda r: r.seq) if candidates else None
            u = None
            if ref is not None and ref.seq > self._last_ref_seq:
                u = ref.u
                self._last_ref_seq = ref.seq
            es = core.step(u)
            p[j + 1], v[j + 1], u_hat[j] = core.p, core.v, es.u_hat
            spikes[j] = es.spikes
            modes.append(MODE_CODES[es.mode])
            if es.spikes:
                self._raster_steps.append((k, es.spikes))
                self._raster_neurons.append(np.asarray(es.fired, dtype=np.int32))  # a copy (int64 -> int32)
        end = step0 + n
        with self._cond:
            self._step = end
            for s in [s for s in self._fate_steps if s < end]:
                note = self._fate_steps.pop(s)
                if note.fate != "delayed" or note.release_step < end:
                    self._fates.pop(note.seq, None)
        mode = protocol.MODES[max(modes)] if modes else core.mode
        batch = harness.telemetry(self.uav, seq, step0, p, v, u_hat, spikes, weight_updates=core.snn.weight_updates,
                                  mode=mode, ref_seq=self._last_ref_seq, rejected=self.stats.rejected_total)
        payload = batch.encode()
        with self._cond:
            self._tele[seq] = payload
            while len(self._tele) > CACHE_TICKS:
                self._tele.popitem(last=False)
        self._put_state(payload)
        self._done_tick = seq
        if end <= self.scenario.steps:
            self._log_p[step0:end + 1], self._log_v[step0:end + 1] = p, v
            self._log_u_hat[step0:end], self._log_spikes[step0:end] = u_hat, spikes
            self._log_modes[step0:end] = modes
            if end - self._log_from >= LOG_CHUNK_STEPS:
                self.flush_log(end)
        if self._plant is not None:
            self._plant.save(core)
            if (end // CHECKPOINT_EVERY) > (step0 // CHECKPOINT_EVERY):
                if self._writer is None:
                    self._writer = CheckpointWriter(self.checkpoint)
                self._writer.submit(snapshot(core, end, self._last_ref_seq))
        return batch

    def run_realtime(self, stop: threading.Event) -> None:
        """Pace on the wall clock from the launcher's start signal: step ``k`` at
        ``epoch + (k + 1/2) dt / speed`` (half a step after the cloud's step ``k``, so its
        reference can arrive), with the newest reference that has arrived; telemetry per batch."""
        start = self.wait_start(stop)
        if start is None:
            return
        period = self.scenario.dt / start.speed

        def pace(k: int) -> None:
            delay = start.epoch + (k + 0.5) * period - time.time()
            if delay > 0:
                stop.wait(delay)

        steps = min(start.steps, self.scenario.steps)
        for seq, (k0, n) in enumerate(batch_plan(self.scenario.schedule, steps)):
            if stop.is_set():
                return
            self.run_steps(seq, k0, n, self._realtime_refs, pace)
        self.flush_log(steps)
        self.t.put(harness.edge_summary_key(self.fleet, self.uav), self.summary().encode())

    def flush_log(self, end: int) -> None:
        """Send the flight log of steps ``[log_from, end)`` as one chunk (harness traffic)."""
        k0 = self._log_from
        if end <= k0:
            return
        steps = StateBatch(uav=self.uav, seq=self._log_seq, step0=k0, n=end - k0, p=self._log_p[k0:end + 1],
                           v=self._log_v[k0:end + 1], u_hat=self._log_u_hat[k0:end], spikes=self._log_spikes[k0:end],
                           weight_updates=self.core.snn.weight_updates, mode=self.core.mode,
                           ref_seq=self._last_ref_seq, rejected=self.stats.rejected_total)
        with self._cond:
            msgs, size = self._tele_msgs, self._tele_bytes
            self._tele_msgs = self._tele_bytes = 0
        chunk = harness.EdgeLog(batch=steps, modes=self._log_modes[k0:end], tick_seq=self._done_tick,
                                tele_msgs=msgs, tele_bytes=size)
        self.t.put(harness.flight_log_key(self.fleet, self.uav), chunk.encode())
        self._log_seq += 1
        self._log_from = end

    def close(self) -> None:
        """Undeclare (see `ServiceShell.close`) and write the checkpoint still waiting, if any."""
        super().close()
        if self._writer is not None:
            self._writer.close()

    def summary(self) -> harness.EdgeSummary:
        snn = self.core.snn
        steps = np.repeat(np.array([k for k, _ in self._raster_steps], dtype=np.int32),
                          [count for _, count in self._raster_steps])
        neurons = np.concatenate(self._raster_neurons) if self._raster_neurons else np.zeros(0, np.int32)
        return harness.EdgeSummary(
            uav=self.uav, neurons=self.scenario.snn.neurons, spikes=snn.spikes_total,
            weight_updates=snn.weight_updates, snn_ops=snn.ops_total, ann_ops_per_step=snn.dense_ann_ops_per_step(),
            rejected=self.stats.rejected_total, raster_steps=steps, raster_neurons=neurons,
            stats={f"rejected.{k}": v for k, v in self.stats.rejected.items()} | {
                "accepted": self.stats.accepted, "dendrite_steps": snn.dendrite_steps,
                "saturated_dendrite_steps": snn.saturated_steps})

    def handle_tick(self, tick: protocol.Tick) -> bool:
        """Process one tick; returns False at the stop tick."""
        if tick.seq <= self._last_tick:  # re-sent tick: re-send what we sent for it
            with self._cond:
                payload = self._tele.get(tick.seq)
            if payload is not None:
                self._put_state(payload)
            if not tick.cloud_up or self._cloud_gone:
                self._ack(self._done_tick)
            return True
        if tick.stop:
            self._last_tick = tick.seq
            with self._cond:
                done = self._step
            self.flush_log(done)
            self.t.put(harness.edge_summary_key(self.fleet, self.uav), self.summary().encode())
            return False
        if tick.active and self.uav not in tick.active:
            return True  # the clock does not count us in yet (we just came up): not our tick
        if self._last_tick < 0 and tick.step0 > 0:
            self._log_from = tick.step0  # joined mid-run: log from here
        self._last_tick = tick.seq
        with self._cond:
            if not self._cloud_gone:  # the clock's count for the cloud we see (we may have joined after a restart)
                self._cloud_epoch = max(self._cloud_epoch, tick.cloud_epoch)
        self.step_batch(tick)
        if not tick.cloud_up or self._cloud_gone:
            self._ack(tick.seq)
        return True

