"""What the cloud and edge service shells share (the imperative shell around their cores).

Decode statistics (every invalid payload counted, never raised in a callback), one condition for
the services' explicit waits, the lockstep tick queue and who handles it (`ServiceShell._pump`),
the realtime start signal, and the Zenoh resources the service declared and must undeclare so
its process can exit.

Lockstep, who steps: a tick is handled by the thread that made it *ready* (`ServiceShell._ready`:
everything it waits for is here) -- the callback that delivered the last message it needed -- so
the common case costs no hand-off to another thread: on a busy host each wake-up is a context
switch and a GIL transfer, and they were a large part of the fleet's CPU. The service's own
thread is a watchdog: a tick that stays not ready for ``STALL_S`` (a message that may never come,
a peer gone) goes to the blocking path, the service's explicit waits with their timeouts. The
order of ticks, and so the run, is the same whichever thread handles them.

Handling a batch inside a callback does not stall the session (DESIGN.md's hazard): zenoh-python
runs each subscriber's callbacks on that subscriber's own Python thread (measured with 1.10: a
callback sleeping 1 s on one subscriber did not delay another's), so only the same subscriber's
next deliveries wait, and they are the ones that tick's handling would have waited for anyway.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

from common import harness, protocol
from common.protocol import DecodeStats
from common.ratelog import RateLimitedLog
from common.transport import Subscription, Token, Transport

log = logging.getLogger("neurotwin.shell")

STALL_S = 0.2  # a tick not ready this long is handed to the blocking path (which waits up to its timeout)
# realtime: an edge this far behind the wall clock (it was paused, or started again mid-run) goes
# on from the batch the clock is in instead of flying the steps it missed back to back
REALTIME_SKIP_S = 0.5


def realtime_step(start: harness.RealtimeStart, dt: float, now: float) -> float:
    """The (fractional) step the wall clock is at, in a realtime run of step ``dt`` begun by ``start``."""
    return (now - start.epoch) * start.speed / dt


class ServiceShell:
    """Base of `CloudService` and `EdgeService`; subclasses implement `handle_tick`."""

    def __init__(self, transport: Transport, fleet: str, name: str = "service",
                 logger: logging.Logger | None = None):
        self.t = transport
        self.fleet = fleet
        self.stats = DecodeStats(RateLimitedLog(logger or log, f"{name}: rejected"))
        self._cond = threading.Condition()
        self._pending: deque[protocol.Tick] = deque()  # lockstep: ticks not yet handled, in order
        self._heads: deque[int] = deque(maxlen=64)  # seqs of the first tick of the latest bundles received
        self._pump_lock = threading.Lock()  # held by the one thread handling ticks
        self._dirty = False  # something changed while another thread held the pump
        self._inline = False  # lockstep running: callbacks handle ready ticks themselves
        self._finished = threading.Event()  # the stop tick was handled (or handling failed)
        self._failure: BaseException | None = None
        self._head = (-1, 0.0)  # (seq, since when) of the first tick found not ready
        self._start: harness.RealtimeStart | None = None
        self._subs: list[Subscription] = []
        self._token: Token | None = None

    def _on_tick(self, key: str, payload: bytes) -> None:
        ticks = self.stats.decode(protocol.decode_ticks, payload)  # one tick or a bundle
        if ticks:
            with self._cond:
                self._heads.append(ticks[0].seq)
                self._pending.extend(ticks)
                self._cond.notify_all()
            self._pump()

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

    def _ready(self, tick: protocol.Tick) -> bool:  # pragma: no cover - abstract
        """Whether `handle_tick` would not wait for ``tick`` (called with ``_cond`` held)."""
        raise NotImplementedError

    def run_lockstep(self, stop: threading.Event) -> None:
        """Follow the clock until the stop tick or ``stop``: callbacks handle the ticks they make
        ready; this thread hands a stalled one to the blocking path. Re-raises a failure."""
        self._inline = True
        self._pump()
        while not self._finished.wait(STALL_S / 2):
            if stop.is_set():
                break
            self._pump(stalled_after=STALL_S)
        if self._failure is not None:
            raise self._failure

    def _pump(self, stalled_after: float | None = None) -> None:
        """Handle the queued ticks that are ready, in order, in the calling thread; with
        ``stalled_after``, also a head tick that has not been ready for that long (blocking).
        Call it after every change that can make a tick ready; it never blocks on another pump."""
        if not self._inline:
            return
        self._dirty = True
        while not self._finished.is_set():
            if not self._pump_lock.acquire(blocking=False):
                return  # the holder sees _dirty and looks again
            try:
                self._dirty = False  # cleared only by the holder, before it reads the state
                while True:
                    with self._cond:
                        if not self._pending:
                            break
                        tick = self._pending[0]
                        if not self._ready(tick):
                            if self._head[0] != tick.seq:
                                self._head = (tick.seq, time.monotonic())
                            if stalled_after is None or time.monotonic() - self._head[1] < stalled_after:
                                break
                        self._pending.popleft()
                    if not self.handle_tick(tick):
                        self._finished.set()
                        return
            except BaseException as exc:  # a callback thread must not die silently: the service's thread re-raises it
                log.exception("%s: handling a tick failed", type(self).__name__)
                self._failure = exc
                self._finished.set()
                return
            finally:
                self._pump_lock.release()
            if not self._dirty:
                return

    def close(self) -> None:
        """Undeclare every subscription and the liveliness token (a process with a live callback
        subscriber never exits, DESIGN.md)."""
        for sub in self._subs:
            sub.undeclare()
        if self._token is not None:
            self._token.undeclare()
        if self.stats.log is not None:
            self.stats.log.flush()
