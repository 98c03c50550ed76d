"""Is a chaos run an exact replay of another? Pure.

Two runs of the same experiment with the same seeds must give the same ``report.json`` (apart
from wall-clock times) and the same flight record, bit for bit. `report_differences` and
`record_differences` list what differs (empty: identical); `WALL_KEYS` names the wall-time
entries that are left out of the comparison.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from common.records import FlightRecord

__all__ = ["WALL_KEYS", "comparable", "record_differences", "report_differences"]

# wall-clock entries of a report (dotted paths; "*" = every element of a list)
WALL_KEYS = ("wall_s", "timings.startup_s", "timings.stepping_s", "timings.report_s", "timings.process_faults.*.t_s",
             "timings.runtime_faults.*.wall_t", "runtime_faults.*.wall_t", "timings.runtime_faults.*.heard_step",
             "runtime_faults.*.heard_step",  # when the launcher heard a runtime command depends on the wall clock
             "run.started_unix", "run.command")  # when and how the run was started, not what it did


def comparable(report: Mapping[str, Any]) -> Any:
    """``report`` without its wall-clock entries (`WALL_KEYS`), as plain JSON-able data."""
    out = _plain(report)
    for path in WALL_KEYS:
        _drop(out, path.split("."))
    return out


def _plain(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    return x


def _drop(node: Any, parts: list[str]) -> None:
    if not parts:
        return
    head, rest = parts[0], parts[1:]
    if head == "*" and isinstance(node, list):
        for item in node:
            _drop(item, rest)
    elif isinstance(node, dict) and head in node:
        if rest:
            _drop(node[head], rest)
        else:
            del node[head]


def report_differences(a: Mapping[str, Any], b: Mapping[str, Any], limit: int = 20) -> list[str]:
    """Dotted paths where two reports differ (wall times left out), at most ``limit``.
    NaN equals NaN; numbers are compared exactly."""
    out: list[str] = []
    _diff(comparable(a), comparable(b), "", out, limit)
    return out


def _diff(a: Any, b: Any, path: str, out: list[str], limit: int) -> None:
    if len(out) >= limit:
        return
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}.{k}".lstrip(".") + (" (only in the second)" if k not in a else
                                                        " (only in the first)"))
            else:
                _diff(a[k], b[k], f"{path}.{k}", out, limit)
        return
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{path.lstrip('.')}: {len(a)} vs {len(b)} items")
            return
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _diff(x, y, f"{path}[{i}]", out, limit)
        return
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return
    if a != b or type(a) is not type(b):
        out.append(f"{path.lstrip('.')}: {a!r} vs {b!r}"[:200])


def record_differences(a: FlightRecord, b: FlightRecord) -> list[str]:
    """The flight-record arrays that are not bit-identical (NaN where NaN), with how many entries differ."""
    out = []
    for name in FlightRecord.ARRAYS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.shape != y.shape:
            out.append(f"{name}: shape {x.shape} vs {y.shape}")
            continue
        if x.dtype.kind == "f":
            same = (x.view(np.uint64) == y.view(np.uint64)) if x.dtype == np.float64 else (x == y)
            same |= np.isnan(x) & np.isnan(y)
        else:
            same = x == y
        if not same.all():
            out.append(f"{name}: {int((~same).sum())} of {same.size} entries differ")
    return out
