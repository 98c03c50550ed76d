"""An edge re-sends every telemetry batch it keeps when the cloud's token comes back, not only its
latest: a restarted cloud resumes at the tick the clock names and waits for that tick's
predecessor, which the edge may have stepped past while the cloud was down (seen in the fleet's
cloud kill experiment: the cloud and the fleet then stalled for the 10 s wait, 3 runs in 8).
In-memory bus, no network."""

from __future__ import annotations

from common import protocol
from common.clock import batch_plan
from common.scenario import load_builtin
from common.transport import LocalBus, LocalTransport
from edge_agent.service import CACHE_TICKS, EdgeService

FLEET = "default"


def _tick(sc, seq: int, cloud_up: bool) -> protocol.Tick:
    k0, n = batch_plan(sc.schedule, sc.steps)[seq]
    return protocol.Tick(seq=seq, step0=k0, n=n, need_states={}, active=tuple(sc.uav_ids), cloud_up=cloud_up)


def _edge_and_cloud_side(steps: int, uav: int) -> tuple[EdgeService, LocalTransport, list[int]]:
    """An edge stepping inline on an in-memory bus, the cloud's side of the bus, and the telemetry
    seqs the cloud's side hears from the edge."""
    sc = load_builtin("flock6").with_steps(steps)
    bus = LocalBus()
    cloud_side = LocalTransport(bus)
    seen: list[int] = []
    cloud_side.subscribe(protocol.state_key(FLEET, uav),
                         lambda key, payload: seen.append(protocol.decode_state(payload, uav=uav).seq))
    return EdgeService(LocalTransport(bus), sc, uav, FLEET), cloud_side, seen


def _fly(edge: EdgeService, ticks: int) -> None:
    """Hand the edge ``ticks`` cloud-down ticks in one bundle (it steps them inline)."""
    edge._inline = True
    bundle = protocol.TickBundle(tuple(_tick(edge.scenario, s, False) for s in range(ticks)))
    edge._on_tick(protocol.tick_key(FLEET), bundle.encode())


def test_a_returning_cloud_gets_all_the_kept_telemetry_oldest_first():
    edge, cloud_side, seen = _edge_and_cloud_side(200, 3)
    token = cloud_side.declare_token(protocol.cloud_alive_key(FLEET))
    token.undeclare()  # the cloud dies; the edge flies its ticks without references
    ticks = CACHE_TICKS + 4
    _fly(edge, ticks)
    assert seen == list(range(ticks))  # one telemetry message per batch (nobody heard them: the cloud was down)
    seen.clear()
    cloud_side.declare_token(protocol.cloud_alive_key(FLEET))  # a restarted cloud
    assert seen == list(range(ticks - CACHE_TICKS, ticks))  # everything kept, oldest first
    edge.close()


def test_a_tick_for_a_cloud_the_edge_has_not_seen_yet_waits_for_its_references():
    # the clock saw the restarted cloud's token before this edge did: the ticks it then issued
    # (cloud_epoch 2) carry references; flying on without them (the edge still thinks the cloud is
    # gone) let edges run past the telemetry the restarted cloud resumes from (cloud kill
    # experiment: a 10 s stall and a diverged twin, 2 runs in 6 with the edges under SCHED_BATCH)
    edge, cloud_side, seen = _edge_and_cloud_side(200, 3)
    edge._inline = True
    token = cloud_side.declare_token(protocol.cloud_alive_key(FLEET))  # the first cloud: epoch 1
    token.undeclare()  # ... is gone
    sc = edge.scenario
    (k0, n0), (k1, n1) = batch_plan(sc.schedule, sc.steps)[:2]
    served_by_the_dead_cloud = protocol.Tick(seq=0, step0=k0, n=n0, cloud_up=True, cloud_epoch=1)
    served_by_its_successor = protocol.Tick(seq=1, step0=k1, n=n1, need_states={3: 0}, cloud_up=True, cloud_epoch=2)
    bundle = protocol.TickBundle((served_by_the_dead_cloud, served_by_its_successor))
    edge._on_tick(protocol.tick_key(FLEET), bundle.encode())
    assert seen == [0]  # tick 0 flown at once (no wait for a dead cloud), tick 1 held
    cloud_side.declare_token(protocol.cloud_alive_key(FLEET))  # the successor's token reaches the edge
    assert seen == [0, 0]  # telemetry re-sent for it to resume from; tick 1 still waits for its reference
    cloud_side.put(protocol.ref_key(FLEET, 3), protocol.encode_reference(3, k1, 0, [0.1, 0.0, 0.0], "cloud"))
    assert seen == [0, 0, 1] and edge._last_ref_seq == 0  # stepped with the successor's reference
    edge.close()


def test_an_edge_started_after_a_cloud_restart_takes_the_clocks_count():
    # this edge saw one appearance of the cloud's token, the clock two (the cloud had restarted
    # before the edge started): when that cloud dies, the ticks issued for it must not hold the edge
    edge, cloud_side, seen = _edge_and_cloud_side(200, 4)
    edge._inline = True
    token = cloud_side.declare_token(protocol.cloud_alive_key(FLEET))
    sc = edge.scenario
    plan = batch_plan(sc.schedule, sc.steps)
    cloud_side.put(protocol.ref_key(FLEET, 4), protocol.encode_reference(4, plan[0][0], 0, [0.1, 0.0, 0.0], "cloud"))
    first = protocol.Tick(seq=0, step0=plan[0][0], n=plan[0][1], cloud_up=True, cloud_epoch=2)
    edge._on_tick(protocol.tick_key(FLEET), first.encode())
    assert seen == [0]  # stepped with the cloud's reference
    token.undeclare()  # the cloud dies with ticks for it in flight
    in_flight = protocol.Tick(seq=1, step0=plan[1][0], n=plan[1][1], need_states={4: 0}, cloud_up=True, cloud_epoch=2)
    edge._on_tick(protocol.tick_key(FLEET), in_flight.encode())
    assert seen == [0, 1]  # flown at once on the SNN: no wait for a dead cloud
    edge.close()


def test_a_cloud_that_was_never_gone_gets_no_resend():
    edge, cloud_side, seen = _edge_and_cloud_side(100, 2)
    _fly(edge, 3)
    seen.clear()
    cloud_side.declare_token(protocol.cloud_alive_key(FLEET))  # first appearance: nothing to resume
    assert seen == []
    edge.close()
