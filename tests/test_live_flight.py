"""The live view's core (`LiveFlight`, no Zenoh): fed a run's recorder chunks in any interleaving, it
gives the MCAP export's messages on the same topics (u joined with u_hat, the fleet's poses per step)."""

from __future__ import annotations

import json
from collections import defaultdict
from types import SimpleNamespace

import numpy as np
import pytest

from common.scenario import load_builtin
from deploy.launcher.sim import run_sim
from deploy.outputs import channels as C
from deploy.outputs.export import run_messages
from deploy.outputs.live import LiveFlight
from deploy.outputs.report import Run

STEPS, CHUNK = 120, 50


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Run:
    sc = load_builtin("flock6").with_steps(STEPS)
    res = run_sim(sc)
    report = {"scenario": sc.name, "seed": sc.seed, "run": {"started_unix": 1.0e9}, "uavs": [], "fleet": {}}
    return Run(dir=tmp_path_factory.mktemp("run"), report=report, record=res.record,
               raster=np.zeros((0, 3), dtype=np.int64), scenario=sc)


def edge_chunks(rec, uav: int):
    i = uav - 1
    for k0 in range(0, rec.steps, CHUNK):
        n = min(CHUNK, rec.steps - k0)
        batch = SimpleNamespace(uav=uav, step0=k0, n=n, p=rec.edge_p[k0:k0 + n + 1, i], v=rec.edge_v[k0:k0 + n + 1, i],
                                u_hat=rec.u_hat[k0:k0 + n, i], spikes=rec.spikes[k0:k0 + n, i])
        yield SimpleNamespace(batch=batch, modes=rec.mode[k0:k0 + n, i])


def cloud_chunks(rec):
    for k0 in range(0, rec.steps, CHUNK):
        n = min(CHUNK, rec.steps - k0)
        yield SimpleNamespace(step0=k0, n=n, uavs=rec.n, u=rec.u[k0:k0 + n], targets=rec.targets[k0:k0 + n],
                              twin_p=rec.twin_p[k0:k0 + n + 1], twin_v=rec.twin_v[k0:k0 + n + 1],
                              sent=rec.ref_sent[k0:k0 + n])


def by_topic(msgs):
    out = defaultdict(list)
    for topic, ns, m in msgs:
        out[topic].append((ns, json.dumps(m, sort_keys=True)))
    return {t: sorted(v) for t, v in out.items()}


@pytest.mark.parametrize("order", ["cloud_first", "edges_first", "interleaved"])
def test_live_messages_are_the_exports(run, order):
    rec = run.record
    start = int(run.report["run"]["started_unix"] * 1e9)
    live = LiveFlight(rec.n, rec.dt, start, run.scenario, scene_every=50, trail=200)
    edges = [list(edge_chunks(rec, u)) for u in range(1, rec.n + 1)]
    cloud = list(cloud_chunks(rec))
    feed = []
    if order == "cloud_first":
        feed = [("c", c) for c in cloud] + [("e", e) for es in edges for e in es]
    elif order == "edges_first":
        feed = [("e", e) for es in reversed(edges) for e in es] + [("c", c) for c in cloud]
    else:
        for j in range(len(cloud)):
            feed += [("e", es[j]) for es in edges[::2]] + [("c", cloud[j])] + [("e", es[j]) for es in edges[1::2]]
    got = live.static()
    for kind, chunk in feed:
        got += live.on_cloud_record(chunk) if kind == "c" else live.on_edge_log(chunk)

    want = by_topic(run_messages(run, scene_every=50, trail=200))
    have = by_topic(got)
    assert set(have) == set(want) - {C.FAULTS}  # the same channels (a sim run has no faults)
    for topic in have:
        if topic == C.TRACKS and order != "cloud_first":
            continue  # the export also sends tracks at the last step; the live view only every scene_every
        if topic.endswith("/spikes"):  # live: counts only (the fired neurons come at the end of a run)
            strip = [(ns, json.loads(m)["count"]) for ns, m in have[topic]]
            assert strip == [(ns, json.loads(m)["count"]) for ns, m in want[topic]]
            continue
        w = want[topic] if topic != C.TRACKS else [x for x in want[topic] if (x[0] - start) % 500_000_000 == 0]
        assert have[topic] == w, topic
    assert live.dropped == 0 and not live.edge and not live.u and not live.state  # nothing left pending


