"""`neurotwin export RUN_DIR --mcap`: a run folder as an MCAP file that opens in Foxglove like a flight log.

The channels, schemas and messages are `deploy.outputs.channels` (the live view serves the same
ones). Log times start at the run's wall-clock start (``report.json``'s ``run.started_unix``; for
an older run folder its flight record's modification time minus the run's wall time) and advance
with simulation time. A ``neurotwin`` metadata record carries the scenario (name and TOML), seed,
version, mode and command line; ``/faults`` carries the fault timeline of a chaos run as
foxglove.Log lines; ``/fleet/tracks`` every UAV's trajectory line and id label. A Foxglove layout
(`deploy.outputs.layout`) is written next to the file.

Streaming: messages are written one at a time in log-time order (the MCAP writer chunks them);
what stays in memory besides the run's arrays is one step's messages and the trails' last
``trail`` samples, whatever the run's length.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.outputs import channels as C
from deploy.outputs.report import Fault, Run, faults, load_run


@dataclass(frozen=True)
class FaultEvent:
    """One line of the fault timeline: a fault starting or ending."""

    t_s: float
    level: int
    text: str


def fault_events(items: list[Fault], duration_s: float) -> list[FaultEvent]:
    """Start and end lines of every fault, in time order (an end at the run's end is not a line)."""
    out = []
    for f in items:
        out.append(FaultEvent(f.start_s, C.LOG_WARNING, f"{f.kind} on {f.target}: starts at {f.start_s:.2f} s"))
        if f.end_s < duration_s:
            out.append(FaultEvent(f.end_s, C.LOG_INFO, f"{f.kind} on {f.target}: ends at {f.end_s:.2f} s"))
    return sorted(out, key=lambda e: e.t_s)


def run_start_ns(run: Run) -> int:
    """Wall-clock time of step 0 (ns since the Unix epoch)."""
    started = (run.report.get("run") or {}).get("started_unix")
    if not isinstance(started, (int, float)):
        started = (run.dir / "flight.npz").stat().st_mtime - float(run.report.get("wall_s", 0.0))
    return int(round(float(started) * 1e9))


def run_metadata(run: Run) -> dict[str, str]:
    """The ``neurotwin`` metadata record: scenario, its TOML, seed, version, mode, command line, start."""
    info = run.report.get("run") or {}
    toml = (run.dir / "scenario.toml").read_text(encoding="utf-8") if (run.dir / "scenario.toml").is_file() else ""
    cmd = info.get("command")
    return {"scenario": str(run.report.get("scenario", "")), "scenario_toml": toml,
            "seed": str(run.report.get("seed", "")), "version": str(info.get("version", "")),
            "mode": str(run.report.get("mode", "")),
            "command": " ".join(cmd) if isinstance(cmd, list) else str(cmd or ""),
            "started_unix_ns": str(run_start_ns(run)), "dt": repr(run.record.dt), "steps": str(run.record.steps),
            "n_uavs": str(run.record.n)}


def _raster_by_step(raster: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray | None]:
    if not len(raster):
        return raster, None
    order = np.lexsort((raster[:, 2], raster[:, 1], raster[:, 0]))
    raster = raster[order]
    return raster, np.searchsorted(raster[:, 0], np.arange(steps + 1))


def run_messages(run: Run, stride: int = 1, scene_every: int = 50, trail: int = 200
                 ) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Every message of the run as (topic, log time ns, message), in log-time order."""
    rec, sc = run.record, run.scenario
    start = run_start_ns(run)
    ids = range(1, rec.n + 1)
    raster, starts = _raster_by_step(run.raster, rec.steps)
    events = deque(fault_events(faults(run.report), rec.steps * rec.dt))
    trails = {i: deque(maxlen=trail) for i in ids}
    every = C.trail_every(scene_every) * stride
    for k in range(0, rec.steps + 1, stride):
        ns = C.step_ns(start, k, rec.dt)
        while events and events[0].t_s <= k * rec.dt + 1e-9:
            e = events.popleft()
            fns = start + int(round(e.t_s * 1e9))
            yield C.FAULTS, fns, C.log_msg(fns, e.level, e.text)
        if k == 0 and sc is not None:
            yield C.SCENE, ns, C.static_scene(ns, sc)
        if k % scene_every == 0:
            yield C.SCENE, ns, C.formation_scene(ns, k * rec.dt, rec.targets[min(k, rec.steps - 1)], sc)
        for side, p_arr, v_arr, fleet in (("twin_pose", rec.twin_p, rec.twin_v, C.FLEET_TWIN),
                                          ("edge_pose", rec.edge_p, rec.edge_v, C.FLEET_EDGE)):
            for i in ids:
                yield C.uav_topic(i, side), ns, C.pose_msg(ns, p_arr[k, i - 1], v_arr[k, i - 1])
            yield fleet, ns, C.poses_msg(ns, p_arr[k], v_arr[k])
        if k % every == 0:
            for i in ids:
                trails[i].append(rec.edge_p[k, i - 1])
        if k % scene_every == 0 or k + stride > rec.steps:
            yield C.TRACKS, ns, C.tracks_scene(ns, trails)
        if k == rec.steps:
            break
        for i in ids:
            yield C.uav_topic(i, "control"), ns, C.control_msg(ns, k, i, rec.u[k, i - 1], rec.u_hat[k, i - 1],
                                                                 rec.ref_sent[k, i - 1], rec.mode[k, i - 1])
            if starts is not None:
                rows = raster[starts[k]:starts[k + 1]]
                fired = rows[rows[:, 1] == i, 2]
            else:
                fired = []
            yield C.uav_topic(i, "spikes"), ns, C.spikes_msg(ns, k, i, rec.spikes[k, i - 1], fired)


def layout_path(mcap_path: Path) -> Path:
    """The Foxglove layout written next to an export: ``run.mcap`` -> ``run.layout.json``."""
    return mcap_path.with_name(mcap_path.stem + ".layout.json")


def export_mcap(run_dir: str | Path, path: str | Path | None = None, stride: int = 1, scene_every: int = 50,
                trail: int = 200) -> Path:
    """Write the run as MCAP (default ``RUN_DIR/run.mcap``) with every ``stride``-th step, the scene every
    ``scene_every`` steps and trails of the last ``trail`` samples, plus its layout; returns the MCAP path."""
    from mcap.writer import Writer

    from deploy.outputs.layout import write_layout

    if stride < 1 or scene_every < 1 or trail < 2:
        raise ValueError("stride and scene_every must be >= 1, trail >= 2")
    run = load_run(run_dir)
    out = Path(path) if path else run.dir / "run.mcap"
    with open(out, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="neurotwin")
        sid = {name: w.register_schema(name=name, encoding="jsonschema", data=json.dumps(s).encode())
               for name, s in C.SCHEMAS.items()}
        chan = {topic: w.register_channel(topic=topic, message_encoding="json", schema_id=sid[schema])
                for topic, schema in C.channel_table(range(1, run.n + 1))}
        w.add_metadata("neurotwin", run_metadata(run))
        for seq, (topic, ns, msg) in enumerate(run_messages(run, stride, scene_every, trail)):
            w.add_message(channel_id=chan[topic], log_time=ns, publish_time=ns, sequence=seq,
                          data=json.dumps(msg, separators=(",", ":")).encode())
        w.finish()
    write_layout(layout_path(out), range(1, run.n + 1))
    return out
