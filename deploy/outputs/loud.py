"""Safety is loud: a run with a violation says so in red, lists it, and exits non-zero.

Exit status ``SAFETY_EXIT`` (3) means the run finished and wrote its folder, but a pair of UAVs
came closer than r_s after take-off or a UAV entered an obstacle, a wall, the floor or the
ceiling (report.json ``fleet.violations`` lists each: time, who, distance). A chaos experiment
whose hypothesis allows it (``min_separation_m`` below r_s) is judged by its hypothesis instead.
"""

from __future__ import annotations

from typing import Any

from rich.console import Console

SAFETY_EXIT = 3
_SHOWN = 12  # violations printed one by one; the rest are counted (all are in report.json)


def violation_lines(report: dict[str, Any]) -> list[str]:
    """One line per violation (at most ``_SHOWN``, then a count), empty when the run was safe."""
    events = report.get("fleet", {}).get("violations") or []
    lines = []
    for e in events[:_SHOWN]:
        if e["kind"] == "separation":
            who = f"UAVs {e['uavs'][0]} and {e['uavs'][1]} {e['distance_m']:.3f} m apart"
        elif e["kind"] == "obstacle":
            who = f"UAV {e['uav']} inside obstacle {e['obstacle']} ({-e['distance_m']:.3f} m deep)"
        else:
            who = f"UAV {e['uav']} beyond the {e.get('face', e['kind'])} ({-e['distance_m']:.3f} m)"
        lines.append(f"{e['kind']} at t = {e['t_s']:.2f}-{e['until_s']:.2f} s: {who}")
    if len(events) > _SHOWN:
        lines.append(f"... and {len(events) - _SHOWN} more (report.json fleet.violations)")
    return lines


def print_violations(console: Console, report: dict[str, Any]) -> bool:
    """Print the violations in red; True if there were any."""
    lines = violation_lines(report)
    if not lines:
        return False
    f = report["fleet"]
    console.print(f"[bold red]SAFETY VIOLATIONS: {f.get('safety_violations', 0)} pair(s) below r_s after "
                  f"take-off, {f.get('surface_violations', 0)} obstacle/wall/floor entries[/]")
    for line in lines:
        console.print(f"[red]  {line}[/]")
    return True
