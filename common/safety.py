"""Safety events of a run, from its flight record: pure, used by the run report.

What counts (DESIGN.md "Safe anywhere"), on the edge positions (where the UAVs really are):

- **take-off**: pads closer than r_s are allowed; take-off ends at the first step at which every
  pair of UAVs is at least r_s apart (step 0 when the pads already are). Pairs below r_s before
  it are reported as ``pad_pairs_below_r_s``, not as violations;
- **separation**: a pair closer than r_s after take-off;
- **obstacle**: a UAV inside an obstacle (signed surface distance < 0);
- **wall / ceiling**: a UAV outside the room's face;
- **floor**: a UAV below the floor, or back on it after it had lifted off (climbed r_s above it):
  the plant stops a UAV on the floor (`common.envelope.ground`), so touching it is the crash.
  The floor clearance is measured from each UAV's lift-off on.

Each violation is one event per pair (or UAV and surface) and contiguous interval: its start
time, who, and the smallest distance in the interval.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common import geometry
from common.scenario import Scenario


def _pairs_below(p: np.ndarray, r: float) -> np.ndarray:
    """(m, 2) index pairs i < j of the finite rows of ``p`` (n, 3) closer than ``r``."""
    from scipy.spatial import cKDTree  # not at import: an edge that imports records stays light

    ok = np.flatnonzero(np.all(np.isfinite(p), axis=1))
    if ok.size < 2:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = cKDTree(p[ok]).query_pairs(r, output_type="ndarray")
    return ok[pairs] if pairs.size else np.zeros((0, 2), dtype=np.int64)


def takeoff_end(separation: np.ndarray, r_s: float) -> int:
    """The first step with every pair at least ``r_s`` apart, from the per-step minimum
    ``separation`` (T,) (T if never)."""
    clear = np.flatnonzero(separation >= r_s)
    return int(clear[0]) if clear.size else len(separation)


def _intervals(hits: dict[tuple, list[tuple[int, float]]], dt: float, kind: str, who) -> list[dict[str, Any]]:
    events = []
    for key, seq in hits.items():
        start, prev, low = seq[0][0], seq[0][0], seq[0][1]
        for k, d in seq[1:] + [(None, math.inf)]:
            if k is not None and k == prev + 1:
                prev, low = k, min(low, d)
                continue
            events.append({"kind": kind, "t_s": round(start * dt, 6), "until_s": round((prev + 1) * dt, 6),
                           **who(key), "distance_m": float(low)})
            if k is not None:
                start, prev, low = k, k, d
    return events


def safety_events(scenario: Scenario, p: np.ndarray, dt: float, separation: np.ndarray) -> dict[str, Any]:
    """Take-off, clearances and every violation of the edge positions ``p`` (T, n, 3), given the
    per-step minimum pair distance ``separation`` (T,) (`common.records.min_separation_series`)."""
    r_s = scenario.control.r_s
    T = p.shape[0]
    end = takeoff_end(separation, r_s)
    close = np.flatnonzero(separation < r_s)
    pad_pairs = {tuple(map(int, x)) for k in close[close < end] for x in _pairs_below(p[k], r_s)}
    sep_hits: dict[tuple, list[tuple[int, float]]] = {}
    for k in close[close >= end]:
        k = int(k)
        for i, j in _pairs_below(p[k], r_s):
            sep_hits.setdefault((int(i), int(j)), []).append((k, float(np.linalg.norm(p[k, j] - p[k, i]))))
    flat = p.reshape(-1, 3)
    ok = np.all(np.isfinite(flat), axis=1)
    n = p.shape[1]
    faces = np.full((T * n, 6), np.inf)
    faces[ok] = geometry.face_distances(flat[ok], scenario.room)
    faces = faces.reshape(T, n, 6)
    floor = faces[:, :, 4].copy()
    airborne = np.maximum.accumulate(np.nan_to_num(floor, nan=-np.inf) >= r_s, axis=0)
    touched = airborne & (floor <= 0.0)
    faces[:, :, 4] = np.where(airborne | (floor < 0.0), floor, np.inf)
    obs = np.full((T * n, len(scenario.obstacles)), np.inf)
    if scenario.obstacles:
        obs[ok] = geometry.obstacle_distances(flat[ok], scenario.obstacles)
    obs = obs.reshape(T, n, -1)
    surface_hits: dict[tuple, list[tuple[int, float]]] = {}
    outside = faces < 0.0
    outside[:, :, 4] |= touched
    for k, i, f in zip(*np.nonzero(outside), strict=True):
        surface_hits.setdefault(("face", int(i), int(f)), []).append((int(k), float(faces[k, i, f])))
    for k, i, o in zip(*np.nonzero(obs < 0.0), strict=True):
        surface_hits.setdefault(("obstacle", int(i), int(o)), []).append((int(k), float(obs[k, i, o])))
    events = _intervals(sep_hits, dt, "separation", lambda key: {"uavs": [key[0] + 1, key[1] + 1]})
    for key, seq in surface_hits.items():
        kind = geometry.FACE_NAMES[key[2]].split()[0] if key[0] == "face" else "obstacle"
        what = ({"face": geometry.FACE_NAMES[key[2]]} if key[0] == "face" else {"obstacle": key[2]})
        events += _intervals({key: sorted(seq)}, dt, kind, lambda k, w=what: {"uav": k[1] + 1, **w})
    events.sort(key=lambda e: (e["t_s"], e["kind"]))
    sep_after = float(np.min(separation[end:])) if end < T else math.inf
    return {
        "takeoff_end_s": end * dt if end < T else None,
        "pad_pairs_below_r_s": len(pad_pairs),
        "min_separation_after_takeoff_m": sep_after,
        "min_obstacle_clearance_m": float(np.min(obs)) if scenario.obstacles else math.inf,
        "min_wall_clearance_m": float(np.min(faces[:, :, :4])),
        "min_floor_clearance_m": float(np.min(faces[:, :, 4])),
        "min_ceiling_clearance_m": float(np.min(faces[:, :, 5])),
        "violations": events,
        "safety_violations": len(sep_hits),
        "surface_violations": len(surface_hits),
    }


def envelope_peaks(u: np.ndarray, edge_v: np.ndarray, dt: float) -> dict[str, float]:
    """Max |u| of the cloud's references, and the edge's max flown acceleration (from its velocity
    steps) and speed, over the run (NaN rows skipped)."""
    un = np.linalg.norm(u, axis=-1)
    dv = np.linalg.norm(np.diff(edge_v, axis=0), axis=-1) / dt
    vn = np.linalg.norm(edge_v, axis=-1)
    return {"max_u_cloud": float(np.nanmax(un)) if np.isfinite(un).any() else 0.0,
            "max_u_edge": float(np.nanmax(dv)) if np.isfinite(dv).any() else 0.0,
            "max_speed": float(np.nanmax(vn)) if np.isfinite(vn).any() else 0.0}
