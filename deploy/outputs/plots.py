"""The run report's figures (matplotlib, Agg backend: headless). One function per PNG.

The data come from `deploy.outputs.report` (pure); this module only draws. Figure numbers refer to the
paper: CVT cells (Fig. 5, 9), twin vs edge trajectories (Fig. 6, 10), u vs u_hat (Fig. 7), spike
rasters (Fig. 8, 11), spikes per UAV (Tables 4, 6).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from common.scenario import Obstacle  # noqa: E402
from deploy.outputs import report as R  # noqa: E402

DPI = 110
FAULT_COLORS = ("tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


def _colors(n: int) -> list[Any]:
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def _region_and_obstacles(ax: Any, run: R.Run, cells: bool) -> None:
    lo, hi = R.region_box(run)
    sites = R.base_targets(run.record)
    if cells and np.all(np.isfinite(sites)):
        xs, ys, labels = R.cvt_cells(lo, hi, sites)
        ax.pcolormesh(xs, ys, labels, cmap="tab20" if run.n > 10 else "tab10", alpha=0.18, shading="nearest",
                      vmin=0, vmax=(20 if run.n > 10 else 10) - 1)
        ax.contour(xs, ys, labels, levels=np.arange(run.n) + 0.5, colors="0.35", linewidths=0.7)
    ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, ec="k", lw=1.2,
                           label="region Q"))
    if run.scenario is not None:
        room = run.scenario.room
        ax.add_patch(Rectangle(room.lo[:2], room.hi[0] - room.lo[0], room.hi[1] - room.lo[1], fill=False,
                               ec="0.45", lw=2.0, ls="-.", label="walls"))
        for j, o in enumerate(run.scenario.obstacles):
            ax.add_patch(_footprint(o, 0.0, color="0.25", alpha=0.8, label="obstacle" if j == 0 else None))
            if run.r_s:
                ax.add_patch(_footprint(o, run.r_s, fill=False, ls=":", ec="0.25",
                                        label="obstacle + r_s" if j == 0 else None))


def _footprint(o: Obstacle, grow: float, **style: Any) -> Any:
    """An obstacle's top-view outline, grown by ``grow`` (a box's corners stay square)."""
    if o.shape == "box":
        lo, hi = np.array(o.lo[:2]) - grow, np.array(o.hi[:2]) + grow
        return Rectangle(tuple(lo), *(hi - lo), **style)
    return Circle(o.center[:2], o.radius + grow, **style)


def _draw_obstacle_3d(ax: Any, o: Obstacle, floor: float, ceiling: float) -> None:
    """A wireframe of a sphere, a floor-to-ceiling cylinder or a box."""
    if o.shape == "sphere":
        uu, vv = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
        cx, cy, cz = o.center
        ax.plot_wireframe(cx + o.radius * np.cos(uu) * np.sin(vv), cy + o.radius * np.sin(uu) * np.sin(vv),
                          cz + o.radius * np.cos(vv), color="0.3", lw=0.5)
        return
    lo, hi = o.bounds(floor, ceiling)
    if o.shape == "cylinder":
        uu, zz = np.mgrid[0:2 * np.pi:24j, lo[2]:hi[2]:6j]
        ax.plot_wireframe(o.center[0] + o.radius * np.cos(uu), o.center[1] + o.radius * np.sin(uu), zz,
                          color="0.3", lw=0.5)
        return
    for a in range(3):  # the 12 edges: 4 along each axis
        b, c = [i for i in range(3) if i != a]
        for yb in (lo[b], hi[b]):
            for yc in (lo[c], hi[c]):
                seg = np.zeros((2, 3))
                seg[:, a] = (lo[a], hi[a])
                seg[:, b], seg[:, c] = yb, yc
                ax.plot(*seg.T, color="0.3", lw=0.7)


def plot_cvt(run: R.Run, path: Path) -> Path:
    """Fig. 5 / 9: the CVT cells of the region and each UAV's assigned generator (its target)."""
    fig, ax = plt.subplots(figsize=(6.5, 6))
    _region_and_obstacles(ax, run, cells=True)
    sites = R.base_targets(run.record)
    colors = _colors(run.n)
    for i in range(run.n):
        ax.plot(*sites[i, :2], "o", color=colors[i], ms=8, mec="k")
        ax.annotate(f"{i + 1}", sites[i, :2], textcoords="offset points", xytext=(6, 6), fontsize=9)
    lo, hi = R.region_box(run)
    pad = 0.05 * max(hi[:2] - lo[:2])
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"CVT cells and assigned targets (z = {sites[0, 2]:.2g} m)")
    return _save(fig, path)


