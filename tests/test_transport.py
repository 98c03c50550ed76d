"""Transport tests: LocalTransport semantics (no network) and ZenohTransport against a real router.

The integration tests start ``python -m deploy.launcher.router`` on a free 127.0.0.1 port, connect
ZenohTransport clients in this process and in a child process, and check that every process
they start exits. A watchdog (faulthandler) kills the run if a test hangs instead of blocking CI.
"""

from __future__ import annotations

import faulthandler
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from common import protocol as P
from common.transport import (
    Inbox,
    LocalBus,
    LocalTransport,
    Transport,
    TransportClosed,
    ZenohTransport,
    free_loopback_port,
)
from deploy.launcher.router import run_router

ROOT = Path(__file__).resolve().parents[1]
HANG_S = 25.0


@pytest.fixture(autouse=True)
def _watchdog() -> Iterator[None]:
    faulthandler.dump_traceback_later(HANG_S, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def wait_for(pred, timeout_s: float = 3.0, every_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(every_s)
    return pred()


# --------------------------------------------------------------------------- LocalTransport


def test_local_transport_is_a_transport() -> None:
    assert isinstance(LocalTransport(), Transport)


def test_local_put_subscribe_wildcards() -> None:
    bus = LocalBus()
    a, b = bus.transport(), bus.transport()
    exact, one, many = Inbox(), Inbox(), Inbox()
    a.subscribe(P.state_key("f", 2), exact)
    a.subscribe(P.states_wildcard("f"), one)
    a.subscribe(P.fleet_wildcard("f"), many)
    b.put(P.state_key("f", 2), b"s2")
    b.put(P.state_key("f", 3), b"s3")
    b.put(P.ref_key("f", 3), b"r3")
    b.put(P.state_key("g", 3), b"other fleet")
    assert [p for _, p in exact.drain()] == [b"s2"]
    assert [p for _, p in one.drain()] == [b"s2", b"s3"]
    assert [p for _, p in many.drain()] == [b"s2", b"s3", b"r3"]
    assert bus.puts[0] == (P.state_key("f", 2), 2)


def test_local_handler_exception_is_swallowed() -> None:
    t = LocalTransport()
    got = Inbox()
    t.subscribe("k/**", lambda k, p: 1 / 0)
    t.subscribe("k/**", got)
    t.put("k/a", b"x")
    assert got.drain() == [("k/a", b"x")]


def test_local_liveliness_history_and_close() -> None:
    bus = LocalBus()
    edge, cloud = bus.transport(), bus.transport()
    edge.declare_token(P.uav_alive_key("f", 1))
    events: list[tuple[str, bool]] = []
    cloud.watch_liveliness(P.uav_alive_wildcard("f"), lambda k, a: events.append((k, a)))
    assert events == [(P.uav_alive_key("f", 1), True)]  # history
    tok2 = edge.declare_token(P.uav_alive_key("f", 2))
    tok2.undeclare()
    tok2.undeclare()  # idempotent
    edge.close()  # like a process death: remaining tokens go
    assert events[1:] == [
        (P.uav_alive_key("f", 2), True),
        (P.uav_alive_key("f", 2), False),
        (P.uav_alive_key("f", 1), False),
    ]
    with pytest.raises(TransportClosed):
        edge.put("a/b", b"")


def test_local_queryable_and_unsubscribe() -> None:
    bus = LocalBus()
    a, b = bus.transport(), bus.transport()
    q = a.declare_queryable(P.scenario_key("f"), lambda k: b"scenario:" + k.encode())
    assert b.get(P.scenario_key("f"), 1.0) == b"scenario:" + P.scenario_key("f").encode()
    assert b.get(P.scenario_key("g"), 1.0) is None
    q.undeclare()
    assert b.get(P.scenario_key("f"), 1.0) is None
    inbox = Inbox()
    sub = a.subscribe("x/*", inbox)
    b.put("x/1", b"1")
    sub.undeclare()
    b.put("x/2", b"2")
    assert inbox.drain() == [("x/1", b"1")]


def test_inbox_bounded_drops_newest() -> None:
    inbox = Inbox(maxsize=2)
    for i in range(4):
        inbox("k", bytes([i]))
    assert inbox.dropped == 2 and [p for _, p in inbox.drain()] == [b"\x00", b"\x01"]
    assert inbox.get(0.01) is None


# --------------------------------------------------------------------------- Zenoh integration


class Proc:
    """A child process with its stdout lines on a queue (so waits can time out)."""

    def __init__(self, args: list[str]) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.p = subprocess.Popen(
            args,
            cwd=ROOT,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line.rstrip("\n"))

    def expect(self, prefix: str, timeout_s: float = 8.0) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                line = self.lines.get(timeout=max(left, 0.01))
            except queue.Empty:
                err = self.p.stderr.read() if self.p.poll() is not None and self.p.stderr else ""
                raise AssertionError(f"no line starting {prefix!r} within {timeout_s}s; stderr: {err}") from None
            if line.startswith(prefix):
                return line

    def send(self, line: str) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def wait(self, timeout_s: float = 5.0) -> int:
        return self.p.wait(timeout=timeout_s)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(timeout=5)


def start_router() -> tuple[Proc, str]:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = Proc([sys.executable, "-m", "deploy.launcher.router", "--listen", endpoint])
    router.expect("router ready")
    return router, endpoint


@pytest.fixture
def router() -> Iterator[str]:
    proc, endpoint = start_router()
    try:
        yield endpoint
    finally:
        if proc.p.poll() is None:
            proc.p.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(5)
        finally:
            proc.kill()
        assert rc == 0, f"router exited with {rc}"


@pytest.fixture
def clients(router: str) -> Iterator[list[ZenohTransport]]:
    made: list[ZenohTransport] = []
    try:
        made.extend(ZenohTransport.connect([router], connect_timeout_ms=5000) for _ in range(2))
        yield made
    finally:
        for t in made:
            t.close()


# Child process: a Zenoh client holding a token, echoing pings, serving a queryable.
PEER = r"""
import sys, time
from common.transport import ZenohTransport
endpoint, fleet, mode = sys.argv[1:4]
prefix = f"neurotwin/{fleet}"
t = ZenohTransport.connect([endpoint], connect_timeout_ms=5000)
t.declare_token(f"{prefix}/uav/7/alive")
t.subscribe(f"{prefix}/sim/ping", lambda k, p: t.put(f"{prefix}/sim/pong", p))
t.declare_queryable(f"{prefix}/scenario", lambda k: b"scenario-from-peer")
t.put(f"{prefix}/uav/7/state", b"hello from child")
print("peer ready", flush=True)
for line in sys.stdin:
    if line.strip() == "hello":
        t.put(f"{prefix}/uav/7/state", b"hello again")
    if line.strip() == "quit":
        break
if mode == "close":
    t.close()
print("peer bye", flush=True)
"""


def start_peer(endpoint: str, fleet: str, mode: str = "close") -> Proc:
    peer = Proc([sys.executable, "-c", PEER, endpoint, fleet, mode])
    peer.expect("peer ready")
    return peer


@pytest.mark.integration
def test_put_subscribe_wildcards(clients: list[ZenohTransport]) -> None:
    a, b = clients
    exact, one, many = Inbox(), Inbox(), Inbox()
    a.subscribe(P.state_key("w", 2), exact)
    a.subscribe(P.states_wildcard("w"), one)
    a.subscribe(P.fleet_wildcard("w"), many)
    time.sleep(0.2)  # let the router learn the subscriptions
    b.put(P.state_key("w", 2), b"s2")
    b.put(P.state_key("w", 3), b"s3")
    b.put(P.ref_key("w", 3), b"r3")
    b.put(P.state_key("other", 3), b"not mine")
    assert wait_for(lambda: len(many) == 3)
    time.sleep(0.05)
    assert exact.drain() == [(P.state_key("w", 2), b"s2")]
    assert sorted(p for _, p in one.drain()) == [b"s2", b"s3"]
    assert sorted(p for _, p in many.drain()) == [b"r3", b"s2", b"s3"]


@pytest.mark.integration
def test_handler_exception_does_not_stop_delivery(clients: list[ZenohTransport]) -> None:
    a, b = clients
    got = Inbox()
    a.subscribe("neurotwin/x/**", lambda k, p: 1 / 0)
    a.subscribe("neurotwin/x/**", got)
    time.sleep(0.2)
    for i in range(5):
        b.put("neurotwin/x/k", bytes([i]))
    assert wait_for(lambda: len(got) == 5)


@pytest.mark.integration
def test_cross_process_liveliness_query_and_rtt(clients: list[ZenohTransport], router: str) -> None:
    a, b = clients
    fleet = "xp"
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    a.watch_liveliness(P.uav_alive_wildcard(fleet), lambda k, alive: events.put((k, alive)))
    states = Inbox()
    a.subscribe(P.states_wildcard(fleet), states)
    pongs = Inbox()
    a.subscribe(P.sim_key(fleet, "pong"), pongs)
    peer = start_peer(router, fleet)
    try:
        assert events.get(timeout=5) == (P.uav_alive_key(fleet, 7), True)
        late: queue.Queue[tuple[str, bool]] = queue.Queue()  # declared after the token: history
        b.watch_liveliness(P.uav_alive_wildcard(fleet), lambda k, alive: late.put((k, alive)))
        assert late.get(timeout=5) == (P.uav_alive_key(fleet, 7), True)
        peer.send("hello")
        got = states.get(5)
        if got is not None and got[1] == b"hello from child":  # may or may not beat our subscription
            got = states.get(5)
        assert got == (P.state_key(fleet, 7), b"hello again")
        assert a.get(P.scenario_key(fleet), 2.0) == b"scenario-from-peer"

        # round trip a -> router -> child -> router -> a (print, don't assert)
        rtts = []
        for i in range(300):
            t0 = time.perf_counter()
            a.put(P.sim_key(fleet, "ping"), i.to_bytes(2, "little") + b"x" * 62)
            assert pongs.get(2.0) is not None
            rtts.append(time.perf_counter() - t0)
        rtts.sort()
        print(
            f"\nRTT via router, 64 B, cross-process: median {rtts[len(rtts) // 2] * 1e6:.0f} us, "
            f"p99 {rtts[int(len(rtts) * 0.99)] * 1e6:.0f} us"
        )
        t0 = time.perf_counter()
        for _ in range(50):
            a.get(P.scenario_key(fleet), 2.0)
        print(f"queryable get round trip: {(time.perf_counter() - t0) / 50 * 1e3:.2f} ms")

        t_kill = time.perf_counter()
        peer.p.send_signal(signal.SIGKILL)
        assert events.get(timeout=5) == (P.uav_alive_key(fleet, 7), False)
        assert late.get(timeout=5) == (P.uav_alive_key(fleet, 7), False)
        print(f"SIGKILLed token holder seen gone after {(time.perf_counter() - t_kill) * 1e3:.1f} ms")
        assert peer.wait(5) == -signal.SIGKILL
        assert a.get(P.scenario_key(fleet), 0.5) is None
    finally:
        peer.kill()


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["close", "noclose"])
def test_child_exits_cleanly(router: str, mode: str) -> None:
    """With close(), and with only the shutdown hook (no close), a child with live callbacks exits."""
    peer = start_peer(router, "exit", mode)
    try:
        peer.send("quit")
        peer.expect("peer bye")
        assert peer.wait(5) == 0
    finally:
        peer.kill()


@pytest.mark.integration
def test_router_exits_on_sigint() -> None:
    proc, endpoint = start_router()
    try:
        with ZenohTransport.connect([endpoint], connect_timeout_ms=5000) as t:
            t.put("neurotwin/a/b", b"x")
        proc.p.send_signal(signal.SIGINT)
        assert proc.wait(5) == 0
    finally:
        proc.kill()


@pytest.mark.integration
def test_run_router_in_thread_with_stop_event() -> None:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=run_router, args=([endpoint], stop), kwargs={"on_ready": lambda s: ready.set()})
    th.start()
    try:
        assert ready.wait(5)
        with (
            ZenohTransport.connect([endpoint], connect_timeout_ms=5000) as a,
            ZenohTransport.connect([endpoint], connect_timeout_ms=5000) as b,
        ):
            inbox = Inbox()
            a.subscribe("neurotwin/t/**", inbox)
            time.sleep(0.2)
            b.put("neurotwin/t/k", b"v")
            assert inbox.get(3) == ("neurotwin/t/k", b"v")
    finally:
        stop.set()
        th.join(5)
    assert not th.is_alive()


