"""Integration: a real router, cloud and edge processes on loopback, checked against the sim."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.scenario import load_builtin
from deploy.launcher.fleet import FleetError, run_fleet
from deploy.launcher.sim import run_sim
from tests.helpers import processes_mentioning

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def short_flock():
    # 120 steps: the 50 continuous one-step batches, then 14 five-step batches
    return load_builtin("flock6").with_steps(120)


def scheduling_policies(run_dir) -> dict[str, set[int]]:
    """The scheduling policies of every thread of the run's edge and cloud processes, by role
    (forked services by their ``comm``, fresh interpreters by their command line)."""
    found: dict[str, set[int]] = {}
    for pid in processes_mentioning(str(run_dir), pids=True):
        try:
            comm = Path(f"/proc/{pid}/comm").read_text().strip()
            cmd = Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
            role = next((r for r in ("edge", "cloud")
                         if comm.startswith(r) or f"deploy.launcher.process {r} " in cmd), None)
            if role is None:
                continue  # the zygote
            found.setdefault(role, set()).update(os.sched_getscheduler(int(t)) for t in os.listdir(f"/proc/{pid}/task"))
        except OSError:
            continue  # a thread or process that ended meanwhile
    return found


def policy_sampler(run_dir) -> tuple[dict[str, set[int]], object]:
    """An ``on_batch`` callback that records `scheduling_policies` once, mid-run, and its dict."""
    policies: dict[str, set[int]] = {}

    def sample(done, _recorder):
        if done >= 60 and not policies:
            policies.update(scheduling_policies(run_dir))

    return policies, sample


@pytest.fixture(scope="module")
def fleet_and_sim(short_flock, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("fleet")
    policies, sample = policy_sampler(run_dir)
    fleet = run_fleet(short_flock, run_dir, on_batch=sample)
    return run_dir, fleet, run_sim(short_flock), policies


def test_fleet_matches_sim(fleet_and_sim):
    _, fleet, sim, _ = fleet_and_sim
    f, s = fleet.record, sim.record
    assert np.array_equal(f.spikes, s.spikes)
    for name in ("edge_p", "edge_v", "twin_p", "twin_v", "u", "u_hat", "targets"):
        np.testing.assert_allclose(getattr(f, name), getattr(s, name), rtol=0, atol=1e-12, err_msg=name)
    assert np.array_equal(f.ref_sent, s.ref_sent)
    assert np.array_equal(f.mode, s.mode)  # per step, from the edges' flight logs
    assert fleet.neurons == sim.neurons and fleet.snn_ops == sim.snn_ops
    for name in ("ref_msgs", "ref_bytes", "state_msgs", "state_bytes"):
        assert np.array_equal(getattr(fleet.counters, name), getattr(sim.counters, name)), name
    key = np.lexsort(fleet.raster.T[::-1])
    skey = np.lexsort(sim.raster.T[::-1])
    assert np.array_equal(fleet.raster[key], sim.raster[skey])


def test_lockstep_edges_run_under_sched_batch(fleet_and_sim):
    *_, policies = fleet_and_sim
    # every thread of every edge (Zenoh's too: started after the policy was set), and only the edges
    assert policies == {"edge": {os.SCHED_BATCH}, "cloud": {os.SCHED_OTHER}}


def test_fleet_leaves_no_process_and_writes_logs(fleet_and_sim):
    run_dir, *_ = fleet_and_sim
    assert not processes_mentioning(str(run_dir))
    logs = sorted(p.name for p in (run_dir / "logs").iterdir())
    # the services were forked from the zygote (deploy.launcher.zygote), whose log is kept only if not empty
    assert logs == sorted(["router.log", "cloud.log"] + [f"edge{i}.log" for i in range(1, 7)])


def test_dead_edge_is_reported_with_name_and_status(short_flock, tmp_path):
    def kill_edge(done, recorder):
        # early in the run: the services may be up to TICK_WINDOW ticks past the clock's view of
        # progress, so a kill at the clock's step 60 of 120 could come after the run was over
        if done >= 20 and not procs_holder.get("killed"):  # once: a forked edge is reaped at once, then gone
            procs_holder["killed"] = 1
            os.kill(procs_holder["pid"], 9)

    procs_holder: dict[str, int] = {}
    import deploy.launcher.fleet as fleet_mod

    original = fleet_mod.ProcessGroup.start

    def start(self, name, argv):
        proc = original(self, name, argv)
        if name == "edge3":
            procs_holder["pid"] = proc.popen.pid
        return proc

    fleet_mod.ProcessGroup.start = start
    try:
        with pytest.raises(FleetError, match=r"process edge3 exited with status -9"):
            run_fleet(short_flock, tmp_path, on_batch=kill_edge)
    finally:
        fleet_mod.ProcessGroup.start = original
    assert not processes_mentioning(str(tmp_path))


def test_cli_fleet_up_writes_fleet_report(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "fleet", "up", "--scenario", "deploy15",
                           "--steps", "60", "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["mode"] == "fleet" and report["n_uavs"] == 15 and report["steps"] == 60
    assert all(u["ref_msgs"] == 50 + 2 for u in report["uavs"])  # 50 continuous, then steps 50 and 55
    assert report["fleet"]["safety_violations"] == 0
    assert not processes_mentioning(str(out))


def test_realtime_fleet_flies_close_to_the_lockstep_reference(short_flock, tmp_path):
    policies, sample = policy_sampler(tmp_path)
    fleet = run_fleet(short_flock, tmp_path, realtime=True, speed=1.0, on_batch=sample)
    assert policies == {"edge": {os.SCHED_OTHER}, "cloud": {os.SCHED_OTHER}}  # wake-ups due on the wall clock
    sim = run_sim(short_flock)
    f, s = fleet.record, sim.record
    # every step was flown and logged, every scheduled reference sent
    assert np.isfinite(f.edge_p).all() and np.isfinite(f.u).all()
    assert np.array_equal(fleet.counters.ref_msgs, sim.counters.ref_msgs)
    # wall-clock pacing (late references on a loaded machine) changes the numbers, not the flight
    assert np.max(np.abs(f.edge_p - s.edge_p)) < 0.5
    assert np.nanmax(np.linalg.norm(f.edge_p - f.twin_p, axis=2)) < 0.5
    assert not processes_mentioning(str(tmp_path))


def test_agents_sharing_a_host_process_give_the_same_run(short_flock, fleet_and_sim, tmp_path):
    # also the fresh-interpreter path (no zygote): same run
    _, _, sim, _ = fleet_and_sim
    policies, sample = policy_sampler(tmp_path)
    hosted = run_fleet(short_flock, tmp_path, agents_per_process=3, fork_services=False, on_batch=sample)
    assert policies == {"edge": {os.SCHED_BATCH}, "cloud": {os.SCHED_OTHER}}  # set by Popen's preexec_fn too
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == ["cloud.log", "edges1-3.log", "edges4-6.log",
                                                                     "router.log"]
    assert not processes_mentioning(str(tmp_path))
    assert np.array_equal(hosted.record.spikes, sim.record.spikes)
    np.testing.assert_allclose(hosted.record.edge_p, sim.record.edge_p, rtol=0, atol=1e-12)


def test_a_reused_run_folder_starts_fresh(tmp_path):
    sc = load_builtin("flock6").with_steps(60)
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "edge1.npz").write_bytes(b"an older run's checkpoint")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "edge1.log").write_text("older run\n")
    run_fleet(sc, tmp_path)
    assert "older run" not in (tmp_path / "logs" / "edge1.log").read_text()


def test_event_schedule_fleet_matches_sim(tmp_path):
    # send-on-delta: references inside a batch, announced by per-edge manifests (not by step 0)
    sc = load_builtin("flock6").with_steps(100).with_overrides(schedule={"kind": "event", "period": 5,
                                                                        "threshold": 0.05, "max_silence": 20})
    fleet, sim = run_fleet(sc, tmp_path), run_sim(sc)
    assert sim.record.ref_sent.sum() < sim.record.ref_sent.size  # the schedule does skip references
    assert np.array_equal(fleet.record.ref_sent, sim.record.ref_sent)
    assert np.array_equal(fleet.record.spikes, sim.record.spikes)
    np.testing.assert_allclose(fleet.record.edge_p, sim.record.edge_p, rtol=0, atol=1e-12)
    assert np.array_equal(fleet.counters.ref_bytes, sim.counters.ref_bytes)


def _established_tcp(pid: int) -> int:
    """Established TCP connections of process ``pid`` (its socket inodes in /proc/<pid>/net/tcp)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    count = 0
    for table in ("tcp", "tcp6"):
        with open(f"/proc/{pid}/net/{table}") as f:
            for row in list(f)[1:]:
                cols = row.split()
                count += cols[3] == "01" and cols[9] in inodes  # 01: ESTABLISHED
    return count


