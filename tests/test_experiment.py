"""Chaos experiments (pure): file parsing and its errors, process faults, disturbances, recovery
time and the verdict on synthetic flight records."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from chaos.experiment import (
    Disturbance,
    Hypothesis,
    ProcessFault,
    builtin_names,
    chaos_section,
    disturbances,
    evaluate,
    load_experiment,
    loads_experiment,
    merge_disturbances,
    metric_series,
    resolve_experiment,
)
from chaos.faults import ChaosError
from chaos.plan import ChaosPlan
from common.records import FlightRecord

DT = 0.01

GOOD = """
name = "cut"
scenario = "flock6"
steps = 1000
units = "seconds"

[hypothesis]
min_separation_m = "r_s"
max_deviation_m = 0.05
max_tracking_error = 1.0
max_recovery_s = 1.0

[method]
seed = 5

[[method.faults]]
id = "loss"
kind = "loss"
rate = 0.1
uav = 2
start = 3.0
end = 5.0

[[method.processes]]
at = 6.0
action = "kill"
target = "edge:2"

[[method.processes]]
at = 7.0
action = "restart"
target = "edge:2"

[sweep]
param = "rate"
values = [0.0, 0.25, 0.5]
"""


# --------------------------------------------------------------------------- parsing


def test_builtin_experiments_parse_and_resolve() -> None:
    names = builtin_names()
    assert {"loss_sweep", "delay_sweep", "partition_one", "partition_all", "cloud_restart", "edge_restart",
            "router_restart"} <= set(names)
    for name in names:
        exp = load_experiment(name)
        for point in exp.points():
            plan, pfs = resolve_experiment(point, DT, point.steps or 5000)
            assert plan.units == "steps"
    loss = load_experiment("loss_sweep").points()
    assert [p.plan.faults[0].model.rate for p in loss] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    delay = load_experiment("delay_sweep").points()
    assert [resolve_experiment(p, DT, 2500)[0].faults[0].model.delay for p in delay] == [0, 5, 10, 20, 30, 50]
    assert delay[-1].name == "delay_sweep@0.5" and delay[-1].point == ("delay", 0.5)


def test_experiment_model_and_resolution() -> None:
    exp = loads_experiment(GOOD, "cut.toml")
    assert exp.name == "cut" and exp.steps == 1000 and exp.plan.seed == 5
    assert exp.hypothesis.max_deviation_m == 0.05 and exp.hypothesis.min_separation_m == "r_s"
    pts = exp.points()
    assert [p.plan.faults[0].model.rate for p in pts] == [0.0, 0.25, 0.5]
    plan, pfs = resolve_experiment(pts[1], DT, 1000)
    assert plan.faults[0].window.start == 300 and plan.faults[0].window.end == 500
    assert pfs == [ProcessFault(600, "kill", "edge:2"), ProcessFault(700, "restart", "edge:2")]
    assert pfs[0].process_name == "edge2" and pfs[0].uav == 2
    with pytest.raises(ChaosError, match="past the end"):
        resolve_experiment(exp, DT, 650)


@pytest.mark.parametrize(("old", "new", "field"), [
    ("max_deviation_m = 0.05", "max_deviation_m = -1", "hypothesis.max_deviation_m"),
    ('min_separation_m = "r_s"', 'min_separation_m = "big"', "hypothesis.min_separation_m"),
    ("max_recovery_s = 1.0", "max_recovery_s = 1.0\nspeed = 3", "hypothesis"),
    ("rate = 0.1", "rate = 1.1", "method.faults[0].rate"),
    ('kind = "loss"', 'kind = "flood"', "method.faults[0].kind"),
    ('target = "edge:2"\n\n[[method.processes]]\nat = 7.0', 'target = "edge:0"\n\n[[method.processes]]\nat = 7.0',
     "method.processes[0].target"),
    ('action = "kill"', 'action = "explode"', "method.processes[0].action"),
    ('action = "kill"', 'action = "resume"', "method.processes[0].action"),
    ("at = 6.0", "at = -6.0", "method.processes[0].at"),
    ('param = "rate"', 'param = "colour"', "sweep.param"),
    ("values = [0.0, 0.25, 0.5]", "values = [0.0, 0.25, 2.0]", "sweep.values[2]"),
    ("values = [0.0, 0.25, 0.5]", "values = []", "sweep.values"),
    ('param = "rate"', 'param = "rate"\nfault = "nope"', "sweep.fault"),
    ('name = "cut"', 'name = "cut"\ncolour = "red"', "file"),
    ("steps = 1000", "steps = 0", "steps"),
    ('units = "seconds"', 'units = "minutes"', "units"),
    ('scenario = "flock6"', 'scenario = "flock6"\nscenario_file = "x.toml"', "scenario_file"),
])
def test_experiment_errors_name_the_field(old: str, new: str, field: str) -> None:
    assert old in GOOD
    with pytest.raises(ChaosError) as e:
        loads_experiment(GOOD.replace(old, new, 1), "x.toml")
    assert e.value.field == f"x.toml: {field}", str(e.value)


def test_unreadable_and_unknown_experiments() -> None:
    with pytest.raises(ChaosError, match="built-in"):
        load_experiment("no_such_experiment")
    with pytest.raises(ChaosError, match="not valid TOML"):
        loads_experiment("name = ", "bad.toml")


def test_process_fault_validation() -> None:
    for step, action, target, field in [(-1, "kill", "cloud", "step"), (1, "nuke", "cloud", "action"),
                                        (1, "kill", "edge3", "target"), (1, "kill", "db", "target")]:
        with pytest.raises(ChaosError) as e:
            ProcessFault(step, action, target)  # type: ignore[arg-type]
        assert e.value.field == field
    assert ProcessFault(3, "restart", "router").process_name == "router"


# --------------------------------------------------------------------------- disturbances


def plan_steps(text: str) -> ChaosPlan:
    return ChaosPlan.loads(text)


def test_disturbances_from_link_and_process_faults() -> None:
    plan = plan_steps('[[faults]]\nid = "a"\nkind = "partition"\nstart = 100\nend = 200\n'
                      '[[faults]]\nid = "b"\nkind = "delay"\ndelay = 3\nstart = 900')
    pfs = [ProcessFault(300, "kill", "cloud"), ProcessFault(350, "restart", "cloud"),
           ProcessFault(400, "pause", "edge:1"), ProcessFault(420, "resume", "edge:1"),
           ProcessFault(500, "restart", "router"), ProcessFault(600, "kill", "edge:2")]
    d = disturbances(plan, pfs, 1000)
    assert d == [Disturbance(100, 200, "partition a"), Disturbance(300, 350, "kill+restart cloud"),
                 Disturbance(400, 420, "pause+resume edge:1"), Disturbance(500, 500, "restart router"),
                 Disturbance(900, None, "delay b")]
    merged = merge_disturbances([Disturbance(0, 10, "x"), Disturbance(5, 20, "y"), Disturbance(30, None, "z"),
                                 Disturbance(40, 50, "w")])
    assert merged == [Disturbance(0, 20, "x + y"), Disturbance(30, None, "z + w")]
    with pytest.raises(ChaosError):
        disturbances(ChaosPlan(units="seconds"), [], 10)


# --------------------------------------------------------------------------- verdict on synthetic records


def synthetic(steps: int = 1000, n: int = 3) -> FlightRecord:
    rec = FlightRecord(n=n, steps=steps, dt=DT)
    t = np.arange(steps + 1) * DT
    for i in range(n):
        rec.edge_p[:, i] = np.column_stack([t, np.full_like(t, 2.0 * i), np.full_like(t, 5.0)])
    rec.twin_p[:] = rec.edge_p
    rec.u[:] = 0.1
    rec.u_hat[:] = 0.1
    return rec


def disturb(rec: FlightRecord, start: int, heal: int, back: int, uav: int = 2) -> None:
    """UAV ``uav`` drifts 0.2 m from its twin during [start, heal) and is back within 0.05 m at ``back``."""
    i = uav - 1
    rec.edge_p[start:heal, i, 0] += 0.2
    ramp = np.linspace(0.2, 0.06, back - heal)
    rec.edge_p[heal:back, i, 0] += ramp
    rec.u_hat[start:heal, i] += 3.0  # tracking error far outside the bound while the link is down


REPORT = {"fleet": {"min_separation_m": 1.9}}
PLAN = ChaosPlan.loads('[[faults]]\nid = "cut"\nkind = "partition"\nuav = 2\nstart = 300\nend = 500')
HYP = Hypothesis(max_deviation_m=0.05, max_tracking_error=1.0, max_recovery_s=1.0, hold_s=0.5, window_s=0.2)


def test_recovery_time_is_heal_to_back_within_bounds() -> None:
    rec = synthetic()
    disturb(rec, 300, 500, 560)
    v = evaluate(HYP, REPORT, rec, r_s=0.5, plan=PLAN)
    # deviation is back at 560; the tracking error's 0.2 s rolling window clears at 520
    assert [(h.step, h.recovery_steps) for h in v.heals] == [(500, 60)]
    assert v.ok and v.word == "held"
    d = v.as_dict()
    assert d["recovery"] == [{"heal_step": 500, "heal_s": 5.0, "cause": "partition cut", "recovery_s": 0.6}]
    assert {c["name"]: c["ok"] for c in d["checks"]} == {"min_separation_m": True, "max_u": True,
                                                         "max_violations": True, "max_deviation_m": True,
                                                         "max_tracking_error": True, "max_recovery_s": True,
                                                         "alive_at_end": True}


def test_envelope_and_violation_checks() -> None:
    fleet = {"u_max": 5.0, "max_u_cloud": 4.0, "max_u_edge": 4.5, "violations": []}
    assert evaluate(HYP, {"fleet": fleet}, synthetic(), r_s=0.5, plan=PLAN).ok
    hot = evaluate(HYP, {"fleet": {**fleet, "max_u_edge": 5.2}}, synthetic(), r_s=0.5, plan=PLAN)
    bad = [c for c in hot.checks if not c.ok]
    assert [c.name for c in bad] == ["max_u"] and bad[0].value == pytest.approx(5.2) and bad[0].bound == 5.0
    listed = [{"kind": "separation", "t_s": 3.0, "uavs": [1, 2], "distance_m": 0.4},
              {"kind": "floor", "t_s": 4.0, "uav": 3, "distance_m": 0.0}]
    crash = evaluate(HYP, {"fleet": {**fleet, "violations": listed}}, synthetic(), r_s=0.5, plan=PLAN)
    bad = [c for c in crash.checks if not c.ok]
    assert [c.name for c in bad] == ["max_violations"] and bad[0].value == 2 and bad[0].detail == "floor, separation"
    lenient = dataclasses.replace(HYP, max_violations=2, max_u=6.0)
    assert evaluate(lenient, {"fleet": {**fleet, "max_u_edge": 5.2, "violations": listed}}, synthetic(), r_s=0.5,
                    plan=PLAN).ok
    off = dataclasses.replace(HYP, max_violations=None, max_u=None)
    names = {c.name for c in evaluate(off, {"fleet": fleet}, synthetic(), r_s=0.5, plan=PLAN).checks}
    assert "max_u" not in names and "max_violations" not in names


def test_verdict_fails_on_slow_recovery_steady_state_excursion_and_separation() -> None:
    rec = synthetic()
    disturb(rec, 300, 500, 560)
    slow = evaluate(Hypothesis(max_deviation_m=0.05, max_recovery_s=0.3, hold_s=0.5), REPORT, rec, r_s=0.5, plan=PLAN)
    assert not slow.ok and [c.name for c in slow.checks if not c.ok] == ["max_recovery_s"]
    rec.edge_p[800, 0, 1] += 0.1  # a steady-state excursion long after recovery
    excursion = evaluate(HYP, REPORT, rec, r_s=0.5, plan=PLAN)
    bad = [c for c in excursion.checks if not c.ok]
    assert [c.name for c in bad] == ["max_deviation_m"] and bad[0].value == pytest.approx(0.1)
    close = evaluate(HYP, {"fleet": {"min_separation_m": 0.4}}, synthetic(), r_s=0.5, plan=PLAN)
    assert [c.name for c in close.checks if not c.ok] == ["min_separation_m"]
    custom = evaluate(Hypothesis(min_separation_m=0.3), {"fleet": {"min_separation_m": 0.4}}, synthetic(), r_s=0.5,
                      plan=PLAN)
    assert custom.ok


def test_never_recovered_fails_with_the_cause() -> None:
    rec = synthetic()
    rec.edge_p[300:, 1, 0] += 0.2  # never comes back
    v = evaluate(HYP, REPORT, rec, r_s=0.5, plan=PLAN)
    check = next(c for c in v.checks if c.name == "max_recovery_s")
    assert not check.ok and "never recovered after partition cut" in check.detail
    assert v.heals[0].recovery_steps is None


def test_a_baseline_violation_before_any_fault_fails() -> None:
    rec = synthetic()
    rec.u_hat[150:200, 0] += 5.0  # after the settle time, before the fault
    v = evaluate(HYP, REPORT, rec, r_s=0.5, plan=PLAN)
    assert [c.name for c in v.checks if not c.ok] == ["max_tracking_error"]
    rec2 = synthetic()
    rec2.u_hat[:50, 0] += 5.0  # inside the take-off transient (settle_s = 1 s): ignored
    assert evaluate(HYP, REPORT, rec2, r_s=0.5, plan=PLAN).ok


def test_alive_at_end_and_killed_edges() -> None:
    rec = synthetic()
    rec.edge_p[600:, 2] = np.nan  # edge 3 killed at 600: no data after
    rec.twin_p[600:, 2, 0] += 5.0
    pfs = [ProcessFault(600, "kill", "edge:3")]
    names = ["router", "cloud", "edge1", "edge2", "edge3"]
    alive = {"router": True, "cloud": True, "edge1": True, "edge2": True, "edge3": False}
    v = evaluate(HYP, REPORT, rec, r_s=0.5, plan=PLAN, process_faults=pfs, alive=alive, expected=names)
    assert v.ok, v.as_dict()
    assert "killed on purpose: edge3" in next(c.detail for c in v.checks if c.name == "alive_at_end")
    dead = evaluate(HYP, REPORT, rec, r_s=0.5, plan=PLAN, process_faults=pfs, alive=alive | {"cloud": False},
                    expected=names)
    assert [c.name for c in dead.checks if not c.ok] == ["alive_at_end"]
    unknown = evaluate(HYP, REPORT, synthetic(), r_s=0.5, plan=PLAN)
    assert next(c for c in unknown.checks if c.name == "alive_at_end").value is None


def test_metric_series_rolling_rms_and_exclusion() -> None:
    rec = synthetic(steps=100, n=2)
    rec.u_hat[:, 0] = rec.u[:, 0] + np.array([1.0, 0.0, 0.0])
    rec.u_hat[50:, 1] = rec.u[50:, 1] + np.array([0.0, 3.0, 0.0])
    dev, trk = metric_series(rec, window_s=0.1)
    assert trk[:50] == pytest.approx(1.0) and trk[59:] == pytest.approx(3.0)
    assert trk[54] == pytest.approx(np.sqrt(5 * 9 / 10))  # window half in, half out
    _, trk_ex = metric_series(rec, window_s=0.1, excluded={2: 50})
    assert trk_ex == pytest.approx(1.0)
    assert dev == pytest.approx(0.0)


def test_chaos_section_shape() -> None:
    exp = loads_experiment(GOOD, "cut.toml").points()[1]
    plan, pfs = resolve_experiment(exp, DT, 1000)
    rec = synthetic()
    v = evaluate(HYP, REPORT, rec, r_s=0.5, plan=plan, process_faults=pfs)
    stats = {"links": {"uav/2/ref": {"sent": 10, "dropped": 2}}, "faults": {"loss": {"matched": 10, "dropped": 2}},
             "totals": {"sent": 10, "dropped": 2}, "source": "links"}
    sec = chaos_section(exp, plan, pfs, v, stats, DT)
    assert sec["verdict"] == v.word and sec["sweep_point"] == {"param": "rate", "value": 0.25}
    f = sec["faults"][0]
    assert (f["kind"], f["start_s"], f["end_s"], f["counts"]["dropped"]) == ("loss", 3.0, 5.0, 2)
    assert f["target"] == "uav 2"
    assert sec["faults"][1]["kind"] == "kill+restart" and sec["faults"][1]["target"] == "edge:2"
    assert sec["links"]["uav/2/ref"]["dropped"] == 2 and sec["process_faults"][0]["t_s"] == 6.0