@pytest.mark.integration
def test_get_without_queryable_and_closed_transport(clients: list[ZenohTransport]) -> None:
    a, b = clients
    t0 = time.perf_counter()
    assert a.get(P.scenario_key("nobody"), 0.3) is None
    assert time.perf_counter() - t0 < 2.0
    sub = b.subscribe("neurotwin/c/**", lambda k, p: None)
    b.close()
    sub.undeclare()  # after close: a no-op
    b.close()  # idempotent
    with pytest.raises(TransportClosed):
        b.put("neurotwin/c/k", b"x")
    with pytest.raises(TransportClosed):
        b.subscribe("neurotwin/c/**", lambda k, p: None)


@pytest.mark.integration
def test_put_throughput_print(clients: list[ZenohTransport]) -> None:
    a, b = clients
    got = Inbox()
    b.subscribe("neurotwin/bulk/k", got)
    time.sleep(0.2)
    n = 5000
    payload = P.Reference(uav=1, step=0, seq=0, u=[0.1, 0.2, 0.3]).encode()
    t0 = time.perf_counter()
    for _ in range(n):
        a.put("neurotwin/bulk/k", payload)
    dt = time.perf_counter() - t0
    assert wait_for(lambda: len(got) == n, 5.0)
    print(f"\nput: {dt / n * 1e6:.1f} us each ({len(payload)} B Reference), all {n} delivered")


