"""`neurotwin fleet status --connect ENDPOINT`: a live table of the cloud and every UAV.

It joins the fleet as a read-only client (the ``monitor`` role of the router's access control)
and builds its picture only from what the fleet publishes anyway:

- liveliness tokens ``cloud/alive`` and ``uav/<id>/alive`` (up / gone, seen within milliseconds
  of a crash; a frozen host only after its lease);
- telemetry ``uav/<id>/state`` (step, position, speed, mode, spikes, weight updates, the edge's
  count of rejected messages) and references ``uav/<id>/ref`` (how many, the last step, whether
  signed);
- the mission: the lockstep clock's ticks ``sim/tick`` (the step it is at, the stop tick), the
  realtime start signal ``sim/start``, and the scenario the cloud serves (its length).

Counters say what they count from: spikes, states and refs are what this monitor saw since it
started (the caption gives the time; spikes summed over the steps telemetry reported, each step
once, so a duplicated or re-sent batch does not count twice); weight updates and rejected messages
are the edge's own totals since it started.

`FleetView` is the state and the table (no Zenoh: tested on a `LocalTransport`); `run_status`
is the shell (a Rich ``Live`` refresh, or one snapshot after ``--duration`` seconds).
Exit status of the command: 0, or 1 when ``--expect N`` is given and the cloud or any of UAVs
1..N is not up at the end (for scripts: ``neurotwin fleet status -c tls/host:7447 --once --expect 6``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
from rich.table import Table

from common import harness, protocol
from common.protocol import DecodeStats
from common.transport import Transport


@dataclass
class UavRow:
    uav: int
    alive: bool = False
    seen_alive: bool = False
    step: int | None = None
    p: np.ndarray | None = None
    speed: float | None = None
    mode: str = "-"
    spikes: int = 0  # summed over the steps seen, each once (see `counted_to`)
    spikes_from: int | None = None  # the first step summed
    counted_to: int = 0  # steps below this are in ``spikes``
    weight_updates: int = 0
    rejected: int = 0
    state_msgs: int = 0
    ref_msgs: int = 0
    ref_step: int | None = None
    signed: bool | None = None
    last_seen: float | None = None  # monotonic time of the last telemetry


@dataclass
class Mission:
    """What a monitor knows of the mission: the clock's ticks, the realtime start, the scenario."""

    tick_end: int | None = None  # the end step of the newest lockstep tick seen
    tick_seen: float | None = None  # monotonic time of that tick
    stopped: bool = False  # the stop tick was seen
    start: harness.RealtimeStart | None = None
    start_seen_wall: float | None = None
    scenario: str | None = None
    steps: int | None = None
    dt: float | None = None


def mission_text(m: Mission, telemetry_step: int | None, cloud_alive: bool, now: float, wall: float) -> str:
    """One line on the mission's state (pure: ``now`` monotonic, ``wall`` epoch seconds)."""
    total = m.steps or (m.start.steps if m.start is not None else None)
    of = f"/{total}" if total else ""
    name = f"{m.scenario}, " if m.scenario else ""
    if m.stopped:
        return f"{name}lockstep, ended at step {m.tick_end}{of} (the clock's stop tick)"
    if m.tick_end is not None:
        return f"{name}lockstep, clock at step {m.tick_end}{of} (last tick {now - m.tick_seen:.1f} s ago)"
    if m.start is not None:
        since = time.strftime("%H:%M:%S", time.gmtime(m.start.epoch))
        end = m.start.epoch + m.start.steps * m.dt / m.start.speed if m.dt else None
        if end is not None and wall >= end:
            return f"{name}realtime, started {since} UTC, ended (step {m.start.steps}/{m.start.steps})"
        at = "" if telemetry_step is None else f", telemetry at step {telemetry_step}{of}"
        return f"{name}realtime, started {since} UTC at speed {m.start.speed:g}{at}"
    if telemetry_step is not None:
        ended = total is not None and telemetry_step >= total
        return (f"{name}{'ended' if ended else 'running'} (telemetry at step {telemetry_step}{of}; no clock tick or "
                "start signal seen since this monitor started)")
    if cloud_alive:
        return f"{name}no mission running: the services wait for a start (no tick, start signal or telemetry)"
    return "unknown: no cloud, clock or telemetry seen"


