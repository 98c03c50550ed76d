"""docs/foxglove_export.png from an exported MCAP file: what Foxglove shows, drawn with matplotlib
from nothing but the file (the `mcap` reader): the top view of the 3D panel (CVT cells, targets,
obstacles, walls and every UAV's trajectory line with its label), u against u_hat of one UAV, and
its spike counts.

    neurotwin sim --scenario flock6 --steps 1500 --out runs/fig --quiet --no-report
    neurotwin export runs/fig --mcap
    python docs/foxglove_figure.py runs/fig/run.mcap docs/foxglove_export.png
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from mcap.reader import make_reader  # noqa: E402


def read(path: str, uav: int = 1):
    scene, tracks, control, spikes = {}, None, [], []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["neurotwin"]
        for _sch, ch, m in reader.iter_messages(topics=["/scene", "/fleet/tracks", f"/uav/{uav}/control",
                                                        f"/uav/{uav}/spikes"]):
            msg = json.loads(m.data)
            if ch.topic == "/scene":
                scene.update({e["id"]: e for e in msg["entities"]})  # the newest of every entity
            elif ch.topic == "/fleet/tracks":
                tracks = msg
            elif ch.topic.endswith("/control"):
                control.append((m.log_time, msg))
            else:
                spikes.append((m.log_time, msg["count"]))
    return meta, scene, tracks, control, spikes


def main(path: str, out: str, uav: int = 1) -> None:
    meta, scene, tracks, control, spikes = read(path, uav)
    t0 = int(meta["started_unix_ns"])
    fig = plt.figure(figsize=(12, 6.5))
    top = fig.add_subplot(1, 2, 1)
    for line in scene.get("walls", {}).get("lines", []):
        pts = line["points"]
        for a, b in zip(pts[::2], pts[1::2], strict=True):
            top.plot([a["x"], b["x"]], [a["y"], b["y"]], color="0.6", lw=1)
    for cell in scene.get("cvt_cells", {}).get("lines", []):
        xs = [p["x"] for p in cell["points"]] + [cell["points"][0]["x"]]
        ys = [p["y"] for p in cell["points"]] + [cell["points"][0]["y"]]
        top.plot(xs, ys, color="tab:blue", lw=0.8, alpha=0.7)
    obstacles = scene.get("obstacles", {})
    for s in obstacles.get("spheres", []) + obstacles.get("cylinders", []):
        p, r = s["pose"]["position"], s["size"]["x"] / 2
        top.add_patch(plt.Circle((p["x"], p["y"]), r, color="0.4", alpha=0.6))
    for s in obstacles.get("cubes", []):
        p, d = s["pose"]["position"], s["size"]
        top.add_patch(plt.Rectangle((p["x"] - d["x"] / 2, p["y"] - d["y"] / 2), d["x"], d["y"], color="0.4", alpha=0.6))
    for s in scene.get("targets", {}).get("spheres", []):
        top.plot(s["pose"]["position"]["x"], s["pose"]["position"]["y"], "kx", ms=6)
    for e in tracks["entities"] if tracks else []:
        for line in e["lines"]:
            c = line["color"]
            top.plot([p["x"] for p in line["points"]], [p["y"] for p in line["points"]], lw=1.5,
                     color=(c["r"], c["g"], c["b"]))
        for t in e["texts"]:
            top.annotate(t["text"], (t["pose"]["position"]["x"], t["pose"]["position"]["y"]), fontsize=8)
    top.set_aspect("equal")
    top.set_title(f"/scene + /fleet/tracks (top view), {meta['scenario']}, seed {meta['seed']}")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    series = defaultdict(list)
    for ns, c in control:
        t = (ns - t0) / 1e9
        for a in "xy":
            series[f"u.{a}"].append((t, c["u"][a]))
            series[f"u_hat.{a}"].append((t, c["u_hat"][a]))
    ax = fig.add_subplot(2, 2, 2)
    for name, style in (("u.x", "-"), ("u_hat.x", "--"), ("u.y", "-"), ("u_hat.y", "--")):
        ts, vs = zip(*series[name], strict=True)
        ax.plot(ts, vs, style, lw=1, label=f"/uav/{uav}/control.{name}")
    ax.set_ylabel("m/s$^2$")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("u vs u_hat (Plot panel)")
    sp = fig.add_subplot(2, 2, 4, sharex=ax)
    ts, counts = zip(*[((ns - t0) / 1e9, n) for ns, n in spikes], strict=True)
    sp.vlines(ts, 0, counts, lw=0.6)
    sp.set_xlabel("s since the run's start")
    sp.set_ylabel(f"/uav/{uav}/spikes.count")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