def plot_trajectories_top(run: R.Run, path: Path) -> Path:
    """Fig. 6 / 10, top view: twin (solid) vs edge (dashed) paths over the CVT cells, targets, obstacles."""
    rec = run.record
    fig, ax = plt.subplots(figsize=(9, 6))
    _region_and_obstacles(ax, run, cells=True)
    colors = _colors(run.n)
    for i in range(run.n):
        c = colors[i]
        ax.plot(rec.twin_p[:, i, 0], rec.twin_p[:, i, 1], "-", color=c, lw=1.6, alpha=0.8)
        ax.plot(rec.edge_p[:, i, 0], rec.edge_p[:, i, 1], "--", color="k", lw=0.8, alpha=0.9)
        ax.plot(*rec.edge_p[0, i, :2], "o", color=c, mec="k", ms=5)
        ax.plot(*rec.edge_p[-1, i, :2], "s", color=c, mec="k", ms=5)
        ax.annotate(f"{i + 1}", rec.edge_p[-1, i, :2], textcoords="offset points", xytext=(4, 4), fontsize=8)
    t0, t1 = rec.targets[0], rec.targets[-1]
    ax.plot(t0[:, 0], t0[:, 1], "x", color="k", ms=7, label="targets t = 0")
    if not np.allclose(t0, t1):
        ax.plot(t1[:, 0], t1[:, 1], "+", color="k", ms=9, label="targets at end")
    ax.plot([], [], "-", color="0.4", lw=1.6, label="virtual twin")
    ax.plot([], [], "--", color="k", lw=0.8, label="edge (SNN)")
    ax.plot([], [], "o", color="0.6", mec="k", label="start")
    ax.plot([], [], "s", color="0.6", mec="k", label="end")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Twin vs edge trajectories, top view")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return _save(fig, path)


def plot_trajectories_3d(run: R.Run, path: Path) -> Path:
    """Fig. 6 / 10 in 3D: twin vs edge paths, targets and obstacles."""
    rec = run.record
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    colors = _colors(run.n)
    for i in range(run.n):
        ax.plot(*rec.twin_p[:, i].T, "-", color=colors[i], lw=1.5, alpha=0.85)
        ax.plot(*rec.edge_p[:, i].T, "--", color="k", lw=0.7)
        ax.scatter(*rec.edge_p[0, i], color=colors[i], s=15)
    t0 = rec.targets[0]
    ax.scatter(t0[:, 0], t0[:, 1], t0[:, 2], marker="x", color="k", s=30, label="targets t = 0")
    if run.scenario is not None:
        room = run.scenario.room
        top = room.ceiling if np.isfinite(room.ceiling) else float(np.nanmax(rec.edge_p[..., 2])) + 1.0
        for o in run.scenario.obstacles:
            _draw_obstacle_3d(ax, o, room.floor, top)
    ax.plot([], [], "-", color="0.4", label="virtual twin")
    ax.plot([], [], "--", color="k", label="edge (SNN)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("Twin vs edge trajectories")
    ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path)


def plot_control(run: R.Run, uav: int, path: Path) -> Path:
    """Fig. 7: the cloud's u and the SNN's u_hat per axis for one UAV, and |u - u_hat|."""
    rec, i = run.record, uav - 1
    t = np.arange(rec.steps) * rec.dt
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    for a, name in enumerate("xyz"):
        ax = axes[a]
        ax.plot(t, rec.u[:, i, a], color="tab:blue", lw=1.4, label="u (cloud)")
        ax.plot(t, rec.u_hat[:, i, a], color="tab:orange", lw=1.0, ls="--", label="û (SNN)")
        ax.set_ylabel(f"u_{name} (m/s²)")
        if a == 0:
            ax.legend(loc="upper right", fontsize=8)
    err = np.linalg.norm(rec.u[:, i] - rec.u_hat[:, i], axis=1)
    axes[3].plot(t, err, color="tab:red", lw=1.0, label="|u - û|")
    sent = rec.ref_sent[:, i]
    if run.scenario is not None:
        axes[3].axhline(run.scenario.snn.error_threshold, color="0.4", ls=":", label="learning threshold")
    axes[3].set_ylabel("error (m/s²)")
    axes[3].set_xlabel("t (s)")
    axes[3].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"UAV {uav}: cloud reference vs SNN output ({int(sent.sum())} references received)")
    return _save(fig, path)


