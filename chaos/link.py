"""The chaos link: a `Transport` that wraps a service's transport and applies a `ChaosPlan` to the
control-link messages the service sends. The service never knows.

``ChaosTransport(inner, plan, role="cloud", fleet="default", mode="lockstep", dt=0.01)``

- Faults act at the sender: the cloud's link faults its ``uav/<i>/ref`` puts, edge i's link its
  ``uav/<i>/state`` puts (so a two-way partition of UAV i is the cloud dropping refs to i and edge i
  dropping its states). Every other key (harness ``sim/**``, ``chaos/**``, liveliness, queries)
  passes untouched, and so does a control-link payload that does not decode.
- A fault's decision depends only on (plan seed, fault id, link, message seq) and the message's
  time: in lockstep its step (``Reference.step``, ``StateBatch.step0 + n - 1``), windows and delays
  in steps; in realtime simulated seconds since the run's start (the launcher's ``sim/start``:
  its epoch and speed; until it comes, since ``epoch``), so a process started mid-run (a restart)
  keeps the plan's windows where they are.
- Lockstep: for every control message it drops, delays or corrupts, the link first publishes a
  `common.harness.FateNote` on ``sim/fate`` (same session, before the message), so a receiver's
  lockstep wait never hangs. A delayed message is released when the sender reaches its release
  step: learned from the sender's own later puts and from the clock's ``sim/tick`` (a service's
  tick handler is wrapped so the link sees each tick first). The stop tick releases everything
  still held and publishes the counters.
- Realtime: delayed messages are released by a timer thread on the wall clock; no fate notes.
- Runtime commands (`chaos.commands`): the link applies ``chaos/cmd`` and acknowledges on
  ``chaos/ack/<role>``.
- Counters (`chaos.commands.ChaosStats`, cumulative, per link and per fault id) go to
  ``chaos/stats/<role>`` as they change: in lockstep before the sender's next progress put (the
  cloud's manifest or record, an edge's flight log, ack or summary), so what the recorder has
  when it sees that progress a kill cannot take back; in realtime every 0.5 s; and at the stop
  tick and at close. A resend of a message already decided is counted ``resent``, not again.
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from chaos.commands import ChaosAck, ChaosCommand, ChaosStats, ack_key, cmd_key, decode_command, stats_key
from chaos.faults import PASS, ChaosError, Corrupt, Draw, Fate, corrupt_bytes
from chaos.plan import ChaosPlan, FaultSpec, Reader, Window, fault_from_table, link_of_key
from common import harness, protocol
from common.protocol import ProtocolError
from common.ratelog import RateLimitedLog
from common.transport import Handler, LivelinessHandler, QueryHandler, Subscription, Token, Transport

log = logging.getLogger("neurotwin.chaos")

MODES = ("lockstep", "realtime")
REPORT_EVERY_S = 0.5  # realtime: a link with new counts reports them this often

__all__ = ["MODES", "ChaosTransport", "wrap"]


class ChaosTransport:
    """A `Transport` that faults the control-link messages its service sends (see the module doc)."""

    def __init__(self, inner: Transport, plan: ChaosPlan | None, role: str, fleet: str = "default",
                 mode: str = "lockstep", *, dt: float | None = None, epoch: float | None = None,
                 clock: Callable[[], float] = time.time, fate_notes: bool | None = None,
                 commands: bool = True) -> None:
        if mode not in MODES:
            raise ChaosError(f"must be one of {', '.join(MODES)} (got {mode!r})", "mode")
        protocol.validate_fleet(fleet)
        try:
            ack_key(fleet, role)
        except ProtocolError:
            raise ChaosError(f"must be 1-64 of [A-Za-z0-9_.-] (got {role!r})", "role") from None
        self.inner = inner
        self.role = role
        self.fleet = fleet
        self.mode = mode
        self.dt = dt
        self.units = "steps" if mode == "lockstep" else "seconds"
        plan = plan or ChaosPlan()
        self.seed = plan.seed
        self._faults: list[FaultSpec] = list(plan.in_units(self.units, dt).faults)
        self.clock = clock
        self.epoch = clock() if epoch is None else epoch
        self.speed = 1.0  # realtime: simulated seconds per wall second (the run's start signal says)
        self.fate_notes = (mode == "lockstep") if fate_notes is None else fate_notes
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._links: dict[str, Counter[str]] = {}
        self._fault_counts: dict[str, Counter[str]] = {}
        self._commands: list[str] = []
        self._rejected = RateLimitedLog(log, f"chaos {role}: rejected command")
        self._max_seq: dict[str, int] = {}  # link -> highest seq decided (a put of one at or below: resent)
        self._incarnation = f"{time.time_ns():016x}-{os.getpid()}"  # sorts by start time
        self._report_seq = 0
        self._dirty = False  # counters changed since the last report
        self._fault_dirty = False  # a fault counter changed since the last report
        self._last_report = 0.0
        self._report_keys = _report_keys(fleet)
        self._pending: list[tuple[float, int, str, bytes, int]] = []  # (release, order, key, payload, copies)
        self._order = 0
        self._horizon = -1  # lockstep: the highest step the sender has reached (its own puts): releases
        self._tick_horizon = -1  # lockstep: the highest step of the ticks seen (they run ahead)
        self._max_step_sent = -1
        self._closed = False
        self._stopped = False
        self._tick_key = protocol.tick_key(fleet)
        self._fate_key = harness.fate_key(fleet)
        self._manifest_key = harness.manifest_key(fleet)
        # the link's own tick subscription, until the service subscribes to ticks (then the
        # service's handler is wrapped and feeds the link first: one delivery per tick, not two)
        self._tick_sub: Subscription | None = inner.subscribe(self._tick_key, self._on_tick_sample)
        self._subs: list[Subscription] = []
        if commands:
            self._subs.append(inner.subscribe(cmd_key(fleet), self._on_command))
        self._releaser: threading.Thread | None = None
        if mode == "realtime":
            self._subs.append(inner.subscribe(harness.start_key(fleet), self._on_start))
            self._releaser = threading.Thread(target=self._release_loop, name=f"chaos-release-{role}", daemon=True)
            self._releaser.start()

    # ------------------------------------------------------------------ state

    @property
    def faults(self) -> tuple[FaultSpec, ...]:
        """The active faults (plan and injected), in the link's units."""
        with self._lock:
            return tuple(self._faults)

    @property
    def horizon(self) -> int:
        return self._horizon

    def now(self) -> float:
        """The link's time: lockstep the next step to come, realtime seconds since ``epoch``."""
        if self.mode == "lockstep":
            return float(max(self._horizon, self._tick_horizon) + 1)
        return self._t()

    def _t(self) -> float:
        """Realtime: simulated seconds since the run's start."""
        return (self.clock() - self.epoch) * self.speed

    def _on_own_manifest(self, payload: bytes) -> None:
        """The sender (the cloud) finished a batch: release what is due by its last step."""
        try:
            m = harness.decode_manifest(payload)
        except ProtocolError:
            return
        self.advance(m.step0 + m.n - 1)

    def advance(self, step: int) -> None:
        """Lockstep: the sender reached ``step`` (a batch of its ended there): release what is due."""
        with self._lock:
            self._release(self._advance(step))

    def counts(self, link: str) -> dict[str, int]:
        with self._lock:
            return dict(self._links.get(link, Counter()))

    def stats(self) -> ChaosStats:
        with self._lock:
            return ChaosStats(role=self.role, links={k: dict(v) for k, v in self._links.items()},
                              faults={k: dict(v) for k, v in self._fault_counts.items()},
                              commands=tuple(self._commands), incarnation=self._incarnation,
                              seq=self._report_seq)

    def publish_stats(self) -> None:
        """Report the counters on ``chaos/stats/<role>`` (cumulative; the recorder keeps the newest)."""
        with self._lock:
            self._report_seq += 1
            self._dirty = self._fault_dirty = False
            self._last_report = time.monotonic()
            payload = self.stats().encode()
            self.inner.put(stats_key(self.fleet, self.role), payload)

    def _report_if_dirty(self, faults_only: bool = False) -> None:
        if self._fault_dirty or (self._dirty and not faults_only):
            _quietly(self.publish_stats)

    # ------------------------------------------------------------------ Transport

    def put(self, key: str, payload: bytes) -> None:
        link = link_of_key(key)
        if link is None:
            if key == self._manifest_key and self.mode == "lockstep" and self._pending:
                self._on_own_manifest(payload)
            if (key in self._report_keys or _is_edge_report_key(key)
                    or (key == self._manifest_key and self._fault_dirty)):
                # the sender marks its progress (or ends a batch): the counters go first, so what the
                # recorder has when it sees the progress a kill cannot take back
                self._report_if_dirty()
            self.inner.put(key, payload)
            return
        name, uav, kind = link
        seq, step = _seq_step(payload, uav, kind)
        self._put_control(key, payload, name, uav, kind, seq, step, len(payload))

    def account(self, key: str, seq: int, step: int, size: int) -> None:
        """Decide, count and pass on a control-link message known by its ``seq``, ``step`` and
        payload ``size`` only -- a recorded stream replayed (`chaos.accounting`): the same decisions
        and counters as `put`, with zeros standing in for the payload."""
        link = link_of_key(key)
        if link is None:
            raise ChaosError(f"not a control-link key ({key!r})", "key")
        name, uav, kind = link
        self._put_control(key, bytes(size), name, uav, kind, seq, step, size)

    def _put_control(self, key: str, payload: bytes, name: str, uav: int, kind: str, seq: int | None, step: int,
                     size: int) -> None:
        with self._lock:
            self._dirty = True
            c = self._links.setdefault(name, Counter())
            if seq is not None and seq <= self._max_seq.get(name, -1):
                c["resent"] += 1  # decided before: the same fate, counted once
                fate, corrupter = self._decide(name, uav, kind, seq, float(step) if self.mode == "lockstep"
                                               else self._t(), size, count=False)
                if fate.drop:
                    return
                if fate.intact or fate.delay > 0:  # a resend is not held back again
                    self._send(key, payload, 1)
                    return
                self._apply(fate, corrupter, key, payload, name, uav, kind, seq, step, Counter(), note=False)
                return
            c["sent"] += 1
            if seq is None:
                c["undecodable"] += 1
                c["delivered"] += 1
                self.inner.put(key, payload)
                return
            self._max_seq[name] = seq
            if not self._faults and not self._pending:  # nothing to decide or release
                c["delivered"] += 1
                self.inner.put(key, payload)
                if kind == "state" and self._fault_dirty:
                    self._report_if_dirty(faults_only=True)
                return
            if self.mode == "lockstep":
                self._max_step_sent = max(self._max_step_sent, step)
                self._release(self._advance(step))
                t = float(step)
            else:
                t = self._t()
            fate, corrupter = self._decide(name, uav, kind, seq, t, size)
            if fate.intact:
                c["delivered"] += 1
                self.inner.put(key, payload)
            else:
                self._apply(fate, corrupter, key, payload, name, uav, kind, seq, step, c)
            if kind == "state" and self._fault_dirty and self.mode == "lockstep":
                self._report_if_dirty(faults_only=True)  # an edge's batch is done: what its faults did

    def _decide(self, name: str, uav: int, kind: str, seq: int, t: float,
                size: int, count: bool = True) -> tuple[Fate, FaultSpec | None]:
        fate, corrupter = PASS, None
        for spec in self._faults:
            if not spec.window.contains(t) or not spec.target.matches(self.fleet, uav, kind):
                continue
            f = spec.model.decide(Draw(self.seed, spec.id, name, seq), t, size)
            fc = self._fault_counts.setdefault(spec.id, Counter()) if count else Counter()
            fc["seen"] += 1
            self._fault_dirty |= count
            if f.intact:
                continue
            for what, hit in (("dropped", f.drop), ("delayed", f.delay > 0), ("duplicated", f.copies > 1),
                              ("corrupted", f.corrupt)):
                if hit:
                    fc[what] += 1
            if f.corrupt and corrupter is None:
                corrupter = spec
            fate = fate.then(f)
            if fate.drop:
                break
        return fate, corrupter

    def _apply(self, fate: Fate, corrupter: FaultSpec | None, key: str, payload: bytes, name: str, uav: int,
               kind: str, seq: int, step: int, c: Counter[str], note: bool = True) -> None:
        if fate.drop:
            c["dropped"] += 1
            if note:
                self._note(key, uav, kind, seq, step, "dropped")
            return
        if fate.corrupt and isinstance(corrupter, FaultSpec) and isinstance(corrupter.model, Corrupt):
            m = corrupter.model
            payload = corrupt_bytes(payload, Draw(self.seed, corrupter.id, name, seq), m.nbytes, m.frame)
            c["corrupted"] += 1
        if fate.copies > 1:
            c["duplicated"] += fate.copies - 1
        delay = fate.delay
        if self.mode == "lockstep":
            delay = float(math.floor(delay + 0.5))
        if delay > 0:
            c["delayed"] += 1
            if fate.reordered:
                c["reordered"] += 1
        if not note:
            pass
        elif fate.corrupt:
            self._note(key, uav, kind, seq, step, "corrupted")
        elif delay > 0:
            self._note(key, uav, kind, seq, step, "delayed", step + int(delay) if self.mode == "lockstep" else -1)
        if delay <= 0:
            self._send(key, payload, fate.copies)
            return
        release = step + delay if self.mode == "lockstep" else self.clock() + delay / self.speed
        heapq.heappush(self._pending, (release, self._order, key, payload, fate.copies))
        self._order += 1
        if self.mode == "lockstep":
            self._release(self._advance(self._horizon))
        else:
            self._cond.notify_all()

    def _note(self, key: str, uav: int, kind: str, seq: int, step: int, fate: str, release_step: int = -1) -> None:
        if self.fate_notes and self.mode == "lockstep":
            note = harness.FateNote(key=key, uav=uav, kind=kind, seq=seq, step=step, fate=fate,
                                    release_step=release_step)
            self.inner.put(self._fate_key, note.encode())

    def _send(self, key: str, payload: bytes, copies: int) -> None:
        name = key.split("/", 2)[2] if key.count("/") >= 2 else key
        c = self._links.setdefault(name, Counter())
        for _ in range(copies):
            c["delivered"] += 1
            self.inner.put(key, payload)

    def _advance(self, step: int) -> list[tuple[float, int, str, bytes, int]]:
        """Lockstep: raise the horizon to ``step``; pop the held messages now due."""
        self._horizon = max(self._horizon, int(step))
        due = []
        while self._pending and self._pending[0][0] <= self._horizon:
            due.append(heapq.heappop(self._pending))
        return due

    def _release(self, due: list[tuple[float, int, str, bytes, int]]) -> None:
        for _, _, key, payload, copies in due:
            self._send(key, payload, copies)

    def subscribe(self, key_expr: str, handler: Handler) -> Subscription:
        if not protocol.key_intersects(key_expr, self._tick_key):
            return self.inner.subscribe(key_expr, handler)

        def tick_first(key: str, payload: bytes) -> None:
            if key == self._tick_key:
                self._on_tick_sample(key, payload)
            handler(key, payload)

        sub = self.inner.subscribe(key_expr, tick_first)
        with self._lock:
            own, self._tick_sub = self._tick_sub, None
        if own is not None:
            _quietly(own.undeclare)
        return sub

    def declare_token(self, key: str) -> Token:
        return self.inner.declare_token(key)

    def watch_liveliness(self, key_expr: str, on_change: LivelinessHandler) -> Subscription:
        return self.inner.watch_liveliness(key_expr, on_change)

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        return self.inner.declare_queryable(key, handler)

    def get(self, key: str, timeout_s: float) -> bytes | None:
        return self.inner.get(key, timeout_s)

    def close(self) -> None:
        """Publish the counters, drop what is still held (counted ``expired``), close the inner transport."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for _, _, key, _, _ in self._pending:
                name = key.split("/", 2)[2]
                self._links.setdefault(name, Counter())["expired"] += 1
            self._pending.clear()
            self._cond.notify_all()
        for sub in [*self._subs, *([self._tick_sub] if self._tick_sub is not None else [])]:
            _quietly(sub.undeclare)
        _quietly(self.publish_stats)
        self._rejected.flush()
        if self._releaser is not None:
            self._releaser.join(timeout=1.0)
        self.inner.close()

    def __enter__(self) -> ChaosTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ clock and release

    def _on_tick_sample(self, key: str, payload: bytes) -> None:
        if self.mode != "lockstep":
            return
        try:
            ticks = protocol.decode_ticks(payload)
        except ProtocolError:
            return
        for tick in ticks:
            self._on_tick(tick)

    def _on_tick(self, tick: protocol.Tick) -> None:
        with self._lock:
            if self._closed or (tick.stop and self._stopped):
                return
            if tick.stop:
                self._stopped = True
                due = sorted(self._pending)
                self._pending.clear()
                self._release(due)
            else:
                # ticks run ahead of the sender (the clock's window): they move the link's notion of
                # time for runtime commands, but delayed messages wait for the sender's own steps
                self._tick_horizon = max(self._tick_horizon, tick.step0 + tick.n - 1)
        if tick.stop:  # what the release changed, before the service's final chunks
            _quietly(self.publish_stats)

    def _on_start(self, key: str, payload: bytes) -> None:
        """Realtime: the run's start signal: its epoch and speed are the plan's time origin and scale."""
        try:
            start = harness.decode_start(payload)
        except ProtocolError:
            return
        with self._lock:
            self.epoch, self.speed = start.epoch, start.speed

    def _release_loop(self) -> None:
        with self._cond:
            while not self._closed:
                now = self.clock()
                if self._dirty and time.monotonic() - self._last_report >= REPORT_EVERY_S:
                    _quietly(self.publish_stats)  # realtime: the counters as they go, a few times a second
                while self._pending and self._pending[0][0] <= now:
                    _, _, key, payload, copies = heapq.heappop(self._pending)
                    _quietly(self._send, key, payload, copies)
                wait = 0.05 if not self._pending else min(0.05, max(0.0005, self._pending[0][0] - now))
                self._cond.wait(wait)

    # ------------------------------------------------------------------ runtime commands

    def _on_command(self, key: str, payload: bytes) -> None:
        try:
            cmd = decode_command(payload)
        except ProtocolError as e:
            self._rejected.add(e.field or "payload", str(e))
            return
        if cmd.roles and self.role not in cmd.roles:
            return
        try:
            applied_from, late = self.apply_command(cmd)
            ack = ChaosAck(id=cmd.id, role=self.role, ok=True, applied_from=applied_from, late=late)
        except ChaosError as e:
            ack = ChaosAck(id=cmd.id, role=self.role, ok=False, error=str(e)[:400])
        _quietly(self.inner.put, ack_key(self.fleet, self.role), ack.encode())

    def apply_command(self, cmd: ChaosCommand) -> tuple[int, bool]:
        """Apply an inject or clear; returns ``(applied_from, late)``. Windows in the command are
        relative to its application point: ``from_step`` if >= 0, else now."""
        with self._lock:
            if cmd.from_step >= 0 and self.mode == "lockstep":
                at, applied_from = float(cmd.from_step), cmd.from_step
            else:
                at = self.now()
                applied_from = int(at) if self.mode == "lockstep" else -1
            late = (self.mode == "lockstep" and cmd.from_step >= 0
                    and max(self._max_step_sent, self._horizon) >= cmd.from_step)
            if cmd.op == "inject":
                assert cmd.fault is not None
                spec = fault_from_table(Reader(cmd.fault, "fault"), cmd.id)
                one = ChaosPlan(seed=self.seed, faults=(spec,), units=cmd.units).in_units(self.units, self.dt)
                spec = one.faults[0]
                w = spec.window
                spec = replace(spec, window=Window(at + w.start, None if w.end is None else at + w.end))
                self._faults = [f for f in self._faults if f.id != spec.id] + [spec]
            else:
                known = {f.id for f in self._faults}
                unknown = [i for i in cmd.ids if i not in known]
                kept = []
                for f in self._faults:
                    if cmd.ids and f.id not in cmd.ids:
                        kept.append(f)
                    elif f.window.start < at:
                        end = at if f.window.end is None else min(f.window.end, at)
                        kept.append(replace(f, window=Window(f.window.start, end)))
                self._faults = kept
                if unknown:
                    self._commands.append(cmd.id)
                    raise ChaosError(f"no fault with id {', '.join(unknown)} (the others were cleared)", "ids")
            self._commands.append(cmd.id)
            return applied_from, late


def _report_keys(fleet: str) -> frozenset[str]:
    """Harness keys whose put marks the sender's progress for the launcher (the cloud's progress
    and record, an edge's ack, flight log and summary): a link reports its counters before them."""
    return frozenset({harness.progress_key(fleet), harness.cloud_record_key(fleet)})


