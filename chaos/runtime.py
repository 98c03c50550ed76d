"""Runtime faults (``neurotwin chaos inject`` / ``clear``) as a run's record keeps them. Pure.

The launcher's recorder hears every `chaos.commands.ChaosCommand` on ``chaos/cmd`` and every
link's `ChaosAck`; `RuntimeLog` gathers them, one entry per command id: what was asked (the
fault table, its units, the step it applies from), when the launcher heard it, and each link's
answer (applied from which step, refused with which error, late). `runtime_rows` turns the
entries into the report's ``runtime_faults``: time, target and parameters of each, with the
window it was on (an inject's window from where the links applied it, cut short by a later
clear) and what it did (the links' counters under its id).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping
from typing import Any

from chaos.commands import ChaosAck, ChaosCommand
from chaos.faults import ChaosError
from chaos.plan import Reader, fault_from_table

__all__ = ["MAX_COMMANDS", "RuntimeLog", "runtime_rows"]

MAX_COMMANDS = 1000  # entries kept (a flood of commands must not grow the launcher without bound)


class RuntimeLog:
    """The runtime commands and acknowledgements of one run, by command id. Thread-safe."""

    def __init__(self) -> None:
        self._entries: dict[str, dict[str, Any]] = {}
        self.dropped = 0  # commands beyond MAX_COMMANDS
        self._lock = threading.Lock()

    def _entry(self, cid: str) -> dict[str, Any] | None:
        e = self._entries.get(cid)
        if e is None:
            if len(self._entries) >= MAX_COMMANDS:
                self.dropped += 1
                return None
            e = self._entries[cid] = {"id": cid, "op": None, "fault": None, "ids": [], "units": "steps",
                                      "from_step": -1, "roles": [], "heard_step": None, "wall_t": None,
                                      "applied": {}, "refused": {}, "late": []}
        return e

    def command(self, cmd: ChaosCommand, step: int, wall_t: float) -> None:
        """The launcher heard ``cmd`` when the run was at ``step``."""
        with self._lock:
            e = self._entry(cmd.id)
            if e is None or e["op"] is not None:
                return
            e.update(op=cmd.op, fault=None if cmd.fault is None else dict(cmd.fault), ids=list(cmd.ids),
                     units=cmd.units, from_step=cmd.from_step, roles=list(cmd.roles), heard_step=step,
                     wall_t=wall_t)

    def ack(self, ack: ChaosAck) -> None:
        with self._lock:
            e = self._entry(ack.id)
            if e is None:
                return
            if ack.ok:
                e["applied"][ack.role] = ack.applied_from
            else:
                e["refused"][ack.role] = ack.error
            if ack.late and ack.role not in e["late"]:
                e["late"].append(ack.role)

    def entries(self) -> list[dict[str, Any]]:
        """Every command heard, in the order heard (plain data)."""
        with self._lock:
            return [{**e, "applied": dict(e["applied"]), "refused": dict(e["refused"]), "late": list(e["late"])}
                    for e in self._entries.values() if e["op"] is not None]


def _target_text(fault: Mapping[str, Any]) -> str:
    if "key" in fault:
        where = str(fault["key"])
    elif "uavs" in fault:
        uavs = fault["uavs"]
        where = "all" if uavs == "all" else ("uav " if len(uavs) == 1 else "uavs ") + ",".join(map(str, uavs))
    elif "uav" in fault:
        where = f"uav {fault['uav']}"
    else:
        where = "all"
    d = fault.get("direction", "both")
    return where if d == "both" else f"{where} {d}"


def runtime_rows(entries: Iterable[Mapping[str, Any]], dt: float, steps: int,
                 fault_counts: Mapping[str, Mapping[str, int]] | None = None) -> list[dict[str, Any]]:
    """The report's ``runtime_faults``: per command its op, kind, parameters, target, the step and
    time it applied from (the links' answer; the command's own ``from_step`` if none answered),
    and for an inject its window ``start_s`` / ``end_s`` (None: on to the end) in run time, which
    links applied or refused it, and its counters (``fault_counts``: the links' per-fault counts)."""
    rows = []
    entries = list(entries)
    clears = []  # (step, ids) of the clears, to cut the injects' windows short
    for e in entries:
        if e["op"] == "clear":
            at = _applied_step(e)
            if at is not None:
                clears.append((at, set(e.get("ids") or ())))
    for e in entries:
        at = _applied_step(e)
        row: dict[str, Any] = {"id": e["id"], "op": e["op"], "from_step": at,
                               "t_s": None if at is None else at * dt, "heard_step": e.get("heard_step"),
                               "wall_t": e.get("wall_t"), "roles_ok": sorted(e.get("applied", {})),
                               "refused": dict(e.get("refused", {})), "late": list(e.get("late", []))}
        if e["op"] == "inject" and e.get("fault"):
            fault = dict(e["fault"])
            row.update(kind=str(fault.get("kind", "?")), target=_target_text(fault), params=_params(fault))
            start, end = _window(fault, e.get("units", "steps"), dt)
            if at is not None:
                s0 = at + start
                e1 = None if end is None else at + end
                cut = [c for c, ids in clears if c > s0 and (not ids or e["id"] in ids)]
                if cut and (e1 is None or min(cut) < e1):
                    e1 = min(cut)
                row["start_s"] = s0 * dt
                row["end_s"] = None if e1 is None or e1 >= steps else e1 * dt
            row["counts"] = dict((fault_counts or {}).get(e["id"], {}))
        else:
            row.update(kind="clear", target="ids " + ",".join(e.get("ids") or ()) if e.get("ids") else "all faults",
                       params={})
        rows.append(row)
    return rows


def _applied_step(e: Mapping[str, Any]) -> int | None:
    steps = [s for s in e.get("applied", {}).values() if s is not None and s >= 0]
    if steps:
        return min(steps)
    return e["from_step"] if e.get("from_step", -1) >= 0 else None


def _params(fault: Mapping[str, Any]) -> dict[str, Any]:
    skip = {"kind", "uav", "uavs", "key", "direction", "start", "end", "duration", "id"}
    return {k: v for k, v in fault.items() if k not in skip}


def _window(fault: Mapping[str, Any], units: str, dt: float) -> tuple[int, int | None]:
    """The fault's window relative to its application point, in steps."""
    try:
        spec = fault_from_table(Reader(dict(fault), "fault"), "runtime")
    except ChaosError:
        return 0, None
    f = 1.0 if units == "steps" else 1.0 / dt
    start = int(round(spec.window.start * f))
    return start, None if spec.window.end is None else int(round(spec.window.end * f))