def plot_raster_uav(run: R.Run, uav: int, path: Path) -> Path:
    """Fig. 8: one UAV's spike raster (step x neuron) and its spikes per step."""
    steps, neurons = R.uav_raster(run.raster, uav)
    rec = run.record
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    ax.scatter(steps, neurons, s=1.5, marker="|", color="k", linewidths=0.6)
    n_neurons = run.report["uavs"][uav - 1]["neurons"]
    ax.set_ylim(-1, n_neurons)
    ax.set_ylabel("neuron")
    u = run.report["uavs"][uav - 1]
    ax.set_title(f"UAV {uav}: {u['spikes']} spikes, {100 * u['utilization']:.2f} % of {n_neurons * rec.steps:,}")
    ax2.plot(np.arange(rec.steps), rec.spikes[:, uav - 1], color="tab:blue", lw=0.8)
    ax2.set_ylabel("spikes / step")
    ax2.set_xlabel("time step")
    ax2.set_xlim(0, rec.steps)
    return _save(fig, path)


def plot_raster_fleet(run: R.Run, path: Path) -> Path:
    """Fig. 11: every UAV's raster stacked (UAV k's neurons in band k)."""
    rec = run.record
    neurons = max(u["neurons"] for u in run.report["uavs"])
    fig, ax = plt.subplots(figsize=(10, max(4.0, 0.55 * run.n + 1.5)))
    colors = _colors(run.n)
    for uid in range(1, run.n + 1):
        s, nn = R.uav_raster(run.raster, uid)
        ax.scatter(s, (uid - 1) * neurons + nn, s=1.0, marker="|", color=colors[uid - 1], linewidths=0.5)
        if uid > 1:
            ax.axhline((uid - 1) * neurons, color="0.8", lw=0.6)
    ax.set_yticks([(k + 0.5) * neurons for k in range(run.n)])
    ax.set_yticklabels([f"UAV {k + 1}" for k in range(run.n)], fontsize=8)
    ax.set_ylim(0, run.n * neurons)
    ax.set_xlim(0, rec.steps)
    ax.set_xlabel("time step")
    ax.set_title(f"Spike rasters of the fleet ({neurons} neurons per UAV)")
    return _save(fig, path)


def plot_spikes_table(run: R.Run, path: Path) -> Path:
    """Tables 4 / 6 as bars: spikes and utilization per UAV, ours next to the paper's where it has one."""
    from deploy.outputs.paper_tables import for_scenario

    uavs = run.report["uavs"]
    ids = np.array([u["id"] for u in uavs])
    ours = np.array([100 * u["utilization"] for u in uavs])
    table = for_scenario(run.report.get("scenario", ""))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.55 * len(ids) + 2), 4.5))
    w = 0.4 if table else 0.7
    ax.bar(ids - (w / 2 if table else 0), ours, width=w, color="tab:blue", label="this run")
    for x, y, u in zip(ids, ours, uavs, strict=True):
        ax.annotate(f"{u['spikes']}", (x - (w / 2 if table else 0), y), ha="center", va="bottom", fontsize=7,
                    rotation=90 if table else 0, xytext=(0, 2), textcoords="offset points")
    if table:
        paper = np.array([table.utilization_pct(int(i)) or np.nan for i in ids])
        ax.bar(ids + w / 2, paper, width=w, color="tab:gray", label=f"paper {table.name}")
    ax.set_xticks(ids)
    ax.set_xlabel("UAV")
    ax.set_ylabel("utilization (% of available spikes)")
    ax.set_title("Spikes per UAV (labels: spike counts, this run)")
    ax.legend()
    return _save(fig, path)


def _fault_axis(ax: Any, faults: Sequence[R.Fault], t_end: float) -> None:
    kinds = sorted({f.kind for f in faults})
    lanes = sorted({(f.kind, f.target) for f in faults})
    for j, (kind, target) in enumerate(lanes):
        for f in faults:
            if (f.kind, f.target) == (kind, target):
                ax.barh(j, max(f.end_s - f.start_s, t_end * 0.002), left=f.start_s, height=0.6,
                        color=FAULT_COLORS[kinds.index(kind) % len(FAULT_COLORS)])
    ax.set_yticks(range(len(lanes)))
    ax.set_yticklabels([f"{k} {t}" for k, t in lanes], fontsize=7)
    ax.set_ylim(-0.7, max(len(lanes), 1) - 0.3)
    ax.set_ylabel("faults")


