"""`neurotwin export RUN_DIR --mcap`: a run folder as an MCAP file for Foxglove.

JSON messages with JSON schemas (``jsonschema`` schema encoding, ``json`` message encoding); the
Foxglove schemas are named as Foxglove's own (``foxglove.PoseInFrame``, ``foxglove.PosesInFrame``,
``foxglove.SceneUpdate``) so its 3D panel draws them. Log time is simulation time from 0.

| topic | schema | what |
| --- | --- | --- |
| ``/uav/<id>/twin_pose``, ``/uav/<id>/edge_pose`` | foxglove.PoseInFrame | position, heading along the velocity |
| ``/fleet/twin_poses``, ``/fleet/edge_poses`` | foxglove.PosesInFrame | every UAV's pose |
| ``/uav/<id>/control`` | neurotwin.Control | the cloud's u, the SNN's u_hat, error, reference sent, mode |
| ``/uav/<id>/spikes`` | neurotwin.Spikes | spike count and the neurons that fired |
| ``/scene`` | foxglove.SceneUpdate | obstacles, region Q, formation targets (every ``scene_every`` steps) |
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from common.scenario import Scenario
from deploy.outputs.report import Run, load_run

FRAME = "world"
MODES = {0: "track", 1: "hold", 2: "failsafe", 3: "down"}

# --------------------------------------------------------------------------- JSON schemas

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration", "properties": {
    "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _xyz(title: str, keys: str = "xyz") -> dict[str, Any]:
    return {"type": "object", "title": title, "properties": {k: {"type": "number"} for k in keys}}


_VEC3 = _xyz("foxglove.Vector3")
_QUAT = _xyz("foxglove.Quaternion", "xyzw")
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = _xyz("foxglove.Color", "rgba")
_SHAPE = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
_ARRAY_OF = lambda item: {"type": "array", "items": item}  # noqa: E731

POSE_IN_FRAME = {"title": "foxglove.PoseInFrame", "type": "object", "properties": {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}}
POSES_IN_FRAME = {"title": "foxglove.PosesInFrame", "type": "object", "properties": {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "poses": _ARRAY_OF(_POSE)}}
SCENE_UPDATE = {"title": "foxglove.SceneUpdate", "type": "object", "properties": {
    "deletions": _ARRAY_OF({"title": "foxglove.SceneEntityDeletion", "type": "object", "properties": {
        "timestamp": _TIME, "type": {"type": "integer"}, "id": {"type": "string"}}}),
    "entities": _ARRAY_OF({"title": "foxglove.SceneEntity", "type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": _ARRAY_OF({"type": "object", "properties": {"key": {"type": "string"},
                                                                "value": {"type": "string"}}}),
        "arrows": _ARRAY_OF({"type": "object"}), "cubes": _ARRAY_OF(dict(_SHAPE, title="foxglove.CubePrimitive")),
        "spheres": _ARRAY_OF(dict(_SHAPE, title="foxglove.SpherePrimitive")),
        "cylinders": _ARRAY_OF({"type": "object"}), "lines": _ARRAY_OF({"type": "object"}),
        "triangles": _ARRAY_OF({"type": "object"}), "texts": _ARRAY_OF({"type": "object"}),
        "models": _ARRAY_OF({"type": "object"})}})}}
CONTROL = {"title": "neurotwin.Control", "type": "object", "properties": {
    "timestamp": _TIME, "step": {"type": "integer"}, "uav": {"type": "integer"},
    "u": _xyz("neurotwin.Vector3"), "u_hat": _xyz("neurotwin.Vector3"), "error": {"type": "number"},
    "ref_sent": {"type": "boolean"}, "mode": {"type": "string"}}}
SPIKES = {"title": "neurotwin.Spikes", "type": "object", "properties": {
    "timestamp": _TIME, "step": {"type": "integer"}, "uav": {"type": "integer"}, "count": {"type": "integer"},
    "neurons": _ARRAY_OF({"type": "integer"})}}
SCHEMAS = {s["title"]: s for s in (POSE_IN_FRAME, POSES_IN_FRAME, SCENE_UPDATE, CONTROL, SPIKES)}

# --------------------------------------------------------------------------- messages (pure)


def stamp(t: float) -> dict[str, int]:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _v(x: np.ndarray) -> dict[str, float]:
    return {"x": float(x[0]), "y": float(x[1]), "z": float(x[2])}


def pose(p: np.ndarray, v: np.ndarray) -> dict[str, Any]:
    """A foxglove.Pose at ``p``, yawed along the horizontal velocity ``v`` (identity when hovering)."""
    yaw = float(np.arctan2(v[1], v[0])) if np.hypot(v[0], v[1]) > 1e-6 else 0.0
    return {"position": _v(p), "orientation": {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)),
                                               "w": float(np.cos(yaw / 2))}}


def _shape(center: Any, size: Any, rgba: tuple[float, float, float, float]) -> dict[str, Any]:
    return {"pose": {"position": _v(np.asarray(center, float)),
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "size": _v(np.asarray(size, float)), "color": dict(zip("rgba", rgba, strict=True))}


def _entity(t: float, eid: str, spheres: list[Any] | None = None, cubes: list[Any] | None = None,
            cylinders: list[Any] | None = None) -> dict[str, Any]:
    return {"timestamp": stamp(t), "frame_id": FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": cubes or [], "spheres": spheres or [],
            "cylinders": cylinders or [], "lines": [], "triangles": [], "texts": [], "models": []}


_OBSTACLE_RGBA = (0.4, 0.4, 0.4, 0.9)


def _obstacle_entity(t: float, sc: Scenario) -> dict[str, Any]:
    """Obstacles as Foxglove primitives: spheres, cylinders (floor to ceiling, or 1 m above the
    region without a ceiling) and cubes."""
    top = sc.room.ceiling if math.isfinite(sc.room.ceiling) else sc.region.hi[2] + 1.0
    kinds: dict[str, list[Any]] = {"spheres": [], "cylinders": [], "cubes": []}
    for o in sc.obstacles:
        if o.shape == "sphere":
            kinds["spheres"].append(_shape(o.center, (2 * o.radius,) * 3, _OBSTACLE_RGBA))
            continue
        lo, hi = o.bounds(sc.room.floor, top)
        kinds["cylinders" if o.shape == "cylinder" else "cubes"].append(
            _shape((lo + hi) / 2, hi - lo, _OBSTACLE_RGBA))
    return _entity(t, "obstacles", **kinds)


def scene_update(run: Run, step: int, static: bool) -> dict[str, Any]:
    """The scene at ``step``: the formation targets, plus (``static``) obstacles and region Q."""
    t = step * run.record.dt
    k = min(step, run.record.steps - 1)
    targets = run.record.targets[k]
    ents = [_entity(t, "targets", spheres=[_shape(p, (0.12, 0.12, 0.12), (0.1, 0.1, 0.1, 0.9))
                                           for p in targets if np.all(np.isfinite(p))])]
    if static and run.scenario is not None:
        sc = run.scenario
        ents.append(_obstacle_entity(t, sc))
        lo, hi = np.array(sc.region.lo), np.array(sc.region.hi)
        size = np.maximum(hi - lo, 0.02)
        ents.append(_entity(t, "region", cubes=[_shape((lo + hi) / 2, size, (0.2, 0.5, 1.0, 0.15))]))
    return {"deletions": [], "entities": ents}


# --------------------------------------------------------------------------- writer


def export_mcap(run_dir: str | Path, path: str | Path | None = None, stride: int = 1, scene_every: int = 50) -> Path:
    """Write the run as MCAP (default ``RUN_DIR/run.mcap``) with every ``stride``-th step; returns the path."""
    from mcap.writer import Writer

    if stride < 1 or scene_every < 1:
        raise ValueError("stride and scene_every must be >= 1")
    run = load_run(run_dir)
    rec = run.record
    out = Path(path) if path else run.dir / "run.mcap"
    raster = run.raster
    order = np.lexsort((raster[:, 2], raster[:, 1], raster[:, 0])) if len(raster) else np.zeros(0, dtype=int)
    raster = raster[order]
    step_starts = np.searchsorted(raster[:, 0], np.arange(rec.steps + 1)) if len(raster) else None
    with open(out, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="neurotwin")
        sid = {name: w.register_schema(name=name, encoding="jsonschema", data=json.dumps(s).encode())
               for name, s in SCHEMAS.items()}

        def channel(topic: str, schema: str) -> int:
            return w.register_channel(topic=topic, message_encoding="json", schema_id=sid[schema])

        ids = range(1, rec.n + 1)
        ch = {
            "twin": {i: channel(f"/uav/{i}/twin_pose", "foxglove.PoseInFrame") for i in ids},
            "edge": {i: channel(f"/uav/{i}/edge_pose", "foxglove.PoseInFrame") for i in ids},
            "control": {i: channel(f"/uav/{i}/control", "neurotwin.Control") for i in ids},
            "spikes": {i: channel(f"/uav/{i}/spikes", "neurotwin.Spikes") for i in ids},
        }
        fleet_twin = channel("/fleet/twin_poses", "foxglove.PosesInFrame")
        fleet_edge = channel("/fleet/edge_poses", "foxglove.PosesInFrame")
        scene = channel("/scene", "foxglove.SceneUpdate")
        seq = 0

        def put(chan: int, t: float, msg: dict[str, Any]) -> None:
            nonlocal seq
            ns = int(round(t * 1e9))
            w.add_message(channel_id=chan, log_time=ns, publish_time=ns, sequence=seq,
                          data=json.dumps(msg, separators=(",", ":")).encode())
            seq += 1

        for k in range(0, rec.steps + 1, stride):
            t = k * rec.dt
            if k % scene_every == 0 or k == 0:
                put(scene, t, scene_update(run, k, static=(k == 0)))
            for side, p_arr, v_arr, fleet_ch in (("twin", rec.twin_p, rec.twin_v, fleet_twin),
                                                 ("edge", rec.edge_p, rec.edge_v, fleet_edge)):
                poses = []
                for i in ids:
                    ps = pose(p_arr[k, i - 1], v_arr[k, i - 1])
                    poses.append(ps)
                    put(ch[side][i], t, {"timestamp": stamp(t), "frame_id": FRAME, "pose": ps})
                put(fleet_ch, t, {"timestamp": stamp(t), "frame_id": FRAME, "poses": poses})
            if k == rec.steps:
                break
            for i in ids:
                u, uh = rec.u[k, i - 1], rec.u_hat[k, i - 1]
                put(ch["control"][i], t, {"timestamp": stamp(t), "step": k, "uav": i, "u": _v(u), "u_hat": _v(uh),
                                          "error": float(np.linalg.norm(u - uh)),
                                          "ref_sent": bool(rec.ref_sent[k, i - 1]),
                                          "mode": MODES.get(int(rec.mode[k, i - 1]), "unknown")})
                if step_starts is not None:
                    rows = raster[step_starts[k]:step_starts[k + 1]]
                    fired = rows[rows[:, 1] == i, 2].tolist()
                else:
                    fired = []
                put(ch["spikes"][i], t, {"timestamp": stamp(t), "step": k, "uav": i,
                                         "count": int(rec.spikes[k, i - 1]), "neurons": [int(x) for x in fired]})
        w.finish()
    return out
