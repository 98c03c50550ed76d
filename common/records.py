"""Flight records and the run report (`report.json`, DESIGN.md "Run report").

A `FlightRecord` holds per-step arrays of one run, whoever produced it (the in-process sim or the
fleet's recorder): twin and edge states, the cloud's ``u``, the SNN's ``u_hat``, spikes, which
references were sent, and the edge's mode. `build_report` turns a record plus bandwidth counters
into the stable report dictionary. Both are pure; saving is `save_record` / `write_report`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.files import write_atomic
from common.safety import envelope_peaks, safety_events
from common.scenario import Scenario

REPORT_SCHEMA = 1
SETTLE_S = 1.0  # "settled" metrics are taken after t = 1 s (the paper: errors converge before 1 s)
MODE_CODES = {"track": 0, "hold": 1, "failsafe": 2, "down": 3}


@dataclass
class FlightRecord:
    """Per-step arrays of one run. Index ``k`` of the state arrays is the state *before* step k
    (``k = 0 .. steps``); index ``k`` of the control arrays is what step k used."""

    n: int
    steps: int
    dt: float
    twin_p: np.ndarray = field(init=False)
    twin_v: np.ndarray = field(init=False)
    edge_p: np.ndarray = field(init=False)
    edge_v: np.ndarray = field(init=False)
    u: np.ndarray = field(init=False)
    u_hat: np.ndarray = field(init=False)
    targets: np.ndarray = field(init=False)
    spikes: np.ndarray = field(init=False)
    ref_sent: np.ndarray = field(init=False)
    mode: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        s, n = self.steps, self.n
        self.twin_p = np.full((s + 1, n, 3), np.nan)
        self.twin_v = np.full((s + 1, n, 3), np.nan)
        self.edge_p = np.full((s + 1, n, 3), np.nan)
        self.edge_v = np.full((s + 1, n, 3), np.nan)
        self.u = np.full((s, n, 3), np.nan)
        self.u_hat = np.full((s, n, 3), np.nan)
        self.targets = np.full((s, n, 3), np.nan)
        self.spikes = np.zeros((s, n), dtype=np.int32)
        self.ref_sent = np.zeros((s, n), dtype=bool)
        self.mode = np.zeros((s, n), dtype=np.int8)

    ARRAYS = ("twin_p", "twin_v", "edge_p", "edge_v", "u", "u_hat", "targets", "spikes", "ref_sent", "mode")


def save_record(record: FlightRecord, path: str | Path, raster: np.ndarray | None = None) -> None:
    """Write the record as a compressed ``.npz`` (``raster``: optional (k, 3) int rows step, uav, neuron)."""
    arrays = {name: getattr(record, name) for name in FlightRecord.ARRAYS}
    arrays["meta"] = np.array([record.n, record.steps], dtype=np.int64)
    arrays["dt"] = np.array(record.dt)
    if raster is not None:
        arrays["raster"] = raster.astype(np.int32)
    np.savez_compressed(path, **arrays)


def load_record(path: str | Path) -> tuple[FlightRecord, np.ndarray | None]:
    with np.load(path) as data:
        n, steps = (int(x) for x in data["meta"])
        record = FlightRecord(n=n, steps=steps, dt=float(data["dt"]))
        for name in FlightRecord.ARRAYS:
            setattr(record, name, data[name])
        raster = data["raster"] if "raster" in data.files else None
    return record, raster


# --------------------------------------------------------------------------- metrics


def hold_coder(u: np.ndarray, ref_sent: np.ndarray) -> np.ndarray:
    """The floor the schedule allows: a coder that jumps to each received ``u`` and holds it.
    Before the first reference it outputs zero. ``u`` (steps, n, 3), ``ref_sent`` (steps, n)."""
    steps = u.shape[0]
    idx = np.where(ref_sent, np.arange(steps)[:, None], -1)
    last = np.maximum.accumulate(idx, axis=0)  # (steps, n) index of the last sent step, -1 if none
    held = np.take_along_axis(u, np.maximum(last, 0)[:, :, None], axis=0)
    held[last < 0] = 0.0
    return held


def saturated_fraction(saturated_steps: int, dendrite_steps: int) -> float | None:
    """The fraction of an SNN's dendrite-steps with a saturated input (None before its first step)."""
    return saturated_steps / dendrite_steps if dendrite_steps else None


