"""Chaos experiments (in the manner of Chaos Toolkit): a declaration, not a script. Pure.

An experiment file (TOML)::

    name = "partition-one"
    title = "UAV 3 cut off for 5 s"
    scenario = "flock6"          # or scenario_file = "path.toml"
    steps = 2500                 # optional: only the first N steps
    units = "seconds"            # of every time below ("steps" also works)

    [hypothesis]                 # the steady state that must hold
    min_separation_m = "r_s"     # a number, or "r_s" (the scenario's safety radius); whole run
    max_deviation_m = 0.05       # |p_edge - p_twin|, outside faults and their recovery
    max_tracking_error = 1.0     # rolling RMS |u - u_hat| (m/s^2) over window_s, same periods
    max_recovery_s = 3.0         # after every heal
    alive_at_end = true          # every process alive at the end, unless killed on purpose
    settle_s = 1.0               # ignore the take-off transient
    window_s = 0.5
    hold_s = 1.0                 # "recovered" = back within the bounds for hold_s

    [method]
    seed = 7                     # the chaos seed
    [[method.faults]]            # link faults: a chaos.plan fault table each
    kind = "partition"
    uav = 3
    start = 12.0
    duration = 5.0
    [[method.processes]]         # process faults
    at = 20.0
    action = "kill"              # kill | pause | resume | restart
    target = "cloud"             # cloud | router | edge:<id>

    [sweep]                      # optional: run the experiment once per value
    fault = "f0"                 # a fault id (default: the first fault)
    param = "rate"
    values = [0.0, 0.1, 0.2]

Recovery time (after each heal: a link fault's window end, a process restart or resume): the
time from the heal until the twin-edge deviation and the tracking error are back within the
hypothesis bounds and stay there for ``hold_s`` (or until the next fault, or the end of the run).
`evaluate` checks the hypothesis on a run's report and `FlightRecord` and gives the verdict.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from chaos.faults import KINDS, ChaosError
from chaos.plan import ChaosPlan, Reader
from common.records import FlightRecord

__all__ = ["ACTIONS", "Check", "Disturbance", "Experiment", "Heal", "Hypothesis", "ProcessFault", "Sweep",
           "Verdict", "builtin_names", "builtin_path", "chaos_section", "disturbances", "evaluate",
           "load_experiment", "loads_experiment", "merge_disturbances", "metric_series",
           "recovery_times", "resolve_experiment"]

ACTIONS = ("kill", "pause", "resume", "restart")
_TARGET_RE = re.compile(r"^(cloud|router|edge:[1-9][0-9]{0,6})$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
EXPERIMENTS_DIR = Path(__file__).with_name("experiments")


# --------------------------------------------------------------------------- process faults


@dataclass(frozen=True)
class ProcessFault:
    """A process fault of the fleet launcher: at lockstep ``step``, ``action`` the process ``target``
    (``"cloud"``, ``"router"`` or ``"edge:<id>"``). ``restart`` = kill and start again at once."""

    step: int
    action: Literal["kill", "pause", "resume", "restart"]
    target: str

    def __post_init__(self) -> None:
        if isinstance(self.step, bool) or not isinstance(self.step, int) or self.step < 0:
            raise ChaosError(f"must be a step >= 0 (got {self.step!r})", "step")
        if self.action not in ACTIONS:
            raise ChaosError(f"must be one of {', '.join(ACTIONS)} (got {self.action!r})", "action")
        if not isinstance(self.target, str) or not _TARGET_RE.match(self.target):
            raise ChaosError(f"must be cloud, router or edge:<id> (got {self.target!r})", "target")

    @property
    def uav(self) -> int | None:
        """The UAV id of an ``edge:<id>`` target."""
        return int(self.target.split(":")[1]) if self.target.startswith("edge:") else None

    @property
    def process_name(self) -> str:
        """The launcher's process name (``cloud``, ``router``, ``edge3``)."""
        return f"edge{self.uav}" if self.uav is not None else self.target


# --------------------------------------------------------------------------- the experiment model


@dataclass(frozen=True)
class Hypothesis:
    """The steady state an experiment expects to hold (None: not checked)."""

    min_separation_m: float | str | None = "r_s"
    max_deviation_m: float | None = None
    max_tracking_error: float | None = None
    max_recovery_s: float | None = None
    alive_at_end: bool = True
    # |u| of every reference and every flown edge acceleration within this (m/s^2; "u_max": the
    # scenario's envelope); and at most this many safety violations (report.json fleet.violations)
    max_u: float | str | None = "u_max"
    max_violations: int | None = 0
    settle_s: float = 1.0
    window_s: float = 0.5
    hold_s: float = 1.0


