"""A service process lingers after the stop tick, but a SIGTERM ends the linger at once -- also
when the kernel delivers it to a thread other than the main one (Zenoh's threads, callbacks).

No wall time is asserted (`neurotwin bench` measures it): the linger's clock is a counter, and
what is checked is that it waits in short waits only, so the main thread runs a signal's handler
soon after it arrived, and that it ends when its time is up."""

from __future__ import annotations

import signal
import threading

from deploy.launcher.process import LINGER_WAIT_S, _linger


class CountingEvent(threading.Event):
    """An Event that records the timeout of every wait."""

    def __init__(self) -> None:
        super().__init__()
        self.waits: list[float] = []

    def wait(self, timeout: float | None = None) -> bool:
        self.waits.append(float("inf") if timeout is None else timeout)
        return super().wait(timeout)


def test_linger_ends_after_a_signal_another_thread_received():
    stop = CountingEvent()
    previous = signal.signal(signal.SIGUSR1, lambda *_: stop.set())  # as _stop_on_signals does for SIGTERM
    ready = threading.Event()
    done = threading.Event()

    def other_thread() -> None:  # the signal lands here; Python runs the handler in the main thread
        ready.set()
        done.wait(30)

    t = threading.Thread(target=other_thread, daemon=True)
    t.start()
    ready.wait(5)
    try:
        threading.Timer(0.2, lambda: signal.pthread_kill(t.ident, signal.SIGUSR1)).start()
        _linger(stop, seconds=5.0, clock=lambda: 0.0)  # a clock that never moves: only the signal ends it
    finally:
        done.set()
        signal.signal(signal.SIGUSR1, previous)
    assert stop.is_set()
    assert stop.waits and max(stop.waits) <= LINGER_WAIT_S  # one long wait would have lasted the whole 5 s


def test_linger_lasts_its_time_without_a_signal():
    now = [0.0]

    def clock() -> float:  # every look at the clock moves it on by one wait
        return now[0]

    class Ticking(CountingEvent):
        def wait(self, timeout: float | None = None) -> bool:
            self.waits.append(timeout)
            now[0] += timeout
            return False

    stop = Ticking()
    _linger(stop, seconds=0.35, clock=clock)
    assert abs(sum(stop.waits) - 0.35) < 1e-9 and max(stop.waits) <= LINGER_WAIT_S and now[0] >= 0.35
