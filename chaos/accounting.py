"""What a lockstep chaos run's faults did, recomputed from its recorded stream. Pure.

The chaos links count what each fault did as they go and report it on the wire
(`chaos.link.ChaosTransport.publish_stats`); `replay_stats` recomputes the same counters from
the flight record alone: every reference the cloud sent (``FlightRecord.ref_seq``, its step and
payload size) and every telemetry an edge sent (``FlightRecord.state_bytes`` at its batch's last
step, seq = the batch's index), fed in send order through one fresh `ChaosTransport` per link
and process incarnation -- a restarted process's link starts from scratch, and what a killed
one still held (delayed) is lost with it -- with the runtime commands each link applied. A
fault's decision depends only on the plan seed, the fault, the link, the seq and the step, so
the two must agree; `count_differences` says where they do not.

Re-sent messages (an edge's telemetry when the cloud comes back, a tick's outputs sent again)
are decided once, so the counters compared are those of distinct messages (`COMPARED`); the
deliveries of re-sends are not in the record.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from chaos.commands import ChaosCommand, merge_stats
from chaos.link import ChaosTransport
from chaos.plan import ChaosPlan
from common import protocol
from common.records import FlightRecord
from common.transport import LocalBus

__all__ = ["COMPARED", "COMPARED_FAULT", "count_differences", "incarnations", "replay_stats", "runtime_commands"]

COMPARED = ("sent", "dropped", "delayed", "reordered", "duplicated", "corrupted")  # per link
COMPARED_FAULT = ("seen", "dropped", "delayed", "duplicated", "corrupted")  # per fault id


def incarnations(process_faults: Iterable[Mapping[str, Any]], n_uavs: int) -> dict[str, list[tuple[int, int | None]]]:
    """Role -> the ``[start, end)`` steps of each incarnation of its link (``end`` None: alive at
    the end). ``process_faults``: the launcher's applied faults (``step``, ``action``, ``target``
    and the ``uavs`` its process hosts); a kill ends the link, a restart ends it and starts a new
    one, a pause keeps it (the process is frozen, not gone)."""
    roles = ["cloud"] + [f"edge{u}" for u in range(1, n_uavs + 1)]
    spans: dict[str, list[list[Any]]] = {r: [[0, None]] for r in roles}
    for f in sorted(process_faults, key=lambda f: f["step"]):
        if f["action"] not in ("kill", "restart"):
            continue
        if f["target"] == "cloud":
            roles = ["cloud"]
        elif f["target"].startswith("edge:"):
            roles = [f"edge{u}" for u in f.get("uavs") or [int(f["target"].split(":", 1)[1])]]
        else:  # the router: no link ends
            continue
        step = int(f["step"])
        for r in roles:
            if r not in spans:
                continue
            if spans[r][-1][1] is None:
                spans[r][-1][1] = step
            if f["action"] == "restart":
                spans[r].append([step, None])
    return {r: [(a, b) for a, b in v] for r, v in spans.items()}


def runtime_commands(runtime: Iterable[Mapping[str, Any]]) -> dict[str, list[tuple[int, ChaosCommand]]]:
    """Role -> ``(step, command)`` of every runtime command that role applied (its ack: ok, from
    ``applied_from``), as the command that link applied at that step."""
    out: dict[str, list[tuple[int, ChaosCommand]]] = {}
    for r in runtime:
        for role, at in (r.get("applied") or {}).items():
            if at is None or at < 0:
                continue
            cmd = ChaosCommand(id=r["id"], op=r["op"], fault=r.get("fault"), ids=tuple(r.get("ids") or ()),
                               from_step=int(at), units=r.get("units", "steps"))
            out.setdefault(role, []).append((int(at), cmd))
    for cmds in out.values():
        cmds.sort(key=lambda sc: sc[0])
    return out


class _Role:
    """One role's link over the run: the incarnation alive now, and the counters of those ended."""

    def __init__(self, plan_text: str, role: str, fleet: str, bus: LocalBus, spans: list[tuple[int, int | None]],
                 commands: list[tuple[int, ChaosCommand]]) -> None:
        self.plan_text, self.role, self.fleet, self.bus = plan_text, role, fleet, bus
        self.spans = list(spans)
        self.commands = list(commands)
        self.stats: list[Any] = []
        self.ct: ChaosTransport | None = None
        self.span: tuple[int, int | None] | None = None

    def at(self, step: int) -> ChaosTransport | None:
        """The link alive at ``step`` (None: its process is down). An incarnation that ended
        before ``step`` leaves its counters as they were: what it still held is lost with it."""
        if self.span is not None and self.span[1] is not None and step >= self.span[1]:
            assert self.ct is not None
            self.stats.append(self.ct.stats())
            self.ct, self.span = None, None
        while self.span is None and self.spans and self.spans[0][0] <= step:
            span = self.spans.pop(0)
            if span[1] is not None and step >= span[1]:
                continue  # over before anything was sent in it
            # a fresh plan per incarnation: a model's state (a token bucket) lives in its process
            self.ct = ChaosTransport(self.bus.transport(), ChaosPlan.loads(self.plan_text), self.role, self.fleet,
                                     "lockstep", fate_notes=False, commands=False)
            self.span = span
        while self.ct is not None and self.commands and self.commands[0][0] <= step:
            self.ct.apply_command(self.commands.pop(0)[1])
        return self.ct

    def finish(self, end_step: int) -> list[Any]:
        """The counters of every incarnation; one alive at the end releases what it holds (the stop tick)."""
        ct = self.at(end_step)
        if ct is not None:
            ct._on_tick(protocol.Tick(seq=0, step0=end_step, n=0, stop=True))
            self.stats.append(ct.stats())
        return self.stats


