"""Scenario model: everything a run needs to know, loaded from TOML and validated.

A scenario is plain, immutable data. Every process of a fleet (cloud, edges, recorder) builds the
same `Scenario` from the same TOML text, so the cores behave identically in-process and
distributed. Validation names the offending field and says why, e.g.
``control.r_s: must be > 0 (got -1)``; it raises `ScenarioError`, which the CLI turns into a clear
message and a non-zero exit.

Built-in scenarios live in ``common/scenarios/*.toml``; the numbers the paper does not give (room
size, start positions, obstacles, flock speed) are chosen there, each with a comment.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from common import geometry

SCHEMA_VERSION = 1


class ScenarioError(ValueError):
    """A scenario file or value is invalid; the message names the field and the reason."""


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class Region:
    """The bounded area Q of the CVT (Table 1): an axis-aligned box; a plane when lo[2] == hi[2]."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @property
    def is_plane(self) -> bool:
        return self.lo[2] == self.hi[2]


@dataclass(frozen=True)
class Start:
    """Initial positions: explicit, or uniform in a box with a minimum spacing (seeded)."""

    kind: str  # "explicit" | "random_box"
    positions: tuple[tuple[float, float, float], ...] = ()
    lo: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hi: tuple[float, float, float] = (0.0, 0.0, 0.0)
    min_spacing: float = 0.0


