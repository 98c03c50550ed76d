"""The Foxglove channels of a run: topics, JSON schemas and message builders (pure).

One set for both viewers: `deploy.outputs.export` writes them into an MCAP file, the live view
(`deploy.tools.view`) serves them over the Foxglove WebSocket protocol. Messages are JSON with JSON
schemas (``jsonschema`` schema encoding, ``json`` message encoding); the Foxglove schemas are named
as Foxglove's own (``foxglove.PoseInFrame``, ``foxglove.PosesInFrame``, ``foxglove.SceneUpdate``,
``foxglove.Log``) so its 3D, Plot and Log panels draw them. Times are integer nanoseconds
(``stamp``): the run's wall-clock start plus simulation time.

| topic | schema | what |
| --- | --- | --- |
| ``/uav/<id>/twin_pose``, ``/uav/<id>/edge_pose`` | foxglove.PoseInFrame | position, heading along the velocity |
| ``/fleet/twin_poses``, ``/fleet/edge_poses`` | foxglove.PosesInFrame | every UAV's pose |
| ``/uav/<id>/control`` | neurotwin.Control | the cloud's u, the SNN's u_hat, error, reference sent, mode |
| ``/uav/<id>/spikes`` | neurotwin.Spikes | spike count and the neurons that fired |
| ``/scene`` | foxglove.SceneUpdate | static: obstacles, room walls; then targets, region Q and CVT cells |
| ``/fleet/tracks`` | foxglove.SceneUpdate | per UAV a trajectory line (``trail`` samples, `trail_every`) and id label |
| ``/faults`` | foxglove.Log | the fault timeline: a line when a fault starts and when it ends |
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from common.scenario import Scenario

FRAME = "world"
MODES = {0: "track", 1: "hold", 2: "failsafe", 3: "down"}
LOG_INFO, LOG_WARNING = 2, 3  # foxglove.Log levels

# --------------------------------------------------------------------------- JSON schemas

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration", "properties": {
    "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _xyz(title: str, keys: str = "xyz") -> dict[str, Any]:
    return {"type": "object", "title": title, "properties": {k: {"type": "number"} for k in keys}}


def _array_of(item: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": item}


_VEC3 = _xyz("foxglove.Vector3")
_POINT3 = _xyz("foxglove.Point3")
_QUAT = _xyz("foxglove.Quaternion", "xyzw")
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = _xyz("foxglove.Color", "rgba")
_SHAPE = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
_LINE = {"type": "object", "title": "foxglove.LinePrimitive", "properties": {
    "type": {"type": "integer", "minimum": 0, "maximum": 2}, "pose": _POSE, "thickness": {"type": "number"},
    "scale_invariant": {"type": "boolean"}, "points": _array_of(_POINT3), "color": _COLOR,
    "colors": _array_of(_COLOR), "indices": _array_of({"type": "integer", "minimum": 0})}}
_TEXT = {"type": "object", "title": "foxglove.TextPrimitive", "properties": {
    "pose": _POSE, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
    "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}}}

POSE_IN_FRAME = {"title": "foxglove.PoseInFrame", "type": "object", "properties": {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}}
POSES_IN_FRAME = {"title": "foxglove.PosesInFrame", "type": "object", "properties": {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "poses": _array_of(_POSE)}}
SCENE_UPDATE = {"title": "foxglove.SceneUpdate", "type": "object", "properties": {
    "deletions": _array_of({"title": "foxglove.SceneEntityDeletion", "type": "object", "properties": {
        "timestamp": _TIME, "type": {"type": "integer"}, "id": {"type": "string"}}}),
    "entities": _array_of({"title": "foxglove.SceneEntity", "type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": _array_of({"type": "object", "properties": {"key": {"type": "string"},
                                                                "value": {"type": "string"}}}),
        "arrows": _array_of({"type": "object"}), "cubes": _array_of(dict(_SHAPE, title="foxglove.CubePrimitive")),
        "spheres": _array_of(dict(_SHAPE, title="foxglove.SpherePrimitive")),
        "cylinders": _array_of({"type": "object"}), "lines": _array_of(_LINE),
        "triangles": _array_of({"type": "object"}), "texts": _array_of(_TEXT),
        "models": _array_of({"type": "object"})}})}}
LOG = {"title": "foxglove.Log", "type": "object", "properties": {
    "timestamp": _TIME, "level": {"type": "integer", "minimum": 0, "maximum": 5}, "message": {"type": "string"},
    "name": {"type": "string"}, "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}}
CONTROL = {"title": "neurotwin.Control", "type": "object", "properties": {
    "timestamp": _TIME, "step": {"type": "integer"}, "uav": {"type": "integer"},
    "u": _xyz("neurotwin.Vector3"), "u_hat": _xyz("neurotwin.Vector3"), "error": {"type": "number"},
    "ref_sent": {"type": "boolean"}, "mode": {"type": "string"}}}
SPIKES = {"title": "neurotwin.Spikes", "type": "object", "properties": {
    "timestamp": _TIME, "step": {"type": "integer"}, "uav": {"type": "integer"}, "count": {"type": "integer"},
    "neurons": _array_of({"type": "integer"})}}
SCHEMAS = {s["title"]: s for s in (POSE_IN_FRAME, POSES_IN_FRAME, SCENE_UPDATE, LOG, CONTROL, SPIKES)}

SCENE, TRACKS, FAULTS = "/scene", "/fleet/tracks", "/faults"
FLEET_TWIN, FLEET_EDGE = "/fleet/twin_poses", "/fleet/edge_poses"


def uav_topic(uav: int, what: str) -> str:
    """``/uav/<id>/<what>``; ``what`` is twin_pose, edge_pose, control or spikes."""
    return f"/uav/{uav}/{what}"


UAV_CHANNELS = (("twin_pose", "foxglove.PoseInFrame"), ("edge_pose", "foxglove.PoseInFrame"),
                ("control", "neurotwin.Control"), ("spikes", "neurotwin.Spikes"))


def channel_table(uav_ids: Iterable[int]) -> list[tuple[str, str]]:
    """Every (topic, schema name) of a run with these UAVs: the same for the MCAP file and the live view."""
    rows = [(uav_topic(i, what), schema) for i in uav_ids for what, schema in UAV_CHANNELS]
    return rows + [(FLEET_TWIN, "foxglove.PosesInFrame"), (FLEET_EDGE, "foxglove.PosesInFrame"),
                   (SCENE, "foxglove.SceneUpdate"), (TRACKS, "foxglove.SceneUpdate"), (FAULTS, "foxglove.Log")]


# --------------------------------------------------------------------------- messages


def stamp(ns: int) -> dict[str, int]:
    """A foxglove time from integer nanoseconds since the Unix epoch."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def step_ns(start_ns: int, step: int, dt: float) -> int:
    """Log time of ``step``: the run's wall-clock start plus simulation time."""
    return start_ns + int(round(step * dt * 1e9))


