"""`neurotwin sweep`: run a grid of reference schedules in-process and find the bandwidth/deviation front.

Schedule spec syntax (one ``--schedule`` each)::

    KIND[:VALUE][,FIELD=VALUE ...]

``KIND`` is ``paper``, ``periodic``, ``event`` or ``predict`` (the scenario's ``[schedule] kind``). The
optional ``:VALUE`` is the kind's main knob: the ``period`` in steps for ``paper`` and ``periodic``, the
``threshold`` (m/s^2) for ``event`` (send-on-delta) and ``predict`` (send-on-prediction-error: the
cloud mirrors each edge's network and sends when its output drifts from u by more).
``FIELD=VALUE`` sets any other field of ``[schedule]``: ``continuous_steps``, ``period``,
``threshold``, ``max_silence``. Fields not given keep the scenario's values. For ``event`` and
``predict`` the ``period`` is the lockstep batch length, i.e. how often the edge reports its
telemetry (`common.clock.batch_plan`). Examples::

    paper                     the scenario's paper schedule (50 continuous steps, then every 5)
    periodic:10               every 10th step
    event:0.05                send-on-delta 0.05, the scenario's batch period and heartbeat
    event:0.02,period=40,max_silence=100
    predict:0.1,period=200,max_silence=200

Each schedule is run with both network modes (``--snn``: ``predict``, the default network, and
``hold``, the earlier one; `common.snn`) and with twin sync on and off (``--sync``): with sync on
the cloud re-anchors the twin to every telemetry batch, so the twin-edge deviation is only the drift
within a batch; with sync off the twin runs open loop and the deviation measures how well the SNN
replays the cloud (``predict`` schedules mirror the edge's network: no deviation either way).

Pure parts (`parse_spec`, `pareto_front`, `best_schedule`, `best_by_tracking`, `markdown_table`) are
unit-tested;
`run_sweep` farms the runs out to at most 2 ``spawn`` worker processes.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import time
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from common.records import build_report, write_json_atomic
from common.scenario import Scenario, ScenarioError
from common.scenario import Schedule as ScheduleSection

KINDS = ("paper", "periodic", "event", "predict")
SNN_MODES = ("predict", "hold")
THRESHOLD_KINDS = ("event", "predict")  # kinds whose main knob is the threshold
FIELDS = tuple(f.name for f in fields(ScheduleSection) if f.name != "kind")
DEFAULT_GRID = (
    "paper",
    "periodic:5", "periodic:10", "periodic:20", "periodic:50",
    "event:0.01,period=20", "event:0.05,period=20", "event:0.1,period=20",
    "event:0.005,period=100", "event:0.01,period=100", "event:0.02,period=100", "event:0.05,period=100",
    "event:0.01,period=200,max_silence=150",
    "predict:0.05,period=100,max_silence=100", "predict:0.1,period=100,max_silence=100",
    "predict:0.1,period=200,max_silence=200", "predict:0.2,period=200,max_silence=200",
)
GOAL_SAVING = 0.95
MAX_WORKERS = 2


class SpecError(ValueError):
    """A ``--schedule`` spec that cannot be parsed; the message says what is wrong."""


def parse_spec(text: str) -> dict[str, Any]:
    """``KIND[:VALUE][,FIELD=VALUE...]`` -> the ``[schedule]`` overrides (always with ``kind``)."""
    text = text.strip()
    if not text:
        raise SpecError("empty schedule spec")
    head, *rest = (part.strip() for part in text.split(","))
    kind, _, value = head.partition(":")
    kind = kind.strip()
    if kind not in KINDS:
        raise SpecError(f"{text!r}: kind must be one of {', '.join(KINDS)} (got {kind!r})")
    out: dict[str, Any] = {"kind": kind}
    if value.strip():
        out["threshold" if kind in THRESHOLD_KINDS else "period"] = value.strip()
    for item in rest:
        name, eq, val = item.partition("=")
        name = name.strip()
        if not eq or not val.strip():
            raise SpecError(f"{text!r}: expected FIELD=VALUE, got {item!r}")
        if name not in FIELDS:
            raise SpecError(f"{text!r}: unknown field {name!r} (fields: {', '.join(FIELDS)})")
        out[name] = val.strip()
    for name, val in list(out.items()):
        if name == "kind":
            continue
        try:
            num = float(val) if name == "threshold" else int(val)
        except ValueError:
            word = "a number" if name == "threshold" else "a whole number"
            raise SpecError(f"{text!r}: {name} must be {word} (got {val!r})") from None
        if (name == "threshold" and not (math.isfinite(num) and num >= 0)) or (name != "threshold" and (
                num < 0 or (name != "continuous_steps" and num < 1))):
            raise SpecError(f"{text!r}: {name} out of range (got {val})")
        out[name] = num
    return out


def spec_label(overrides: dict[str, Any]) -> str:
    """Canonical spec text for a parsed spec (``parse_spec(spec_label(o)) == o``)."""
    kind = overrides["kind"]
    main = "threshold" if kind in THRESHOLD_KINDS else "period"
    label = kind + (f":{overrides[main]:g}" if main in overrides else "")
    extra = [f"{k}={overrides[k]:g}" for k in FIELDS if k in overrides and k != main]
    return ",".join([label, *extra])


def pareto_front(saving: Sequence[float], deviation: Sequence[float]) -> list[bool]:
    """Which points are Pareto-optimal for (maximise ``saving``, minimise ``deviation``).

    A point is on the front when no other point is at least as good in both and strictly better in
    one. Equal points are all on the front. NaN points are never on it."""
    s = np.asarray(saving, dtype=float)
    d = np.asarray(deviation, dtype=float)
    ok = np.isfinite(s) & np.isfinite(d)
    front = []
    for i in range(len(s)):
        if not ok[i]:
            front.append(False)
            continue
        dominated = ok & (s >= s[i]) & (d <= d[i]) & ((s > s[i]) | (d < d[i]))
        front.append(not bool(dominated.any()))
    return front


def report_of(sc: Scenario, result: Any, wall: float, mode: str = "sim") -> dict[str, Any]:
    """report.json of a `deploy.launcher.sim.SimResult` (as `neurotwin sim` builds it)."""
    from deploy.launcher.sim import baseline_sizes

    ref_b, state_b = baseline_sizes(sc)
    c = result.counters
    return build_report(sc, result.record, mode=mode, wall_s=wall, neurons=result.neurons,
                        weight_updates=result.weight_updates, snn_ops=result.snn_ops,
                        ann_ops_per_step=result.ann_ops_per_step, ref_msgs=c.ref_msgs, ref_bytes=c.ref_bytes,
                        state_msgs=c.state_msgs, state_bytes=c.state_bytes, baseline_ref_bytes=ref_b,
                        baseline_state_bytes=state_b, saturated_dendrites=result.saturated_dendrites)


def summarize(report: dict[str, Any]) -> dict[str, Any]:
    """The sweep's row for one run, from its report."""
    uavs, fleet = report["uavs"], report["fleet"]
    bw = fleet["bandwidth"]
    return {
        "saving": bw["saving"], "ref_saving": bw["ref_saving"], "msgs": bw["msgs"], "bytes": bw["bytes"],
        "ref_msgs": bw["ref_msgs"], "state_msgs": bw["state_msgs"],
        "deviation_max_m": max(u["deviation_max_m"] for u in uavs),
        "deviation_final_m": max(u["deviation_final_m"] for u in uavs),
        "utilization_mean": fleet["utilization_mean"],
        "tracking_rmse_settled": float(np.mean([u["tracking_rmse_settled"] for u in uavs])),
        "min_separation_m": fleet["min_separation_m"], "safety_violations": fleet["safety_violations"],
        "min_obstacle_clearance_m": fleet["min_obstacle_clearance_m"],
        "formation_error_m": fleet["formation_error_m"], "wall_s": report["wall_s"],
    }