def replay_stats(plan: ChaosPlan, record: FlightRecord, batches: Sequence[tuple[int, int]],
                 process_faults: Iterable[Mapping[str, Any]] = (), runtime: Iterable[Mapping[str, Any]] = (),
                 fleet: str = "default") -> dict[str, Any]:
    """The links' counters of a lockstep run recomputed from its record (see the module doc):
    `chaos.commands.merge_stats` output with ``source = "replay"``. ``plan`` in steps;
    ``process_faults`` as `incarnations` takes them; ``runtime`` as `runtime_commands`."""
    if plan.units != "steps":
        raise ValueError("replay_stats needs the plan in steps (ChaosPlan.in_units)")
    n, steps = record.n, record.steps
    cmds = runtime_commands(runtime)
    bus = LocalBus()
    text = plan.dumps()
    roles = {r: _Role(text, r, fleet, bus, s, cmds.get(r, [])) for r, s in incarnations(process_faults, n).items()}
    ref_keys = [protocol.ref_key(fleet, i + 1) for i in range(n)]
    state_keys = [protocol.state_key(fleet, i + 1) for i in range(n)]
    cloud = roles["cloud"]
    for j, (k0, nb) in enumerate(batches):
        for k in range(k0, min(k0 + nb, steps)):
            for i in np.flatnonzero(record.ref_seq[k] >= 0):
                ct = cloud.at(k)
                if ct is not None:
                    ct.account(ref_keys[i], int(record.ref_seq[k, i]), k, int(record.ref_bytes[k, i]))
        last = min(k0 + nb, steps) - 1
        if last < k0:
            continue
        ct = cloud.at(last)
        if ct is not None:
            ct.advance(last)  # the cloud's manifest of the batch releases what is due
        for i in np.flatnonzero(record.state_bytes[last] > 0):
            ct = roles[f"edge{i + 1}"].at(last)
            if ct is not None:
                ct.account(state_keys[i], j, last, int(record.state_bytes[last, i]))
    stats = [s for r in roles.values() for s in r.finish(steps)]
    out = merge_stats(stats)
    out["source"] = "replay"
    return out


def count_differences(links: Mapping[str, Any], replay: Mapping[str, Any], limit: int = 20) -> list[str]:
    """Where the links' own counts (`chaos.commands.merge_stats`) and a replay's differ, on the
    counters of distinct messages: per link `COMPARED`, per fault id `COMPARED_FAULT`."""
    out: list[str] = []
    for section, names in (("links", COMPARED), ("faults", COMPARED_FAULT)):
        a, b = links.get(section, {}), replay.get(section, {})
        for key in sorted(set(a) | set(b)):
            for c in names:
                x, y = a.get(key, {}).get(c, 0), b.get(key, {}).get(c, 0)
                if x != y:
                    out.append(f"{section}.{key}.{c}: links {x}, replay {y}")
    return out[:limit]