@dataclass(frozen=True)
class Sweep:
    fault: str
    param: str
    values: tuple[float, ...]


@dataclass(frozen=True)
class TimedProcessFault:
    """A process fault as written in the file: ``at`` in the experiment's units."""

    at: float
    action: str
    target: str


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str = ""
    description: str = ""
    scenario: str | None = None
    scenario_file: str | None = None
    steps: int | None = None
    units: str = "seconds"
    plan: ChaosPlan = field(default_factory=ChaosPlan)
    processes: tuple[TimedProcessFault, ...] = ()
    hypothesis: Hypothesis = field(default_factory=Hypothesis)
    sweep: Sweep | None = None
    source: str = ""
    point: tuple[str, float] | None = None  # (param, value) of one sweep point

    def points(self) -> list[Experiment]:
        """The runs this experiment stands for: itself, or one per sweep value (``name@value``)."""
        if self.sweep is None:
            return [self]
        out = []
        for v in self.sweep.values:
            faults = tuple(
                replace(f, model=type(f.model)(**{**_model_args(f.model), self.sweep.param: v}))
                if f.id == self.sweep.fault else f for f in self.plan.faults)
            out.append(replace(self, name=f"{self.name}@{v:g}", plan=self.plan.with_faults(faults), sweep=None,
                               point=(self.sweep.param, float(v))))
        return out


def _model_args(model: Any) -> dict[str, Any]:
    return {p: getattr(model, p) for p in model.PARAMS}


def resolve_experiment(exp: Experiment, dt: float, steps: int) -> tuple[ChaosPlan, list[ProcessFault]]:
    """The experiment's chaos plan in steps and its process faults at steps, for a run of ``steps``
    steps of ``dt``. A process fault past the end of the run is an error."""
    plan = exp.plan.in_units("steps", dt)
    pfs = []
    for i, p in enumerate(exp.processes):
        step = int(math.floor(p.at / dt + 0.5)) if exp.units == "seconds" else int(p.at)
        if step >= steps:
            raise ChaosError(f"at {p.at:g} {exp.units} is past the end of the run ({steps} steps)",
                             f"method.processes[{i}].at")
        pfs.append(ProcessFault(step, p.action, p.target))  # type: ignore[arg-type]
    return plan, sorted(pfs, key=lambda f: f.step)


# --------------------------------------------------------------------------- loading


