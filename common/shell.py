"""What the cloud and edge service shells share (the imperative shell around their cores).

Decode statistics (every invalid payload counted, never raised in a callback), one condition for
the services' explicit waits, the lockstep tick inbox, the realtime start signal, and the Zenoh
resources the service declared and must undeclare so its process can exit.
"""

from __future__ import annotations

import queue
import threading

from common import harness, protocol
from common.clock import follow_ticks
from common.protocol import DecodeStats
from common.transport import Subscription, Token, Transport


class ServiceShell:
    """Base of `CloudService` and `EdgeService`; subclasses implement `handle_tick`."""

    def __init__(self, transport: Transport, fleet: str):
        self.t = transport
        self.fleet = fleet
        self.stats = DecodeStats()
        self._cond = threading.Condition()
        self._ticks: queue.Queue[protocol.Tick] = queue.Queue()
        self._start: harness.RealtimeStart | None = None
        self._subs: list[Subscription] = []
        self._token: Token | None = None

    def _on_tick(self, key: str, payload: bytes) -> None:
        ticks = self.stats.decode(protocol.decode_ticks, payload)  # one tick or a bundle
        for tick in ticks or ():
            self._ticks.put(tick)

    def _on_start(self, key: str, payload: bytes) -> None:
        start = self.stats.decode(harness.decode_start, payload)
        if start is not None:
            with self._cond:
                self._start = start
                self._cond.notify_all()

    def wait_start(self, stop: threading.Event) -> harness.RealtimeStart | None:
        """Realtime: the launcher's start signal (None if ``stop`` is set first)."""
        with self._cond:
            while self._start is None and not stop.is_set():
                self._cond.wait(0.2)
            return self._start

    def handle_tick(self, tick: protocol.Tick) -> bool:  # pragma: no cover - abstract
        """Process one tick; False at the stop tick."""
        raise NotImplementedError

    def run_lockstep(self, stop: threading.Event) -> None:
        """Follow the clock until the stop tick or ``stop``."""
        follow_ticks(self._ticks, self.handle_tick, stop)

    def close(self) -> None:
        """Undeclare every subscription and the liveliness token (a process with a live callback
        subscriber never exits, DESIGN.md)."""
        for sub in self._subs:
            sub.undeclare()
        if self._token is not None:
            self._token.undeclare()