def run_point(job: tuple[Scenario, dict[str, Any], bool, str]) -> dict[str, Any]:
    """Run one (scenario, schedule overrides, twin sync, network mode) point in-process; a sweep row."""
    from deploy.launcher.sim import run_sim

    base, overrides, sync, snn = job
    sc = base.with_overrides(schedule=dict(overrides), twin={"sync": sync}, snn={"mode": snn}).with_steps(base.steps)
    t0 = time.perf_counter()
    result = run_sim(sc)
    row = {"schedule": spec_label(overrides), "sync": sync, "snn": snn, **dict(overrides)}
    row.update(summarize(report_of(sc, result, time.perf_counter() - t0)))
    return row


def run_sweep(scenario: Scenario, specs: Sequence[str], syncs: Sequence[bool] = (True, False),
              workers: int = MAX_WORKERS, snn_modes: Sequence[str] = SNN_MODES) -> list[dict[str, Any]]:
    """Run every spec x sync x network mode point (at most 2 ``spawn`` workers) and mark the Pareto
    front per (sync, mode)."""
    parsed = [parse_spec(s) for s in specs]
    for o in parsed:  # fail fast on values the scenario model rejects
        try:
            scenario.with_overrides(schedule=dict(o))
        except ScenarioError as exc:
            raise SpecError(f"{spec_label(o)}: {exc}") from None
    jobs = [(scenario, o, sync, m) for m in snn_modes for sync in syncs for o in parsed]
    workers = max(1, min(MAX_WORKERS, workers, len(jobs)))
    if workers == 1:
        rows = [run_point(j) for j in jobs]
    else:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            rows = pool.map(run_point, jobs)
    mark_front(rows)
    return rows


