"""A soak: a seeded random schedule of every fault kind, checked fault by fault. Pure.

`soak_schedule` is a nemesis in the manner of Jepsen's: after the take-off and the formation
(``settle_s``) it takes one fault at a time -- partitions of one or several UAVs, loss and
Gilbert-Elliott bursts, delay, duplicates, reordering, corruption, a bandwidth cap, an edge
killed and restarted or paused and resumed, the cloud killed and restarted, the router
restarted -- holds it for a few seconds, heals it, and leaves a quiet gap long enough to see the
fleet recover before the next one. The kinds come in rounds (every kind once per round, in a
seeded order), so a short soak covers as many kinds as fit and a long one every kind many times;
every parameter, target and duration is drawn from ``numpy.random.default_rng([seed, ...])``.

`fault_verdicts` judges each fault from a run's `chaos.experiment.Verdict`: recovered within the
hypothesis' bound after its heal. `memory_table` turns the samples of every process's resident
memory and open file descriptors into start, end and growth per process incarnation.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chaos.experiment import Heal, TimedProcessFault
from chaos.plan import ChaosPlan, Reader, fault_from_table

__all__ = ["LINK_KINDS", "NEMESES", "PROCESS_KINDS", "Nemesis", "fault_verdicts", "memory_table", "soak_markdown",
           "soak_schedule", "soak_summary"]

LINK_KINDS = ("partition_one", "partition_some", "loss", "gilbert_elliott", "delay", "duplicate", "reorder",
              "corrupt", "bandwidth")
PROCESS_KINDS = ("kill_edge", "pause_edge", "kill_cloud", "restart_router")
NEMESES = LINK_KINDS + PROCESS_KINDS


@dataclass(frozen=True)
class Nemesis:
    """One scheduled fault: ``kind`` (one of `NEMESES`) from ``start_s`` to ``end_s``, on
    ``target`` (UAV ids, ``cloud`` or ``router``); ``fault_id`` names a link fault in the plan,
    ``params`` its parameters."""

    kind: str
    start_s: float
    end_s: float
    target: str
    fault_id: str | None = None
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def cause(self) -> str:
        """The name `chaos.experiment.disturbances` gives this fault (to find its heal)."""
        if self.fault_id is not None:
            return f"{self.params['kind']} {self.fault_id}"
        return {"kill_edge": "kill+restart", "pause_edge": "pause+resume", "kill_cloud": "kill+restart",
                "restart_router": "restart"}[self.kind] + f" {self.target}"


def _uavs(rng: np.random.Generator, n_uavs: int, lo: int, hi: int) -> list[int]:
    k = int(rng.integers(lo, min(hi, n_uavs) + 1))
    return sorted(int(u) for u in rng.choice(np.arange(1, n_uavs + 1), size=k, replace=False))


def _link_fault(kind: str, rng: np.random.Generator, n_uavs: int) -> tuple[dict[str, Any], list[int] | None]:
    """A link fault table (no window) and the UAVs it targets (None: every UAV)."""
    some = None if rng.random() < 0.5 else _uavs(rng, n_uavs, 1, max(1, n_uavs // 2))
    if kind == "partition_one":
        return {"kind": "partition"}, _uavs(rng, n_uavs, 1, 1)
    if kind == "partition_some":
        return {"kind": "partition"}, _uavs(rng, n_uavs, 2, max(2, n_uavs // 2))
    if kind == "loss":
        return {"kind": "loss", "rate": round(float(rng.uniform(0.2, 0.6)), 3)}, some
    if kind == "gilbert_elliott":
        return {"kind": "gilbert_elliott", "p_enter": round(float(rng.uniform(0.05, 0.2)), 3),
                "p_exit": round(float(rng.uniform(0.2, 0.5)), 3)}, some
    if kind == "delay":
        return {"kind": "delay", "delay": round(float(rng.uniform(0.03, 0.2)), 3),
                "jitter": round(float(rng.uniform(0.0, 0.03)), 3)}, some
    if kind == "duplicate":
        return {"kind": "duplicate", "rate": round(float(rng.uniform(0.3, 0.9)), 3),
                "copies": int(rng.integers(1, 4))}, some
    if kind == "reorder":
        return {"kind": "reorder", "rate": round(float(rng.uniform(0.2, 0.5)), 3),
                "gap": round(float(rng.uniform(0.02, 0.1)), 3)}, some
    if kind == "corrupt":
        return {"kind": "corrupt", "rate": round(float(rng.uniform(0.1, 0.4)), 3),
                "nbytes": int(rng.integers(1, 5))}, some
    if kind == "bandwidth":  # bytes per second per link: a reference or a telemetry is ~100-300 bytes
        return {"kind": "bandwidth", "rate": float(rng.integers(1000, 4000)), "max_delay": 0.2}, some
    raise ValueError(f"not a link fault kind: {kind!r}")


def soak_schedule(seed: int, duration_s: float, n_uavs: int, *, settle_s: float = 15.0,
                  fault_s: tuple[float, float] = (2.0, 5.0), gap_s: tuple[float, float] = (7.0, 10.0),
                  kinds: Sequence[str] = NEMESES) -> tuple[ChaosPlan, list[TimedProcessFault], list[Nemesis]]:
    """The soak's link faults (a plan in seconds, seeded by ``seed``), its process faults (in
    seconds) and the list of every fault scheduled, in order. Each fault lasts ``fault_s`` (a
    router restart is instant), then ``gap_s`` of quiet; none starts before ``settle_s`` or ends
    later than ``duration_s`` minus a gap."""
    unknown = [k for k in kinds if k not in NEMESES]
    if unknown or not kinds:
        raise ValueError(f"unknown fault kind(s) {', '.join(unknown)} (known: {', '.join(NEMESES)})")
    rng = np.random.default_rng([seed, 19])
    faults: list[dict[str, Any]] = []
    processes: list[TimedProcessFault] = []
    schedule: list[Nemesis] = []
    t = settle_s
    order: list[str] = []
    while True:
        if not order:
            order = [kinds[i] for i in rng.permutation(len(kinds))]
        kind = order.pop(0)
        length = 0.0 if kind == "restart_router" else float(rng.uniform(*fault_s))
        gap = float(rng.uniform(*gap_s))
        if t + length + gap > duration_s:
            break
        start, end = round(t, 2), round(t + length, 2)
        if kind in LINK_KINDS:
            table, uavs = _link_fault(kind, rng, n_uavs)
            fid = f"s{len(schedule)}-{table['kind']}"
            entry = {**table, "id": fid, "start": start, "end": end}
            if uavs is not None:
                entry["uavs"] = uavs
            faults.append(entry)
            target = "all" if uavs is None else ",".join(map(str, uavs))
            schedule.append(Nemesis(kind, start, end, target, fid, table))
        elif kind in ("kill_edge", "pause_edge"):
            uav = int(rng.integers(1, n_uavs + 1))
            first, then = ("kill", "restart") if kind == "kill_edge" else ("pause", "resume")
            processes += [TimedProcessFault(start, first, f"edge:{uav}"), TimedProcessFault(end, then, f"edge:{uav}")]
            schedule.append(Nemesis(kind, start, end, f"edge:{uav}"))
        elif kind == "kill_cloud":
            processes += [TimedProcessFault(start, "kill", "cloud"), TimedProcessFault(end, "restart", "cloud")]
            schedule.append(Nemesis(kind, start, end, "cloud"))
        else:
            processes.append(TimedProcessFault(start, "restart", "router"))
            schedule.append(Nemesis(kind, start, end, "router"))
        t = end + gap
    plan = ChaosPlan(seed=seed, units="seconds",
                     faults=tuple(fault_from_table(Reader(dict(f), f"faults[{i}]"), f["id"])
                                  for i, f in enumerate(faults)))
    return plan, processes, schedule


def fault_verdicts(schedule: Sequence[Nemesis], heals: Iterable[Heal], dt: float,
                   max_recovery_s: float | None) -> list[dict[str, Any]]:
    """Per scheduled fault: its heal (`chaos.experiment.Heal`, matched by cause and step), the
    UAVs it affected, its recovery and the time to fresh references, and whether it held
    (recovered, within ``max_recovery_s`` when given)."""
    by_cause: dict[str, list[Heal]] = {}
    for h in heals:
        by_cause.setdefault(h.cause, []).append(h)
    out = []
    for nm in schedule:
        cands = by_cause.get(nm.cause, [])
        heal = min(cands, key=lambda h: abs(h.step * dt - nm.end_s)) if cands else None
        rec = None if heal is None or heal.recovery_steps is None else heal.recovery_steps * dt
        ok = rec is not None and (max_recovery_s is None or rec <= max_recovery_s)
        out.append({"kind": nm.kind, "target": nm.target, "fault_id": nm.fault_id, "params": dict(nm.params),
                    "start_s": nm.start_s, "end_s": nm.end_s, "heal_s": None if heal is None else heal.step * dt,
                    "uavs": [] if heal is None else list(heal.uavs), "recovery_s": rec,
                    "fresh_s": None if heal is None or heal.fresh_steps is None else heal.fresh_steps * dt,
                    "interrupted_by": None if heal is None else heal.interrupted_by,
                    "verdict": "held" if ok else ("not healed" if heal is None else "deviated")})
    return out


def memory_table(samples: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per process incarnation (name, pid) in the order first seen: the first and last sample's
    time, resident memory (MB) and open file descriptors, and their growth. ``samples``: dicts
    with ``t_s``, ``name``, ``pid``, ``rss_kb``, ``fds``."""
    first: dict[tuple[str, int], Mapping[str, Any]] = {}
    last: dict[tuple[str, int], Mapping[str, Any]] = {}
    for s in samples:
        key = (str(s["name"]), int(s["pid"]))
        first.setdefault(key, s)
        last[key] = s
    rows = []
    for key, a in first.items():
        b = last[key]
        rows.append({"name": key[0], "pid": key[1], "from_s": a["t_s"], "to_s": b["t_s"],
                     "rss_start_mb": a["rss_kb"] / 1024.0, "rss_end_mb": b["rss_kb"] / 1024.0,
                     "rss_growth_mb": (b["rss_kb"] - a["rss_kb"]) / 1024.0,
                     "fds_start": a["fds"], "fds_end": b["fds"], "fds_growth": b["fds"] - a["fds"]})
    return rows


