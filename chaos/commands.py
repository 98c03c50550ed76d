"""Runtime chaos control messages (keys under ``neurotwin/<fleet>/chaos/``). Pure.

- ``chaos/cmd``          `ChaosCommand`  (``neurotwin chaos inject`` / ``clear``) to every chaos link;
- ``chaos/ack/<role>``   `ChaosAck`      a chaos link applied (or refused) a command;
- ``chaos/stats/<role>`` `ChaosStats`    a chaos link's counters, as they go (the newest report of each
                                         link incarnation counts; `merge_stats` sums them).

A command carries ``from_step``: in lockstep the fault applies to messages of step >= from_step
(deterministic); -1 means "now" (realtime, or lockstep without replay guarantees). The fault is the
same table as a plan's ``[[faults]]`` entry (`chaos.plan.fault_from_table`); its window is in the
command's ``units``. Encoding follows `common.protocol`: msgpack v1 maps, decoders raise
`ProtocolError` naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from common.protocol import (
    SCHEMA_VERSION,
    ProtocolError,
    _int,
    _Message,
    _pack,
    _set,
    _str,
    _unpack,
    chaos_key,
)

OPS = ("inject", "clear")
MAX_ERROR = 400
MAX_FAULT_FIELDS = 32
COUNTERS = ("sent", "delivered", "dropped", "delayed", "reordered", "duplicated", "corrupted", "undecodable",
            "expired", "resent")
# per fault id: distinct messages the fault's window and target matched, and what it did to them
FAULT_COUNTERS = ("seen", "dropped", "delayed", "duplicated", "corrupted")


def cmd_key(fleet: str) -> str:
    return chaos_key(fleet, "cmd")


def ack_key(fleet: str, role: str = "*") -> str:
    return chaos_key(fleet, "ack", role)


def stats_key(fleet: str, role: str = "*") -> str:
    return chaos_key(fleet, "stats", role)


def _scalar_map(name: str, x: Any) -> dict[str, Any]:
    if not isinstance(x, Mapping) or len(x) > MAX_FAULT_FIELDS:
        raise ProtocolError(f"must be a map of at most {MAX_FAULT_FIELDS} fields", name)
    out: dict[str, Any] = {}
    for k, v in x.items():
        _str(f"{name}.key", k)
        ok = isinstance(v, bool | int | float | str) or (
            isinstance(v, list | tuple) and len(v) <= 10_000 and all(isinstance(i, int | float | str) for i in v))
        if not ok:
            raise ProtocolError("must be a number, string, bool or list of them", f"{name}.{k}")
        out[k] = list(v) if isinstance(v, list | tuple) else v
    return out


@dataclass(frozen=True, eq=False)
class ChaosCommand(_Message):
    """Inject one fault (``op="inject"``, ``fault`` = a plan fault table) or clear faults
    (``op="clear"``, ``ids`` = fault ids; empty: every fault, plan and injected)."""

    id: str
    op: str
    fault: Mapping[str, Any] | None = None
    ids: tuple[str, ...] = ()
    from_step: int = -1
    units: str = "steps"
    roles: tuple[str, ...] = ()  # empty: every chaos link

    def __post_init__(self) -> None:
        _set(self, "id", _str("id", self.id))
        _set(self, "op", _str("op", self.op, OPS))
        if self.op == "inject":
            if self.fault is None:
                raise ProtocolError("an inject command needs a fault", "fault")
            _set(self, "fault", _scalar_map("fault", self.fault))
        elif self.fault is not None:
            raise ProtocolError("only an inject command carries a fault", "fault")
        if not isinstance(self.ids, list | tuple):
            raise ProtocolError("must be a list of fault ids", "ids")
        _set(self, "ids", tuple(_str("ids", i) for i in self.ids))
        _set(self, "from_step", _int("from_step", self.from_step, -1))
        _set(self, "units", _str("units", self.units, ("steps", "seconds")))
        if not isinstance(self.roles, list | tuple):
            raise ProtocolError("must be a list of roles", "roles")
        _set(self, "roles", tuple(_str("roles", r) for r in self.roles))

    def encode(self) -> bytes:
        m: dict[str, Any] = {"v": SCHEMA_VERSION, "k": "chaos_cmd", "id": self.id, "op": self.op,
                             "ids": list(self.ids), "from_step": self.from_step, "units": self.units,
                             "roles": list(self.roles)}
        if self.fault is not None:
            m["fault"] = dict(self.fault)
        return _pack(m)


def decode_command(payload: bytes) -> ChaosCommand:
    m = _unpack(payload, "chaos_cmd", ("id", "op", "ids", "from_step", "units", "roles"), ("fault",))
    return ChaosCommand(id=m["id"], op=m["op"], fault=m.get("fault"), ids=m["ids"], from_step=m["from_step"],
                        units=m["units"], roles=m["roles"])


@dataclass(frozen=True, eq=False)
class ChaosAck(_Message):
    """``role`` applied command ``id`` (``ok``) from ``applied_from`` (its step, or -1: now), or
    refused it (``error``). ``late``: in lockstep, the role had already sent messages of a step
    >= the command's from_step, so the run is no longer an exact replay."""

    id: str
    role: str
    ok: bool
    error: str = ""
    applied_from: int = -1
    late: bool = False

    def __post_init__(self) -> None:
        _set(self, "id", _str("id", self.id))
        _set(self, "role", _str("role", self.role))
        for f in ("ok", "late"):
            if not isinstance(getattr(self, f), bool):
                raise ProtocolError("must be a bool", f)
        if not isinstance(self.error, str) or len(self.error) > MAX_ERROR:
            raise ProtocolError(f"must be a string of at most {MAX_ERROR} characters", "error")
        _set(self, "applied_from", _int("applied_from", self.applied_from, -1))

    def encode(self) -> bytes:
        return _pack({"v": SCHEMA_VERSION, "k": "chaos_ack", "id": self.id, "role": self.role, "ok": self.ok,
                      "error": self.error, "applied_from": self.applied_from, "late": self.late})


