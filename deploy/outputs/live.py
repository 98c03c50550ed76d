"""The live view's core: the fleet's recorder streams in, the export's Foxglove messages out (pure).

`LiveFlight` takes decoded wire messages -- an edge's flight-log chunk (`common.harness.EdgeLog`),
the cloud's record (`common.harness.CloudRecord`), a chaos command, a fate note, a liveliness
change -- and returns the messages of `deploy.outputs.channels` they complete, as
``(topic, log time ns, message)``. The same topics and schemas as `deploy.outputs.export`:

- an edge chunk gives that UAV's ``edge_pose`` and ``spikes`` of its steps (live, spike counts
  only: the neurons that fired reach the launcher at the end of the run);
- a cloud record gives every UAV's ``twin_pose``, ``/fleet/twin_poses`` and the formation scene;
- ``control`` (u with u_hat) and ``/fleet/edge_poses`` (with the trajectory lines) need both
  sides: a step is sent once every UAV's part is in, or -- for a UAV (or the cloud) that is down --
  once the data is ``horizon`` steps past it, with what arrived (`LiveFlight._complete`);
- faults, as they happen: chaos commands, fate notes and liveliness changes as foxglove.Log lines.

``stride``: only every stride-th step of the per-step channels (the scene and tracks keep their
pace); ``wanted(topic)``: build only the messages of topics someone watches (the live server says).
Memory is bounded: pending steps are sent or dropped (counted) once they fall that far behind.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from deploy.outputs import channels as C

Out = list[tuple[str, int, dict[str, Any]]]


class LiveFlight:
    """Assembles the Foxglove messages of a running fleet from its recorder streams."""

    def __init__(self, n: int, dt: float, start_ns: int, scenario: Any = None, scene_every: int = 50,
                 trail: int = 200, horizon: int = 1000, stride: int = 1,
                 wanted: Callable[[str], bool] | None = None):
        self.n, self.dt, self.start_ns, self.scenario = n, dt, start_ns, scenario
        self.scene_every, self.horizon, self.stride = scene_every, horizon, stride
        self.wanted = wanted or (lambda topic: True)  # a topic nobody watches: its messages are not built
        self.ids = range(1, n + 1)
        self.trails: dict[int, deque] = {i: deque(maxlen=trail) for i in self.ids}
        self.u: dict[int, np.ndarray] = {}  # step -> (n, 3) the cloud's u (NaN: not in yet)
        self.sent: dict[int, np.ndarray] = {}
        self.edge: dict[int, dict[str, np.ndarray]] = {}  # step -> u_hat (n, 3), mode (n,)
        self.state: dict[int, np.ndarray] = {}  # state index -> (n, 6) edge p, v
        self.newest_edge = self.newest_cloud = -1  # newest step the edges / the cloud have reached
        self.dropped = 0  # pending steps given up (their other side never came)
        self.closed_state = self.closed_control = 0  # steps below were sent or given up: later parts dropped
        self.latest: dict[str, tuple[int, dict[str, Any]]] = {}  # topic -> last message, for a late viewer

    def ns(self, step: int) -> int:
        return C.step_ns(self.start_ns, step, self.dt)

    def static(self, topic: str | None = None) -> Out:
        """What a late viewer of ``topic`` (None: both) gets: on ``/scene`` the static scene (obstacles,
        walls) and the newest formation, on ``/fleet/tracks`` the newest tracks."""
        out: Out = []
        if self.scenario is not None and topic in (None, C.SCENE):
            out.append((C.SCENE, self.start_ns, C.static_scene(self.start_ns, self.scenario)))
        for t in (C.SCENE, C.TRACKS):
            if topic in (None, t) and t in self.latest:
                out.append((t, *self.latest[t]))
        return out

    # ------------------------------------------------------------------ streams

    def on_edge_log(self, chunk: Any) -> Out:
        b = chunk.batch
        i, k0 = b.uav - 1, b.step0
        if not 1 <= b.uav <= self.n:
            return []
        out: Out = []
        first = 0 if k0 == 0 else 1  # row 0 repeats the previous chunk's last state
        pose_t, spikes_t = C.uav_topic(b.uav, "edge_pose"), C.uav_topic(b.uav, "spikes")
        want_pose, want_spikes = self.wanted(pose_t), self.wanted(spikes_t)
        p, v, spikes = b.p.tolist(), b.v.tolist(), b.spikes.tolist()  # Python floats: cheaper to build from
        for j in range(first, b.n + 1):
            k = k0 + j
            if k % self.stride:
                continue
            if want_pose:
                out.append((pose_t, self.ns(k), C.pose_msg(self.ns(k), p[j], v[j])))
            if k < self.closed_state:
                continue
            row = self.state.get(k)
            if row is None:
                row = self.state[k] = np.full((self.n, 6), np.nan)
            row[i, :3], row[i, 3:] = b.p[j], b.v[j]
        for j in range(b.n):
            k = k0 + j
            if k % self.stride:
                continue
            if want_spikes:
                out.append((spikes_t, self.ns(k), C.spikes_msg(self.ns(k), k, b.uav, spikes[j], [])))
            if k < self.closed_control:
                continue
            e = self.edge.get(k)
            if e is None:
                e = self.edge[k] = {"u_hat": np.full((self.n, 3), np.nan), "mode": np.full(self.n, -1)}
            e["u_hat"][i], e["mode"][i] = b.u_hat[j], chunk.modes[j]
        self.newest_edge = max(self.newest_edge, k0 + b.n)
        return out + self._complete(range(k0, k0 + b.n + 1))

    def on_cloud_record(self, c: Any) -> Out:
        if c.uavs != self.n:
            return []
        out: Out = []
        first = 0 if c.step0 == 0 else 1
        twin_t = {i: C.uav_topic(i, "twin_pose") for i in self.ids if self.wanted(C.uav_topic(i, "twin_pose"))}
        want_fleet = self.wanted(C.FLEET_TWIN)
        tp, tv = c.twin_p.tolist(), c.twin_v.tolist()
        for j in range(first, c.n + 1):
            k, ns = c.step0 + j, self.ns(c.step0 + j)
            if k % self.stride:
                continue
            for i, topic in twin_t.items():
                out.append((topic, ns, C.pose_msg(ns, tp[j][i - 1], tv[j][i - 1])))
            if want_fleet:
                out.append((C.FLEET_TWIN, ns, C.poses_msg(ns, tp[j], tv[j])))
        for j in range(c.n):
            k, ns = c.step0 + j, self.ns(c.step0 + j)
            if k >= self.closed_control and k % self.stride == 0:
                self.u[k], self.sent[k] = np.asarray(c.u[j]), np.asarray(c.sent[j], bool)
            if k % self.scene_every == 0:
                msg = C.formation_scene(ns, k * self.dt, c.targets[j], self.scenario)
                self.latest[C.SCENE] = (ns, msg)
                out.append((C.SCENE, ns, msg))
        self.newest_cloud = max(self.newest_cloud, c.step0 + c.n)
        return out + self._complete(range(c.step0, c.step0 + c.n + 1))

    def _complete(self, steps: Iterable[int]) -> Out:
        """Messages of the steps that now have every part, then of those given up: a fleet pose once the
        edges are ``horizon`` steps past it; a control once both the edges and the cloud are (or either
        is ``4 * horizon`` past it: the other side is down)."""
        out: Out = []
        for k in steps:
            out += self._control(k, force=False) + self._fleet_edge(k, force=False)
        h = self.horizon
        self.closed_state = max(self.closed_state, self.newest_edge - h)
        self.closed_control = max(self.closed_control, min(self.newest_edge, self.newest_cloud) - h,
                                  max(self.newest_edge, self.newest_cloud) - 4 * h)
        for k in sorted(x for x in set(self.edge) | set(self.u) if x < self.closed_control):
            out += self._control(k, force=True)
        for k in sorted(x for x in self.state if x < self.closed_state):
            out += self._fleet_edge(k, force=True)
        return out

    def _control(self, k: int, force: bool) -> Out:
        e, u = self.edge.get(k), self.u.get(k)
        if e is None or u is None:
            if force:  # one side never came (a UAV or the cloud was down): nothing to compare
                self.edge.pop(k, None), self.u.pop(k, None), self.sent.pop(k, None)
                self.dropped += 1
            return []
        have = e["mode"] >= 0
        if not (force or have.all()):
            return []
        out: Out = []
        ns = self.ns(k)
        uu, uh, sent, mode = u.tolist(), e["u_hat"].tolist(), self.sent[k].tolist(), e["mode"].tolist()
        for i in self.ids:
            if have[i - 1] and self.wanted(C.uav_topic(i, "control")):
                out.append((C.uav_topic(i, "control"), ns,
                            C.control_msg(ns, k, i, uu[i - 1], uh[i - 1], sent[i - 1], mode[i - 1])))
        del self.edge[k], self.u[k], self.sent[k]
        return out

    def _fleet_edge(self, k: int, force: bool) -> Out:
        row = self.state.get(k)
        if row is None or not (force or np.isfinite(row[:, 0]).all()):
            return []
        del self.state[k]
        ns = self.ns(k)
        rows = row.tolist()
        out: Out = [(C.FLEET_EDGE, ns, C.poses_msg(ns, [r[:3] for r in rows], [r[3:] for r in rows]))] \
            if self.wanted(C.FLEET_EDGE) else []
        if k % (C.trail_every(self.scene_every) * self.stride) == 0:
            for i in self.ids:
                self.trails[i].append(row[i - 1, :3])
        if k % self.scene_every < self.stride:  # once per scene_every steps
            msg = C.tracks_scene(ns, self.trails)
            self.latest[C.TRACKS] = (ns, msg)
            out.append((C.TRACKS, ns, msg))
        return out

    # ------------------------------------------------------------------ faults

    def _fault(self, level: int, text: str, step: int | None = None) -> Out:
        ns = self.ns(max(self.newest_edge, self.newest_cloud, 0) if step is None else step)
        return [(C.FAULTS, ns, C.log_msg(ns, level, text))]

    def on_chaos_command(self, cmd: Any) -> Out:
        when = "now" if cmd.from_step < 0 else f"from {cmd.units[:-1]} {cmd.from_step}"
        roles = ",".join(cmd.roles) or "every link"
        if cmd.op == "inject":
            f = dict(cmd.fault or {})
            what = f.get("kind", "fault")
            target = f.get("target", f.get("link", ""))
            text = " ".join(str(x) for x in ("inject", what, target, f"(id {cmd.id})", when, "on", roles) if x != "")
            return self._fault(C.LOG_WARNING, text)
        return self._fault(C.LOG_INFO, f"clear {','.join(cmd.ids) or 'every fault'} (id {cmd.id}) {when} on {roles}")

    def on_fate(self, note: Any) -> Out:
        tail = f", comes at step {note.release_step}" if note.fate == "delayed" else ""
        return self._fault(C.LOG_WARNING, f"{note.kind} of UAV {note.uav} seq {note.seq} (step {note.step}) "
                                          f"{note.fate}{tail}", step=note.step)

    def on_alive(self, who: str, alive: bool) -> Out:
        return self._fault(C.LOG_INFO if alive else C.LOG_WARNING, f"{who} {'up' if alive else 'gone'}")