def plot_safety(run: R.Run, path: Path) -> Path:
    """Twin-edge deviation, nearest-neighbour distance against r_s and obstacle clearance over time; for a
    chaos run the fault timeline below (and fault intervals shaded in every panel)."""
    rec, t = run.record, run.t
    clearance = R.obstacle_clearance(rec.edge_p, run.scenario)
    fl = R.faults(run.report)
    panels = ["dev", "sep"] + (["clr"] if clearance is not None else []) + (["faults"] if fl else [])
    ratios = [3 if p != "faults" else max(1.0, 0.35 * len({(f.kind, f.target) for f in fl})) for p in panels]
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.6 * len(panels) + 0.5), sharex=True,
                             gridspec_kw={"height_ratios": ratios})
    axes = np.atleast_1d(axes)
    colors = _colors(run.n)
    dev = R.deviation(rec)
    nn = R.nearest_neighbour_distance(rec.edge_p)
    for p, ax in zip(panels, axes, strict=True):
        if p == "dev":
            for i in range(run.n):
                ax.plot(t, dev[:, i], color=colors[i], lw=0.9, label=f"UAV {i + 1}")
            ax.set_ylabel("|p_edge - p_twin| (m)")
            ax.set_title("Twin-edge deviation, separation and clearance")
            ax.legend(fontsize=7, ncol=min(run.n, 8), loc="upper left")
        elif p == "sep":
            for i in range(run.n):
                ax.plot(t, nn[:, i], color=colors[i], lw=0.8)
            ax.plot(t, nn.min(axis=1), color="k", lw=1.4, label="fleet minimum")
            if run.r_s:
                ax.axhline(run.r_s, color="tab:red", ls="--", label=f"r_s = {run.r_s:g} m")
            ax.set_ylabel("nearest UAV (m)")
            ax.set_ylim(bottom=0)
            ax.legend(fontsize=7, loc="upper right")
        elif p == "clr":
            assert clearance is not None
            for i in range(run.n):
                ax.plot(t, clearance[:, i], color=colors[i], lw=0.8)
            ax.plot(t, clearance.min(axis=1), color="k", lw=1.4, label="fleet minimum")
            ax.axhline(0.0, color="tab:red", lw=1.0, label="surface")
            if run.r_s:
                ax.axhline(run.r_s, color="tab:red", ls="--", label=f"r_s = {run.r_s:g} m")
            ax.set_ylabel("obstacle clearance (m)")
            ax.set_ylim(bottom=min(0.0, float(np.nanmin(clearance))) - 0.1,
                        top=min(float(np.nanmax(clearance)), 4 * (run.r_s or 1.0) + 1))
            ax.legend(fontsize=7, loc="upper right")
        else:
            _fault_axis(ax, fl, float(t[-1]))
        if p != "faults":
            for f in fl:
                ax.axvspan(f.start_s, f.end_s, color="tab:red", alpha=0.07)
    axes[-1].set_xlabel("t (s)")
    axes[-1].set_xlim(0, t[-1])
    return _save(fig, path)