def decode_ack(payload: bytes) -> ChaosAck:
    m = _unpack(payload, "chaos_ack", ("id", "role", "ok", "error", "applied_from", "late"))
    return ChaosAck(id=m["id"], role=m["role"], ok=m["ok"], error=m["error"], applied_from=m["applied_from"],
                    late=m["late"])


def _counter_map(name: str, x: Any) -> dict[str, dict[str, int]]:
    if not isinstance(x, Mapping):
        raise ProtocolError("must be a map", name)
    out: dict[str, dict[str, int]] = {}
    for k, counts in x.items():
        if not isinstance(k, str) or not 1 <= len(k) <= 64 or not isinstance(counts, Mapping):
            raise ProtocolError("must map names (1-64 characters) to counter maps", name)
        out[k] = {_str(f"{name}[{k}]", c): _int(f"{name}[{k}].{c}", v, 0) for c, v in counts.items()}
    return out


@dataclass(frozen=True, eq=False)
class ChaosStats(_Message):
    """A chaos link's counters, cumulative since the link started: per link (``uav/<i>/ref``, see
    `COUNTERS`: each distinct message once, ``resent`` the puts of a seq already decided, ``delivered``
    every put that went out) and per fault id (`FAULT_COUNTERS`, distinct messages); ``commands``
    lists the ids of the runtime commands it applied. A link reports them as it goes (``seq``
    counts its reports; ``incarnation`` tells a restarted process's link from its predecessor's),
    so a kill erases nothing the recorder has: keep the newest report of every incarnation, sum them."""

    role: str
    links: Mapping[str, Mapping[str, int]] = field(default_factory=dict)
    faults: Mapping[str, Mapping[str, int]] = field(default_factory=dict)
    commands: tuple[str, ...] = ()
    incarnation: str = ""
    seq: int = 0

    def __post_init__(self) -> None:
        _set(self, "role", _str("role", self.role))
        _set(self, "links", _counter_map("links", self.links))
        _set(self, "faults", _counter_map("faults", self.faults))
        _set(self, "commands", tuple(_str("commands", c) for c in self.commands))
        if not isinstance(self.incarnation, str) or len(self.incarnation) > 64:
            raise ProtocolError("must be a string of at most 64 characters", "incarnation")
        _set(self, "seq", _int("seq", self.seq, 0))

    def encode(self) -> bytes:
        return _pack({"v": SCHEMA_VERSION, "k": "chaos_stats", "role": self.role, "links": dict(self.links),
                      "faults": dict(self.faults), "commands": list(self.commands),
                      "incarnation": self.incarnation, "seq": self.seq})


def decode_stats(payload: bytes) -> ChaosStats:
    m = _unpack(payload, "chaos_stats", ("role", "links", "faults", "commands"), ("incarnation", "seq"))
    if not isinstance(m["commands"], list):
        raise ProtocolError("must be a list", "commands")
    return ChaosStats(role=m["role"], links=m["links"], faults=m["faults"], commands=tuple(m["commands"]),
                      incarnation=m.get("incarnation", ""), seq=m.get("seq", 0))


def merge_stats(stats: list[ChaosStats]) -> dict[str, Any]:
    """Sum several links' counters: ``{"links": {link: counts}, "faults": {id: counts}, "totals": counts}``."""
    links: dict[str, dict[str, int]] = {}
    faults: dict[str, dict[str, int]] = {}
    for s in stats:
        for dst, src in ((links, s.links), (faults, s.faults)):
            for name, counts in src.items():
                acc = dst.setdefault(name, {})
                for c, v in counts.items():
                    acc[c] = acc.get(c, 0) + v
    totals: dict[str, int] = {c: 0 for c in COUNTERS}
    for counts in links.values():
        for c, v in counts.items():
            totals[c] = totals.get(c, 0) + v
    return {"links": dict(sorted(links.items(), key=lambda kv: _link_order(kv[0]))), "faults": faults,
            "totals": totals}


def _link_order(link: str) -> tuple:
    parts = link.split("/")
    return (int(parts[1]) if len(parts) == 3 and parts[1].isdigit() else 0, link)
