"""A service process lingers after the stop tick, but a SIGTERM ends the linger at once -- also
when the kernel delivers it to a thread other than the main one (Zenoh's threads, callbacks)."""

from __future__ import annotations

import signal
import threading
import time

from deploy.launcher.process import _linger


def test_linger_ends_soon_after_a_signal_another_thread_received():
    stop = threading.Event()
    previous = signal.signal(signal.SIGUSR1, lambda *_: stop.set())  # as _stop_on_signals does for SIGTERM
    ready = threading.Event()
    done = threading.Event()

    def other_thread() -> None:  # the signal lands here; Python runs the handler in the main thread
        ready.set()
        done.wait(5)

    t = threading.Thread(target=other_thread, daemon=True)
    t.start()
    ready.wait(5)
    try:
        threading.Timer(0.2, lambda: signal.pthread_kill(t.ident, signal.SIGUSR1)).start()
        start = time.monotonic()
        _linger(stop, seconds=5.0)
        waited = time.monotonic() - start
    finally:
        done.set()
        signal.signal(signal.SIGUSR1, previous)
    assert stop.is_set()
    assert waited < 1.0  # one long wait would have lasted the whole 5 s


def test_linger_lasts_its_time_without_a_signal():
    start = time.monotonic()
    _linger(threading.Event(), seconds=0.35)
    assert 0.3 <= time.monotonic() - start < 1.0
