"""`neurotwin view --connect ENDPOINT`: watch a running fleet live in Foxglove.

A read-only Zenoh client (the ``monitor`` role of a secured router) that subscribes to what the
fleet's recorder streams anyway -- the edges' flight-log chunks ``sim/edge/<id>/log`` and the
cloud's record ``sim/cloud/record`` -- plus the fault signals (``chaos/cmd``, ``sim/fate``,
liveliness tokens), and serves them over the Foxglove WebSocket protocol on a loopback port with
the same channels and JSON schemas as `neurotwin export --mcap` (`deploy.outputs.channels`,
assembled by `deploy.outputs.live.LiveFlight`). It never puts, so a lockstep fleet flies the same
numbers with or without a viewer. It does not subscribe to the control link (``uav/*/ref``,
``uav/*/state``): every delivery of those costs the fleet CPU, so the view follows the recorder's
chunks (a chunk is 250 steps, 2.5 s of flight at dt = 0.01).

The server is the maintained Foxglove SDK's (``foxglove-sdk``: ``foxglove.start_server``). A viewer
that subscribes to ``/scene`` or ``/fleet/tracks`` late gets the static scene and the newest
formation and tracks at once. Zenoh callbacks only enqueue; one worker thread decodes, assembles
and logs; messages of a channel no client subscribes to are not even built.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from common import harness, protocol
from common.protocol import DecodeStats
from common.scenario import Scenario, ScenarioError, loads
from deploy.outputs import channels as C
from deploy.outputs.live import LiveFlight

log = logging.getLogger("neurotwin.view")

HOST = "127.0.0.1"  # loopback only: the viewer has no access control of its own
QUEUE_MAX = 4096  # wire messages waiting for the worker; beyond, the newest are dropped (counted)


class ViewStats:
    """Messages served per topic, and when the first and last went out (for rates)."""

    def __init__(self) -> None:
        self.count: Counter[str] = Counter()
        self.first: float | None = None
        self.last: float | None = None
        self.queue_dropped = 0

    def add(self, topic: str) -> None:
        now = time.monotonic()
        self.first = self.first if self.first is not None else now
        self.last = now
        self.count[topic] += 1

    def as_dict(self) -> dict[str, Any]:
        span = (self.last - self.first) if self.first is not None and self.last is not None else 0.0
        return {"span_s": span, "queue_dropped": self.queue_dropped,
                "topics": {t: {"messages": n, "per_s": n / span if span > 0 else 0.0}
                           for t, n in sorted(self.count.items())}}


class LiveView:
    """Zenoh subscriptions in, a Foxglove WebSocket server out."""

    def __init__(self, transport: Any, fleet: str, port: int, scenario: Scenario | None = None,
                 scene_every: int = 50, stride: int = 1, scenario_timeout_s: float = 60.0):
        import foxglove

        self.t, self.fleet, self.scene_every = transport, fleet, scene_every
        self.stats = ViewStats()
        self.decode = DecodeStats()
        self.q: queue.Queue[tuple[str, str, Any]] = queue.Queue(QUEUE_MAX)
        self.stop = threading.Event()
        self.last_in = time.monotonic()  # when the last wire message came in
        self.subs = [
            transport.subscribe(harness.flight_log_key(fleet, "*"), self._enqueue("log")),
            transport.subscribe(harness.cloud_record_key(fleet), self._enqueue("cloud")),
            transport.subscribe(protocol.chaos_key(fleet, "cmd"), self._enqueue("chaos")),
            transport.subscribe(harness.fate_key(fleet), self._enqueue("fate")),
            transport.watch_liveliness(protocol.fleet_prefix(fleet) + "/**", self._enqueue("alive")),
        ]
        self.scenario = scenario or self._fetch_scenario(scenario_timeout_s)
        sc = self.scenario
        self.flight = LiveFlight(sc.n_uavs, sc.dt, time.time_ns(), sc, scene_every=scene_every, stride=stride,
                                 wanted=lambda topic: self.channels[topic].has_sinks())
        self.started = False  # log times start at the wall clock of the first data
        self.ctx = foxglove.Context()
        self.channels = {
            topic: foxglove.Channel(topic, message_encoding="json", context=self.ctx, schema=foxglove.Schema(
                name=schema, encoding="jsonschema", data=json.dumps(C.SCHEMAS[schema]).encode()))
            for topic, schema in C.channel_table(sc.uav_ids)}
        self.server = foxglove.start_server(name=f"neurotwin {fleet}", host=HOST, port=port, context=self.ctx,
                                            server_listener=_listener(self))
        self.worker = threading.Thread(target=self._run, name="view-worker", daemon=True)
        self.worker.start()

    @property
    def port(self) -> int:
        return self.server.port

    def _enqueue(self, kind: str):  # noqa: ANN202 - a Zenoh handler
        def handler(key: str, payload: Any) -> None:
            self.last_in = time.monotonic()
            try:
                self.q.put_nowait((kind, key, payload))
            except queue.Full:
                self.stats.queue_dropped += 1
        return handler

    def _fetch_scenario(self, timeout_s: float) -> Scenario:
        deadline = time.monotonic() + timeout_s
        while True:
            payload = self.t.get(protocol.scenario_key(self.fleet), timeout_s=2.0)
            if payload:
                return loads(payload.decode("utf-8"), source="scenario from the cloud")
            if time.monotonic() > deadline:
                raise ScenarioError(f"no scenario on {protocol.scenario_key(self.fleet)} within {timeout_s:g} s "
                                    "(is the fleet's cloud up? or give --scenario-file)")
            time.sleep(0.2)

    # ------------------------------------------------------------------ worker

    def _emit(self, out: list[tuple[str, int, dict[str, Any]]]) -> None:
        for topic, ns, msg in out:
            self.channels[topic].log(json.dumps(msg, separators=(",", ":")).encode(), log_time=ns)
            self.stats.add(topic)

    def _restart_clock(self, step0: int) -> None:
        """Log times: step ``step0`` is now (the first data a viewer sees; lockstep has no wall clock)."""
        if not self.started:
            self.flight.start_ns = time.time_ns() - int(round(step0 * self.flight.dt * 1e9))
            self.started = True

    def _handle(self, kind: str, key: str, payload: Any) -> None:
        f = self.flight
        if kind == "log":
            chunk = self.decode.decode(harness.decode_edge_log, payload)
            if chunk is not None and key == harness.flight_log_key(self.fleet, chunk.batch.uav):
                self._restart_clock(chunk.batch.step0)
                self._emit(f.on_edge_log(chunk))
        elif kind == "cloud":
            rec = self.decode.decode(harness.decode_cloud_record, payload)
            if rec is not None:
                self._restart_clock(rec.step0)
                self._emit(f.on_cloud_record(rec))
        elif kind == "chaos":
            from chaos.commands import decode_command

            cmd = self.decode.decode(decode_command, payload)
            if cmd is not None:
                self._emit(f.on_chaos_command(cmd))
        elif kind == "fate":
            note = self.decode.decode(harness.decode_fate, payload)
            if note is not None:
                self._emit(f.on_fate(note))
        elif kind == "alive":
            who = key.removeprefix(protocol.fleet_prefix(self.fleet) + "/").removesuffix("/alive")
            self._emit(f.on_alive(who.replace("uav/", "UAV "), bool(payload)))
        elif kind == "static":
            self._emit(f.static(key))

    def _run(self) -> None:
        self._emit(self.flight.static())
        while not self.stop.is_set():
            try:
                item = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._handle(*item)
            except Exception:  # one bad message must not end the view
                log.exception("view: cannot serve a %s message", item[0])

    def resend(self, topic: str) -> None:
        try:
            self.q.put_nowait(("static", topic, None))
        except queue.Full:
            self.stats.queue_dropped += 1

    def close(self, drain_s: float = 4.0, quiet_s: float = 0.5) -> None:
        """Serve what is queued and what still arrives until the wire is quiet for ``quiet_s`` (a fleet's
        last records may still be on their way when the view is told to stop), at most ``drain_s``; then stop."""
        deadline = time.monotonic() + drain_s
        while time.monotonic() < deadline and (not self.q.empty() or time.monotonic() - self.last_in < quiet_s):
            time.sleep(0.05)
        self.stop.set()
        self.worker.join(timeout=5)
        for s in self.subs:
            s.undeclare()
        self.server.stop()


def _listener(view: LiveView) -> Any:
    """Foxglove server callbacks: a late subscriber to the scene or the tracks gets them at once."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client: Any, channel: Any) -> None:
            if channel.topic in (C.SCENE, C.TRACKS):
                view.resend(channel.topic)

    return Listener()