def _is_edge_report_key(key: str) -> bool:
    return key.endswith(("/ack", "/log", "/summary")) and "/sim/edge/" in key


def _seq_step(payload: bytes, uav: int, kind: str) -> tuple[int | None, int]:
    """The seq and step of a control-link payload, or (None, -1) if it does not decode."""
    try:
        if kind == "ref":
            ref = protocol.decode_reference(payload, uav=uav)
            return ref.seq, ref.step
        batch = protocol.decode_state(payload, uav=uav)
        return batch.seq, batch.step0 + batch.n - 1
    except ProtocolError:
        return None, -1


def _quietly(fn: Callable[..., object], *args: object) -> None:
    try:
        fn(*args)
    except Exception:
        log.exception("chaos: %s failed; ignored", getattr(fn, "__name__", fn))


def wrap(inner: Transport, plan_path: str | Path | None, role: str, fleet: str = "default",
         mode: str = "lockstep", dt: float | None = None, epoch: float | None = None) -> Transport:
    """``inner`` wrapped in a `ChaosTransport` with the plan in ``plan_path`` (None: an empty plan,
    still listening for runtime commands). For the service processes (``--chaos-plan FILE``)."""
    plan = ChaosPlan.load(plan_path) if plan_path else ChaosPlan()
    return ChaosTransport(inner, plan, role, fleet, mode, dt=dt, epoch=epoch)
