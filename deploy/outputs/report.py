"""`neurotwin report`: a run folder's ``report.json`` + ``flight.npz`` -> ``report.md`` and figure data.

Everything here is pure (arrays and dictionaries in, arrays, dictionaries and markdown text out)
except `load_run` and `snn_step_timing` (it measures wall time); `deploy.outputs.render.generate`
writes the folder's ``report.md`` and PNGs (`deploy.outputs.plots`). The markdown tables are written from column
specs (`UAV_COLUMNS`, `FLEET_ROWS`, `BANDWIDTH_ROWS`) and `parse_markdown_tables` reads them back,
which is how the tests check that report.md says what report.json says.

Works for sim, fleet and chaos runs. A chaos run's report.json has a ``chaos`` section with
``faults: [{kind, start_s, end_s, target, ...}]``; it is optional.
"""

from __future__ import annotations

import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.geometry import obstacle_distances
from common.records import FlightRecord, load_record
from common.scenario import Scenario, ScenarioError, load_file

# --------------------------------------------------------------------------- the run


@dataclass
class Run:
    """One run folder, loaded: its report, flight record, spike raster and scenario (None if absent)."""

    dir: Path
    report: dict[str, Any]
    record: FlightRecord
    raster: np.ndarray  # (k, 3) int rows (step, uav id, neuron)
    scenario: Scenario | None

    @property
    def n(self) -> int:
        return self.record.n

    @property
    def t(self) -> np.ndarray:
        """Time of each state sample (steps + 1,), s."""
        return np.arange(self.record.steps + 1) * self.record.dt

    @property
    def r_s(self) -> float | None:
        return self.scenario.control.r_s if self.scenario else None


class RunError(ValueError):
    """A folder that is not a readable run folder; the message says what is missing."""


def load_run(run_dir: str | Path) -> Run:
    """Read ``report.json``, ``flight.npz`` and (if present) ``scenario.toml`` of a run folder."""
    import json

    run_dir = Path(run_dir)
    for name in ("report.json", "flight.npz"):
        if not (run_dir / name).is_file():
            raise RunError(f"{run_dir}: no {name} (not a run folder?)")
    try:
        report = json.loads((run_dir / "report.json").read_text(encoding="utf-8"))
    except ValueError as exc:
        raise RunError(f"{run_dir / 'report.json'}: not valid JSON ({exc})") from None
    if not isinstance(report, dict) or "uavs" not in report or "fleet" not in report:
        raise RunError(f"{run_dir / 'report.json'}: not a run report (no uavs/fleet)")
    record, raster = load_record(run_dir / "flight.npz")
    scenario = None
    if (run_dir / "scenario.toml").is_file():
        try:
            scenario = load_file(run_dir / "scenario.toml")
        except ScenarioError:
            scenario = None
    if raster is None:
        raster = np.zeros((0, 3), dtype=np.int64)
    return Run(dir=run_dir, report=report, record=record, raster=np.asarray(raster), scenario=scenario)


def default_uav(report: dict[str, Any]) -> int:
    """The UAV shown in the single-UAV figures when none is chosen: the one with the most spikes."""
    return max(report["uavs"], key=lambda u: (u["spikes"], -u["id"]))["id"]


# --------------------------------------------------------------------------- figure data


def deviation(record: FlightRecord) -> np.ndarray:
    """|p_edge - p_twin| per state sample and UAV, (steps + 1, n), m."""
    return np.linalg.norm(record.edge_p - record.twin_p, axis=2)


def nearest_neighbour_distance(p: np.ndarray) -> np.ndarray:
    """Per step and UAV, the distance to the nearest other UAV, (T, n); inf for a single UAV."""
    diff = p[:, :, None, :] - p[:, None, :, :]
    d = np.linalg.norm(diff, axis=-1)
    n = p.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    return d.min(axis=2) if n > 1 else np.full(p.shape[:2], np.inf)


