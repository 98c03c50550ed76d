"""What the cloud tells each edge about a batch's references (the lockstep's per-edge manifests)."""

from __future__ import annotations

import numpy as np

from cloud_service.service import CloudService
from common import harness, protocol
from common.clock import batch_plan
from common.scenario import load_builtin
from common.transport import LocalBus

FLEET = "default"


def _cloud_and_wire(scenario):
    bus = LocalBus()
    cloud = CloudService(bus.transport(), scenario, fleet=FLEET)
    seen: list[tuple[str, bytes]] = []
    probe = bus.transport()
    for key in (protocol.refs_wildcard(FLEET), harness.edge_manifest_key(FLEET, "*"), harness.manifest_key(FLEET)):
        probe.subscribe(key, lambda k, p: seen.append((k, p)))
    return cloud, seen


def _telemetry(cloud: CloudService, uav: int, seq: int, step: int) -> None:
    i = uav - 1
    p = np.repeat(cloud.core.twin.p[i][None], 2, 0)
    v = np.repeat(cloud.core.twin.v[i][None], 2, 0)
    batch = harness.telemetry(uav, seq, step - 1, p, v, np.zeros((1, 3)), np.zeros(1, np.int64), weight_updates=0,
                              mode="track", ref_seq=seq, rejected=0)
    cloud._on_state(protocol.state_key(FLEET, uav), batch.encode())


def test_fixed_schedule_manifests_only_for_edges_without_a_reference():
    sc = load_builtin("flock6").with_steps(60)
    cloud, seen = _cloud_and_wire(sc)
    cloud._alive = set(sc.uav_ids)
    cloud.handle_tick(protocol.Tick(seq=0, step0=0, n=1, active=sc.uav_ids))
    kinds = [k.rsplit("/", 1)[-1] for k, _ in seen]
    assert kinds == ["ref"] * 6 + ["batch"]  # every UAV its step-0 reference, then only the broadcast
    assert seen[-1][0] == harness.manifest_key(FLEET)
    seen.clear()
    for uav in (1, 2, 3, 5, 6):  # UAV 4's telemetry is not here: the cloud does not control it this batch
        _telemetry(cloud, uav, 0, 1)
    cloud._alive.discard(4)  # (gone, so the cloud does not wait for it)
    cloud.handle_tick(protocol.Tick(seq=1, step0=1, n=1, need_states={u: 0 for u in (1, 2, 3, 5, 6)},
                                    active=sc.uav_ids))
    refs = sorted(protocol.uav_id_from_key(k) for k, _ in seen if k.endswith("/ref"))
    mine = [(k, harness.decode_manifest(p)) for k, p in seen if k.endswith("/batch") and "/edge/" in k]
    assert refs == [1, 2, 3, 5, 6]
    assert [k for k, _ in mine] == [harness.edge_manifest_key(FLEET, 4)]
    assert mine[0][1].tick_seq == 1 and dict(mine[0][1].ref_steps) == {}


def test_event_schedule_sends_every_member_its_manifest_after_the_batch():
    sc = load_builtin("flock6").with_steps(60).with_overrides(schedule={"kind": "event", "period": 5})
    cloud, seen = _cloud_and_wire(sc)
    cloud._alive = set(sc.uav_ids)
    (k0, n), = batch_plan(sc.schedule, sc.steps)[:1]
    cloud.handle_tick(protocol.Tick(seq=0, step0=k0, n=n, active=sc.uav_ids))
    mine = {k: harness.decode_manifest(p) for k, p in seen if k.endswith("/batch") and "/edge/" in k}
    assert sorted(mine) == sorted(harness.edge_manifest_key(FLEET, u) for u in sc.uav_ids)
    refs = [protocol.decode_reference(p) for k, p in seen if k.endswith("/ref")]
    for u in sc.uav_ids:  # each manifest lists exactly the steps of that UAV's references
        assert list(mine[harness.edge_manifest_key(FLEET, u)].ref_steps.get(u, ())) == [r.step for r in refs
                                                                                          if r.uav == u]
    last_ref = max(i for i, (k, _) in enumerate(seen) if k.endswith("/ref"))
    first_manifest = min(i for i, (k, _) in enumerate(seen) if "/batch" in k)
    assert last_ref < first_manifest  # the manifests come once the batch's references are out


def test_progress_goes_to_the_clock_once_a_bundle_and_when_the_cloud_caught_up():
    """``sim/cloud/progress`` carries the manifest of the first tick of every bundle and of a tick
    with none pending after it: the clock learns where a waiting cloud is, and no more."""
    sc = load_builtin("flock6").with_steps(60)
    bus = LocalBus()
    cloud = CloudService(bus.transport(), sc, fleet=FLEET)
    progress: list[int] = []
    bus.transport().subscribe(harness.progress_key(FLEET), lambda k, p: progress.append(
        harness.decode_manifest(p).tick_seq))
    cloud._alive = set(sc.uav_ids)
    cloud._inline = True  # lockstep: callbacks handle the ticks they make ready

    def bundle(seqs):
        ticks = tuple(protocol.Tick(seq=s, step0=s, n=1, active=sc.uav_ids,
                                    need_states={u: s - 1 for u in sc.uav_ids} if s else {}) for s in seqs)
        cloud._on_tick(protocol.tick_key(FLEET), protocol.TickBundle(ticks).encode())

    for seq in range(6):  # the telemetry ticks 1..6 need, except tick 7's
        for uav in sc.uav_ids:
            _telemetry(cloud, uav, seq, seq + 1)
    bundle(range(0, 4))
    assert progress == [0, 3]  # the bundle's first tick, and the last: nothing pending after it
    bundle(range(4, 8))
    assert progress == [0, 3, 4]  # tick 7 waits for telemetry 6: tick 6 had 7 pending after it
    for uav in sc.uav_ids:
        _telemetry(cloud, uav, 6, 7)
    assert cloud._last_tick == 7
    assert progress == [0, 3, 4, 7]
