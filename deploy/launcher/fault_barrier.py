"""Process faults at a defined point of the lockstep protocol, so a chaos run replays exactly.

A process fault due at step ``s`` is applied after batch ``j = barrier_index(batches, s)`` (the
first batch ending at or after ``s``): the clock issues no tick past ``j`` until the fault is
applied (tick ``j`` says so: `common.protocol.Tick.hold`), waits until every service has
finished tick ``j`` (`barrier_reached`: the cloud's manifest of ``j``, every member edge's
acknowledgement of ``j``; a service finishing a hold tick first publishes what it holds --
record, flight log, checkpoint), applies the fault, and waits until the launcher's liveliness view shows it
(`settle`: a killed or paused process's tokens gone, a restarted or resumed one's back). Only then
do the next ticks go out, carrying that view: every service sees the fault at the same step, in
every run.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence
from typing import Any

from common import protocol

__all__ = ["barrier_index", "barrier_reached", "process_tokens", "settle"]


def barrier_index(batches: Sequence[tuple[int, int]], step: int) -> int:
    """The index of the batch after which a process fault due at ``step`` is applied: the first
    batch whose end (``step0 + n``) is at or after ``step`` (the last batch if none is)."""
    ends = [k0 + n for k0, n in batches]
    return min(bisect.bisect_left(ends, step), len(batches) - 1)


def barrier_reached(rec: Any, fleet: str, j: int, members: Sequence[int], cloud_up: bool) -> bool:
    """Whether every service of tick ``j`` has finished it: the cloud (if the tick counted it up and
    its token is alive) has published its manifest of ``j``, and every member edge whose token is
    alive has acknowledged ``j`` (a flight-log chunk or an ack). Call with ``rec.cond`` held or not."""
    alive = set(rec.alive)
    if cloud_up and protocol.cloud_alive_key(fleet) in alive and rec.cloud_tick < j:
        return False
    return all(rec.edge_done[u] >= j or protocol.uav_alive_key(fleet, u) not in alive for u in members)


def process_tokens(target: str, hosts: dict[str, str], fleet: str, rec: Any) -> set[str]:
    """The liveliness tokens of the process hosting ``target`` (every UAV it hosts; the router:
    every token alive before its fault)."""
    if target == "router":
        return set(rec.alive_before_router) or {protocol.cloud_alive_key(fleet)}
    if target == "cloud":
        return {protocol.cloud_alive_key(fleet)}
    name = hosts[target]
    return {protocol.uav_alive_key(fleet, int(t.split(":", 1)[1])) for t, host in hosts.items()
            if host == name and t.startswith("edge:")}


def settle(wait: Callable[[Callable[[], bool], float, str], None], rec: Any, tokens: set[str], gone: bool,
           timeout_s: float, what: str) -> None:
    """Wait until the launcher's liveliness view has none of ``tokens`` (``gone``) or all of them."""
    if gone:
        wait(lambda: not (tokens & rec.alive), timeout_s, f"{what} to be seen gone")
    else:
        wait(lambda: tokens <= rec.alive, timeout_s, f"{what} to be seen back")