class FleetView:
    """What a monitor knows about fleet ``fleet``: fed by liveliness, telemetry, references and the
    mission's clock."""

    def __init__(self, transport: Transport, fleet: str = "default", clock=time.monotonic, wall=time.time) -> None:
        self.fleet = protocol.validate_fleet(fleet)
        self.clock = clock
        self.wall = wall
        self.since = wall()  # the time this monitor's own counters count from
        self.mission = Mission()
        self.cloud_alive = False
        self.cloud_seen = False
        self.uavs: dict[int, UavRow] = {}
        self.stats = DecodeStats()
        self._lock = threading.Lock()
        self._subs = [
            transport.watch_liveliness(protocol.fleet_wildcard(fleet), self._on_alive),
            transport.subscribe(protocol.states_wildcard(fleet), self._on_state),
            transport.subscribe(protocol.refs_wildcard(fleet), self._on_ref),
            transport.subscribe(protocol.tick_key(fleet), self._on_tick),
            transport.subscribe(harness.start_key(fleet), self._on_start),
        ]

    def set_scenario(self, name: str, steps: int, dt: float) -> None:
        with self._lock:
            self.mission.scenario, self.mission.steps, self.mission.dt = name, steps, dt

    def _on_tick(self, key: str, payload: bytes) -> None:
        ticks = self.stats.decode(protocol.decode_ticks, payload)
        if not ticks:
            return
        with self._lock:
            m = self.mission
            m.tick_end = max([t.step0 + t.n for t in ticks] + ([m.tick_end] if m.tick_end is not None else []))
            m.tick_seen = self.clock()
            m.stopped |= any(t.stop for t in ticks)

    def _on_start(self, key: str, payload: bytes) -> None:
        start = self.stats.decode(harness.decode_start, payload)
        if start is not None:
            with self._lock:
                self.mission.start, self.mission.start_seen_wall = start, self.wall()
    def _row(self, uav: int) -> UavRow:
        row = self.uavs.get(uav)
        if row is None:
            row = self.uavs[uav] = UavRow(uav)
        return row

    def _on_alive(self, key: str, alive: bool) -> None:
        with self._lock:
            if key == protocol.cloud_alive_key(self.fleet):
                self.cloud_alive = alive
                self.cloud_seen |= alive
                return
            uav = protocol.uav_id_from_key(key)
            if uav is not None and key == protocol.uav_alive_key(self.fleet, uav):
                row = self._row(uav)
                row.alive = alive
                row.seen_alive |= alive

    def _on_state(self, key: str, payload: bytes) -> None:
        uav = protocol.uav_id_from_key(key)
        b = self.stats.decode(protocol.decode_state, payload, uav=uav)
        if b is None:
            return
        with self._lock:
            row = self._row(b.uav)
            row.step, row.p, row.speed = b.last_step, b.p[-1], float(np.linalg.norm(b.v[-1]))
            row.mode, row.weight_updates, row.rejected = b.mode, b.weight_updates, b.rejected
            if row.spikes_from is None:
                row.spikes_from = row.counted_to = b.step0
            new = b.spikes[max(0, row.counted_to - b.step0):]  # each step once: a re-sent batch adds nothing
            row.spikes += int(np.sum(new))
            row.counted_to = max(row.counted_to, b.step0 + b.n)
            row.state_msgs += 1
            row.last_seen = self.clock()

    def _on_ref(self, key: str, payload: bytes) -> None:
        uav = protocol.uav_id_from_key(key)
        ref = self.stats.decode(protocol.decode_reference, payload, uav=uav)
        if ref is None:
            return
        with self._lock:
            row = self._row(ref.uav)
            row.ref_msgs += 1
            row.ref_step = ref.step
            row.signed = ref.mac is not None

    def up(self, n: int) -> bool:
        """Whether the cloud and UAVs 1..n all hold their liveliness tokens now."""
        with self._lock:
            return self.cloud_alive and all(self.uavs.get(u, UavRow(u)).alive for u in range(1, n + 1))

    def table(self, expect: int = 0) -> Table:
        """The Rich table: one row for the cloud, one per UAV seen (or expected)."""
        now = self.clock()
        with self._lock:
            for u in range(1, expect + 1):
                self._row(u)
            rows = [self.uavs[u] for u in sorted(self.uavs)]
            refs = sum(r.ref_msgs for r in rows)
            signed = {r.signed for r in rows if r.signed is not None}
            steps = [r.step for r in rows if r.step is not None]
            mission = mission_text(self.mission, max(steps) if steps else None, self.cloud_alive, now, self.wall())
            since = time.strftime("%H:%M:%S", time.gmtime(self.since))
            firsts = {r.spikes_from for r in rows if r.spikes_from is not None}
            from_step = f", from step {firsts.pop()}" if len(firsts) == 1 else (", from each UAV's first step seen"
                                                                                   if firsts else "")
            t = Table(title=f"fleet {self.fleet!r}: cloud {'up' if self.cloud_alive else 'DOWN'}, "
                            f"{sum(r.alive for r in rows)}/{len(rows)} UAVs up"
                            + (f", {self.stats.rejected_total} undecodable" if self.stats.rejected_total else "")
                            + f"\nmission: {mission}",
                      caption=f"spikes (all steps{from_step}), states, refs: seen since {since} UTC (this monitor's "
                              "start); w-upd, rejected: the edge's own totals since it started")
            for col in ("who", "status", "step", "position m", "speed m/s", "mode", "spikes", "w-upd", "rejected",
                        "states", "refs", "ref step", "signed", "seen"):
                t.add_column(col, justify="left" if col in ("who", "status", "mode") else "right")
            t.add_row("cloud", _status(self.cloud_alive, self.cloud_seen), "", "", "", "", "", "", "", "",
                      str(refs), "", _signed(True in signed if signed else None, mixed=len(signed) > 1), "")
            for r in rows:
                t.add_row(
                    f"uav {r.uav}", _status(r.alive, r.seen_alive), "-" if r.step is None else str(r.step),
                    "-" if r.p is None else " ".join(f"{x:+.2f}" for x in r.p),
                    "-" if r.speed is None else f"{r.speed:.2f}", r.mode, str(r.spikes), str(r.weight_updates),
                    str(r.rejected), str(r.state_msgs), str(r.ref_msgs), "-" if r.ref_step is None else str(r.ref_step),
                    _signed(r.signed), "-" if r.last_seen is None else f"{now - r.last_seen:.1f} s ago")
        return t

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _status(alive: bool, seen: bool) -> str:
    return "[green]up[/]" if alive else ("[red]gone[/]" if seen else "[yellow]not seen[/]")