def loads_experiment(text: str, source: str = "experiment") -> Experiment:
    """Parse an experiment file; errors are `ChaosError` naming ``source: field``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ChaosError(f"not valid TOML ({e})", source) from None
    try:
        return _build(Reader(data, ""), source)
    except ChaosError as e:
        raise ChaosError(e.reason, f"{source}: {e.field}" if e.field else source) from None


def load_experiment(path_or_name: str | Path) -> Experiment:
    """Load an experiment file, or a built-in one by name (``chaos/experiments/<name>.toml``)."""
    path = Path(path_or_name)
    if not path.exists() and _NAME_RE.match(str(path_or_name)):
        builtin = builtin_path(str(path_or_name))
        if builtin is None:
            raise ChaosError(f"no such file or built-in experiment (built-ins: {', '.join(builtin_names())})",
                             str(path_or_name))
        path = builtin
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ChaosError(f"cannot read ({e.strerror})", str(path)) from None
    return loads_experiment(text, str(path))


def builtin_names() -> list[str]:
    return sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.toml"))


def builtin_path(name: str) -> Path | None:
    p = EXPERIMENTS_DIR / f"{name}.toml"
    return p if p.is_file() else None


def _build(r: Reader, source: str) -> Experiment:
    name = r.string("name", Path(source).stem if source else "experiment")
    if not _NAME_RE.match(name):
        raise ChaosError(f"must be 1-64 letters, digits, '-' or '_' (got {name!r})", "name")
    title = r.string("title", "")
    description = r.string("description", "")
    scenario = r.string("scenario", None)
    scenario_file = r.string("scenario_file", None)
    if scenario and scenario_file:
        raise ChaosError("give scenario or scenario_file, not both", "scenario_file")
    steps = r.integer("steps", None, ge=1)
    units = r.string("units", "seconds", choices=("seconds", "steps"))

    h = r.sub("hypothesis")
    sep = h.raw("min_separation_m", "r_s")
    if sep != "r_s" and sep is not False:
        sep = h.number("min_separation_m", ge=0)
    elif sep is False:
        sep = None
    hyp = Hypothesis(
        min_separation_m=sep,
        max_deviation_m=h.number("max_deviation_m", None, ge=0),
        max_tracking_error=h.number("max_tracking_error", None, ge=0),
        max_recovery_s=h.number("max_recovery_s", None, ge=0),
        alive_at_end=h.boolean("alive_at_end", True),
        max_u=_max_u(h),
        max_violations=_max_violations(h),
        settle_s=h.number("settle_s", 1.0, ge=0),
        window_s=h.number("window_s", 0.5, gt=0),
        hold_s=h.number("hold_s", 1.0, ge=0),
    )
    h.done()

    m = r.sub("method")
    plan = ChaosPlan.from_reader(m, units_default=units, seed=m.integer("seed", 0, ge=0))
    if m.has("units") and plan.units != units:
        raise ChaosError(f"must match the experiment's units ({units!r})", m.name("units"))
    processes = []
    for t in m.tables("processes"):
        at = t.number("at", ge=0)
        action = t.string("action", choices=ACTIONS)
        target = t.string("target")
        if not _TARGET_RE.match(target):
            raise ChaosError(f"must be cloud, router or edge:<id> (got {target!r})", t.name("target"))
        t.done()
        processes.append(TimedProcessFault(at, action, target))
    _check_process_sequence(processes, m.name("processes"))
    m.done()

    sweep = None
    if r.has("sweep"):
        s = r.sub("sweep")
        if not plan.faults:
            raise ChaosError("a sweep needs a fault in [[method.faults]]", s.path)
        fid = s.string("fault", plan.faults[0].id)
        spec = next((f for f in plan.faults if f.id == fid), None)
        if spec is None:
            raise ChaosError(f"no fault with id {fid!r} (ids: {', '.join(f.id for f in plan.faults)})",
                             s.name("fault"))
        param = s.string("param")
        if param not in spec.model.PARAMS:
            raise ChaosError(f"a {spec.model.kind} fault has no parameter {param!r} "
                             f"(it has {', '.join(spec.model.PARAMS) or 'none'})", s.name("param"))
        values = s.raw("values")
        if not isinstance(values, list) or not values:
            raise ChaosError("must be a non-empty list of numbers", s.name("values"))
        for i, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ChaosError(f"must be a number (got {v!r})", f"{s.name('values')}[{i}]")
            try:
                KINDS[spec.model.kind](**{**_model_args(spec.model), param: v})
            except ChaosError as e:
                raise ChaosError(e.reason, f"{s.name('values')}[{i}]") from None
        s.done()
        sweep = Sweep(fid, param, tuple(float(v) for v in values))
    r.done()
    return Experiment(name=name, title=title, description=description, scenario=scenario,
                      scenario_file=scenario_file, steps=steps, units=units, plan=plan, processes=tuple(processes),
                      hypothesis=hyp, sweep=sweep, source=source)


def _max_u(h: Any) -> float | str | None:
    """``max_u``: "u_max" (default), a number >= 0, or false (not checked)."""
    raw = h.raw("max_u", "u_max")
    if raw is False:
        return None
    return "u_max" if raw == "u_max" else h.number("max_u", ge=0)


def _max_violations(h: Any) -> int | None:
    """``max_violations``: a whole number >= 0 (default 0), or false (not checked)."""
    return None if h.raw("max_violations", 0) is False else h.integer("max_violations", 0, ge=0)


def _check_process_sequence(processes: list[TimedProcessFault], where: str) -> None:
    """Per target, actions must make sense in time order: resume after pause, no double kill."""
    state: dict[str, str] = {}
    order = sorted(enumerate(processes), key=lambda ip: ip[1].at)
    for i, p in order:
        s = state.get(p.target, "up")
        ok = {"kill": s in ("up", "paused"), "pause": s == "up", "resume": s == "paused",
              "restart": True}[p.action]
        if not ok:
            raise ChaosError(f"cannot {p.action} {p.target} while it is {s}", f"{where}[{i}].action")
        state[p.target] = {"kill": "killed", "pause": "paused", "resume": "up", "restart": "up"}[p.action]


# --------------------------------------------------------------------------- disturbances and recovery


@dataclass(frozen=True)
class Disturbance:
    """A period ``[start, end)`` (steps) during which the fleet is disturbed; ``end`` None: never heals."""

    start: int
    end: int | None
    cause: str


@dataclass(frozen=True)
class Heal:
    step: int
    cause: str
    recovery_steps: int | None  # None: never back within the bounds


def disturbances(plan: ChaosPlan, process_faults: Sequence[ProcessFault], steps: int) -> list[Disturbance]:
    """The disturbed periods of a run: each link fault's window (a plan in steps) and each process
    outage (kill -> restart, pause -> resume, restart alone: a zero-length outage at its step)."""
    if plan.units != "steps":
        raise ChaosError("needs a plan in steps (ChaosPlan.in_units)", "units")
    out = []
    for f in plan.faults:
        start = int(f.window.start)
        if start >= steps:
            continue
        end = None if f.window.end is None or f.window.end >= steps else int(f.window.end)
        out.append(Disturbance(start, end, f"{f.model.kind} {f.id}"))
    down: dict[str, ProcessFault] = {}
    for p in sorted(process_faults, key=lambda p: p.step):
        if p.action in ("kill", "pause"):
            down.setdefault(p.target, p)
        elif p.action in ("resume", "restart"):
            began = down.pop(p.target, None)
            start = began.step if began else p.step
            what = f"{began.action}+{p.action}" if began else p.action
            out.append(Disturbance(start, p.step, f"{what} {p.target}"))
    for target, p in down.items():
        if p.target == "router" or p.target == "cloud" or p.action == "pause":
            out.append(Disturbance(p.step, None, f"{p.action} {target}"))
    return sorted(out, key=lambda d: (d.start, d.cause))


def merge_disturbances(dist: Sequence[Disturbance]) -> list[Disturbance]:
    """Overlapping disturbances as one (the fleet heals when the last of them ends)."""
    out: list[Disturbance] = []
    for d in sorted(dist, key=lambda d: d.start):
        last = out[-1] if out else None
        if last is not None and (last.end is None or d.start <= last.end):
            end = None if last.end is None or d.end is None else max(last.end, d.end)
            out[-1] = Disturbance(last.start, end, f"{last.cause} + {d.cause}")
        else:
            out.append(d)
    return out


def _killed_uavs(process_faults: Sequence[ProcessFault]) -> dict[int, int]:
    """UAV -> step of an edge kill that is never followed by a restart (its data is excluded after)."""
    out: dict[int, int] = {}
    for p in sorted(process_faults, key=lambda p: p.step):
        if p.uav is None:
            continue
        if p.action == "kill":
            out[p.uav] = p.step
        elif p.action == "restart":
            out.pop(p.uav, None)
    return out


def metric_series(record: FlightRecord, window_s: float,
                  excluded: Mapping[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per step, over the UAVs: max twin-edge deviation (m) and max rolling RMS of |u - u_hat|
    over ``window_s`` (NaN where no data). ``excluded`` maps UAV ids to the step from which they
    are left out (killed edges)."""
    dev = np.linalg.norm(record.edge_p - record.twin_p, axis=2)[: record.steps]  # (steps, n)
    err = np.linalg.norm(record.u - record.u_hat, axis=2)  # (steps, n)
    for uav, step in (excluded or {}).items():
        if 1 <= uav <= record.n:
            dev[step:, uav - 1] = np.nan
            err[step:, uav - 1] = np.nan
    w = max(1, int(round(window_s / record.dt)))
    e2 = np.where(np.isfinite(err), err * err, 0.0)
    cnt = np.isfinite(err).astype(float)
    c2 = np.vstack([np.zeros((1, record.n)), np.cumsum(e2, axis=0)])
    cc = np.vstack([np.zeros((1, record.n)), np.cumsum(cnt, axis=0)])
    k = np.arange(record.steps)
    lo = np.maximum(0, k + 1 - w)
    num, den = c2[k + 1] - c2[lo], cc[k + 1] - cc[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        roll = np.sqrt(np.where(den > 0, num / np.maximum(den, 1), np.nan))
    return _nanmax_rows(dev), _nanmax_rows(roll)


def _nanmax_rows(x: np.ndarray) -> np.ndarray:
    finite = np.isfinite(x)
    out = np.where(finite, x, -np.inf).max(axis=1)
    return np.where(finite.any(axis=1), out, np.nan)


def _within(dev: np.ndarray, trk: np.ndarray, h: Hypothesis) -> np.ndarray:
    ok = np.ones(len(dev), dtype=bool)
    if h.max_deviation_m is not None:
        ok &= ~(dev > h.max_deviation_m)  # NaN (no data) counts as within
    if h.max_tracking_error is not None:
        ok &= ~(trk > h.max_tracking_error)
    return ok


def recovery_times(dev: np.ndarray, trk: np.ndarray, dist: Sequence[Disturbance], h: Hypothesis,
                   dt: float) -> list[Heal]:
    """For each disturbance that heals: the steps from its heal until deviation and tracking error
    are within the bounds and stay so for ``hold_s`` (or until the next disturbance or the end)."""
    steps = len(dev)
    ok = _within(dev, trk, h)
    hold = max(1, int(round(h.hold_s / dt)))
    bad_idx = np.flatnonzero(~ok)
    heals = []
    for d in dist:
        if d.end is None:
            continue
        h0 = d.end
        later = [x.start for x in dist if x.start > h0]
        stop = min(later) if later else steps
        found = None
        k = h0
        while k < max(stop, h0 + 1) and k < steps:
            nxt = bad_idx[np.searchsorted(bad_idx, k):]
            first_bad = int(nxt[0]) if len(nxt) else steps
            if first_bad >= min(k + hold, stop, steps):
                found = k - h0
                break
            k = first_bad + 1
        heals.append(Heal(h0, d.cause, found))
    return heals


# --------------------------------------------------------------------------- verdict


@dataclass(frozen=True)
class Check:
    name: str
    bound: Any
    value: Any
    ok: bool
    detail: str = ""


@dataclass(frozen=True)
class Verdict:
    checks: tuple[Check, ...]
    heals: tuple[Heal, ...]
    dt: float

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def word(self) -> str:
        return "held" if self.ok else "deviated"

    def as_dict(self) -> dict[str, Any]:
        return {
            "verdict": self.word,
            "ok": self.ok,
            "checks": [{"name": c.name, "bound": c.bound, "value": c.value, "ok": c.ok, "detail": c.detail}
                       for c in self.checks],
            "recovery": [{"heal_step": h.step, "heal_s": h.step * self.dt, "cause": h.cause,
                          "recovery_s": None if h.recovery_steps is None else h.recovery_steps * self.dt}
                         for h in self.heals],
        }


def _steady_mask(steps: int, dist: Sequence[Disturbance], heals: Sequence[Heal], settle: int) -> np.ndarray:
    mask = np.zeros(steps, dtype=bool)
    mask[min(settle, steps):] = True
    rec = {(h.step, h.cause): h.recovery_steps for h in heals}
    for d in dist:
        if d.end is None:
            mask[d.start:] = False
            continue
        r = rec.get((d.end, d.cause))
        mask[d.start: steps if r is None else d.end + r] = False
    return mask


def evaluate(hypothesis: Hypothesis, report: Mapping[str, Any], record: FlightRecord, *, r_s: float,
             plan: ChaosPlan, process_faults: Sequence[ProcessFault] = (),
             alive: Mapping[str, bool] | None = None, expected: Sequence[str] = ()) -> Verdict:
    """Check ``hypothesis`` on one run. ``plan`` in steps; ``alive``: process name -> alive at the end
    (None: unknown, the check is reported but does not fail); ``expected``: every process name of the
    fleet (default: the keys of ``alive``)."""
    h, dt, steps = hypothesis, record.dt, record.steps
    dist = merge_disturbances(disturbances(plan, process_faults, steps))
    killed = _killed_uavs(process_faults)
    dev, trk = metric_series(record, h.window_s, killed)
    heals = recovery_times(dev, trk, dist, h, dt)
    checks: list[Check] = []

    if h.min_separation_m is not None:
        bound = r_s if h.min_separation_m == "r_s" else float(h.min_separation_m)
        fleet = report.get("fleet", {})
        sep = fleet.get("min_separation_after_takeoff_m", fleet.get("min_separation_m"))
        checks.append(Check("min_separation_m", bound, sep, sep is None or sep >= bound,
                            "after take-off" + (" (r_s)" if h.min_separation_m == "r_s" else "")))
    fleet = report.get("fleet", {})
    if h.max_u is not None:
        bound = fleet.get("u_max") if h.max_u == "u_max" else float(h.max_u)
        worst = max(float(fleet.get("max_u_cloud", 0.0)), float(fleet.get("max_u_edge", 0.0)))
        ok = bound is None or bound <= 0 or worst <= bound * (1 + 1e-9)
        checks.append(Check("max_u", bound, worst, ok, "cloud references and edge accelerations, whole run"
                            + (" (u_max)" if h.max_u == "u_max" else "")))
    if h.max_violations is not None:
        listed = fleet.get("violations") or []
        kinds = sorted({v.get("kind", "?") for v in listed})
        checks.append(Check("max_violations", h.max_violations, len(listed), len(listed) <= h.max_violations,
                            ", ".join(kinds) if kinds else "none"))
    steady = _steady_mask(steps, dist, heals, int(round(h.settle_s / dt)))
    for name, bound, series in (("max_deviation_m", h.max_deviation_m, dev),
                                ("max_tracking_error", h.max_tracking_error, trk)):
        if bound is None:
            continue
        vals = series[steady & np.isfinite(series)]
        value = float(vals.max()) if len(vals) else None
        checks.append(Check(name, bound, value, value is None or value <= bound,
                            f"steady state: {int(steady.sum())} of {steps} steps (outside faults and recovery)"))
    if h.max_recovery_s is not None:
        times = [None if x.recovery_steps is None else x.recovery_steps * dt for x in heals]
        never = [x.cause for x in heals if x.recovery_steps is None]
        worst = None if never or not times else max(t for t in times if t is not None)
        ok = not never and (worst is None or worst <= h.max_recovery_s)
        detail = f"{len(heals)} heal(s)" + (f"; never recovered after {', '.join(never)}" if never else "")
        checks.append(Check("max_recovery_s", h.max_recovery_s, worst, ok, detail))
    if h.alive_at_end:
        on_purpose = _killed_on_purpose(process_faults)
        names = list(expected) or list(alive or {})
        if alive is None:
            checks.append(Check("alive_at_end", True, None, True, "unknown: the launcher did not report liveness"))
        else:
            dead = sorted(n for n in names if n not in on_purpose and not alive.get(n, False))
            checks.append(Check("alive_at_end", True, not dead, not dead,
                                (f"dead: {', '.join(dead)}" if dead else "every process alive")
                                + (f"; killed on purpose: {', '.join(sorted(on_purpose))}" if on_purpose else "")))
    return Verdict(tuple(checks), tuple(heals), dt)


def _killed_on_purpose(process_faults: Sequence[ProcessFault]) -> set[str]:
    state: dict[str, bool] = {}
    for p in sorted(process_faults, key=lambda p: p.step):
        if p.action == "kill":
            state[p.process_name] = True
        elif p.action == "restart":
            state[p.process_name] = False
    return {n for n, k in state.items() if k}


def _target_text(t: Any) -> str:
    if t.key is not None:
        where = t.key
    elif t.uavs is None:
        where = "all"
    else:
        where = ("uav " if len(t.uavs) == 1 else "uavs ") + ",".join(map(str, sorted(t.uavs)))
    return where if t.direction == "both" else f"{where} {t.direction}"


def chaos_section(exp: Experiment, plan: ChaosPlan, process_faults: Sequence[ProcessFault], verdict: Verdict,
                  stats: Mapping[str, Any] | None, dt: float) -> dict[str, Any]:
    """The ``chaos`` section of a chaos run's report.json."""
    faults = []
    per_fault = (stats or {}).get("faults", {})
    for f in plan.faults:
        d = f.to_table()
        d["start_s"] = f.window.start * dt
        d["end_s"] = None if f.window.end is None else f.window.end * dt
        d["counts"] = per_fault.get(f.id, {})
        d["target"] = _target_text(f.target)
        faults.append(d)
    for d in disturbances(ChaosPlan(units="steps"), process_faults, 1 << 62):
        what, _, target = d.cause.partition(" ")
        faults.append({"kind": what, "target": target, "start": d.start, "end": d.end, "start_s": d.start * dt,
                       "end_s": None if d.end is None else d.end * dt})
    return {
        "experiment": exp.name,
        "title": exp.title,
        "source": exp.source,
        "sweep_point": None if exp.point is None else {"param": exp.point[0], "value": exp.point[1]},
        "seed": plan.seed,
        "faults": faults,
        "process_faults": [{"step": p.step, "t_s": p.step * dt, "action": p.action, "target": p.target}
                           for p in process_faults],
        "links": (stats or {}).get("links", {}),
        "totals": (stats or {}).get("totals", {}),
        "counts_source": (stats or {}).get("source", "none"),
        **verdict.as_dict(),
    }
