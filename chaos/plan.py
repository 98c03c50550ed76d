"""Chaos plans: fault models with a window and a target, loadable from TOML, validated. Pure.

A plan file::

    seed = 7                # the chaos seed: every decision depends on it, the link and the seq
    units = "steps"         # "steps" (lockstep) or "seconds"; windows, delays, rates use it

    [[faults]]
    kind = "loss"           # loss | gilbert_elliott | delay | duplicate | reorder | corrupt |
    rate = 0.2              #   bandwidth | partition (parameters: see chaos.faults)
    start = 100             # window [start, end); end omitted: until the run ends
    end = 400
    uavs = [1, 2]           # target: uav = 3, uavs = [...], or key = "uav/3/ref"; omitted: every UAV
    direction = "both"      # "both", "to_uav" (cloud -> uav: uav/<i>/ref), "from_uav" (uav/<i>/state)
    id = "loss-1"           # optional; default "f<index>"; part of the random stream's name

Only control-link messages (``uav/<i>/ref``, ``uav/<i>/state``) are ever faulted; harness
(``sim/**``) and chaos (``chaos/**``) traffic never is. `ChaosPlan.in_units` converts a plan
between steps and seconds with the scenario's ``dt``.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from chaos.faults import KINDS, ChaosError, FaultModel
from common.protocol import ROOT, key_intersects

__all__ = ["DIRECTIONS", "UNITS", "ChaosPlan", "FaultSpec", "Reader", "Target", "Window", "fault_from_table",
           "link_of_key"]

UNITS = ("steps", "seconds")
DIRECTIONS = ("both", "to_uav", "from_uav")
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_KEY_RE = re.compile(r"^[A-Za-z0-9_.*/-]{1,200}$")


# --------------------------------------------------------------------------- TOML reader


class Reader:
    """Typed, range-checked fields of one table; errors name the dotted path (``faults[2].rate``)."""

    def __init__(self, table: Any, path: str) -> None:
        if not isinstance(table, Mapping):
            raise ChaosError("must be a table", path or "file")
        self.table = dict(table)
        self.path = path
        self.used: set[str] = set()

    def name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.table

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise ChaosError("missing", self.name(key))
            return default
        return self.table[key]

    def sub(self, key: str) -> Reader:
        return Reader(self.raw(key, {}), self.name(key))

    def tables(self, key: str) -> list[Reader]:
        value = self.raw(key, [])
        if not isinstance(value, list):
            raise ChaosError("must be an array of tables ([[...]])", self.name(key))
        return [Reader(t, f"{self.name(key)}[{i}]") for i, t in enumerate(value)]

    def number(self, key: str, default: Any = ..., *, ge: float | None = None, gt: float | None = None,
               le: float | None = None) -> float:
        v = self.raw(key, default)
        if v is None and default is None:
            return None  # type: ignore[return-value]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
            raise ChaosError(f"must be a finite number (got {v!r})", self.name(key))
        v = float(v)
        if ge is not None and v < ge:
            raise ChaosError(f"must be >= {ge:g} (got {v:g})", self.name(key))
        if gt is not None and v <= gt:
            raise ChaosError(f"must be > {gt:g} (got {v:g})", self.name(key))
        if le is not None and v > le:
            raise ChaosError(f"must be <= {le:g} (got {v:g})", self.name(key))
        return v

    def integer(self, key: str, default: Any = ..., *, ge: int | None = None) -> int:
        v = self.raw(key, default)
        if v is None and default is None:
            return None  # type: ignore[return-value]
        if isinstance(v, bool) or not isinstance(v, int):
            raise ChaosError(f"must be a whole number (got {v!r})", self.name(key))
        if ge is not None and v < ge:
            raise ChaosError(f"must be >= {ge} (got {v})", self.name(key))
        return v

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(key, default)
        if v is None and default is None:
            return None  # type: ignore[return-value]
        if not isinstance(v, str):
            raise ChaosError(f"must be a string (got {v!r})", self.name(key))
        if choices and v not in choices:
            raise ChaosError(f"must be one of {', '.join(choices)} (got {v!r})", self.name(key))
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise ChaosError(f"must be true or false (got {v!r})", self.name(key))
        return v

    def done(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise ChaosError(f"unknown field(s) {', '.join(unknown)}", self.path or "file")


# --------------------------------------------------------------------------- targets and windows


def link_of_key(key: str) -> tuple[str, int, str] | None:
    """``(link, uav, kind)`` of a control-link key ``neurotwin/<fleet>/uav/<i>/ref|state``
    (``link`` is ``"uav/<i>/ref"``), else None."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "uav" or parts[4] not in ("ref", "state"):
        return None
    chunk = parts[3]
    if not chunk.isascii() or not chunk.isdigit() or chunk.startswith("0") or len(chunk) > 7:
        return None
    return f"uav/{chunk}/{parts[4]}", int(chunk), parts[4]


