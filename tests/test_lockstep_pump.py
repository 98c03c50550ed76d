"""Who handles a lockstep tick (common/shell.py `ServiceShell._pump`): the callback thread that made
it ready, or -- when it stays not ready -- the service's own thread, through the blocking path.

The services run on an in-memory bus whose every subscription delivers on its own thread, as
Zenoh's Python callbacks do; the run must equal the in-process sim whichever thread steps.
"""

from __future__ import annotations

import queue
import threading

import numpy as np

from cloud_service.service import CloudService
from common import auth, harness, protocol
from common.clock import batch_plan
from common.scenario import load_builtin
from common.shell import ServiceShell
from common.transport import LocalBus, LocalTransport
from deploy.launcher.sim import run_sim
from edge_agent import service as edge_service
from edge_agent.service import EdgeService

FLEET = "default"


class ThreadedTransport(LocalTransport):
    """A `LocalTransport` whose subscriptions each deliver on their own thread, in order."""

    def __init__(self, bus: LocalBus):
        super().__init__(bus)
        self.workers: list[queue.Queue] = []

    def subscribe(self, key_expr, handler):
        inbox: queue.Queue = queue.Queue()
        self.workers.append(inbox)

        def work() -> None:
            while (item := inbox.get()) is not None:
                handler(*item)

        threading.Thread(target=work, daemon=True).start()
        return super().subscribe(key_expr, lambda key, payload: inbox.put((key, payload)))

    def close(self) -> None:
        for inbox in self.workers:
            inbox.put(None)
        super().close()


def _ticks(scenario, ids):
    ticks = []
    for seq, (k0, n) in enumerate(batch_plan(scenario.schedule, scenario.steps)):
        need = {u: seq - 1 for u in ids} if seq else {}
        ticks.append(protocol.Tick(seq=seq, step0=k0, n=n, need_states=need, active=tuple(ids)))
    ticks.append(protocol.Tick(seq=len(ticks), step0=scenario.steps, n=0, stop=True))
    return ticks


def _start(service) -> tuple[threading.Thread, list[BaseException]]:
    errors: list[BaseException] = []

    def run() -> None:
        try:
            service.run_lockstep(threading.Event())
        except BaseException as exc:  # noqa: BLE001 - the test reads it
            errors.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, errors


def test_a_fleet_stepped_by_its_callbacks_equals_the_sim():
    sc = load_builtin("flock6").with_steps(80)
    bus, key = LocalBus(), auth.new_key()
    transports = [ThreadedTransport(bus) for _ in range(1 + sc.n_uavs)]
    cloud = CloudService(transports[0], sc, FLEET, fleet_key=key)
    edges = [EdgeService(t, sc, u, FLEET, fleet_key=key) for t, u in zip(transports[1:], sc.uav_ids, strict=True)]
    logs: dict[int, list[harness.EdgeLog]] = {u: [] for u in sc.uav_ids}
    probe = bus.transport()
    probe.subscribe(harness.flight_log_key(FLEET, "*"),
                    lambda k, p: (c := harness.decode_edge_log(p)) and logs[c.batch.uav].append(c))
    threads = [_start(s) for s in (cloud, *edges)]
    clock = bus.transport()
    ticks = _ticks(sc, sc.uav_ids)
    for b in range(0, len(ticks), 4):  # the whole run at once: the services' own waits keep the order
        clock.put(protocol.tick_key(FLEET), protocol.TickBundle(tuple(ticks[b:b + 4])).encode())
    for thread, errors in threads:
        thread.join(30)
        assert not thread.is_alive() and not errors
    sim = run_sim(sc).record
    for u in sc.uav_ids:
        chunks = sorted(logs[u], key=lambda c: c.batch.step0)
        p = np.concatenate([c.batch.p[:-1] for c in chunks] + [chunks[-1].batch.p[-1:]])
        np.testing.assert_allclose(p, sim.edge_p[:, u - 1], rtol=0, atol=1e-12)
        assert np.array_equal(np.concatenate([c.batch.spikes for c in chunks]), sim.spikes[:, u - 1])
        assert chunks[-1].tick_seq == len(ticks) - 2  # the last batch's tick
    for t in transports:
        t.close()


def test_a_tick_that_never_gets_ready_goes_to_the_blocking_path(monkeypatch):
    """An edge told the cloud is up gets neither a reference nor a manifest: after STALL_S its own
    thread takes the tick, waits WAIT_S for the references, then flies on its SNN."""
    monkeypatch.setattr(edge_service, "WAIT_S", 0.3)
    sc = load_builtin("flock6").with_steps(60)
    bus = LocalBus()
    edge = EdgeService(ThreadedTransport(bus), sc, 1, FLEET)
    tele: list[protocol.StateBatch] = []
    bus.transport().subscribe(protocol.state_key(FLEET, 1), lambda k, p: tele.append(protocol.decode_state(p)))
    thread, errors = _start(edge)
    clock = bus.transport()
    clock.put(protocol.tick_key(FLEET), protocol.Tick(seq=0, step0=0, n=1, active=(1,)).encode())
    deadline = threading.Event()
    for _ in range(50):
        if tele:
            break
        deadline.wait(0.05)
    assert [b.seq for b in tele] == [0] and edge._head[0] == 0  # the tick was seen not ready, then stepped
    clock.put(protocol.tick_key(FLEET), protocol.Tick(seq=1, step0=1, n=0, stop=True).encode())
    thread.join(5)
    assert not thread.is_alive() and not errors


def test_a_failure_on_a_callback_thread_is_raised_by_the_service_thread(monkeypatch):
    sc = load_builtin("flock6").with_steps(60)
    bus = LocalBus()
    edge = EdgeService(ThreadedTransport(bus), sc, 1, FLEET)

    def broken(tick):
        raise RuntimeError("broken core")

    monkeypatch.setattr(edge, "step_batch", broken)
    done = threading.Event()
    failure: list[BaseException] = []

    def run() -> None:
        try:
            edge.run_lockstep(threading.Event())
        except RuntimeError as exc:
            failure.append(exc)
        done.set()

    threading.Thread(target=run, daemon=True).start()
    # cloud_up=False: ready at once, so the tick callback's thread steps it (and fails)
    bus.transport().put(protocol.tick_key(FLEET), protocol.Tick(seq=0, step0=0, n=1, cloud_up=False).encode())
    assert done.wait(5) and str(failure[0]) == "broken core"


class _Racy(ServiceShell):
    """A service whose tick 1 becomes ready -- and a callback pumps -- just after the pump's holder
    found it not ready (the interleaving is replayed in the holder's own thread)."""

    def __init__(self):
        super().__init__(LocalBus().transport(), FLEET)
        self.ready: set[int] = {0}
        self.handled: list[int] = []
        self._inline = True

    def _ready(self, tick):
        answer = tick.seq in self.ready
        if not answer and tick.seq == 1 and 1 not in self.ready:
            self.ready.add(1)  # a reference arrives now ...
            self._pump()  # ... and its callback finds the pump held: it can only leave word
        return answer

    def handle_tick(self, tick):
        self.handled.append(tick.seq)
        return True


def test_a_change_while_another_thread_holds_the_pump_is_not_lost():
    racy = _Racy()
    racy._pending.extend(protocol.Tick(seq=s, step0=s, n=1) for s in (0, 1))
    racy._pump()
    assert racy.handled == [0, 1]
