"""What every run must satisfy, in any room: measured on a run's flight record and report.

`measure` evaluates each invariant of `INVARIANTS` on one run (an in-process sim's `SimResult`,
through the run report `common.records.build_report`), `failures` keeps the violated ones. Each
`Measure` has the worst value over the run, the limit, ``excess`` (how far past the limit, in the
invariant's unit: > 0 is a failure) and where it happened (UAV, step, pair, surface).

| invariant | worst value | limit |
| --- | --- | --- |
| ``separation`` | min pair distance after take-off (`common.safety`) | >= r_s |
| ``obstacle`` | min signed distance to an obstacle surface | >= 0, no obstacle event |
| ``wall`` | min signed distance to a wall | >= 0, no wall event |
| ``floor_ceiling`` | min distance to the floor (from lift-off) or the ceiling | no floor/ceiling event |
| ``cloud_u`` | max \\|u\\| of the cloud's law (every step, every UAV) | <= u_max |
| ``edge_u`` | max \\|dv/dt\\| the edge flew (from its velocity steps) | <= u_max |
| ``edge_v`` | max \\|v\\| of the edge | <= v_max |
| ``twin_v`` | max \\|v\\| of the cloud's twin | <= v_max |
| ``utilization`` | max spikes / (N steps) of a UAV | <= 3 % |
| ``tracking_rmse`` | max RMSE of \\|u - u_hat\\| after 1 s / the hold coder's | <= 1.5 |
| ``tracking_max`` | max of \\|u - u_hat\\| after 1 s / the hold coder's | <= 1.5 |
| ``formation`` | the report's formation error at the end (mean \\|p - c\\|) | <= 0.1 m |

The surface rows fail exactly when the run report (`common.safety`) lists an event of theirs,
so they say what a run's safety exit says (a UAV back on the floor after lift-off is a floor
event at distance 0).

``formation`` applies only to a deployment that ran long enough to arrive (``arrives``, from the
scenario generator) and whose targets (the CVT cells' generators) are all at least r_d apart, so
eq. 9 leaves them alone; elsewhere its `Measure` says ``applies=False`` and never fails. The
tracking ratios need steps after 1 s (a shorter run does not apply). ``GROUPS`` names the sets the
tests assert: ``safety``, ``envelope``, ``formation``, ``snn``.

Limits are compared with a relative tolerance of `REL_TOL` (a saturated |u| is u_max up to
rounding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from common import geometry
from common.records import SETTLE_S, build_report
from common.scenario import Scenario

REL_TOL = 1e-9
UTILIZATION_MAX = 0.03
TRACKING_RATIO_MAX = 1.5
FORMATION_ERROR_MAX_M = 0.1

INVARIANTS = ("separation", "obstacle", "wall", "floor_ceiling", "cloud_u", "edge_u", "edge_v", "twin_v",
              "utilization", "tracking_rmse", "tracking_max", "formation")
GROUPS = {
    "safety": ("separation", "obstacle", "wall", "floor_ceiling"),
    "envelope": ("cloud_u", "edge_u", "edge_v", "twin_v"),
    "formation": ("formation",),
    "snn": ("utilization", "tracking_rmse", "tracking_max"),
}
UNITS = {"separation": "m", "obstacle": "m", "wall": "m", "floor_ceiling": "m", "cloud_u": "m/s^2",
         "edge_u": "m/s^2", "edge_v": "m/s", "twin_v": "m/s", "utilization": "", "tracking_rmse": "x",
         "tracking_max": "x", "formation": "m"}


@dataclass(frozen=True)
class Measure:
    """One invariant on one run: its worst ``value``, the ``limit``, ``excess`` past it (> 0: failed)."""

    name: str
    value: float
    limit: float
    excess: float
    where: str = ""
    applies: bool = True
    violations: int = 0  # safety events the run report lists for it (a touch-down after lift-off is one)

    @property
    def ok(self) -> bool:
        return not self.applies or (self.excess <= REL_TOL * max(1.0, abs(self.limit)) and not self.violations)

    def line(self) -> str:
        unit = UNITS.get(self.name, "")
        return f"{self.name}: {self.value:.6g} {unit} (limit {self.limit:.6g}; {self.where})".replace("  ", " ")


def _at_most(name: str, value: float, limit: float, where: str, applies: bool = True) -> Measure:
    return Measure(name, float(value), float(limit), float(value - limit), where, applies)


def _at_least(name: str, value: float, limit: float, where: str, applies: bool = True, violations: int = 0
              ) -> Measure:
    return Measure(name, float(value), float(limit), float(limit - value), where, applies, violations)


def _argmax(x: np.ndarray) -> tuple[float, tuple[int, ...]]:
    """(max, index) of ``x`` ignoring NaN; (-inf, zeros) if all NaN."""
    if not np.isfinite(x).any():
        return -math.inf, (0,) * x.ndim
    flat = np.where(np.isnan(x), -np.inf, x)
    idx = np.unravel_index(int(np.argmax(flat)), x.shape)
    return float(flat[idx]), tuple(int(i) for i in idx)


def _norms(a: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a, axis=-1)


def _surfaces(scenario: Scenario, p: np.ndarray, fleet: dict[str, Any]) -> list[Measure]:
    """Obstacle, wall and floor/ceiling clearances of the edge positions ``p`` (T, n, 3), judged by
    the run report's safety events (`common.safety`: inside an obstacle, beyond a wall or the
    ceiling, below the floor or back on it after lift-off): the value is the smallest clearance
    (the floor's counted from lift-off, as the report does), ``violations`` the events."""
    T, n, _ = p.shape
    flat = p.reshape(-1, 3)
    ok = np.all(np.isfinite(flat), axis=1)
    faces = np.full((T * n, 6), np.inf)
    faces[ok] = geometry.face_distances(flat[ok], scenario.room)
    faces = faces.reshape(T, n, 6)
    events = fleet["violations"]

    def count(*kinds: str) -> tuple[int, str]:
        hits = [e for e in events if e["kind"] in kinds]
        first = (f"; first: UAV {hits[0]['uav']} {hits[0].get('face', hits[0]['kind'])} at {hits[0]['t_s']:.2f} s"
                 if hits else "")
        return len(hits), first

    def clearance(key: str) -> float:
        x = fleet.get(key)
        return math.inf if x is None else float(x)

    low, (k, i, f) = _argmax(-faces[:, :, :4])
    hits, first = count("wall")
    out = [_at_least("wall", -low, 0.0, f"UAV {i + 1}, {geometry.FACE_NAMES[f]}, step {k}{first}", violations=hits)]
    floor, ceiling = clearance("min_floor_clearance_m"), clearance("min_ceiling_clearance_m")
    hits, first = count("floor", "ceiling")
    which = "floor (from lift-off)" if floor <= ceiling else "ceiling"
    out.append(_at_least("floor_ceiling", min(floor, ceiling), 0.0, f"{which}{first}", violations=hits))
    if scenario.obstacles:
        obs = np.full((T * n, len(scenario.obstacles)), np.inf)
        obs[ok] = geometry.obstacle_distances(flat[ok], scenario.obstacles)
        low, (k, i, j) = _argmax(-obs.reshape(T, n, -1))
        hits, first = count("obstacle")
        ob = scenario.obstacles[j]
        out.append(_at_least("obstacle", -low, 0.0, f"UAV {i + 1}, obstacle {j} ({ob.shape}), step {k}{first}",
                             violations=hits))
    else:
        out.append(Measure("obstacle", math.inf, 0.0, -math.inf, "no obstacles", applies=False))
    return out


def _envelope(scenario: Scenario, record: Any) -> list[Measure]:
    c = scenario.control
    dt = record.dt
    out = []
    u, (k, i) = _argmax(_norms(record.u))
    out.append(_at_most("cloud_u", u, c.u_max, f"UAV {i + 1}, step {k}"))
    flown, (k, i) = _argmax(_norms(np.diff(record.edge_v, axis=0)) / dt)
    out.append(_at_most("edge_u", flown, c.u_max, f"UAV {i + 1}, step {k}"))
    for name, v in (("edge_v", record.edge_v), ("twin_v", record.twin_v)):
        speed, (k, i) = _argmax(_norms(v))
        out.append(_at_most(name, speed, c.v_max, f"UAV {i + 1}, step {k}"))
    return out


def _snn(report: dict[str, Any], steps: int, dt: float) -> list[Measure]:
    uavs = report["uavs"]
    util = max(uavs, key=lambda u: u["utilization"])
    out = [_at_most("utilization", util["utilization"], UTILIZATION_MAX, f"UAV {util['id']}")]
    settled = steps > int(round(SETTLE_S / dt))
    for name, err, floor in (("tracking_rmse", "tracking_rmse_settled", "floor_rmse_settled"),
                             ("tracking_max", "tracking_max_settled", "floor_max_settled")):
        ratios = [(_ratio(u[err], u[floor]), u) for u in uavs]
        worst, u = max(ratios, key=lambda x: x[0])
        out.append(_at_most(name, worst, TRACKING_RATIO_MAX,
                            f"UAV {u['id']}, {u[err]:.4g} vs floor {u[floor]:.4g}", applies=settled))
    return out


def _ratio(err: float, floor: float) -> float:
    """err / floor; a zero floor makes any error an infinite ratio (and no error a ratio of 1)."""
    if floor > 0:
        return err / floor
    return 1.0 if err <= 0 else math.inf


def cell_spacing(targets: np.ndarray) -> float:
    """The smallest distance between two formation targets (inf for one UAV)."""
    t = targets[np.all(np.isfinite(targets), axis=1)]
    if len(t) < 2:
        return math.inf
    d = _norms(t[:, None, :] - t[None, :, :])
    d[np.diag_indices(len(t))] = np.inf
    return float(d.min())


def _formation(scenario: Scenario, record: Any, report: dict[str, Any], arrives: bool) -> Measure:
    spacing = cell_spacing(record.targets[-1])
    applies = arrives and spacing >= scenario.control.r_d
    err = _norms(record.edge_p[-1] - record.targets[-1])
    i = int(np.nanargmax(err))
    why = f"worst UAV {i + 1} {err[i]:.3f} m; cells {spacing:.2f} m apart (r_d {scenario.control.r_d:g})"
    if not arrives:
        why += "; run too short to arrive"
    return _at_most("formation", report["fleet"]["formation_error_m"], FORMATION_ERROR_MAX_M, why, applies=applies)


def run_report(scenario: Scenario, result: Any) -> dict[str, Any]:
    """The run report (`common.records.build_report`) of an in-process sim's ``result``."""
    from deploy.launcher.sim import baseline_sizes

    ref_b, state_b = baseline_sizes(scenario)
    c = result.counters
    return build_report(scenario, result.record, mode="sim", wall_s=0.0, neurons=result.neurons,
                        weight_updates=result.weight_updates, snn_ops=result.snn_ops,
                        ann_ops_per_step=result.ann_ops_per_step, ref_msgs=c.ref_msgs, ref_bytes=c.ref_bytes,
                        state_msgs=c.state_msgs, state_bytes=c.state_bytes, baseline_ref_bytes=ref_b,
                        baseline_state_bytes=state_b)


def measure(scenario: Scenario, result: Any, *, arrives: bool = False,
            report: dict[str, Any] | None = None) -> dict[str, Measure]:
    """Every invariant of `INVARIANTS` on one run. ``result``: a `deploy.launcher.sim.SimResult` (its
    ``record``, counters and SNN totals); ``report``: its run report if already built."""
    record = result.record
    report = report or run_report(scenario, result)
    fleet = report["fleet"]
    sep = fleet["min_separation_after_takeoff_m"]
    sep = math.inf if sep is None else sep
    firsts = [e for e in fleet["violations"] if e["kind"] == "separation"]
    where = (f"UAVs {firsts[0]['uavs']} at {firsts[0]['t_s']:.2f} s" if firsts else
             f"take-off ended {fleet['takeoff_end_s']} s" if fleet["takeoff_end_s"] is not None
             else "take-off never ended")
    out = [_at_least("separation", sep, scenario.control.r_s, where, applies=fleet["takeoff_end_s"] is not None)]
    out += _surfaces(scenario, record.edge_p, fleet)
    out += _envelope(scenario, record)
    out += _snn(report, record.steps, record.dt)
    out.append(_formation(scenario, record, report, arrives))
    return {m.name: m for m in sorted(out, key=lambda m: INVARIANTS.index(m.name))}


def failures(measures: dict[str, Measure], names: tuple[str, ...] = INVARIANTS) -> list[Measure]:
    """The invariants among ``names`` that failed, each with its worst value."""
    return [m for n, m in measures.items() if n in names and not m.ok]


def run_generated(generated: Any) -> dict[str, Measure]:
    """Fly a `deploy.tools.scenario_gen.Generated` scenario in-process (`deploy.launcher.sim.run_sim`: the real
    cloud core, edge cores and SNNs, through the wire encoding) and measure it."""
    from deploy.launcher.sim import run_sim

    return measure(generated.scenario, run_sim(generated.scenario, sign=False), arrives=generated.arrives)