@dataclass(frozen=True)
class Target:
    """Which links a fault acts on: UAVs (None = all), a key expression, a direction."""

    uavs: frozenset[int] | None = None
    key: str | None = None  # relative to neurotwin/<fleet>/ (or absolute, starting with "neurotwin/")
    direction: str = "both"

    def __post_init__(self) -> None:
        if self.direction not in DIRECTIONS:
            raise ChaosError(f"must be one of {', '.join(DIRECTIONS)} (got {self.direction!r})", "direction")
        if self.uavs is not None:
            uavs = frozenset(self.uavs)
            if not uavs or any(isinstance(u, bool) or not isinstance(u, int) or u < 1 for u in uavs):
                raise ChaosError(f"must be UAV ids >= 1 (got {sorted(self.uavs)!r})", "uavs")
            object.__setattr__(self, "uavs", uavs)
        if self.key is not None and (not isinstance(self.key, str) or not _KEY_RE.match(self.key)
                                     or "//" in self.key or self.key.startswith("/")):
            raise ChaosError(f"must be a key expression like 'uav/3/ref' or 'uav/*/state' (got {self.key!r})",
                             "key")

    def matches(self, fleet: str, uav: int, kind: str) -> bool:
        """Whether the link ``uav/<uav>/<kind>`` of fleet ``fleet`` is targeted."""
        if self.direction == "to_uav" and kind != "ref":
            return False
        if self.direction == "from_uav" and kind != "state":
            return False
        if self.uavs is not None and uav not in self.uavs:
            return False
        if self.key is not None:
            expr = self.key if self.key.startswith(ROOT + "/") else f"{ROOT}/{fleet}/{self.key}"
            return key_intersects(expr, f"{ROOT}/{fleet}/uav/{uav}/{kind}")
        return True

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"direction": self.direction}
        if self.uavs is not None:
            out["uavs"] = sorted(self.uavs)
        if self.key is not None:
            out["key"] = self.key
        return out


@dataclass(frozen=True)
class Window:
    """``[start, end)`` in the plan's units; ``end`` None: open-ended."""

    start: float = 0.0
    end: float | None = None

    def __post_init__(self) -> None:
        if self.end is not None and self.end <= self.start:
            raise ChaosError(f"must be > start ({self.start:g}) (got {self.end:g})", "end")

    def contains(self, t: float) -> bool:
        return self.start <= t and (self.end is None or t < self.end)


@dataclass(frozen=True)
class FaultSpec:
    """One fault of a plan: a model, where (target) and when (window)."""

    id: str
    model: FaultModel
    target: Target = Target()
    window: Window = Window()

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not _ID_RE.match(self.id):
            raise ChaosError(f"must be 1-64 of [A-Za-z0-9_.-] (got {self.id!r})", "id")

    def to_table(self) -> dict[str, Any]:
        """The TOML table this fault reads back from (`fault_from_table`)."""
        out = {"id": self.id, **self.model.params(), "start": self.window.start}
        if self.window.end is not None:
            out["end"] = self.window.end
        out.update(self.target.describe())
        return out


def fault_from_table(r: Reader, default_id: str) -> FaultSpec:
    """Parse one ``[[faults]]`` table (see the module docstring)."""
    kind = r.string("kind", choices=tuple(KINDS))
    cls = KINDS[kind]
    params = {p: r.raw(p) for p in cls.PARAMS if r.has(p)}
    try:
        model = cls(**params)
    except ChaosError as e:
        raise ChaosError(e.reason, r.name(e.field)) from None
    except TypeError:
        missing = [p for p in cls.PARAMS if p not in params]
        raise ChaosError(f"missing (a {kind} fault needs {', '.join(missing)})", r.name(missing[0])) from None
    start = r.number("start", 0.0, ge=0)
    end = r.number("end", None, ge=0)
    if r.has("duration"):
        if end is not None:
            raise ChaosError("give end or duration, not both", r.name("duration"))
        end = start + r.number("duration", gt=0)
    if end is not None and end <= start:
        raise ChaosError(f"must be > start ({start:g}) (got {end:g})", r.name("end"))
    uavs = None
    if r.has("uav") and r.has("uavs"):
        raise ChaosError("give uav or uavs, not both", r.name("uavs"))
    if r.has("uav"):
        uavs = [r.integer("uav", ge=1)]
    elif r.has("uavs"):
        raw = r.raw("uavs")
        if raw == "all":
            uavs = None
        elif not isinstance(raw, list) or not raw:
            raise ChaosError(f"must be a non-empty list of UAV ids or \"all\" (got {raw!r})", r.name("uavs"))
        else:
            uavs = raw
    try:
        target = Target(uavs=None if uavs is None else frozenset(uavs), key=r.string("key", None),
                        direction=r.string("direction", "both"))
    except ChaosError as e:
        raise ChaosError(e.reason, r.name(e.field)) from None
    except TypeError:
        raise ChaosError(f"must be UAV ids >= 1 (got {uavs!r})", r.name("uavs")) from None
    fid = r.string("id", default_id)
    try:
        spec = FaultSpec(fid, model, target, Window(start, end))
    except ChaosError as e:
        raise ChaosError(e.reason, r.name(e.field)) from None
    r.done()
    return spec


