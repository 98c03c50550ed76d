"""The cloud service: the fleet's `CloudCore` (virtual twin, CVT, control law) behind a transport.

Publishes each UAV's reference on ``uav/<id>/ref``, subscribes to ``uav/*/state``, holds the
liveliness token ``cloud/alive`` and answers the ``scenario`` queryable (so an edge on another
host needs only the router address and its id). Every payload is validated; an invalid one is
counted and logged, never raised inside a callback.

Lockstep, per tick ``(seq, step0, n, need_states)``: wait until it holds the edge telemetry the
tick names (an edge that is gone is not waited for), re-anchor the twins to it (twin sync), step
the batch, publish the references and the edges' manifests (`_publish_edge_manifests`: under a
fixed schedule right after step0, the only step with references, so the edges step while the
cloud computes the rest of the batch), then the whole manifest and the clock's progress
(`_publish_whole_manifest`, at the end of the batch: nobody on the critical path waits for
them). The per-step cloud
record (for the recorder) goes out in chunks of ``RECORD_CHUNK_STEPS`` steps and at the stop tick.

Membership comes with the tick (the clock's liveliness view, so it changes at the same step in
every service): a UAV whose edge is gone is dropped and the CVT re-planned for the rest; one that
comes back is re-anchored to its telemetry and taken back in. A chaos fate note on telemetry ends
the wait for it (the twin runs open loop that batch). A cloud started mid-run resumes from the
edges' telemetry (twins re-anchored, reference seqs continued). A re-sent tick makes the cloud
re-send what it published for it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping

import numpy as np

from cloud_service.core import CloudCore
from common import auth, harness, protocol
from common.clock import is_fixed_send_step
from common.protocol import StateBatch
from common.scenario import Scenario, dumps
from common.shell import ServiceShell
from common.transport import Transport

log = logging.getLogger("neurotwin.cloud")

RECORD_CHUNK_STEPS = 250  # cloud-record chunk size (harness traffic, sent to the recorder), at most
WAIT_S = 10.0  # longest wait for telemetry a tick names (then the twin runs on without it)
CACHE_TICKS = 16  # ticks whose output is kept for re-sending


class CloudService(ServiceShell):
    """The cloud on the wire. Construct, then `run_lockstep` or `run_realtime` (both block)."""

    def __init__(self, transport: Transport, scenario: Scenario, fleet: str = "default", sender: str = "cloud",
                 fleet_key: bytes | None = None):
        super().__init__(transport, fleet)
        self.scenario = scenario
        self.sender = sender
        self.fleet_key = fleet_key  # set: every reference carries an HMAC (common.auth) the edges check
        self.core = CloudCore(scenario)
        self._states: dict[int, dict[int, StateBatch]] = {}  # uav -> seq -> batch (recent only)
        self._alive: set[int] = set()
        self._record: list[tuple] = []  # batches not yet sent to the recorder
        # a chunk of the record stays well under the wire's 1 MiB payload limit (4 arrays of 3 floats per UAV)
        self._chunk_steps = max(1, min(RECORD_CHUNK_STEPS, (512 * 1024) // (scenario.n_uavs * (4 * 3 * 8 + 1 + 4))))
        self._state_fates: dict[tuple[int, int], harness.FateNote] = {}
        self._need: Mapping[int, int] | None = None  # the telemetry the stepping thread waits for
        self._last_tick = -1
        self._out: list[tuple[str, bytes]] = []
        self._cache: OrderedDict[int, list[tuple[str, bytes]]] = OrderedDict()  # tick -> what we put
        self._scenario_bytes = dumps(scenario).encode("utf-8")
        self._subs = [
            transport.subscribe(protocol.states_wildcard(fleet), self._on_state),
            transport.subscribe(protocol.tick_key(fleet), self._on_tick),
            transport.subscribe(harness.fate_key(fleet), self._on_fate),
            transport.subscribe(harness.start_key(fleet), self._on_start),
            transport.watch_liveliness(protocol.uav_alive_wildcard(fleet), self._on_edge),
            transport.declare_queryable(protocol.scenario_key(fleet), lambda key: self._scenario_bytes),
        ]
        self._token = transport.declare_token(protocol.cloud_alive_key(fleet))

    # ------------------------------------------------------------------ callbacks (tiny)

    def _on_state(self, key: str, payload: bytes) -> None:
        uav = protocol.uav_id_from_key(key)
        batch = self.stats.decode(protocol.decode_state, payload, uav=uav)
        if batch is None or batch.uav > self.scenario.n_uavs:
            if batch is not None:
                self.stats.reject(protocol.ProtocolError(f"no UAV {batch.uav} in the scenario", "uav"))
            log.warning("rejected state on %s: %s", key, self.stats.last_error)
            return
        with self._cond:
            per_uav = self._states.setdefault(batch.uav, {})
            per_uav[batch.seq] = batch
            for old in [s for s in per_uav if s < batch.seq - 16]:
                del per_uav[old]
            self._notify_if_ready()
        self._pump()

    def _notify_if_ready(self) -> None:
        """Wake the stepping thread once the telemetry it waits for is all here (not at every
        message: each wake is a thread switch on a busy machine). Call with ``_cond`` held."""
        need = self._need
        if need is None or all(self._have(u, s) for u, s in need.items()):
            self._cond.notify_all()

    def _on_edge(self, key: str, alive: bool) -> None:
        uav = protocol.uav_id_from_key(key)
        if uav is None:
            return
        with self._cond:
            (self._alive.add if alive else self._alive.discard)(uav)
            self._notify_if_ready()
        self._pump()

    # ------------------------------------------------------------------ stepping

    def _on_fate(self, key: str, payload: bytes) -> None:
        note = self.stats.decode(harness.decode_fate, payload)
        if note is not None and note.kind == "state":
            with self._cond:
                self._state_fates[(note.uav, note.seq)] = note
                self._notify_if_ready()
            self._pump()

    def _have(self, uav: int, seq: int) -> bool:
        """The telemetry ``seq`` of ``uav`` is here, or its fate note, or the UAV is gone."""
        return (seq < 0 or seq in self._states.get(uav, {}) or (uav, seq) in self._state_fates
                or uav not in self._alive)

    def _ready(self, tick: protocol.Tick) -> bool:
        """Whether `handle_tick` would not wait: all the telemetry the tick names is here (call with
        ``_cond`` held)."""
        return tick.stop or tick.seq <= self._last_tick or all(self._have(u, s) for u, s in tick.need_states.items())

    def _reference(self, uav: int, step: int, seq: int, u: np.ndarray) -> bytes:
        """The encoded reference (signed when there is a fleet key)."""
        if self.fleet_key is not None:
            return auth.signed_reference(uav, step, seq, u, self.sender, self.fleet_key)
        return protocol.encode_reference(uav, step, seq, u, self.sender)

    def _put(self, key: str, payload: bytes) -> None:
        self._out.append((key, payload))
        self.t.put(key, payload)

    def handle_tick(self, tick: protocol.Tick) -> bool:
        """Process one tick; returns False at the stop tick. A re-sent tick re-sends our output."""
        if tick.seq <= self._last_tick:
            for key, payload in self._cache.get(tick.seq, ()):
                self.t.put(key, payload)
            return True
        if tick.stop:
            self._last_tick = tick.seq
            self.flush_record()
            return False
        self._out = []
        self.step_batch(tick)
        self._cache[tick.seq] = self._out
        while len(self._cache) > CACHE_TICKS:
            self._cache.popitem(last=False)
        self._last_tick = tick.seq
        return True

    def step_batch(self, tick: protocol.Tick) -> None:
        sc, core = self.scenario, self.core
        deadline = time.monotonic() + WAIT_S
        with self._cond:
            self._need = tick.need_states
            while not all(self._have(u, s) for u, s in tick.need_states.items()):
                left = deadline - time.monotonic()
                if left <= 0:
                    log.warning("tick %d: telemetry missing, twins run on", tick.seq)
                    break
                self._cond.wait(min(left, 0.5))
            self._need = None
            noted = {u for u, s in tick.need_states.items() if (u, s) in self._state_fates}
            # telemetry the chaos layer delayed or corrupted is not used even if it is here (its arrival
            # time would decide the run): that batch the twin runs open loop
            reports = {u: None if u in noted else self._states.get(u, {}).get(s) for u, s in tick.need_states.items()}
        resuming = self._last_tick < 0 and tick.step0 > 0
        members = set(tick.active) if tick.active else set(sc.uav_ids)
        # from the second tick on: the UAVs that stepped the previous tick (telemetry here or lost on the way)
        controlled = members if tick.step0 == 0 else {u for u in members if reports.get(u) is not None or u in noted}
        if resuming:
            core.takeoff.release_all()  # a cloud started mid-run finds the fleet airborne
        for uav, batch in reports.items():
            if batch is None:
                if uav in noted or tick.step0 > 0:
                    core.lost(uav - 1)  # its twin follows the edge's own rules until it is heard again
                continue
            core.heard(uav - 1, batch.u_hat[-1], batch.ref_seq, tick.step0)
            rejoining = uav in controlled and not core.active[uav - 1]
            if sc.twin.sync or resuming or rejoining:
                core.twin.reanchor(uav - 1, batch.p[-1], batch.v[-1])
            # never send a sequence number the edge already has (a restarted cloud, a returning
            # UAV): its replay guard would refuse it
            core.next_ref_seq[uav - 1] = max(core.next_ref_seq[uav - 1], batch.ref_seq + 1)
        mask = np.array([u in controlled for u in sc.uav_ids])
        if core.set_active(mask, tick.step0):
            log.warning("tick %d: fleet is now %s, CVT re-planned", tick.seq, sorted(controlled))
        n, N = tick.n, sc.n_uavs
        u = np.empty((n, N, 3))
        targets = np.empty((n, N, 3))
        twin_p = np.empty((n + 1, N, 3))
        twin_v = np.empty((n + 1, N, 3))
        sent = np.zeros((n, N), dtype=bool)
        ref_bytes = np.zeros((n, N), dtype=np.int32)
        twin_p[0], twin_v[0] = core.twin.p, core.twin.v
        ref_steps: dict[int, list[int]] = {}
        # paper / periodic schedules send only at fixed steps and a batch never runs past the next
        # one (common.clock.batch_plan), so only step0 can carry references: the manifest goes out
        # right after them and the edges step while the cloud computes the rest of the batch (the
        # twin's prediction and the record), off the critical path
        early = sc.schedule.kind in ("paper", "periodic") and is_fixed_send_step(sc.schedule, tick.step0)
        for j in range(n):
            k = tick.step0 + j
            cs = core.step(k)
            u[j], targets[j], sent[j] = cs.u, cs.targets, cs.send
            twin_p[j + 1], twin_v[j + 1] = core.twin.p, core.twin.v
            outgoing = []
            for i in np.flatnonzero(cs.send):
                if early and j > 0:  # cannot happen (batch_plan); never send what the manifest did not list
                    log.error("tick %d: a reference at step %d inside a fixed-schedule batch; not sent", tick.seq, k)
                    sent[j, i] = False
                    continue
                payload = self._reference(int(i) + 1, k, core.take_ref_seq(int(i), k), cs.u[i])
                ref_bytes[j, i] = len(payload)
                outgoing.append((protocol.ref_key(self.fleet, int(i) + 1), payload))
                ref_steps.setdefault(int(i) + 1, []).append(k)
            # built first, then put back to back: Zenoh's sender thread then writes several in one go
            # (one wake-up of it, and of the router's reader, instead of one per reference)
            for key, payload in outgoing:
                self._put(key, payload)
            if j == (0 if early else n - 1):
                self._publish_edge_manifests(tick, members, ref_steps, early)
        # the whole manifest (and the clock's progress) only now: no edge waits for it, so it stays
        # off the critical path (the references -> edges) of a fixed-schedule batch
        self._publish_whole_manifest(tick, ref_steps)
        self._record.append((tick.seq, tick.step0, n, u, targets, twin_p, twin_v, sent, ref_bytes))
        if sum(r[2] for r in self._record) >= self._chunk_steps:
            self.flush_record()

    def _publish_edge_manifests(self, tick: protocol.Tick, members: set[int], ref_steps: dict[int, list[int]],
                                early: bool) -> None:
        """Tell every edge of the tick which of its steps carry a reference.

        A fixed schedule (``early``) sends every controlled UAV exactly one reference, at step0:
        that reference settles the edge's wait, so only the UAVs without one get their manifest
        (``sim/edge/<id>/batch``); an event schedule sends every member its manifest."""
        for uav in sorted(members):
            if early and uav in ref_steps:
                continue
            mine = {uav: ref_steps[uav]} if uav in ref_steps else {}
            self._put(harness.edge_manifest_key(self.fleet, uav),
                      harness.CloudManifest(tick_seq=tick.seq, step0=tick.step0, n=tick.n, ref_steps=mine).encode())

    def _publish_whole_manifest(self, tick: protocol.Tick, ref_steps: dict[int, list[int]]) -> None:
        """The whole manifest of the tick on ``sim/cloud/batch``, once the cloud's batch is done: it
        marks the end of the batch for the cloud's chaos link (delayed messages are released on
        the sender's progress) and for observers; that of the first tick of every tick bundle, and
        of a tick with none pending after it, also goes on ``sim/cloud/progress`` for the clock
        (which needs no more)."""
        whole = harness.CloudManifest(tick_seq=tick.seq, step0=tick.step0, n=tick.n, ref_steps=ref_steps).encode()
        self._put(harness.manifest_key(self.fleet), whole)
        # the clock's progress report: at the first tick of every bundle, and whenever no tick is
        # pending after this one (so the clock always knows where a cloud that waits for it is)
        if tick.seq in self._heads or not self._pending:
            self._put(harness.progress_key(self.fleet), whole)

    def flush_record(self) -> None:
        """Send the buffered per-step record (contiguous batches) as one `CloudRecord` chunk."""
        if not self._record:
            return
        parts, self._record = self._record, []
        rec = harness.CloudRecord(
            tick_seq=parts[-1][0], step0=parts[0][1], n=sum(p[2] for p in parts), uavs=self.scenario.n_uavs,
            u=np.concatenate([p[3] for p in parts]), targets=np.concatenate([p[4] for p in parts]),
            # each batch's row 0 is its re-anchored start state, as in the sim's record
            twin_p=np.concatenate([p[5][:-1] for p in parts] + [parts[-1][5][-1:]]),
            twin_v=np.concatenate([p[6][:-1] for p in parts] + [parts[-1][6][-1:]]),
            sent=np.concatenate([p[7] for p in parts]), ref_bytes=np.concatenate([p[8] for p in parts]))
        self.t.put(harness.cloud_record_key(self.fleet), rec.encode())

    def run_realtime(self, stop: threading.Event) -> None:
        """Pace on the wall clock from the launcher's start signal: step ``k`` at
        ``epoch + k dt / speed``. Twins are re-anchored to the newest telemetry that has arrived
        (twin sync); membership follows liveliness."""
        start = self.wait_start(stop)
        if start is None:
            return
        sc, core = self.scenario, self.core
        period = sc.dt / start.speed
        used = dict.fromkeys(sc.uav_ids, -1)  # newest telemetry seq used per UAV
        heard_at = dict.fromkeys(sc.uav_ids, 0)  # the step at which each UAV's newest telemetry came
        # an edge reports every batch (at most the schedule's gap of steps): two gaps and a margin
        # without telemetry and its twin follows the edge's link-loss rules
        gap = sc.schedule.max_silence if sc.schedule.kind in ("event", "predict") else sc.schedule.period
        silent_after = 2 * gap + max(2, int(round(0.05 / sc.dt)))
        steps = min(start.steps, sc.steps)
        for k in range(steps):
            delay = start.epoch + k * period - time.time()
            if delay > 0 and stop.wait(delay):
                break
            with self._cond:
                newest = {u: max(b) for u, b in self._states.items() if b and max(b) > used.get(u, -1)}
                batches = {u: self._states[u][s] for u, s in newest.items()}
                alive = set(self._alive)
            for uav, batch in batches.items():
                used[uav] = batch.seq
                heard_at[uav] = k
                core.heard(uav - 1, batch.u_hat[-1], batch.ref_seq, batch.step0 + batch.n)
                if sc.twin.sync or not core.active[uav - 1]:
                    core.twin.reanchor(uav - 1, batch.p[-1], batch.v[-1])
            for uav, at in heard_at.items():
                if k - at > silent_after and not core.edges.silent[uav - 1]:
                    core.lost(uav - 1)
            if core.set_active(np.array([u in alive for u in sc.uav_ids]), k):
                log.warning("step %d: fleet is now %s, CVT re-planned", k, sorted(alive))
            self._out = []
            p_before, v_before = core.twin.p.copy(), core.twin.v.copy()
            cs = core.step(k)
            ref_bytes = np.zeros((1, sc.n_uavs), dtype=np.int32)
            for i in np.flatnonzero(cs.send):
                payload = self._reference(int(i) + 1, k, core.take_ref_seq(int(i), k), cs.u[i])
                ref_bytes[0, i] = len(payload)
                self._put(protocol.ref_key(self.fleet, int(i) + 1), payload)
            self._record.append((k, k, 1, cs.u[None], cs.targets[None], np.stack([p_before, core.twin.p]),
                                 np.stack([v_before, core.twin.v]), cs.send[None], ref_bytes))
            if len(self._record) >= self._chunk_steps:
                self.flush_record()
        self.flush_record()