def _rms(x: np.ndarray, axis: int = 0) -> np.ndarray:
    return np.sqrt(np.mean(x * x, axis=axis)) if x.shape[axis] else np.zeros(x.shape[1 - axis])


def min_separation_series(p: np.ndarray) -> np.ndarray:
    """Per step, the smallest distance between any two UAVs (inf for a single UAV). ``p`` (T, n, 3)."""
    T, n, _ = p.shape
    out = np.full(T, np.inf)
    if n < 2:
        return out
    for k in range(T):
        pk = p[k]
        if not np.all(np.isfinite(pk)):
            pk = pk[np.all(np.isfinite(pk), axis=1)]
            if len(pk) < 2:
                continue
        d, _ = _kdtree(pk).query(pk, k=2)
        out[k] = float(d[:, 1].min())
    return out


def _kdtree(points: np.ndarray):  # noqa: ANN202 - scipy's cKDTree
    """A k-d tree of ``points``; scipy is imported here, not at module load (an edge process that
    imports this module for its mode codes would pay ~0.4 s of start-up for it)."""
    from scipy.spatial import cKDTree

    return cKDTree(points)


def _finite(x: float) -> float | None:
    """JSON has no inf/NaN: report them as null."""
    return float(x) if math.isfinite(x) else None


def build_report(
    scenario: Scenario,
    record: FlightRecord,
    *,
    mode: str,
    wall_s: float,
    neurons: list[int],
    weight_updates: list[int],
    snn_ops: list[int],
    ann_ops_per_step: list[int],
    ref_msgs: np.ndarray,
    ref_bytes: np.ndarray,
    state_msgs: np.ndarray,
    state_bytes: np.ndarray,
    baseline_ref_bytes: float,
    baseline_state_bytes: float,
    extra: dict[str, Any] | None = None,
    saturated_dendrites: Sequence[float | None] | None = None,
) -> dict[str, Any]:
    """The DESIGN.md report: per-UAV spikes, tracking, deviation, bandwidth; fleet safety and savings.

    ``baseline_*_bytes`` are the payload sizes of one reference and one single-step state message:
    the continuous-streaming baseline sends both every step for every UAV."""
    steps, n, dt = record.steps, record.n, record.dt
    settle = min(steps, int(round(SETTLE_S / dt)))
    err = np.linalg.norm(record.u - record.u_hat, axis=2)  # (steps, n)
    floor = np.linalg.norm(record.u - hold_coder(record.u, record.ref_sent), axis=2)
    dev = np.linalg.norm(record.edge_p - record.twin_p, axis=2)  # (steps+1, n)
    spikes = record.spikes.sum(axis=0)
    uavs = []
    for i in range(n):
        e_s, f_s = err[settle:, i], floor[settle:, i]
        uavs.append({
            "id": i + 1,
            "neurons": int(neurons[i]),
            "spikes": int(spikes[i]),
            # the paper's quantity: the SNN fires a neuron at most once per step (common/snn.py),
            # so the spike count is the number of distinct neuron-step firings
            "utilization": float(spikes[i] / (neurons[i] * steps)),
            "weight_updates": int(weight_updates[i]),
            "tracking_rmse": float(np.sqrt(np.nanmean(err[:, i] ** 2))),
            "tracking_rmse_settled": float(np.sqrt(np.nanmean(e_s**2))) if len(e_s) else 0.0,
            "tracking_max_settled": float(np.nanmax(e_s)) if len(e_s) else 0.0,
            "floor_rmse_settled": float(np.sqrt(np.nanmean(f_s**2))) if len(f_s) else 0.0,
            "floor_max_settled": float(np.nanmax(f_s)) if len(f_s) else 0.0,
            "deviation_max_m": float(np.nanmax(dev[:, i])),
            "deviation_final_m": float(dev[-1, i]),
            "ref_msgs": int(ref_msgs[i]),
            "ref_bytes": int(ref_bytes[i]),
            "state_msgs": int(state_msgs[i]),
            "state_bytes": int(state_bytes[i]),
            "snn_ops": int(snn_ops[i]),
            # the fraction of dendrite-steps with |M^T r + theta| > 3 (tanh saturated; common/snn.py)
            "saturated_dendrite_fraction": saturated_dendrites[i] if saturated_dendrites else None,
        })
    sep = min_separation_series(record.edge_p)
    safety = safety_events(scenario, record.edge_p, dt, sep)
    peaks = envelope_peaks(record.u, record.edge_v, dt)
    final_targets = record.targets[-1] + 0.0
    formation_error = float(np.nanmean(np.linalg.norm(record.edge_p[-1] - final_targets, axis=1)))
    total_msgs = int(ref_msgs.sum() + state_msgs.sum())
    total_bytes = int(ref_bytes.sum() + state_bytes.sum())
    base_msgs = 2 * n * steps
    base_bytes = float(n * steps * (baseline_ref_bytes + baseline_state_bytes))
    ann_total = float(sum(ann_ops_per_step) * steps)
    report: dict[str, Any] = {
        "schema": REPORT_SCHEMA,
        "scenario": scenario.name,
        "mode": mode,
        "seed": scenario.seed,
        "dt": dt,
        "steps": steps,
        "n_uavs": n,
        "wall_s": float(wall_s),
        "uavs": uavs,
        "fleet": {
            "min_separation_m": _finite(float(sep.min())),
            "safety_violations": safety["safety_violations"],  # pairs below r_s after take-off
            "min_obstacle_clearance_m": _finite(safety["min_obstacle_clearance_m"]),
            "min_separation_after_takeoff_m": _finite(safety["min_separation_after_takeoff_m"]),
            "takeoff_end_s": safety["takeoff_end_s"],
            "pad_pairs_below_r_s": safety["pad_pairs_below_r_s"],
            "min_wall_clearance_m": _finite(safety["min_wall_clearance_m"]),
            "min_floor_clearance_m": _finite(safety["min_floor_clearance_m"]),
            "min_ceiling_clearance_m": _finite(safety["min_ceiling_clearance_m"]),
            "surface_violations": safety["surface_violations"],  # UAV/surface pairs: obstacle, wall, floor, ceiling
            "violations": safety["violations"],
            "u_max": scenario.control.u_max,
            "v_max": scenario.control.v_max,
            **peaks,
            "formation_error_m": formation_error,
            "utilization_mean": float(np.mean([u["utilization"] for u in uavs])),
            "compute_saving_vs_ann": float(1.0 - sum(snn_ops) / ann_total) if ann_total else 0.0,
            "bandwidth": {
                "msgs": total_msgs,
                "bytes": total_bytes,
                "baseline_msgs": base_msgs,
                "baseline_bytes": int(base_bytes),
                "saving": float(1.0 - total_bytes / base_bytes) if base_bytes else 0.0,
                "ref_msgs": int(ref_msgs.sum()),
                "ref_bytes": int(ref_bytes.sum()),
                "state_msgs": int(state_msgs.sum()),
                "state_bytes": int(state_bytes.sum()),
                "ref_saving": float(1.0 - ref_bytes.sum() / (n * steps * baseline_ref_bytes))
                if baseline_ref_bytes else 0.0,
            },
        },
    }
    if extra:
        report.update(extra)
    return report


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinite float replaced by None (JSON has neither); a metric of
    data that is missing (a UAV that was down the whole run) is reported as null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write JSON so a reader never sees a torn file (temp file + fsync + rename); NaN/inf -> null."""
    path = Path(path)
    data = json_safe(data)
    write_atomic(path, lambda fh: json.dump(data, fh, indent=2, allow_nan=False), binary=False)
