"""Lockstep batching: how a run's steps are grouped into clock ticks.

A tick grants a batch of consecutive steps. Every service steps a whole batch on one tick, and an
edge reports one `StateBatch` per batch (its telemetry, which is also its acknowledgement). The
cloud re-anchors its twins to the reported edge state at the start of each batch (twin sync).

For the ``paper`` and ``periodic`` schedules a batch never runs past the next step that carries
references (lookahead), so each batch starts at a send step: in the paper schedule the 50
continuous steps are 50 one-step batches, then batches of ``period`` steps. For ``event`` the
send steps are not known in advance; batches are ``period`` steps long and the references inside
a batch are announced by the cloud's batch manifest.

The in-process sim uses the same batches, so its bandwidth (one state message per batch) and its
numbers match the distributed fleet exactly.
"""

from __future__ import annotations

from common.scenario import Schedule


def is_fixed_send_step(schedule: Schedule, step: int) -> bool:
    """For ``paper`` and ``periodic``: whether ``step`` carries a reference for every UAV."""
    if schedule.kind == "paper":
        if step < schedule.continuous_steps:
            return True
        return (step - schedule.continuous_steps) % schedule.period == 0
    if schedule.kind == "periodic":
        return step % schedule.period == 0
    raise ValueError(f"schedule {schedule.kind!r} has no fixed send steps")


def batch_plan(schedule: Schedule, steps: int, max_batch: int | None = None) -> list[tuple[int, int]]:
    """List of ``(step0, n)`` batches covering steps ``0 .. steps-1`` in order."""
    limit = max_batch or schedule.period
    batches: list[tuple[int, int]] = []
    k = 0
    while k < steps:
        if schedule.kind == "paper" and k < schedule.continuous_steps:
            n = 1
        elif schedule.kind == "paper":
            # next send step strictly after k
            offset = (k - schedule.continuous_steps) % schedule.period
            n = min(schedule.period - offset, limit)
        elif schedule.kind == "periodic":
            n = min(schedule.period - k % schedule.period, limit)
        else:
            n = limit
        n = min(n, steps - k)
        batches.append((k, n))
        k += n
    return batches