def test_direct_links_give_the_same_run_over_links_that_skip_the_router(short_flock, fleet_and_sim, tmp_path):
    _, _, sim, _ = fleet_and_sim
    links: dict[str, int] = {}
    pids: dict[str, int] = {}
    import deploy.launcher.fleet as fleet_mod

    original = fleet_mod.ProcessGroup.start

    def start(self, name, argv):
        proc = original(self, name, argv)
        pids[name] = proc.popen.pid
        return proc

    def count(done, recorder):
        if done >= 60 and not links:
            links.update({name: _established_tcp(pids[name]) for name in ("edge1", "cloud")})

    fleet_mod.ProcessGroup.start = start
    try:
        direct = run_fleet(short_flock, tmp_path, on_batch=count, direct_links=True)
    finally:
        fleet_mod.ProcessGroup.start = original
    assert np.array_equal(direct.record.spikes, sim.record.spikes)
    np.testing.assert_allclose(direct.record.edge_p, sim.record.edge_p, rtol=0, atol=1e-12)
    assert not processes_mentioning(str(tmp_path))
    # a client has one connection (to the router); a peer also has its links to the other peers
    assert links["edge1"] >= 2 and links["cloud"] >= 2, links


def test_direct_links_need_the_embedded_router(short_flock, tmp_path):
    with pytest.raises(FleetError, match="embedded router"):
        run_fleet(short_flock, tmp_path, connect="tcp/127.0.0.1:9", direct_links=True)