def plot_bandwidth(run: R.Run, path: Path) -> Path:
    """Cumulative control-link messages and bytes against continuous streaming."""
    s = R.link_series(run)
    bw = run.report["fleet"]["bandwidth"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    a1.plot(s.t, s.ref_msgs + s.state_msgs, color="tab:blue", lw=1.6, label="control link (ref + state)")
    a1.plot(s.t, s.ref_msgs, color="tab:green", lw=1.0, label="references")
    a1.plot(s.t, s.state_msgs, color="tab:purple", lw=1.0, label="states")
    a1.plot(s.t, s.baseline_msgs, color="k", ls="--", label="continuous baseline")
    a1.set_ylabel("messages (cumulative)")
    a1.legend(fontsize=8)
    a1.set_title(f"Control-link traffic: {100 * bw['saving']:.1f} % fewer bytes than continuous streaming")
    a2.plot(s.t, s.bytes / 1e3, color="tab:blue", lw=1.6, label="control link")
    a2.plot(s.t, s.baseline_bytes / 1e3, color="k", ls="--", label="continuous baseline")
    a2.set_ylabel("kB (cumulative)")
    a2.set_xlabel("t (s)")
    a2.legend(fontsize=8)
    for f in R.faults(run.report):
        for ax in (a1, a2):
            ax.axvspan(f.start_s, f.end_s, color="tab:red", alpha=0.07)
    return _save(fig, path)


def write_plots(run: R.Run, uav: int) -> list[Path]:
    """Every report figure into the run folder; returns their paths."""
    d = run.dir
    return [
        plot_cvt(run, d / "cvt.png"),
        plot_trajectories_top(run, d / "trajectories_top.png"),
        plot_trajectories_3d(run, d / "trajectories_3d.png"),
        plot_control(run, uav, d / f"control_uav{uav}.png"),
        plot_raster_uav(run, uav, d / f"raster_uav{uav}.png"),
        plot_raster_fleet(run, d / "raster_fleet.png"),
        plot_spikes_table(run, d / "spikes_per_uav.png"),
        plot_safety(run, d / "safety.png"),
        plot_bandwidth(run, d / "bandwidth.png"),
    ]


def plot_sweep(rows: Sequence[dict[str, Any]], path: Path, title: str = "schedules") -> Path:
    """Bandwidth saving vs max twin-edge deviation (log) and vs utilization, one row per twin-sync mode,
    the Pareto front (max saving, min deviation) joined and circled."""
    syncs = sorted({r["sync"] for r in rows}, reverse=True)
    fig, axes = plt.subplots(len(syncs), 2, figsize=(12, 4.6 * len(syncs)), squeeze=False)
    kinds = {"paper": ("tab:red", "*"), "periodic": ("tab:blue", "o"), "event": ("tab:green", "^")}
    for row_axes, sync in zip(axes, syncs, strict=True):
        group = [r for r in rows if r["sync"] == sync]
        sv = np.array([100 * r["saving"] for r in group])
        dv = np.array([r["deviation_max_m"] for r in group])
        ut = np.array([100 * r["utilization_mean"] for r in group])
        front = np.array([bool(r.get("pareto")) for r in group])
        for ax, x, xlabel in ((row_axes[0], dv, "max twin-edge deviation (m)"),
                              (row_axes[1], ut, "SNN utilization mean (%)")):
            for r, xi, yi in zip(group, x, sv, strict=True):
                c, m = kinds[r["kind"]]
                ax.plot(xi, yi, m, color=c, ms=10 if m == "*" else 7, mec="k", mew=0.5)
                ax.annotate(r["schedule"], (xi, yi), fontsize=6.5, xytext=(4, 3), textcoords="offset points")
            if front.any():
                ax.plot(x[front], sv[front], "o", ms=14, mfc="none", mec="k", mew=1.2)
            ax.axhline(95, color="0.5", ls=":", lw=1)
            ax.set_xlabel(xlabel)
            ax.set_ylabel("bandwidth saving (%)")
            ax.grid(alpha=0.3)
        if front.any():
            order = np.argsort(dv[front])
            row_axes[0].plot(dv[front][order], sv[front][order], "-", color="k", lw=0.8, label="Pareto front")
        if np.all(dv > 0):
            row_axes[0].set_xscale("log")
            subs = (1.0, 2.0, 5.0) if np.log10(dv.max() / dv.min()) < 2 else (1.0,)
            row_axes[0].xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=subs))
            row_axes[0].xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x:g}"))
            row_axes[0].xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        paper = [r for r in group if r["schedule"] == "paper"]
        if paper:
            row_axes[0].axvline(paper[0]["deviation_max_m"], color="tab:red", ls=":", lw=1,
                                label="paper's max deviation")
        for k, (c, m) in kinds.items():
            row_axes[0].plot([], [], m, color=c, mec="k", label=k)
        row_axes[0].plot([], [], ":", color="0.5", label="95 % goal")
        row_axes[0].legend(fontsize=8, loc="lower right")
        row_axes[0].set_title(f"{title}, twin sync {'on' if sync else 'off'}: saving vs deviation")
        row_axes[1].set_title(f"twin sync {'on' if sync else 'off'}: saving vs utilization (circled: Pareto)")
    fig.tight_layout()
    return _save(fig, path)