def obstacle_clearance(p: np.ndarray, scenario: Scenario | None) -> np.ndarray | None:
    """Per step and UAV, the distance to the nearest obstacle surface, (T, n); None without obstacles."""
    if scenario is None or not scenario.obstacles:
        return None
    t, n = p.shape[:2]
    return obstacle_distances(p.reshape(t * n, 3), scenario.obstacles).min(axis=1).reshape(t, n)


def base_targets(record: FlightRecord) -> np.ndarray:
    """The CVT generators assigned to the UAVs at step 0 (n, 3): the cells' sites."""
    return record.targets[0]


def region_box(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """The CVT region Q (lo, hi) from the scenario, else the bounding box of the base targets."""
    if run.scenario is not None:
        return np.array(run.scenario.region.lo), np.array(run.scenario.region.hi)
    t = base_targets(run.record)
    return np.nanmin(t, axis=0), np.nanmax(t, axis=0)


def cvt_cells(lo: Sequence[float], hi: Sequence[float], sites: np.ndarray, resolution: int = 300
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sampled nearest-site map of the region's xy rectangle: (xs, ys, labels), labels[j, i] is the
    0-based index of the site nearest to (xs[i], ys[j]); the Voronoi cells of the sites clipped to Q."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    span = hi[:2] - lo[:2]
    nx = max(2, int(resolution * span[0] / max(span)))
    ny = max(2, int(resolution * span[1] / max(span)))
    xs = np.linspace(lo[0], hi[0], nx)
    ys = np.linspace(lo[1], hi[1], ny)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    d = np.linalg.norm(pts[:, None, :] - sites[None, :, :2], axis=2)
    return xs, ys, d.argmin(axis=1).reshape(ny, nx)


def uav_raster(raster: np.ndarray, uav: int) -> tuple[np.ndarray, np.ndarray]:
    """(steps, neurons) of one UAV's spikes."""
    rows = raster[raster[:, 1] == uav] if len(raster) else raster
    return rows[:, 0], rows[:, 2]


@dataclass(frozen=True)
class LinkSeries:
    """Cumulative control-link traffic per step (steps,): messages and bytes, and the continuous baseline."""

    t: np.ndarray
    ref_msgs: np.ndarray
    state_msgs: np.ndarray
    bytes: np.ndarray
    baseline_msgs: np.ndarray
    baseline_bytes: np.ndarray


def link_series(run: Run) -> LinkSeries:
    """When the control link carried what, cumulatively, scaled so the totals equal report.json.

    References come from the record's send mask; state messages are one per UAV at the end of
    each lockstep batch (`common.clock.batch_plan`), as the sim and the fleet send them."""
    from common.clock import batch_plan

    rec, bw = run.record, run.report["fleet"]["bandwidth"]
    steps, n = rec.steps, rec.n
    ref_per_step = rec.ref_sent.sum(axis=1).astype(float)
    state_per_step = np.zeros(steps)
    if run.scenario is not None:
        for k0, nb in batch_plan(run.scenario.schedule, steps):
            state_per_step[k0 + nb - 1] += n
    else:
        state_per_step[:] = n
    refs_total = int(bw.get("ref_msgs", ref_per_step.sum()))
    states_total = int(bw.get("state_msgs", state_per_step.sum()))
    ref_per_step *= refs_total / ref_per_step.sum() if ref_per_step.sum() else 0.0
    state_per_step *= states_total / state_per_step.sum() if state_per_step.sum() else 0.0
    ref_b = bw.get("ref_bytes", 0) / refs_total if refs_total else 0.0
    state_b = bw.get("state_bytes", 0) / states_total if states_total else 0.0
    if "ref_bytes" not in bw and bw["msgs"]:
        ref_b = state_b = bw["bytes"] / bw["msgs"]
    k = np.arange(1, steps + 1)
    return LinkSeries(
        t=k * rec.dt,
        ref_msgs=np.cumsum(ref_per_step), state_msgs=np.cumsum(state_per_step),
        bytes=np.cumsum(ref_per_step * ref_b + state_per_step * state_b),
        baseline_msgs=k * (bw["baseline_msgs"] / steps), baseline_bytes=k * (bw["baseline_bytes"] / steps),
    )


@dataclass(frozen=True)
class Fault:
    """One injected fault of a chaos run, for the timeline."""

    kind: str
    start_s: float
    end_s: float
    target: str


def faults(report: dict[str, Any]) -> list[Fault]:
    """The ``chaos.faults`` of a report (empty for sim/fleet runs or a malformed section)."""
    chaos = report.get("chaos")
    items = chaos.get("faults", []) if isinstance(chaos, dict) else []
    out = []
    duration = report.get("steps", 0) * report.get("dt", 0.0)
    for f in items if isinstance(items, list) else []:
        if not isinstance(f, dict):
            continue
        try:
            start = float(f.get("start_s", 0.0))
            end = f.get("end_s")
            end = duration if end is None else float(end)
        except (TypeError, ValueError):
            continue
        target = f.get("target", f.get("targets", f.get("link", "all")))
        if isinstance(target, (list, tuple)):
            target = ",".join(str(x) for x in target)
        out.append(Fault(kind=str(f.get("kind", "fault")), start_s=start, end_s=max(end, start),
                         target=str(target)))
    return out


# --------------------------------------------------------------------------- SNN timing


def snn_step_timing(scenario: Scenario, record: FlightRecord, uav: int, repeats: int = 1) -> dict[str, Any]:
    """Wall time per step of a fresh `SpikeCodingNetwork` (the UAV's seed) replaying the recorded reference
    stream (``u`` at the steps a reference was sent, nothing otherwise), split by step class:
    quiet (no reference, no spike), reference without spike, spiking. Also a dense ANN step with the
    same matrix sizes for comparison. Numbers are machine-dependent: reported, never asserted."""
    from common.snn import edge_network, reference_gap

    i = uav - 1
    u, sent = record.u[:, i], record.ref_sent[:, i]
    best: np.ndarray | None = None
    spikes = np.zeros(record.steps, dtype=np.int64)
    for _ in range(max(1, repeats)):
        snn = edge_network(scenario, uav)
        x = record.edge_v[:, i] * (1.0 / scenario.control.v_max)  # the input currents the edge had
        silent = np.arange(record.steps) - np.maximum.accumulate(np.where(sent, np.arange(record.steps), -1))
        drive = silent <= reference_gap(scenario.schedule)
        ns = np.empty(record.steps, dtype=np.int64)
        clock = time.perf_counter_ns
        for k in range(record.steps):
            ref = u[k] if sent[k] else None
            xk, dk = x[k], bool(drive[k])
            t0 = clock()
            snn.step(ref, xk, dk)
            ns[k] = clock() - t0
            spikes[k] = snn.spikes_last_step
        best = ns if best is None else np.minimum(best, ns)
    assert best is not None
    classes = {"quiet": (~sent) & (spikes == 0), "reference": sent & (spikes == 0), "spiking": spikes > 0}
    out: dict[str, Any] = {"uav": uav, "steps": record.steps,
                           "replay_matches_record": bool(np.array_equal(spikes, record.spikes[:, i]))}
    for name, mask in classes.items():
        x = best[mask] / 1e3
        out[name] = {"steps": int(mask.sum()), "median_us": float(np.median(x)) if len(x) else None,
                     "mean_us": float(np.mean(x)) if len(x) else None}
    out["all_mean_us"] = float(best.mean() / 1e3)
    out["ann_median_us"] = _dense_ann_step_us(snn)
    return out


def _dense_ann_step_us(snn: Any, reps: int = 2000) -> float:
    """Median wall time of one dense step with the SNN's matrices: D^T e, Omega_f r, M^T r, Omega_s psi, D r."""
    rng = np.random.default_rng(0)
    D, Of, M = snn.D, snn.Omega_f, snn.M
    Os = rng.standard_normal((snn.n, snn.p))  # (predict mode's N extra MACs per input current: not timed)
    r, e = rng.standard_normal(snn.n), rng.standard_normal(D.shape[0])
    ns = np.empty(reps, dtype=np.int64)
    for j in range(reps):
        t0 = time.perf_counter_ns()
        psi = np.tanh(M.T @ r + snn.theta)
        v = D.T @ e - Of @ r + Os @ psi
        r = 0.999 * r + 1e-3 * np.tanh(v)
        _ = D @ r
        ns[j] = time.perf_counter_ns() - t0
    return float(np.median(ns) / 1e3)


# --------------------------------------------------------------------------- markdown tables

# header, report key, scale, format
UAV_COLUMNS: tuple[tuple[str, str, float, str], ...] = (
    ("UAV", "id", 1, "d"), ("neurons", "neurons", 1, "d"), ("spikes", "spikes", 1, "d"),
    ("utilization %", "utilization", 100, ".3f"), ("weight updates", "weight_updates", 1, "d"),
    ("tracking RMSE", "tracking_rmse", 1, ".4f"), ("RMSE > 1 s", "tracking_rmse_settled", 1, ".4f"),
    ("hold-coder RMSE > 1 s", "floor_rmse_settled", 1, ".4f"), ("max err > 1 s", "tracking_max_settled", 1, ".4f"),
    ("max deviation m", "deviation_max_m", 1, ".4g"), ("final deviation m", "deviation_final_m", 1, ".4g"),
    ("refs", "ref_msgs", 1, "d"), ("ref bytes", "ref_bytes", 1, "d"), ("states", "state_msgs", 1, "d"),
    ("state bytes", "state_bytes", 1, "d"),
)
# label, dotted key under report["fleet"], scale, format
FLEET_ROWS: tuple[tuple[str, str, float, str], ...] = (
    ("min separation (m)", "min_separation_m", 1, ".4f"),
    ("safety violations (pairs closer than r_s)", "safety_violations", 1, "d"),
    ("min obstacle clearance (m)", "min_obstacle_clearance_m", 1, ".4f"),
    ("formation error (m)", "formation_error_m", 1, ".4f"),
    ("utilization mean (%)", "utilization_mean", 100, ".4f"),
    ("compute saving vs dense ANN (%)", "compute_saving_vs_ann", 100, ".3f"),
    ("bandwidth saving vs continuous (%)", "bandwidth.saving", 100, ".3f"),
    ("reference-link saving (%)", "bandwidth.ref_saving", 100, ".3f"),
)
# label, msgs key, bytes key under report["fleet"]["bandwidth"]
BANDWIDTH_ROWS: tuple[tuple[str, str, str], ...] = (
    ("references (cloud -> edge)", "ref_msgs", "ref_bytes"),
    ("states (edge -> cloud)", "state_msgs", "state_bytes"),
    ("control link total", "msgs", "bytes"),
    ("continuous baseline", "baseline_msgs", "baseline_bytes"),
)


def dotted(d: dict[str, Any], key: str) -> Any:
    """``dotted(d, "a.b") == d["a"]["b"]`` (None if missing)."""
    for part in key.split("."):
        if not isinstance(d, dict) or part not in d:
            return None
        d = d[part]
    return d


def fmt_cell(value: Any, scale: float, fmt: str) -> str:
    """A table cell: ``value * scale`` in ``fmt``; ``-`` for None (JSON null: none / infinite)."""
    if value is None:
        return "-"
    if fmt == "d":
        return str(int(round(value * scale)))
    return format(value * scale, fmt)


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def uav_table(report: dict[str, Any]) -> str:
    return md_table([c[0] for c in UAV_COLUMNS],
                    [[fmt_cell(u.get(k), s, f) for _, k, s, f in UAV_COLUMNS] for u in report["uavs"]])


def fleet_table(report: dict[str, Any]) -> str:
    return md_table(["metric", "value"],
                    [[label, fmt_cell(dotted(report["fleet"], k), s, f)] for label, k, s, f in FLEET_ROWS])


def bandwidth_table(report: dict[str, Any]) -> str:
    bw = report["fleet"]["bandwidth"]
    base = bw["baseline_bytes"]
    rows = [[label, fmt_cell(bw.get(m), 1, "d"), fmt_cell(bw.get(b), 1, "d"),
             fmt_cell(bw[b] / base if base and bw.get(b) is not None else None, 100, ".3f")]
            for label, m, b in BANDWIDTH_ROWS]
    return md_table(["traffic", "messages", "bytes", "% of baseline bytes"], rows)


def paper_table(report: dict[str, Any]) -> str | None:
    """Our spikes and utilization next to the paper's Table 4 / 6 (deploy15 / flock6), else None."""
    from deploy.outputs.paper_tables import for_scenario

    table = for_scenario(report.get("scenario", ""))
    if table is None:
        return None
    rows = []
    for u in report["uavs"]:
        ps, pu = table.spikes(u["id"]), table.utilization_pct(u["id"])
        rows.append([u["id"], u["spikes"], f"{100 * u['utilization']:.3f}", "-" if ps is None else ps,
                     "-" if pu is None else f"{pu:.1f}",
                     "-" if ps is None or not ps else f"{u['spikes'] / ps:.2f}"])
    mean_ours = 100 * float(np.mean([u["utilization"] for u in report["uavs"]]))
    mean_paper = float(np.mean([r[2] for r in table.rows]))
    rows.append(["mean", "", f"{mean_ours:.3f}", "", f"{mean_paper:.2f}", ""])
    return md_table(["UAV", "spikes (ours)", "utilization % (ours)", f"spikes ({table.name})",
                     f"utilization % ({table.name})", "ours / paper"], rows)


def parse_markdown_tables(text: str) -> dict[str, list[dict[str, str]]]:
    """Every pipe table of a markdown text, keyed by the nearest heading above it (text after the #s).
    A second table under the same heading gets the key ``"<heading> (2)"``."""
    tables: dict[str, list[dict[str, str]]] = {}
    heading = ""
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        m = re.match(r"^#+\s+(.*)$", line)
        if m:
            heading = m.group(1).strip()
        elif line.startswith("|") and i + 1 < len(lines) and re.match(r"^\|[\s:|-]+\|$", lines[i + 1].strip()):
            header = [c.strip() for c in line.strip("|").split("|")]
            rows = []
            i += 2
            while i < len(lines) and lines[i].strip().startswith("|"):
                cells = [c.strip() for c in lines[i].strip().strip("|").split("|")]
                rows.append(dict(zip(header, cells, strict=False)))
                i += 1
            key, j = heading, 2
            while key in tables:
                key, j = f"{heading} ({j})", j + 1
            tables[key] = rows
            continue
        i += 1
    return tables


def _fmt_opt(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def timing_section(timing: dict[str, Any]) -> str:
    rows = []
    for name, label in (("quiet", "quiet (no reference, no spike)"), ("reference", "reference, no spike"),
                        ("spiking", "spiking")):
        c = timing[name]
        rows.append([label, c["steps"], _fmt_opt(c["median_us"], ".2f"), _fmt_opt(c["mean_us"], ".2f")])
    rows.append(["dense ANN step, same matrices", "-", f"{timing['ann_median_us']:.2f}", "-"])
    note = ("" if timing["replay_matches_record"] else
            "\n\nThe replay's spikes differ from the recorded ones (e.g. references were lost on the link): "
            "the stream replayed is what the cloud sent.")
    return (f"A fresh SNN of UAV {timing['uav']} (same seed) replays the run's reference stream, {timing['steps']} "
            f"steps, timed step by step (best of the repeats). Mean over all steps {timing['all_mean_us']:.2f} µs."
            + note + "\n\n" + md_table(["step class", "steps", "median µs", "mean µs"], rows))


def build_markdown(run: Run, uav: int, figures: Sequence[str] = (), timing: dict[str, Any] | None = None) -> str:
    """The whole report.md text (pure): summary, tables, compute, chaos faults, figure links."""
    rep = run.report
    fleet, bw = rep["fleet"], rep["fleet"]["bandwidth"]
    dur = rep["steps"] * rep["dt"]
    out = [f"# Run report: {rep.get('scenario', '?')} ({rep.get('mode', '?')})", "",
           f"Seed {rep.get('seed')}, {rep['n_uavs']} UAVs, {rep['steps']} steps of {rep['dt']:g} s ({dur:g} s), "
           f"wall {rep.get('wall_s', 0.0):.2f} s. Folder `{run.dir}`.", "",
           f"**Savings.** Bandwidth {100 * bw['saving']:.1f} % below continuous streaming ({bw['bytes']} of "
           f"{bw['baseline_bytes']} bytes); SNN utilization {100 * fleet['utilization_mean']:.2f} % of the available "
           f"spikes; compute {100 * fleet['compute_saving_vs_ann']:.1f} % below a dense ANN.", ""]
    if run.scenario is not None:
        s = run.scenario.schedule
        desc = {"paper": f"paper: every step for {s.continuous_steps} steps, then every {s.period}",
                "periodic": f"periodic: every {s.period} steps",
                "event": f"event: send-on-delta {s.threshold:g}, heartbeat {s.max_silence} steps, "
                         f"telemetry every {s.period} steps"}[s.kind]
        out += [f"Schedule {desc}; twin sync {'on' if run.scenario.twin.sync else 'off'}.", ""]
    out += ["## Fleet", "", fleet_table(rep), "", "## Bandwidth", "", bandwidth_table(rep), "",
            "## Per-UAV", "", uav_table(rep), ""]
    paper = paper_table(rep)
    if paper is not None:
        from deploy.outputs.paper_tables import for_scenario

        t = for_scenario(rep["scenario"])
        assert t is not None
        note = "" if rep["steps"] * rep["uavs"][0]["neurons"] == t.available_spikes else (
            f" This run has {rep['steps']} steps, so its available spikes differ from the paper's "
            f"{t.available_spikes:,}.")
        out += ["## Paper comparison", "",
                f"Spikes per UAV against the paper's {t.name} (utilization = spikes / (neurons x steps)).{note}",
                "", paper, ""]
    out += ["## Compute", "",
            "Utilization, as the paper defines it, is spikes / (neurons x steps): the share of the available spikes "
            "used. `compute saving vs ANN` counts the arithmetic the SNN core actually performed against a dense "
            "recurrent ANN with the same matrices evaluated every step.", ""]
    ops = [[u["id"], u.get("snn_ops", "-")] for u in rep["uavs"]]
    if ops and ops[0][1] != "-":
        out += [md_table(["UAV", "SNN ops"], ops), ""]
    if timing is not None:
        out += ["### SNN time per step (measured)", "", timing_section(timing), ""]
    fl = faults(rep)
    if "chaos" in rep:
        out += ["## Chaos faults", ""]
        out += [md_table(["kind", "start s", "end s", "target"],
                         [[f.kind, f"{f.start_s:g}", f"{f.end_s:g}", f.target] for f in fl]) if fl
                else "No faults listed.", ""]
    if figures:
        out += ["## Figures", ""]
        out += [f"![{Path(f).stem}]({Path(f).name})" for f in figures]
        out.append("")
    out.append(f"Single-UAV figures show UAV {uav}.")
    return "\n".join(out) + "\n"