def mark_front(rows: list[dict[str, Any]]) -> None:
    """Set ``row["pareto"]`` per (sync, network mode) group (saving up, deviation down) in place."""
    for key in {(r["sync"], r.get("snn")) for r in rows}:
        group = [r for r in rows if (r["sync"], r.get("snn")) == key]
        for r, on in zip(group, pareto_front([r["saving"] for r in group],
                                             [r["deviation_max_m"] for r in group]), strict=True):
            r["pareto"] = on


def best_schedule(rows: Sequence[dict[str, Any]], sync: bool, goal: float = GOAL_SAVING,
                  snn: str | None = None) -> dict[str, Any] | None:
    """Within one sync group (and network mode, if given; else the first mode in the rows): the
    schedules with saving >= ``goal``, a max deviation no larger than the paper schedule's (first
    ``paper`` row) and no safety violation; of those the smallest deviation (then highest saving).
    None if nothing meets the goal or there is no paper row."""
    modes = [r.get("snn") for r in rows]
    snn = snn if snn is not None else (modes[0] if modes else None)
    group = [r for r in rows if r["sync"] == sync and r.get("snn") == snn]
    paper = next((r for r in group if r["schedule"] == "paper"), None)
    if paper is None:
        return None
    ok = [r for r in group if r["saving"] >= goal and r["deviation_max_m"] <= paper["deviation_max_m"]
          and not r.get("safety_violations")]
    return min(ok, key=lambda r: (r["deviation_max_m"], -r["saving"])) if ok else None


def best_by_tracking(rows: Sequence[dict[str, Any]], sync: bool, reference_snn: str = "hold"
                     ) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """(best, reference) within one sync group: the reference is the ``paper`` schedule with the
    ``reference_snn`` network; the best is the row of any network mode with the highest saving whose
    fleet-mean tracking RMSE after 1 s is no worse than the reference's, with no safety violation."""
    group = [r for r in rows if r["sync"] == sync]
    ref = next((r for r in group if r["schedule"] == "paper" and r.get("snn") == reference_snn), None)
    if ref is None:
        return None, None
    ok = [r for r in group if r["tracking_rmse_settled"] <= ref["tracking_rmse_settled"]
          and not r.get("safety_violations")]
    return (max(ok, key=lambda r: (r["saving"], -r["tracking_rmse_settled"])) if ok else None), ref


COLUMNS = (  # header, key, format
    ("schedule", "schedule", "{}"), ("snn", "snn", "{}"), ("sync", "sync", "{}"), ("saving %", "saving", "{:.2%}"),
    ("ref saving %", "ref_saving", "{:.2%}"), ("msgs", "msgs", "{}"), ("bytes", "bytes", "{}"),
    ("max dev m", "deviation_max_m", "{:.4g}"), ("final dev m", "deviation_final_m", "{:.4g}"),
    ("util %", "utilization_mean", "{:.3%}"), ("rmse>1s", "tracking_rmse_settled", "{:.4f}"),
    ("min sep m", "min_separation_m", "{:.3f}"), ("violations", "safety_violations", "{}"),
    ("clearance m", "min_obstacle_clearance_m", "{:.3f}"), ("formation err m", "formation_error_m", "{:.3f}"),
    ("Pareto", "pareto", "{}"),
)