@pytest.mark.integration
def test_client_reconnects_after_router_restart() -> None:
    """Subscriptions come back by themselves once a router is up again on the same endpoint."""
    proc, endpoint = start_router()
    try:
        with (
            ZenohTransport.connect([endpoint], connect_timeout_ms=5000) as a,
            ZenohTransport.connect([endpoint], connect_timeout_ms=5000) as b,
        ):
            inbox = Inbox()
            a.subscribe("neurotwin/rc/k", inbox)
            time.sleep(0.2)
            b.put("neurotwin/rc/k", b"before")
            assert inbox.get(3) == ("neurotwin/rc/k", b"before")
            proc.p.send_signal(signal.SIGKILL)
            proc.wait(5)
            t0 = time.perf_counter()
            proc = Proc([sys.executable, "-m", "deploy.launcher.router", "--listen", endpoint])
            proc.expect("router ready")

            def delivered() -> bool:
                b.put("neurotwin/rc/k", b"after")
                return inbox.get(0.05) is not None

            assert wait_for(delivered, timeout_s=8.0, every_s=0.0)
            print(f"\ndelivery resumed {(time.perf_counter() - t0) * 1e3:.0f} ms after the router restarted")
        proc.p.send_signal(signal.SIGTERM)
        assert proc.wait(5) == 0
    finally:
        proc.kill()
