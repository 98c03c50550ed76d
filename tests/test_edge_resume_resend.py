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


def test_a_returning_cloud_gets_all_the_kept_telemetry_oldest_first():
    sc = load_builtin("flock6").with_steps(200)
    bus = LocalBus()
    cloud_side, edge_t = LocalTransport(bus), LocalTransport(bus)
    seen: list[int] = []
    cloud_side.subscribe(protocol.state_key(FLEET, 3),
                         lambda key, payload: seen.append(protocol.decode_state(payload, uav=3).seq))
    token = cloud_side.declare_token(protocol.cloud_alive_key(FLEET))
    edge = EdgeService(edge_t, sc, 3, FLEET)
    edge._inline = True
    token.undeclare()  # the cloud dies; the edge flies its ticks without references
    ticks = CACHE_TICKS + 4
    bundle = protocol.TickBundle(tuple(_tick(sc, s, False) for s in range(ticks)))
    edge._on_tick(protocol.tick_key(FLEET), bundle.encode())
    assert seen == list(range(ticks))  # one telemetry message per batch (nobody heard them: the cloud was down)
    seen.clear()
    cloud_side.declare_token(protocol.cloud_alive_key(FLEET))  # a restarted cloud
    assert seen == list(range(ticks - CACHE_TICKS, ticks))  # everything kept, oldest first
    edge.close()


def test_a_cloud_that_was_never_gone_gets_no_resend():
    sc = load_builtin("flock6").with_steps(100)
    bus = LocalBus()
    cloud_side, edge_t = LocalTransport(bus), LocalTransport(bus)
    seen: list[int] = []
    cloud_side.subscribe(protocol.state_key(FLEET, 2),
                         lambda key, payload: seen.append(protocol.decode_state(payload, uav=2).seq))
    edge = EdgeService(edge_t, sc, 2, FLEET)
    edge._inline = True
    edge._on_tick(protocol.tick_key(FLEET), protocol.TickBundle(tuple(_tick(sc, s, False) for s in range(3))).encode())
    seen.clear()
    cloud_side.declare_token(protocol.cloud_alive_key(FLEET))  # first appearance: nothing to resume
    assert seen == []
    edge.close()