def soak_summary(verdicts: Sequence[Mapping[str, Any]], memory: Sequence[Mapping[str, Any]],
                 violations: int) -> dict[str, Any]:
    """Totals of a soak: faults applied and held, per kind (count, held, worst recovery), the
    safety violations, and the largest memory and descriptor growth within one process."""
    kinds: dict[str, dict[str, Any]] = {}
    for v in verdicts:
        k = kinds.setdefault(v["kind"], {"applied": 0, "held": 0, "worst_recovery_s": None})
        k["applied"] += 1
        k["held"] += v["verdict"] == "held"
        r = v["recovery_s"]
        if r is not None and (k["worst_recovery_s"] is None or r > k["worst_recovery_s"]):
            k["worst_recovery_s"] = r
    return {"faults": len(verdicts), "held": sum(v["verdict"] == "held" for v in verdicts),
            "violations": violations, "by_kind": kinds,
            "max_rss_growth_mb": max((m["rss_growth_mb"] for m in memory), default=0.0),
            "max_fds_growth": max((m["fds_growth"] for m in memory), default=0)}


def _f(x: Any, fmt: str = "{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def soak_markdown(soak: Mapping[str, Any]) -> str:
    """soak.md: the soak's settings, totals by fault kind, every fault with its verdict, and the
    memory table."""
    s = soak["summary"]
    out = [f"# Soak: {soak['scenario']}, {soak['minutes']:g} min, seed {soak['seed']}", "",
           f"{soak.get('note', '')}", "",
           f"**{s['faults']} faults applied, {s['held']} held; {s['violations']} safety violations; "
           f"largest growth in one process: {s['max_rss_growth_mb']:+.1f} MB resident, "
           f"{s['max_fds_growth']:+d} file descriptors.** Hypothesis: {soak['hypothesis']}.", "",
           "## By fault kind", "", "| kind | applied | held | worst recovery s |", "|---|---|---|---|"]
    for kind, k in sorted(s["by_kind"].items()):
        out.append(f"| {kind} | {k['applied']} | {k['held']} | {_f(k['worst_recovery_s'])} |")
    out += ["", "## Every fault", "",
            "| # | kind | target | start s | end s | parameters | UAVs | fresh refs s | recovery s | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for i, v in enumerate(soak["faults"]):
        params = ", ".join(f"{k} {val}" for k, val in v["params"].items() if k != "kind") or "-"
        cut = f" (cut short by {v['interrupted_by']})" if v.get("interrupted_by") else ""
        out.append(f"| {i} | {v['kind']} | {v['target']} | {v['start_s']:g} | {v['end_s']:g} | {params} | "
                   f"{','.join(map(str, v['uavs'])) or '-'} | {_f(v['fresh_s'])} | {_f(v['recovery_s'])} | "
                   f"{v['verdict']}{cut} |")
    out += ["", "## Memory and file descriptors per process", "",
            "Resident memory (VmRSS) and open file descriptors of every process, at its first and last "
            "sample; a restarted process is a new row. An edge's flight log is preallocated for the whole run "
            "and its pages are touched as the UAV flies (~85 bytes a step: 10 MB in 20 min at dt = 0.01), and "
            "its spike raster grows with the spikes: an edge grows with the time it flew by design.", "",
            "| process | pid | from s | to s | RSS start MB | RSS end MB | growth MB | fds start | fds end |",
            "|---|---|---|---|---|---|---|---|---|"]
    for m in soak["memory"]:
        out.append(f"| {m['name']} | {m['pid']} | {m['from_s']:.0f} | {m['to_s']:.0f} | {m['rss_start_mb']:.1f} | "
                   f"{m['rss_end_mb']:.1f} | {m['rss_growth_mb']:+.1f} | {m['fds_start']} | {m['fds_end']} |")
    return "\n".join(out) + "\n"