def _cell(fmt: str, value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "on" if value else "off"
    return fmt.format(value).replace("%", "")


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The sweep as a markdown table (percent columns without the % sign)."""
    lines = ["| " + " | ".join(h for h, _, _ in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        cells = []
        for h, key, fmt in COLUMNS:
            v = r.get(key)
            cells.append(("**yes**" if v else "") if h == "Pareto" else _cell(fmt, v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def sweep_markdown(scenario: Scenario, rows: Sequence[dict[str, Any]], command: str = "") -> str:
    """sweep.md: the table, the goal, the best schedule per sync mode."""
    out = [f"# Schedule sweep: {scenario.name}, seed {scenario.seed}, {scenario.steps} steps", ""]
    if command:
        out += [f"`{command}`", ""]
    out += ["Bandwidth saving = 1 - control-link bytes / continuous streaming (one reference and one state per UAV "
            "per step). Max dev = largest |p_edge - p_twin| of any UAV. With twin sync on it is the drift within "
            "one telemetry batch; with sync off the twin runs open loop. Pareto = not beaten in both saving and "
            "max deviation within its sync group.", "", markdown_table(rows), "",
            f"## Best schedule (goal: saving >= {GOAL_SAVING:.0%}, max deviation <= the paper schedule's, "
            "no violation)", ""]
    for snn in sorted({r.get("snn") for r in rows}, key=str):
        for sync in sorted({r["sync"] for r in rows}, reverse=True):
            best = best_schedule(rows, sync, snn=snn)
            paper = next((r for r in rows if r["sync"] == sync and r["schedule"] == "paper" and r.get("snn") == snn),
                         None)
            ref = f" (paper: saving {paper['saving']:.2%}, max dev {paper['deviation_max_m']:.4g} m)" if paper else ""
            head = f"- {snn} network, twin sync {'on' if sync else 'off'}"
            if best is None:
                out.append(f"{head}: no schedule met the goal{ref}")
            else:
                out.append(f"{head}: **{best['schedule']}**: saving {best['saving']:.2%}, max dev "
                           f"{best['deviation_max_m']:.4g} m, utilization {best['utilization_mean']:.3%}{ref}")
    out += ["", "## Highest saving at tracking no worse than the paper schedule with the hold network", ""]
    for sync in sorted({r["sync"] for r in rows}, reverse=True):
        best, ref = best_by_tracking(rows, sync)
        head = f"- twin sync {'on' if sync else 'off'}"
        if ref is None:
            out.append(f"{head}: no paper/hold row")
        elif best is None:
            out.append(f"{head}: none (paper/hold RMSE {ref['tracking_rmse_settled']:.4f})")
        else:
            out.append(f"{head}: **{best['schedule']}** ({best.get('snn')} network): saving {best['saving']:.2%}, "
                       f"RMSE after 1 s {best['tracking_rmse_settled']:.4f} (paper/hold "
                       f"{ref['tracking_rmse_settled']:.4f}), max dev {best['deviation_max_m']:.4g} m, "
                       f"violations {best['safety_violations']}")
    return "\n".join(out) + "\n"


def write_sweep(out_dir: Path, scenario: Scenario, rows: list[dict[str, Any]], command: str = "",
                plot: bool = True) -> list[Path]:
    """Write sweep.json, sweep.md and (``plot``) sweep.png into ``out_dir``; returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    best = {("on" if s else "off"): (b["schedule"] if (b := best_schedule(rows, s)) else None)
            for s in {r["sync"] for r in rows}}
    by_tracking = {("on" if s else "off"): ({"schedule": b["schedule"], "snn": b.get("snn")}
                                            if (b := best_by_tracking(rows, s)[0]) else None)
                   for s in {r["sync"] for r in rows}}
    data = {"scenario": scenario.name, "seed": scenario.seed, "steps": scenario.steps, "goal_saving": GOAL_SAVING,
            "command": command, "best": best, "best_by_tracking": by_tracking, "rows": rows}
    paths = [out_dir / "sweep.json", out_dir / "sweep.md"]
    write_json_atomic(paths[0], data)
    paths[1].write_text(sweep_markdown(scenario, rows, command), encoding="utf-8")
    if plot:
        from deploy.outputs.plots import plot_sweep

        paths.append(plot_sweep(rows, out_dir / "sweep.png", title=f"{scenario.name}: schedules"))
    return paths


def load_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a written sweep.json."""
    return json.loads(Path(path).read_text(encoding="utf-8"))["rows"]