def run_view(connect: list[str], *, fleet: str = "default", port: int = 8765, zenoh_config: str | None = None,
             scenario: Scenario | None = None, duration_s: float | None = None, stats_path: Path | None = None,
             stride: int = 1, connect_timeout_s: float = 15.0, console: Any = None) -> dict[str, Any]:
    """Serve the fleet to Foxglove until Ctrl-C / SIGTERM (or ``duration_s``); returns the served-message stats."""
    import signal

    from common.transport import ZenohTransport, zenoh_client_config

    def _term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    transport = ZenohTransport(zenoh_client_config(connect, config_file=zenoh_config,
                                                   connect_timeout_ms=int(connect_timeout_s * 1000)))
    view = None
    try:
        view = LiveView(transport, fleet, port, scenario, stride=stride)
        if console is not None:
            console.print(f"view: ws://{HOST}:{view.port} (Foxglove: Open connection > Foxglove WebSocket), "
                          f"fleet {fleet!r}, {view.scenario.n_uavs} UAVs; Ctrl-C to stop", highlight=False)
        try:
            deadline = None if duration_s is None else time.monotonic() + duration_s
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        return view.stats.as_dict() | {"decode": view.decode.as_dict(), "dropped_steps": view.flight.dropped}
    finally:
        if view is not None:
            view.close()
            if stats_path is not None:
                stats = view.stats.as_dict() | {"decode": view.decode.as_dict(), "dropped_steps": view.flight.dropped}
                stats_path.write_text(json.dumps(stats, indent=2), encoding="utf-8")
        transport.close()
