"""The soak: its seeded schedule of every fault kind (pure), and (integration) a short soak of a real
fleet in realtime -- router, cloud and edge processes -- under a link fault and a cloud kill, each
fault judged, every process's memory and file descriptors sampled at start and end."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import pytest

from chaos.experiment import Heal
from chaos.soak import NEMESES, fault_verdicts, memory_table, soak_markdown, soak_schedule, soak_summary
from tests.helpers import processes_mentioning


def test_schedule_is_seeded_covers_every_kind_and_leaves_gaps():
    a = soak_schedule(3, 1200.0, 6)
    assert a == soak_schedule(3, 1200.0, 6) and a[2] != soak_schedule(4, 1200.0, 6)[2]
    plan, processes, schedule = a
    counts = Counter(n.kind for n in schedule)
    assert set(counts) == set(NEMESES) and max(counts.values()) - min(counts.values()) <= 1  # in rounds
    assert schedule[0].start_s == 15.0  # after take-off and formation
    for prev, nxt in zip(schedule, schedule[1:], strict=False):
        assert nxt.start_s - prev.end_s >= 7.0  # a quiet gap to recover in, one fault at a time
    assert schedule[-1].end_s + 7.0 <= 1200.0
    link = [n for n in schedule if n.fault_id is not None]
    assert [f.id for f in plan.faults] == [n.fault_id for n in link] and plan.units == "seconds"
    assert all(f.window.start == n.start_s and f.window.end == n.end_s for f, n in zip(plan.faults, link, strict=True))
    cut_one = [f for f, n in zip(plan.faults, link, strict=True) if n.kind == "partition_one"]
    assert all(f.target.uavs is not None and len(f.target.uavs) == 1 for f in cut_one)
    kills = [p for p in processes if p.action == "kill"]
    assert {p.target for p in kills} & {"cloud"} and any(p.target.startswith("edge:") for p in kills)
    assert sum(p.action == "restart" for p in processes) == counts["kill_edge"] + counts["kill_cloud"] + \
        counts["restart_router"]
    with pytest.raises(ValueError, match="unknown fault kind"):
        soak_schedule(0, 100.0, 6, kinds=("meteor",))


def test_verdicts_memory_and_summary():
    _, _, schedule = soak_schedule(2, 45.0, 6)
    assert [n.kind for n in schedule] == ["reorder", "kill_cloud"]
    reorder, kill = schedule
    heals = [Heal(int(round(reorder.end_s * 100)), reorder.cause, 80, (1, 2), 0, None),
             Heal(int(round(kill.end_s * 100)), "kill+restart cloud", None, (1, 2, 3, 4, 5, 6), None, None)]
    v = fault_verdicts(schedule, heals, 0.01, 5.0)
    assert [(x["kind"], x["recovery_s"], x["verdict"]) for x in v] == [("reorder", 0.8, "held"),
                                                                       ("kill_cloud", None, "deviated")]
    samples = [{"t_s": 0.0, "name": "edge1", "pid": 10, "rss_kb": 51200, "fds": 16},
               {"t_s": 30.0, "name": "edge1", "pid": 10, "rss_kb": 53248, "fds": 17},
               {"t_s": 31.0, "name": "edge1", "pid": 11, "rss_kb": 50000, "fds": 16}]
    mem = memory_table(samples)
    assert [(m["pid"], m["rss_growth_mb"], m["fds_growth"]) for m in mem] == [(10, 2.0, 1), (11, 0.0, 0)]
    s = soak_summary(v, mem, 0)
    assert (s["faults"], s["held"], s["max_rss_growth_mb"], s["by_kind"]["reorder"]["worst_recovery_s"]) == \
        (2, 1, 2.0, 0.8)
    md = soak_markdown({"scenario": "flock6", "minutes": 0.75, "seed": 2, "hypothesis": "h", "faults": v,
                        "memory": mem, "summary": s})
    assert "| reorder | 1 | 1 | 0.80 |" in md and "| edge1 | 11 |" in md


@pytest.mark.integration
def test_a_short_soak_applies_its_faults_judges_each_and_watches_memory(tmp_path):
    out = tmp_path / "soak"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "chaos", "soak", "--minutes", "0.75", "--seed",
                           "2", "--out", str(out), "--no-report", "--sample-every", "5"],
                          capture_output=True, text=True, timeout=300)
    # 0: every fault held; 1: one did not (a realtime fleet on a loaded machine); never 3 (a safety
    # violation) nor an error
    assert proc.returncode in (0, 1), proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    soak = report["soak"]
    assert [f["kind"] for f in soak["faults"]] == ["reorder", "kill_cloud"]
    reorder, kill = soak["faults"]
    assert reorder["counts"]["seen"] > 0 and reorder["uavs"]  # what the link fault did, and to whom
    assert kill["uavs"] == [1, 2, 3, 4, 5, 6] and kill["heal_s"] is not None
    assert any(f["verdict"] == "held" for f in soak["faults"]), soak["faults"]
    assert soak["summary"]["violations"] == 0 and not report["fleet"].get("violations")
    applied = report["timings"]["process_faults"]
    assert [(a["action"], a["target"]) for a in applied] == [("kill", "cloud"), ("restart", "cloud")]
    # every process sampled, the restarted cloud as a second incarnation
    rows = soak["memory"]
    names = Counter(m["name"] for m in rows)
    assert names["cloud"] == 2 and {"router", "zygote", "launcher"} <= set(names)
    assert all(names[f"edge{u}"] == 1 for u in range(1, 7))
    assert all(m["rss_start_mb"] > 1 and m["fds_start"] > 0 for m in rows)
    assert (out / "soak.md").read_text().startswith("# Soak: flock6, 0.75 min, seed 2")
    assert not processes_mentioning(str(tmp_path))