OBSTACLE_SHAPES = ("sphere", "cylinder", "box")


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle, in m: a ``sphere`` (``center``, ``radius``), a vertical ``cylinder`` (a
    pillar from the floor to the ceiling: ``center`` x, y and ``radius``; its z is ignored) or an
    axis-aligned ``box`` (corners ``lo``, ``hi``). Distances to its surface: `common.geometry`."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0
    shape: str = "sphere"
    lo: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hi: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def bounds(self, floor: float = 0.0, ceiling: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
        """The axis-aligned box around the obstacle (a cylinder spans ``floor`` .. ``ceiling``)."""
        if self.shape == "box":
            return np.array(self.lo), np.array(self.hi)
        c, r = np.array(self.center), self.radius
        lo, hi = c - r, c + r
        if self.shape == "cylinder":
            lo[2], hi[2] = floor, ceiling
        return lo, hi


@dataclass(frozen=True)
class Room:
    """The flight volume, a hard boundary: the floor at ``lo[2]``, walls at ``lo``/``hi`` in x and y,
    the ceiling at ``hi[2]`` (``inf``: no ceiling). UAVs keep clear of every face (geofence)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @property
    def floor(self) -> float:
        return self.lo[2]

    @property
    def ceiling(self) -> float:
        return self.hi[2]


#: Envelope defaults of a small indoor quadrotor. u_max: PX4's multicopter position controller
#: caps horizontal acceleration at MPC_ACC_HOR_MAX = 5 m/s^2 by default (its indoor-friendly
#: default; a Crazyflie 2.x's thrust-to-weight of ~1.9 allows ~1.6 g, so 5 m/s^2 keeps a margin for
#: attitude control). v_max: 2 m/s, between Bitcraze's Crazyflie position-controller default of
#: 1 m/s and PX4's 12 m/s (MPC_XY_VEL_MAX); indoors, with r_s of 0.5-1 m, a UAV at 2 m/s stops
#: within v^2 / (2 u_max) = 0.4 m. Both can be set per scenario ([control] u_max, v_max).
DEFAULT_U_MAX = 5.0
DEFAULT_V_MAX = 2.0


@dataclass(frozen=True)
class Control:
    """Gains of the control law, eq. 7-10 and Table 2 (Tables 3 and 5)."""

    r_d: float
    r_s: float
    kp: tuple[float, float, float]
    kv: tuple[float, float, float]
    kc1: float
    kc2: float
    fov_deg: float
    obstacle_step_m: float = 0.05  # Table 2's "scaler": step of the avoidance waypoint search
    # the physical envelope (DEFAULT_U_MAX / DEFAULT_V_MAX below): |u| and |v| limits of every UAV
    u_max: float = 0.0
    v_max: float = 0.0
    # eq. 9 profile: "shifted" (default) vanishes at r_d; "literal" as printed (cloud_service/control.py)
    collision_profile: str = "shifted"
    obstacle_repulsion: bool = True  # our eq. 8-9 safety term against obstacle surfaces (control.py)


@dataclass(frozen=True)
class Flock:
    """Flock motion: after ``start_s`` the formation targets move with ``velocity`` (m/s)."""

    start_s: float = math.inf
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Lloyd:
    """Probabilistic generalized Lloyd parameters (Table 1)."""

    samples: int = 2000
    iterations: int = 200
    alpha1: float = 0.01
    beta1: float = 0.01
    alpha2: float = 0.99
    beta2: float = 0.99


#: The time in which the network can swing its output across the whole envelope (0 to u_max): the
#: paper's reference period (every 5th step of 0.01 s), so the SNN can follow any change the
#: envelope allows between two references of the paper's schedule.
SLEW_TIME_S = 0.05
#: How many times the law's jerk bound one step of the network can follow (chosen once: at the
#: paper's deploy15 gains it asks the same as the swing in SLEW_TIME_S).
JERK_MARGIN = 5.0
#: predict mode: the fraction of a reference's prediction error one eq.-3 update removes (normalised
#: LMS), and the fraction of the slow weights an update forgets (so what a jump of the law taught
#: fades within a few references). Chosen once on deploy15, flock6 and swarm100 (README), not per scenario.
LEARN_GAIN = 0.5
LEARN_DECAY = 0.3
SNN_MODES = ("predict", "hold")
DEFAULT_SNN_MODE = "predict"


@dataclass(frozen=True)
class SNN:
    """Spike-coding network parameters (eq. 1-3, Tables 3 and 5) and our discretisation choices.

    ``decoder_scale`` and ``error_threshold`` left out of a scenario file follow from the envelope
    and the network size (`derived_decoder_scale`, `derived_error_threshold`); a file may set them.
    ``mode``: ``"predict"`` -- the slow connections take the network's own decoded rates and what
    the edge senses (its velocity) as input currents and eq. 3 learns how u evolves between
    references; ``"hold"`` -- the slow connections take only the dendrites of the raw rates (the
    earlier network: between references it holds its output). See common/snn.py.
    """

    neurons: int
    dendrites: int
    mu: float
    lam: float
    nu: float
    k: float
    eta: float
    decoder_scale: float | None = None  # std of D's entries (the paper's N(0,1) scaled, see common/snn.py)
    error_threshold: float | None = None  # |e| above which eq. 3 updates the slow weights
    dendrite_scale: float = 1.0  # std of M's entries (hold) / of the dendrites' read-out of the rates (predict)
    theta_scale: float = 1.0  # std of the dendritic offsets theta
    mode: str = "hold"
    learn_gain: float = LEARN_GAIN  # predict mode: the normalised rate of eq. 3 (common/snn.py)
    learn_decay: float = LEARN_DECAY  # predict mode: the slow weights' decay per eq.-3 update


def derived_decoder_scale(control: Control, dt: float, neurons: int) -> float:
    """The decoder scale sigma (D ~ sigma N(0, 1)) from the envelope, the law's gains and N: the
    coarsest of two slew requirements, so the network can follow whatever the law can do.

    With D_i ~ sigma N(0, I), the neurons whose D_i points along the error (about half) each move
    u_hat by sigma z^+ along it, so one step of all of them (each fires at most once a step) moves
    it by N sigma E[z^+] = N sigma / sqrt(2 pi). Required:

    - a swing across the whole envelope, u_max, within `SLEW_TIME_S` (one reference period of the
      paper's schedule): sigma >= sqrt(2 pi) u_max dt / (N SLEW_TIME_S);
    - `JERK_MARGIN` times the law's fastest continuous change inside the envelope, its jerk bound
      |du/dt| <= max Kv u_max + max Kp v_max (eq. 7 with the velocity term, |u| <= u_max,
      |v| <= v_max), per step: sigma >= sqrt(2 pi) JERK_MARGIN dt (Kv u_max + Kp v_max) / N.

    The spike count of a signal is ~ its total variation / (sigma / sqrt(2 pi)), so utilization is
    ~ the signal's mean |du| per step relative to that slew: the same for every N, dt and u_max at
    the same relative activity. Finer than this, the refractory network lags the law's fast
    changes and spends more spikes on them (measured, README); coarser, its quantisation floor
    ~ sqrt(3) sigma / 2 grows.
    """
    swing = control.u_max / SLEW_TIME_S
    jerk = JERK_MARGIN * (max(control.kv) * control.u_max + max(control.kp) * control.v_max)
    return math.sqrt(2.0 * math.pi) * dt * max(swing, jerk) / neurons


def derived_error_threshold(decoder_scale: float, n_out: int = 3) -> float:
    """eq. 3's gate: the rms |D_i| = sqrt(n_out) sigma, twice the greedy loop's residual bound
    |D_i| / 2 (an error below it is the spike code's quantisation, nothing to learn from)."""
    return math.sqrt(n_out) * decoder_scale


@dataclass(frozen=True)
class Schedule:
    """When the cloud sends a reference: ``paper`` = every step for ``continuous_steps``, then every
    ``period`` steps; ``periodic`` = every ``period`` steps; ``event`` = send-on-delta with
    ``threshold`` and a heartbeat every ``max_silence`` steps; ``predict`` = send-on-prediction-
    error: as ``event``, against what the edge's network outputs (the cloud mirrors it)."""

    kind: str = "paper"
    continuous_steps: int = 50
    period: int = 5
    threshold: float = 0.05
    max_silence: int = 50


@dataclass(frozen=True)
class Twin:
    """Twin synchronisation: when on, the cloud re-anchors each UAV's twin to the state the edge
    reports, so references close the loop on the real UAV; when off the twin runs open loop."""

    sync: bool = True


@dataclass(frozen=True)
class Failsafe:
    """What an edge does when the cloud is silent: after ``silence_s`` without a reference it stops
    following its SNN output and brakes to a hover (u = -kv_hold * v)."""

    silence_s: float = 2.0
    kv_hold: float = 2.0


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    seed: int
    n_uavs: int
    duration_s: float
    dt: float
    region: Region
    start: Start
    control: Control
    snn: SNN
    room: Room
    flock: Flock = field(default_factory=Flock)
    obstacles: tuple[Obstacle, ...] = ()
    lloyd: Lloyd = field(default_factory=Lloyd)
    schedule: Schedule = field(default_factory=Schedule)
    twin: Twin = field(default_factory=Twin)
    failsafe: Failsafe = field(default_factory=Failsafe)
    source_text: str = field(default="", repr=False, compare=False)

    @property
    def steps(self) -> int:
        return int(round(self.duration_s / self.dt))

    @property
    def uav_ids(self) -> list[int]:
        """UAV ids are 1-based, as in the paper's tables."""
        return list(range(1, self.n_uavs + 1))

    def with_seed(self, seed: int | None) -> Scenario:
        return self if seed is None else dataclasses.replace(self, seed=int(seed), source_text="")

    def with_steps(self, steps: int | None) -> Scenario:
        """A shortened copy (for tests and quick runs): ``steps`` steps of the same dt."""
        if steps is None:
            return self
        if steps <= 0:
            raise ScenarioError(f"steps: must be > 0 (got {steps})")
        return dataclasses.replace(self, duration_s=steps * self.dt, source_text="")

    def with_overrides(self, **sections: dict[str, Any]) -> Scenario:
        """A copy with some fields of some sections replaced, validated again."""
        data = to_dict(self)
        for name, values in sections.items():
            data.setdefault(name, {}).update(values)
        return from_dict(data, source=f"{self.name} (overridden)")

    def start_positions(self) -> np.ndarray:
        """Initial positions (n, 3), deterministic from the seed for ``random_box``."""
        if self.start.kind == "explicit":
            return np.array(self.start.positions, dtype=float)
        rng = np.random.default_rng([self.seed, 1])
        lo, hi = np.array(self.start.lo), np.array(self.start.hi)
        points: list[np.ndarray] = []
        for _ in range(100_000):
            candidate = lo + (hi - lo) * rng.random(3)
            if all(np.linalg.norm(candidate - q) >= self.start.min_spacing for q in points):
                points.append(candidate)
                if len(points) == self.n_uavs:
                    return np.array(points)
        raise ScenarioError(
            f"start: cannot place {self.n_uavs} UAVs {self.start.min_spacing} m apart in the start box"
        )


# --------------------------------------------------------------------------- loading


def builtin_names() -> list[str]:
    folder = resources.files("common.scenarios")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    if name not in builtin_names():
        raise ScenarioError(f"unknown scenario {name!r}; built-in scenarios: {', '.join(builtin_names())}")
    return resources.files("common.scenarios").joinpath(f"{name}.toml").read_text(encoding="utf-8")


def load_builtin(name: str) -> Scenario:
    return loads(builtin_text(name), source=f"built-in scenario {name!r}")


def load_file(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a UTF-8 text file") from None
    return loads(text, source=str(path))


def resolve(name: str | None, path: str | Path | None, seed: int | None = None) -> Scenario:
    """The scenario a CLI command was given: ``--scenario NAME`` or ``--scenario-file PATH``."""
    if name and path:
        raise ScenarioError("give either --scenario or --scenario-file, not both")
    scenario = load_file(path) if path else load_builtin(name or "flock6")
    return scenario.with_seed(seed)


def loads(text: str, source: str = "<scenario>") -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    scenario = from_dict(data, source=source)
    return dataclasses.replace(scenario, source_text=text)


def from_dict(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Build and validate a `Scenario` from a parsed TOML table."""
    try:
        return _build(_Reader(data, ""))
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


def to_dict(scenario: Scenario) -> dict[str, Any]:
    """The scenario as plain TOML-compatible data (inverse of `from_dict`)."""
    out = dataclasses.asdict(scenario)
    out.pop("source_text", None)
    out["obstacles"] = [_obstacle_dict(o) for o in scenario.obstacles]
    if math.isinf(scenario.room.ceiling):  # TOML has no inf: no ceiling is said with ceiling = false
        hi = out["room"]["hi"]
        out["room"] = {"lo": out["room"]["lo"], "hi": [hi[0], hi[1], scenario.room.floor + 1.0], "ceiling": False}
    if scenario.start.kind == "explicit":
        out["start"] = {"kind": "explicit", "positions": out["start"]["positions"]}
    else:
        out["start"].pop("positions")
    if math.isinf(scenario.flock.start_s):
        out["flock"]["start_s"] = "never"
    # derived SNN scales stay derived: left out, they follow the (maybe overridden) envelope on load
    snn = scenario.snn
    if snn.error_threshold == derived_error_threshold(snn.decoder_scale):
        del out["snn"]["error_threshold"]
    if snn.decoder_scale == derived_decoder_scale(scenario.control, scenario.dt, snn.neurons):
        del out["snn"]["decoder_scale"]
    return _lists(out)


def _obstacle_dict(o: Obstacle) -> dict[str, Any]:
    if o.shape == "box":
        return {"shape": "box", "lo": list(o.lo), "hi": list(o.hi)}
    if o.shape == "cylinder":
        return {"shape": "cylinder", "center": [o.center[0], o.center[1]], "radius": o.radius}
    return {"shape": "sphere", "center": list(o.center), "radius": o.radius}


def dumps(scenario: Scenario) -> str:
    """TOML text for a scenario (used to hand a scenario over the wire or save a run's copy)."""
    return scenario.source_text or _toml(to_dict(scenario))


def _lists(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _lists(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_lists(v) for v in value]
    return value


def _toml(data: dict[str, Any]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {fmt(v)}" for k, v in data.items() if not isinstance(v, (dict, list)) or (
        isinstance(v, list) and not (v and isinstance(v[0], dict)))]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {fmt(vv)}" for kk, vv in v.items()]
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {fmt(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- validation


class _Reader:
    """Reads typed, range-checked fields from one TOML table, tracking the dotted path."""

    def __init__(self, table: Any, path: str):
        if not isinstance(table, dict):
            raise ScenarioError(f"{path or 'scenario'}: must be a table")
        self.table = table
        self.path = path
        self.used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.table

    def sub(self, key: str, required: bool = False) -> _Reader:
        self.used.add(key)
        if key not in self.table:
            if required:
                raise ScenarioError(f"{self._name(key)}: missing section")
            return _Reader({}, self._name(key))
        return _Reader(self.table[key], self._name(key))

    def raw(self, key: str, default: Any = ..., ) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise ScenarioError(f"{self._name(key)}: missing")
            return default
        return self.table[key]

    def number(self, key: str, default: Any = ..., *, gt: float | None = None, ge: float | None = None,
               le: float | None = None, lt: float | None = None, allow_inf: bool = False) -> float:
        value = self.raw(key, default)
        name = self._name(key)
        if value == "never" and allow_inf:
            return math.inf
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{name}: must be a number (got {value!r})")
        value = float(value)
        if math.isnan(value) or (math.isinf(value) and not allow_inf):
            raise ScenarioError(f"{name}: must be finite (got {value})")
        for bound, ok, word in ((gt, lambda b: value > b, ">"), (ge, lambda b: value >= b, ">="),
                                (lt, lambda b: value < b, "<"), (le, lambda b: value <= b, "<=")):
            if bound is not None and not ok(bound):
                raise ScenarioError(f"{name}: must be {word} {bound:g} (got {value:g})")
        return value

    def integer(self, key: str, default: Any = ..., *, ge: int | None = None, le: int | None = None) -> int:
        value = self.raw(key, default)
        name = self._name(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{name}: must be a whole number (got {value!r})")
        if ge is not None and value < ge:
            raise ScenarioError(f"{name}: must be >= {ge} (got {value})")
        if le is not None and value > le:
            raise ScenarioError(f"{name}: must be <= {le} (got {value})")
        return value

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        name = self._name(key)
        if not isinstance(value, str):
            raise ScenarioError(f"{name}: must be a string (got {value!r})")
        if choices and value not in choices:
            raise ScenarioError(f"{name}: must be one of {', '.join(choices)} (got {value!r})")
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise ScenarioError(f"{self._name(key)}: must be true or false (got {value!r})")
        return value

    def vec3(self, key: str, default: Any = ..., *, positive: bool = False) -> tuple[float, float, float]:
        value = self.raw(key, default)
        return _vec3(value, self._name(key), positive=positive)

    def done(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            where = self.path or "scenario"
            raise ScenarioError(f"{where}: unknown field(s) {', '.join(unknown)}")


def _vec3(value: Any, name: str, positive: bool = False) -> tuple[float, float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * 3
    if not isinstance(value, list) or len(value) != 3:
        raise ScenarioError(f"{name}: must be a list of 3 numbers (got {value!r})")
    out = []
    for i, x in enumerate(value):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ScenarioError(f"{name}[{i}]: must be a finite number (got {x!r})")
        if positive and x <= 0:
            raise ScenarioError(f"{name}[{i}]: must be > 0 (got {x})")
        out.append(float(x))
    return (out[0], out[1], out[2])


def _build(r: _Reader) -> Scenario:
    name = r.string("name")
    if not name or not all(c.isalnum() or c in "-_" for c in name):
        raise ScenarioError(f"name: must be letters, digits, '-' or '_' (got {name!r})")
    description = r.string("description", "")
    seed = r.integer("seed", 0, ge=0)
    n_uavs = r.integer("n_uavs", ge=1, le=10_000)
    duration_s = r.number("duration_s", gt=0)
    dt = r.number("dt", gt=0, le=1.0)
    if duration_s / dt > 10_000_000:
        raise ScenarioError("duration_s: more than 10,000,000 steps")

    rr = r.sub("region", required=True)
    region = Region(lo=rr.vec3("lo"), hi=rr.vec3("hi"))
    rr.done()
    for i, axis in enumerate("xyz"):
        if region.hi[i] < region.lo[i] or (i < 2 and region.hi[i] == region.lo[i]):
            raise ScenarioError(f"region: hi.{axis} must be > lo.{axis} (got {region.lo[i]} .. {region.hi[i]})")

    rs = r.sub("start", required=True)
    kind = rs.string("kind", "random_box", choices=("explicit", "random_box"))
    if kind == "explicit":
        raw = rs.raw("positions")
        if not isinstance(raw, list):
            raise ScenarioError("start.positions: must be a list of [x, y, z] points")
        positions = tuple(_vec3(p, f"start.positions[{i}]") for i, p in enumerate(raw))
        if len(positions) != n_uavs:
            raise ScenarioError(f"start.positions: has {len(positions)} points but n_uavs = {n_uavs}")
        start = Start(kind=kind, positions=positions)
    else:
        start = Start(kind=kind, lo=rs.vec3("lo"), hi=rs.vec3("hi"),
                      min_spacing=rs.number("min_spacing", 0.0, ge=0))
        for i, axis in enumerate("xyz"):
            if start.hi[i] < start.lo[i]:
                raise ScenarioError(f"start: hi.{axis} must be >= lo.{axis}")
    rs.done()

    rc = r.sub("control", required=True)
    control = Control(
        r_d=rc.number("r_d", gt=0), r_s=rc.number("r_s", gt=0),
        kp=rc.vec3("kp", positive=True), kv=rc.vec3("kv", positive=True),
        kc1=rc.number("kc1", ge=0), kc2=rc.number("kc2", ge=0),
        fov_deg=rc.number("fov_deg", gt=0, le=180),
        obstacle_step_m=rc.number("obstacle_step_m", 0.05, gt=0),
        u_max=rc.number("u_max", DEFAULT_U_MAX, gt=0),
        v_max=rc.number("v_max", DEFAULT_V_MAX, gt=0),
        collision_profile=rc.string("collision_profile", "shifted", choices=("literal", "shifted")),
        obstacle_repulsion=rc.boolean("obstacle_repulsion", True),
    )
    rc.done()
    if control.r_d <= control.r_s:
        raise ScenarioError(f"control.r_d: must be > control.r_s (got r_d={control.r_d}, r_s={control.r_s})")
    stop = control.v_max ** 2 / (2.0 * control.u_max)
    margin = surface_range(control) - control.r_s
    if stop >= margin:
        raise ScenarioError(
            f"control: a UAV at v_max = {control.v_max:g} m/s needs v_max^2 / (2 u_max) = {stop:.3g} m to stop, "
            f"not less than the {margin:.3g} m between where the safety terms start (r_s + (r_d - r_s) / 2) "
            "and r_s: lower v_max, raise u_max or widen r_d - r_s")

    rn = r.sub("snn", required=True)
    neurons = rn.integer("neurons", ge=3, le=100_000)
    decoder_scale = (rn.number("decoder_scale", gt=0) if rn.has("decoder_scale")
                     else derived_decoder_scale(control, dt, neurons))
    error_threshold = (rn.number("error_threshold", ge=0) if rn.has("error_threshold")
                       else derived_error_threshold(decoder_scale))
    snn = SNN(
        neurons=neurons, dendrites=rn.integer("dendrites", ge=1, le=100_000),
        mu=rn.number("mu", ge=0), lam=rn.number("lam", ge=0), nu=rn.number("nu", ge=0),
        k=rn.number("k", gt=0), eta=rn.number("eta", ge=0),
        decoder_scale=decoder_scale, error_threshold=error_threshold,
        dendrite_scale=rn.number("dendrite_scale", 1.0, ge=0),
        theta_scale=rn.number("theta_scale", 1.0, ge=0),
        mode=rn.string("mode", DEFAULT_SNN_MODE, choices=SNN_MODES),
        learn_gain=rn.number("learn_gain", LEARN_GAIN, ge=0, le=2),
        learn_decay=rn.number("learn_decay", LEARN_DECAY, ge=0, le=1),
    )
    rn.done()

    rf = r.sub("flock")
    flock = Flock(start_s=rf.number("start_s", math.inf, ge=0, allow_inf=True),
                  velocity=rf.vec3("velocity", [0.0, 0.0, 0.0]))
    rf.done()

    raw_obstacles = r.raw("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise ScenarioError("obstacles: must be an array of tables ([[obstacles]])")
    obstacles = tuple(_obstacle(_Reader(item, f"obstacles[{i}]")) for i, item in enumerate(raw_obstacles))

    rl = r.sub("lloyd")
    lloyd = Lloyd(
        samples=rl.integer("samples", 2000, ge=1, le=10_000_000),
        iterations=rl.integer("iterations", 200, ge=1, le=100_000),
        alpha1=rl.number("alpha1", 0.01, ge=0, le=1), beta1=rl.number("beta1", 0.01, ge=0, le=1),
        alpha2=rl.number("alpha2", 0.99, gt=0, le=1), beta2=rl.number("beta2", 0.99, gt=0, le=1),
    )
    rl.done()
    if not (math.isclose(lloyd.alpha1 + lloyd.alpha2, 1.0) and math.isclose(lloyd.beta1 + lloyd.beta2, 1.0)):
        raise ScenarioError("lloyd: Table 1 needs alpha1 + alpha2 = 1 and beta1 + beta2 = 1")
    if lloyd.samples < n_uavs:
        raise ScenarioError(f"lloyd.samples: must be >= n_uavs ({n_uavs}) (got {lloyd.samples})")

    rsch = r.sub("schedule")
    schedule = Schedule(
        kind=rsch.string("kind", "paper", choices=("paper", "periodic", "event", "predict")),
        continuous_steps=rsch.integer("continuous_steps", 50, ge=0),
        period=rsch.integer("period", 5, ge=1),
        threshold=rsch.number("threshold", 0.05, ge=0),
        max_silence=rsch.integer("max_silence", 50, ge=1),
    )
    rsch.done()

    rt = r.sub("twin")
    twin = Twin(sync=rt.boolean("sync", True))
    rt.done()

    rfs = r.sub("failsafe")
    failsafe = Failsafe(silence_s=rfs.number("silence_s", 2.0, gt=0), kv_hold=rfs.number("kv_hold", 2.0, gt=0))
    rfs.done()

    flock_speed = math.sqrt(sum(x * x for x in flock.velocity))
    if math.isfinite(flock.start_s) and flock_speed >= control.v_max:
        raise ScenarioError(f"flock.velocity: speed {flock_speed:g} m/s must be < control.v_max ({control.v_max:g})")
    room = _room(r) if r.has("room") else None
    r.done()
    scenario = Scenario(name=name, description=description, seed=seed, n_uavs=n_uavs, duration_s=duration_s,
                        dt=dt, region=region, start=start, control=control, snn=snn,
                        room=room or default_room(region, flock, duration_s, start, obstacles, control),
                        flock=flock, obstacles=obstacles, lloyd=lloyd, schedule=schedule, twin=twin,
                        failsafe=failsafe)
    if scenario.steps < 1:
        raise ScenarioError("duration_s: shorter than one step")
    _check_layout(scenario)
    return scenario


def _obstacle(ro: _Reader) -> Obstacle:
    shape = ro.string("shape", "sphere", choices=OBSTACLE_SHAPES)
    if shape == "box":
        ob = Obstacle(shape=shape, lo=ro.vec3("lo"), hi=ro.vec3("hi"))
        for i, axis in enumerate("xyz"):
            if ob.hi[i] <= ob.lo[i]:
                raise ScenarioError(f"{ro.path}: hi.{axis} must be > lo.{axis} (got {ob.lo[i]} .. {ob.hi[i]})")
    else:
        raw = ro.raw("center")
        if shape == "cylinder" and isinstance(raw, list) and len(raw) == 2:
            raw = [*raw, 0.0]  # a pillar's centre may be given as [x, y]
        center = _vec3(raw, f"{ro.path}.center")
        ob = Obstacle(shape=shape, center=(center[0], center[1], 0.0) if shape == "cylinder" else center,
                      radius=ro.number("radius", gt=0))
    ro.done()
    return ob


def surface_range(control: Control) -> float:
    """How far from a surface (obstacle, wall, floor, ceiling) its spring-damper acts:
    r_o = r_s + (r_d - r_s) / 2 (cloud_service/control.py)."""
    return control.r_s + 0.5 * (control.r_d - control.r_s)


def _room(r: _Reader) -> Room:
    rr = r.sub("room")
    lo, hi = rr.vec3("lo"), rr.vec3("hi")
    ceiling = rr.boolean("ceiling", True)
    rr.done()
    room = Room(lo=lo, hi=(hi[0], hi[1], hi[2] if ceiling else math.inf))
    for i, axis in enumerate("xyz"):
        if not room.hi[i] > room.lo[i]:
            raise ScenarioError(f"room: hi.{axis} must be > lo.{axis} (got {room.lo[i]} .. {room.hi[i]})")
    return room


def region_sweep(region: Region, flock: Flock, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The box the CVT region covers over the run (it moves with the flock)."""
    lo, hi = np.array(region.lo), np.array(region.hi)
    if math.isfinite(flock.start_s) and duration_s > flock.start_s:
        shift = np.array(flock.velocity) * (duration_s - flock.start_s)
        lo, hi = np.minimum(lo, lo + shift), np.maximum(hi, hi + shift)
    return lo, hi


def default_room(region: Region, flock: Flock, duration_s: float, start: Start, obstacles: tuple[Obstacle, ...],
                 control: Control) -> Room:
    """The room of a scenario without a [room] section: the floor at z = 0 (or below the lowest
    pad, region or obstacle), no ceiling, and walls r_d beyond everything the run uses (the region
    over the flock's motion, the start pads or box, the obstacles)."""
    lo, hi = region_sweep(region, flock, duration_s)
    pts = [lo, hi]
    if start.kind == "explicit":
        pts += [np.min(np.array(start.positions), axis=0), np.max(np.array(start.positions), axis=0)]
    else:
        pts += [np.array(start.lo), np.array(start.hi)]
    for ob in obstacles:
        pts += list(ob.bounds(0.0, 0.0))
    allp = np.array(pts)
    lo, hi = allp.min(axis=0) - control.r_d, allp.max(axis=0) + control.r_d
    return Room(lo=(float(lo[0]), float(lo[1]), min(0.0, float(allp[:, 2].min()))),
                hi=(float(hi[0]), float(hi[1]), math.inf))


def _inside_room(room: Room, x: np.ndarray) -> bool:
    return bool(np.all(x >= np.array(room.lo)) and np.all(x <= np.array(room.hi)))


def _check_layout(sc: Scenario) -> None:
    """Where things are: region and pads inside the room, obstacles in the room, no pad or
    region inside an obstacle (one clear message each)."""
    room = sc.room
    lo, hi = region_sweep(sc.region, sc.flock, sc.duration_s)
    if not (_inside_room(room, lo) and _inside_room(room, hi)):
        raise ScenarioError(f"region: {sc.region.lo} .. {sc.region.hi} (over the run: {lo.tolist()} .. "
                            f"{hi.tolist()}) must lie inside the room {room.lo} .. {room.hi}")
    for i, ob in enumerate(sc.obstacles):
        olo, ohi = ob.bounds(room.floor, room.ceiling)
        if np.any(olo >= np.array(room.hi)) or np.any(ohi[:2] <= np.array(room.lo[:2])) or ohi[2] <= room.floor:
            raise ScenarioError(f"obstacles[{i}]: a {ob.shape} outside the room {room.lo} .. {room.hi}")
    if sc.start.kind == "explicit":
        pads = np.array(sc.start.positions)
        for i, pad in enumerate(pads):
            if not _inside_room(room, pad):
                raise ScenarioError(f"start.positions[{i}]: {tuple(pad.tolist())} is outside the room "
                                    f"{room.lo} .. {room.hi} (in a wall, the floor or the ceiling)")
        d = geometry.obstacle_distances(pads, sc.obstacles)
        if d.size and d.min() <= 0:
            i, k = np.unravel_index(int(d.argmin()), d.shape)
            raise ScenarioError(f"start.positions[{i}]: {tuple(pads[i].tolist())} is inside obstacles[{k}]")
    else:
        for corner, name in ((np.array(sc.start.lo), "lo"), (np.array(sc.start.hi), "hi")):
            if not _inside_room(room, corner):
                raise ScenarioError(f"start.{name}: {tuple(corner.tolist())} is outside the room "
                                    f"{room.lo} .. {room.hi}")
    if sc.obstacles and geometry.free_fraction(sc.region, sc.obstacles, room, 0.0) == 0.0:
        raise ScenarioError("region: lies entirely inside the obstacles; the CVT has no free space")