def test_a_uav_that_never_reports_is_sent_without_it_after_the_horizon(run):
    rec = run.record
    live = LiveFlight(rec.n, rec.dt, 0, run.scenario, horizon=60)
    got = []
    for c in cloud_chunks(rec):
        got += live.on_cloud_record(c)
    chunks = [list(edge_chunks(rec, u)) for u in range(1, rec.n)]  # UAV n is down the whole run
    for j in range(len(chunks[0])):
        for per_uav in chunks:
            got += live.on_edge_log(per_uav[j])
    topics = by_topic(got)
    stale = STEPS - 60
    assert len(topics[C.FLEET_EDGE]) == stale  # steps 0 .. stale-1, each without the silent UAV
    assert all(len(json.loads(m)["poses"]) == rec.n - 1 for _, m in topics[C.FLEET_EDGE])
    assert len(topics["/uav/1/control"]) == stale and f"/uav/{rec.n}/control" not in topics
    assert len(live.state) <= 61  # bounded by the horizon


def test_late_viewer_gets_the_static_scene_and_the_newest_formation(run):
    rec = run.record
    live = LiveFlight(rec.n, rec.dt, 0, run.scenario, scene_every=50)
    for c in cloud_chunks(rec):
        live.on_cloud_record(c)
    scene = live.static(C.SCENE)
    assert [t for t, _, _ in scene] == [C.SCENE, C.SCENE]
    ids = [{e["id"] for e in m["entities"]} for _, _, m in scene]
    assert ids == [{"obstacles", "walls"}, {"targets", "region", "cvt_cells"}]
    assert scene[1][1] == C.step_ns(0, 100, rec.dt)  # the newest formation update
    assert live.static(C.TRACKS) == []  # no edge data yet: no tracks


def test_faults_as_log_lines(run):
    live = LiveFlight(6, 0.01, 0, run.scenario)
    cmd = SimpleNamespace(id="c1", op="inject", fault={"kind": "drop", "target": "uav 3"}, ids=(), from_step=-1,
                          units="steps", roles=())
    (topic, _, m), = live.on_chaos_command(cmd)
    assert topic == C.FAULTS and m["level"] == C.LOG_WARNING and "inject drop uav 3 (id c1) now" in m["message"]
    note = SimpleNamespace(kind="ref", uav=2, seq=7, step=40, fate="delayed", release_step=55)
    (_, ns, m), = live.on_fate(note)
    assert ns == C.step_ns(0, 40, 0.01) and m["message"] == "ref of UAV 2 seq 7 (step 40) delayed, comes at step 55"
    assert "UAV 4 gone" in live.on_alive("UAV 4", False)[0][2]["message"]


def test_stride_and_unwatched_topics(run):
    """Every stride-th step of the per-step channels; topics nobody watches are not built at all."""
    rec = run.record
    watched = {"/uav/1/control", "/uav/1/edge_pose", C.FLEET_EDGE, C.TRACKS}
    live = LiveFlight(rec.n, rec.dt, 0, run.scenario, scene_every=50, stride=10, wanted=watched.__contains__)
    got = []
    for c in cloud_chunks(rec):
        got += live.on_cloud_record(c)
    for j in range(len(list(cloud_chunks(rec)))):
        for u in range(1, rec.n + 1):
            got += live.on_edge_log(list(edge_chunks(rec, u))[j])
    topics = by_topic(got)
    assert set(topics) == {"/uav/1/control", "/uav/1/edge_pose", C.FLEET_EDGE, C.TRACKS, C.SCENE}
    assert [json.loads(m)["step"] for _, m in topics["/uav/1/control"]] == list(range(0, STEPS, 10))
    assert len(topics["/uav/1/edge_pose"]) == len(topics[C.FLEET_EDGE]) == STEPS // 10 + 1
    assert len(topics[C.TRACKS]) == len(range(0, STEPS + 1, 50))
