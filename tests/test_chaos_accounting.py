"""Integration: fault counts that survive killed processes, on a real fleet (router, cloud, edge
processes on loopback, `neurotwin chaos run`).

A schedule of link faults (a partition, a Gilbert-Elliott burst on the references, a delay, a
duplication) and process faults (the cloud killed and restarted, an edge killed and restarted):
the chaos links report their counters on the wire as they go, the recorder keeps the newest of
every link incarnation, and the sum equals the plan replayed over the recorded stream
(`chaos.accounting.replay_stats`), counter by counter, per link and per fault.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from chaos.accounting import count_differences, incarnations, replay_stats
from chaos.experiment import load_experiment, resolve_experiment
from chaos.plan import ChaosPlan
from common.clock import batch_plan
from common.records import load_record
from common.scenario import load_builtin
from deploy.launcher.sim import run_sim

pytestmark = pytest.mark.integration

EXPERIMENT = """
name = "accounting"
scenario = "flock6"
steps = 900
units = "seconds"

[hypothesis]
min_separation_m = "r_s"
alive_at_end = true

[method]
seed = 11
[[method.faults]]
id = "cut2"
kind = "partition"
uav = 2
start = 1.0
duration = 1.0
[[method.faults]]
id = "burst"
kind = "gilbert_elliott"
p_enter = 0.2
p_exit = 0.3
direction = "to_uav"
start = 2.5
duration = 1.5
[[method.faults]]
id = "slow"
kind = "delay"
delay = 0.05
uavs = [1, 5]
start = 4.0
duration = 1.0
[[method.faults]]
id = "twice"
kind = "duplicate"
rate = 0.5
start = 4.5
duration = 1.5
[[method.processes]]
at = 5.5
action = "kill"
target = "cloud"
[[method.processes]]
at = 6.0
action = "restart"
target = "cloud"
[[method.processes]]
at = 6.5
action = "kill"
target = "edge:4"
[[method.processes]]
at = 7.0
action = "restart"
target = "edge:4"
"""


def test_counts_survive_kills_and_equal_the_plan_replayed_over_the_record(tmp_path):
    path = tmp_path / "accounting.toml"
    path.write_text(textwrap.dedent(EXPERIMENT))
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "chaos", "run", str(path), "--out", str(out),
                           "--no-report", "--quiet"], capture_output=True, text=True, timeout=240)
    assert proc.returncode in (0, 1), proc.stdout[-3000:] + proc.stderr[-3000:]  # 1: a hypothesis failed
    report = json.loads((out / "report.json").read_text())
    chaos = report["chaos"]
    assert chaos["counts_source"] == "links"
    # every incarnation reported: the killed cloud and edge 4 as well as their successors
    roles = [s["role"] for s in report["timings"]["chaos_stats"]]
    assert roles.count("cloud") == 2 and roles.count("edge4") == 2 and len(roles) == 2 + 1 + 6
    # the links' counts against the plan replayed over the recorded stream, recomputed here
    record, _ = load_record(out / "flight.npz")
    sc = load_builtin("flock6").with_steps(900)
    plan, _ = resolve_experiment(load_experiment(path), sc.dt, sc.steps)
    applied = report["timings"]["process_faults"]
    assert [(a["action"], a["target"], a["uavs"]) for a in applied] == [
        ("kill", "cloud", []), ("restart", "cloud", []), ("kill", "edge:4", [4]), ("restart", "edge:4", [4])]
    replayed = replay_stats(plan, record, batch_plan(sc.schedule, sc.steps), applied)
    links = {"links": chaos["links"], "faults": {f["id"]: f["counts"] for f in chaos["faults"] if "id" in f}}
    assert count_differences(links, replayed) == [] and chaos["replay"]["match"] is True
    # what each fault did, per fault id, and what the links saw in all
    faults = {f["id"]: f["counts"] for f in chaos["faults"] if "id" in f}
    assert faults["cut2"]["seen"] == faults["cut2"]["dropped"] > 0
    assert 0 < faults["burst"]["dropped"] < faults["burst"]["seen"]
    assert faults["slow"]["delayed"] == faults["slow"]["seen"] > 0
    assert 0 < faults["twice"]["duplicated"] < faults["twice"]["seen"]
    refs, tele = int((record.ref_seq >= 0).sum()), int((record.state_bytes > 0).sum())
    assert chaos["totals"]["sent"] == refs + tele  # the killed processes' messages counted too
    assert sum(v["sent"] for k, v in chaos["links"].items() if k.endswith("/ref")) == refs
    # no references while the cloud was down, no telemetry from edge 4 while it was
    kill, back = applied[0]["step"], applied[1]["step"]
    assert not (record.ref_seq[kill:back] >= 0).any() and (record.ref_seq[back] >= 0).any()
    e_kill, e_back = applied[2]["step"], applied[3]["step"]
    assert not (record.state_bytes[e_kill:e_back, 3] > 0).any() and (record.state_bytes[e_back:, 3] > 0).any()


def test_incarnations_follow_kills_and_restarts():
    faults = [{"step": 100, "action": "kill", "target": "cloud"}, {"step": 150, "action": "restart", "target": "cloud"},
              {"step": 200, "action": "restart", "target": "edge:2", "uavs": [1, 2]},
              {"step": 300, "action": "pause", "target": "edge:3"}, {"step": 400, "action": "kill", "target": "edge:3"},
              {"step": 500, "action": "restart", "target": "router"}]
    spans = incarnations(faults, 3)
    assert spans == {"cloud": [(0, 100), (150, None)], "edge1": [(0, 200), (200, None)],
                     "edge2": [(0, 200), (200, None)], "edge3": [(0, 400)]}


def test_replay_of_a_killed_link_loses_what_it_held():
    # a delay of 30 steps on UAV 1's references; the cloud dies at step 100 with some held back
    sc = load_builtin("flock6").with_steps(200)
    record = run_sim(sc).record
    plan = ChaosPlan.loads('[[faults]]\nid = "d"\nkind = "delay"\ndelay = 30\nuav = 1')
    batches = batch_plan(sc.schedule, sc.steps)
    alive = replay_stats(plan, record, batches)
    killed = replay_stats(plan, record, batches, [{"step": 100, "action": "kill", "target": "cloud"}])
    refs1 = int((record.ref_seq[:, 0] >= 0).sum())
    assert alive["links"]["uav/1/ref"]["delivered"] == refs1  # released at the stop tick at the latest
    held = int((record.ref_seq[70:100, 0] >= 0).sum())  # due after step 99: lost with the cloud
    assert killed["links"]["uav/1/ref"]["sent"] == int((record.ref_seq[:100, 0] >= 0).sum())
    assert killed["links"]["uav/1/ref"]["delivered"] == killed["links"]["uav/1/ref"]["sent"] - held