def _v(x: Any) -> dict[str, float]:
    return {"x": float(x[0]), "y": float(x[1]), "z": float(x[2])}


def _finite(p: Any) -> bool:
    return math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def pose(p: Any, v: Any) -> dict[str, Any]:
    """A foxglove.Pose at ``p``, yawed along the horizontal velocity ``v`` (identity when hovering).
    Scalar math (``math``, not numpy): the live view builds thousands a second."""
    vx, vy = float(v[0]), float(v[1])
    yaw = math.atan2(vy, vx) if math.hypot(vx, vy) > 1e-6 else 0.0
    return {"position": _v(p), "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def pose_msg(ns: int, p: Any, v: Any) -> dict[str, Any]:
    return {"timestamp": stamp(ns), "frame_id": FRAME, "pose": pose(p, v)}


def poses_msg(ns: int, p: Any, v: Any) -> dict[str, Any]:
    """Every UAV's pose at one step, ``p``/``v`` (n, 3); UAVs without a finite position are left out."""
    return {"timestamp": stamp(ns), "frame_id": FRAME,
            "poses": [pose(p[i], v[i]) for i in range(len(p)) if _finite(p[i])]}


def control_msg(ns: int, step: int, uav: int, u: Any, u_hat: Any, ref_sent: bool, mode: int) -> dict[str, Any]:
    uv, hv = _v(u), _v(u_hat)
    err = math.sqrt((uv["x"] - hv["x"]) ** 2 + (uv["y"] - hv["y"]) ** 2 + (uv["z"] - hv["z"]) ** 2)
    return {"timestamp": stamp(ns), "step": step, "uav": uav, "u": uv, "u_hat": hv, "error": err,
            "ref_sent": bool(ref_sent), "mode": MODES.get(int(mode), "unknown")}


def spikes_msg(ns: int, step: int, uav: int, count: int, neurons: Sequence[int]) -> dict[str, Any]:
    return {"timestamp": stamp(ns), "step": step, "uav": uav, "count": int(count),
            "neurons": [int(x) for x in neurons]}


def log_msg(ns: int, level: int, text: str, name: str = "faults") -> dict[str, Any]:
    return {"timestamp": stamp(ns), "level": level, "message": text, "name": name, "file": "", "line": 0}


def _shape(center: Any, size: Any, rgba: tuple[float, float, float, float]) -> dict[str, Any]:
    return {"pose": {"position": _v(np.asarray(center, float)), "orientation": dict(_IDENTITY)},
            "size": _v(np.asarray(size, float)), "color": dict(zip("rgba", rgba, strict=True))}


def _line(points: Iterable[Any], rgba: tuple[float, float, float, float], kind: int = 0,
          thickness: float = 0.02) -> dict[str, Any]:
    """A foxglove.LinePrimitive (kind 0: strip, 1: loop, 2: list of segments)."""
    return {"type": kind, "pose": {"position": _v((0, 0, 0)), "orientation": dict(_IDENTITY)},
            "thickness": thickness, "scale_invariant": False, "points": [_v(p) for p in points],
            "color": dict(zip("rgba", rgba, strict=True)), "colors": [], "indices": []}


def _text(at: Any, text: str, rgba: tuple[float, float, float, float] = (1, 1, 1, 1)) -> dict[str, Any]:
    return {"pose": {"position": _v(at), "orientation": dict(_IDENTITY)}, "billboard": True, "font_size": 14.0,
            "scale_invariant": True, "color": dict(zip("rgba", rgba, strict=True)), "text": text}


def entity(ns: int, eid: str, **primitives: list[Any]) -> dict[str, Any]:
    """A foxglove.SceneEntity; ``primitives`` by Foxglove's field names (spheres, cubes, cylinders, lines, texts)."""
    e = {"timestamp": stamp(ns), "frame_id": FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
         "lines": [], "triangles": [], "texts": [], "models": []}
    e.update(primitives)
    return e


_OBSTACLE_RGBA = (0.4, 0.4, 0.4, 0.9)
_WALL_RGBA = (0.8, 0.8, 0.8, 0.6)
_CELL_RGBA = (0.2, 0.5, 1.0, 0.8)
UAV_RGBA = ((0.12, 0.47, 0.71, 1.0), (1.0, 0.5, 0.05, 1.0), (0.17, 0.63, 0.17, 1.0), (0.84, 0.15, 0.16, 1.0),
            (0.58, 0.4, 0.74, 1.0), (0.55, 0.34, 0.29, 1.0), (0.89, 0.47, 0.76, 1.0), (0.5, 0.5, 0.5, 1.0),
            (0.74, 0.74, 0.13, 1.0), (0.09, 0.75, 0.81, 1.0))  # matplotlib's tab10, as the report's plots


def _top(sc: Scenario) -> float:
    """Top of pillars and walls: the ceiling, or 1 m above the region without one."""
    return sc.room.ceiling if math.isfinite(sc.room.ceiling) else sc.region.hi[2] + 1.0


def _obstacle_entity(ns: int, sc: Scenario) -> dict[str, Any]:
    """Obstacles as Foxglove primitives: spheres, cylinders (floor to ``_top``) and cubes."""
    top = _top(sc)
    kinds: dict[str, list[Any]] = {"spheres": [], "cylinders": [], "cubes": []}
    for o in sc.obstacles:
        if o.shape == "sphere":
            kinds["spheres"].append(_shape(o.center, (2 * o.radius,) * 3, _OBSTACLE_RGBA))
            continue
        lo, hi = o.bounds(sc.room.floor, top)
        kinds["cylinders" if o.shape == "cylinder" else "cubes"].append(_shape((lo + hi) / 2, hi - lo, _OBSTACLE_RGBA))
    return entity(ns, "obstacles", **kinds)


def box_edges(lo: Sequence[float], hi: Sequence[float]) -> list[tuple[float, float, float]]:
    """The 12 edges of a box as 24 points (a LINE_LIST)."""
    c = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return [c[i] for pair in pairs for i in pair]


def _walls_entity(ns: int, sc: Scenario) -> dict[str, Any]:
    lo = np.array(sc.room.lo, float)
    hi = np.array(sc.room.hi, float)
    hi[2] = _top(sc)
    if not (_finite(lo) and _finite(hi)):
        return entity(ns, "walls")
    return entity(ns, "walls", lines=[_line(box_edges(lo, hi), _WALL_RGBA, kind=2, thickness=0.03)])


def region_at(sc: Scenario, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Region Q at time t: it moves with the flock (``v_flock * max(0, t - start_s)``)."""
    lo, hi = np.array(sc.region.lo, float), np.array(sc.region.hi, float)
    if math.isfinite(sc.flock.start_s) and t > sc.flock.start_s:
        off = np.array(sc.flock.velocity, float) * (t - sc.flock.start_s)
        lo, hi = lo + off, hi + off
    return lo, hi


def voronoi_cells(sites: np.ndarray, lo: Sequence[float], hi: Sequence[float]) -> list[np.ndarray]:
    """The Voronoi cell of every site (n, 2+) in the xy rectangle ``lo..hi``: a (m, 2) polygon each,
    the rectangle clipped by the half-planes nearer to that site than to each other (Sutherland-Hodgman)."""
    xy = np.asarray(sites, float)[:, :2]
    rect = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]], float)
    cells = []
    for i, s in enumerate(xy):
        poly = rect
        for j, o in enumerate(xy):
            if j == i or len(poly) == 0:
                continue
            n, c = o - s, 0.5 * (o @ o - s @ s)  # inside: n . x <= c
            side = poly @ n - c
            out = []
            for k in range(len(poly)):
                a, b, fa, fb = poly[k], poly[(k + 1) % len(poly)], side[k], side[(k + 1) % len(poly)]
                if fa <= 0:
                    out.append(a)
                if (fa <= 0) != (fb <= 0):
                    out.append(a + (b - a) * (fa / (fa - fb)))
            poly = np.array(out) if out else np.zeros((0, 2))
        cells.append(poly)
    return cells


def _cells_entity(ns: int, targets: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> dict[str, Any]:
    """The CVT cells of the targets in region Q, as line loops at the targets' height."""
    live = targets[np.all(np.isfinite(targets), axis=1)]
    if len(live) == 0 or not (_finite(lo) and _finite(hi)):
        return entity(ns, "cvt_cells")
    lines = [_line([(x, y, float(site[2])) for x, y in cell], _CELL_RGBA, kind=1)
             for site, cell in zip(live, voronoi_cells(live, lo, hi), strict=True) if len(cell) >= 3]
    return entity(ns, "cvt_cells", lines=lines)


def static_scene(ns: int, sc: Scenario) -> dict[str, Any]:
    """The part of the scene that never moves: obstacles and the room's walls."""
    return {"deletions": [], "entities": [_obstacle_entity(ns, sc), _walls_entity(ns, sc)]}


def formation_scene(ns: int, t: float, targets: np.ndarray, sc: Scenario | None) -> dict[str, Any]:
    """The formation at time t: its targets, region Q and the targets' CVT cells (without a scenario: targets only)."""
    live = [p for p in targets if _finite(p)]
    ents = [entity(ns, "targets", spheres=[_shape(p, (0.12, 0.12, 0.12), (0.1, 0.1, 0.1, 0.9)) for p in live])]
    if sc is not None:
        lo, hi = region_at(sc, t)
        ents.append(entity(ns, "region", cubes=[_shape((lo + hi) / 2, np.maximum(hi - lo, 0.02),
                                                       (0.2, 0.5, 1.0, 0.15))]))
        ents.append(_cells_entity(ns, np.asarray(targets, float), lo, hi))
    return {"deletions": [], "entities": ents}


def trail_every(scene_every: int) -> int:
    """Steps between the samples of a trajectory line: five per scene update (``trail`` samples then
    cover ``trail / 5`` scene updates of flight)."""
    return max(1, scene_every // 5)


def tracks_scene(ns: int, trails: dict[int, Sequence[np.ndarray]]) -> dict[str, Any]:
    """Per UAV its trajectory line (the samples given, oldest first) and its id label at the newest one."""
    ents = []
    for uav, pts in trails.items():
        live = [p for p in pts if _finite(p)]
        rgba = UAV_RGBA[(uav - 1) % len(UAV_RGBA)]
        lines = [_line(live, rgba)] if len(live) >= 2 else []
        texts = [_text(np.asarray(live[-1]) + (0.0, 0.0, 0.15), f"UAV {uav}", rgba)] if live else []
        ents.append(entity(ns, f"uav/{uav}", lines=lines, texts=texts))
    return {"deletions": [], "entities": ents}