def _signed(signed: bool | None, mixed: bool = False) -> str:
    if mixed:
        return "[red]mixed[/]"
    return "-" if signed is None else ("yes" if signed else "[red]no[/]")


def _ask_scenario(transport: Transport, view: FleetView, timeout_s: float = 1.0) -> None:
    """The mission's scenario (name, length) from the cloud's queryable, if a cloud answers."""
    from common.scenario import ScenarioError, loads

    payload = transport.get(protocol.scenario_key(view.fleet), timeout_s=timeout_s)
    if payload:
        try:
            sc = loads(payload.decode("utf-8"), source="scenario from the cloud")
        except (ScenarioError, UnicodeDecodeError, ValueError) as exc:
            view.stats.reject(protocol.ProtocolError(f"scenario from the cloud: {str(exc)[:80]}", "scenario"))
            return
        view.set_scenario(sc.name, sc.steps, sc.dt)


def run_status(connect: list[str], *, fleet: str = "default", zenoh_config: str | None = None,
               duration_s: float | None = None, expect: int = 0, refresh_s: float = 0.5, console=None,
               connect_timeout_s: float = 5.0) -> bool:
    """Show the live table until Ctrl-C, or for ``duration_s`` and then print one snapshot.

    Returns `FleetView.up(expect)` at the end (True when ``expect`` is 0 and the cloud is up).
    """
    from rich.console import Console
    from rich.live import Live

    from common.transport import ZenohTransport, zenoh_client_config

    console = console or Console()
    transport = ZenohTransport(zenoh_client_config(connect, config_file=zenoh_config,
                                                   connect_timeout_ms=int(connect_timeout_s * 1000)))
    view = FleetView(transport, fleet)
    try:
        _ask_scenario(transport, view)
        if duration_s is not None:
            time.sleep(duration_s)
            console.print(view.table(expect))
        else:
            with Live(view.table(expect), console=console, refresh_per_second=4) as live:
                try:
                    while True:
                        time.sleep(refresh_s)
                        live.update(view.table(expect))
                except KeyboardInterrupt:
                    pass
        return view.up(expect)
    finally:
        view.close()
        transport.close()


__all__ = ["FleetView", "UavRow", "run_status"]