# --------------------------------------------------------------------------- the plan


@dataclass(frozen=True)
class ChaosPlan:
    """A seeded list of faults in one time unit (``"steps"`` or ``"seconds"``)."""

    seed: int = 0
    faults: tuple[FaultSpec, ...] = ()
    units: str = "steps"

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ChaosError(f"must be a whole number >= 0 (got {self.seed!r})", "seed")
        if self.units not in UNITS:
            raise ChaosError(f"must be one of {', '.join(UNITS)} (got {self.units!r})", "units")
        object.__setattr__(self, "faults", tuple(self.faults))
        ids = [f.id for f in self.faults]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ChaosError(f"duplicate fault id(s) {', '.join(dup)}", "faults")

    # ---------------------------------------------------------------- loading

    @classmethod
    def from_reader(cls, r: Reader, *, units_default: str = "steps", faults_key: str = "faults",
                    seed: int | None = None) -> ChaosPlan:
        """Read ``seed``, ``units`` and ``[[faults]]`` from ``r`` (the caller calls ``r.done()``)."""
        if seed is None:
            seed = r.integer("seed", 0, ge=0)
        units = r.string("units", units_default, choices=UNITS)
        faults = tuple(fault_from_table(t, f"f{i}") for i, t in enumerate(r.tables(faults_key)))
        try:
            return cls(seed=seed, faults=faults, units=units)
        except ChaosError as e:
            raise ChaosError(e.reason, r.name(faults_key) if e.field == "faults" else r.name(e.field)) from None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "") -> ChaosPlan:
        r = Reader(data, "")
        try:
            plan = cls.from_reader(r)
            r.done()
        except ChaosError as e:
            raise ChaosError(e.reason, f"{source}: {e.field}" if source else e.field) from None
        return plan

    @classmethod
    def loads(cls, text: str, source: str = "plan") -> ChaosPlan:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ChaosError(f"not valid TOML ({e})", source) from None
        return cls.from_dict(data, source)

    @classmethod
    def load(cls, path: str | Path) -> ChaosPlan:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise ChaosError(f"cannot read ({e.strerror})", str(path)) from None
        return cls.loads(text, str(path))

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "units": self.units, "faults": [f.to_table() for f in self.faults]}

    def dumps(self) -> str:
        """TOML text that `loads` reads back into an equal plan."""
        lines = [f"seed = {self.seed}", f'units = "{self.units}"']
        for f in self.faults:
            lines += ["", "[[faults]]"] + [f"{k} = {_toml(v)}" for k, v in f.to_table().items()]
        return "\n".join(lines) + "\n"

    # ---------------------------------------------------------------- transforms

    def in_units(self, units: str, dt: float | None) -> ChaosPlan:
        """This plan in ``units``; converting between steps and seconds needs the scenario's ``dt``.
        Windows in steps are rounded to whole steps."""
        if units not in UNITS:
            raise ChaosError(f"must be one of {', '.join(UNITS)} (got {units!r})", "units")
        if units == self.units:
            return self
        if not self.faults:
            return replace(self, units=units)
        if dt is None or not dt > 0:
            raise ChaosError(f"converting a plan from {self.units} to {units} needs the scenario's dt", "units")
        factor = dt if units == "seconds" else 1.0 / dt

        def t(x: float | None) -> float | None:
            if x is None:
                return None
            y = x * factor
            return float(math.floor(y + 0.5)) if units == "steps" else y

        faults = tuple(replace(f, model=f.model.rescale(factor), window=Window(t(f.window.start), t(f.window.end)))
                       for f in self.faults)
        return ChaosPlan(seed=self.seed, faults=faults, units=units)

    def with_faults(self, faults: tuple[FaultSpec, ...]) -> ChaosPlan:
        return replace(self, faults=tuple(faults))

    def heals(self) -> list[tuple[float, str]]:
        """``(time, fault id)`` of every window end, in order."""
        return sorted((f.window.end, f.id) for f in self.faults if f.window.end is not None)


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)
