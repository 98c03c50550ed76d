"""One fleet, one owner: a service refuses to start on a liveliness token someone else holds, and
says so when the router does not accept its own.

Liveliness tokens (``cloud/alive``, ``uav/<id>/alive``) are how the fleet knows who is up; two
clouds on one fleet name, or two edges with one UAV id, would fly together unseen. So before a
service declares its token, `refuse_held` asks the router for tokens on its keys (a liveliness
query) and refuses with a message naming the holder (what it serves: the cloud's scenario, the
edge's last telemetry). A holder that is going away (the killed predecessor of a restarted
service) is given the grace of a lease to vanish first.

After the service declared its token, `confirm_accepted` checks that the router accepted it: with
Zenoh 1.10 a session's liveliness query for its own token is answered once by the session itself
and once more by a router that accepted the token; one answer only means the router's access
control dropped it (another UAV's credentials, say) -- and then it drops what the service puts as
well, so the service says so and stops instead of flying blind. Races (two services starting in
the same instant) are not caught; the check is for the operator's mistakes, not an election.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

from common import protocol
from common.scenario import ScenarioError, loads

QUERY_S = 1.0  # one liveliness query
CONFIRM_S = 3.0  # how long the router gets to show it accepted a token


class OwnershipError(RuntimeError):
    """A token is held by another service, or the router does not accept this service's."""


def _cloud_holder(transport: Any, fleet: str) -> str:
    payload = transport.get(protocol.scenario_key(fleet), timeout_s=QUERY_S)
    if payload:
        try:
            return f"a cloud serving scenario {loads(payload.decode('utf-8'), source='the holder').name!r}"
        except (ScenarioError, UnicodeDecodeError, ValueError):
            pass
    return "a cloud (it did not say which scenario it serves)"


def _edge_holder(transport: Any, fleet: str, uav: int) -> str:
    seen: list[protocol.StateBatch] = []

    def on_state(key: str, payload: bytes) -> None:
        with contextlib.suppress(protocol.ProtocolError):
            seen.append(protocol.decode_state(payload, uav=uav))

    sub = transport.subscribe(protocol.state_key(fleet, uav), on_state)
    try:
        deadline = time.monotonic() + QUERY_S
        while not seen and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sub.undeclare()
    if seen:
        b = seen[-1]
        return f"an edge agent flying it (telemetry at step {b.last_step}, mode {b.mode})"
    return "an edge agent (no telemetry from it in the last second: waiting for a mission?)"


def describe(transport: Any, fleet: str, key: str) -> str:
    """Who holds ``key``, as far as the fleet's own messages tell."""
    uav = protocol.uav_id_from_key(key)
    if key == protocol.cloud_alive_key(fleet):
        return _cloud_holder(transport, fleet)
    return _edge_holder(transport, fleet, uav) if uav is not None else "another session"


def refuse_held(transport: Any, fleet: str, keys: list[str], grace_s: float = 3.0) -> None:
    """`OwnershipError` naming the holder if a token on one of ``keys`` is alive (after ``grace_s``
    for it to go: a killed predecessor's token lasts until the router sees its link close or its
    lease end)."""
    deadline = time.monotonic() + grace_s
    while True:
        held = [k for k in keys if transport.liveliness_get(k, QUERY_S)]
        if not held or time.monotonic() >= deadline:
            break
        time.sleep(0.2)
    if held:
        key = held[0]
        what = f"fleet {fleet!r} already has a cloud" if key == protocol.cloud_alive_key(fleet) else \
            f"UAV {protocol.uav_id_from_key(key)} of fleet {fleet!r} is already alive"
        more = f" (and {len(held) - 1} more of this process's UAVs)" if len(held) > 1 else ""
        raise OwnershipError(f"{what}{more}: {key} is held by {describe(transport, fleet, key)}; stop it first, "
                             "or use another fleet name (--fleet)")


def confirm_accepted(transport: Any, keys: list[str], timeout_s: float = CONFIRM_S) -> None:
    """`OwnershipError` if the router has not accepted this session's tokens on ``keys`` within
    ``timeout_s`` (see the module doc: two answers to a query for one's own token)."""
    deadline = time.monotonic() + timeout_s
    pending = list(keys)
    while pending:
        pending = [k for k in pending if len(transport.liveliness_get(k, QUERY_S)) < 2]
        if not pending or time.monotonic() >= deadline:
            break
        time.sleep(0.2)
    if pending:
        raise OwnershipError(f"the router does not accept the liveliness token {pending[0]}: its access control "
                             "refuses this service's credentials for that key (another UAV's or role's config?), "
                             "so it also drops what this service sends")


__all__ = ["OwnershipError", "confirm_accepted", "describe", "refuse_held"]
