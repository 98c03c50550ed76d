"""`neurotwin bench`: measured costs of every layer, in one table (issue 7).

Rows (each with its goal or the anchor it is compared with):

- SNN us/step, one `SpikeCodingNetwork` stepped from Python, quiet (no reference, no spike) and
  active (a reference arrived) steps at N = 100, 150, 1000 on the paper's schedule; the literal
  reference network at N = 150; a `SpikeCodingNetworkBatch` of M networks, per network;
- cloud us/step (`CloudCore.step`: control law eq. 7-10, schedule, twin) for 6, 15, 100 and 1000
  UAVs, and the plan (Lloyd CVT + assignment) time; the authors' MATLAB case study 2 redone
  (8 UAVs, 4 obstacles, 1426 steps of 0.1 s, Lloyd 1000 samples x 100 iterations);
- in-process sim wall time (`deploy.launcher.sim.run_sim`) and simulated seconds per wall second;
- fleet wall time (`deploy.launcher.fleet.run_fleet`: start-up, stepping, report writing), Zenoh overhead per
  lockstep step (fleet stepping minus sim stepping, per step), RSS of the edge processes; start-up
  and stepping against issue 3's targets for this 2-vCPU machine (`FLEET_GOALS`, one process per
  UAV); ``--agents-per-process K`` hosts K agents in each edge process instead. Each fleet runs
  ``--repeat`` times (default 3; flock6 and deploy15 take turns, so a slow spell of the machine
  falls on both): a row shows the median, the start-up and stepping rows also the range, and the
  targets are judged on the median;
- memory of one `EdgeCore` (tracemalloc).

``--quick`` skips the slow rows (1000 UAVs, N = 1000, the fleets); ``--fleet-only`` measures only
the sims and the fleets; ``--json FILE`` saves every number. Timings are medians where a row
repeats; the machine's load shows up in them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from common.scenario import Obstacle, Scenario, load_builtin

DT = 0.01


# --------------------------------------------------------------------------- SNN


def _paper_signal(k: int, phase: np.ndarray | float = 0.0) -> np.ndarray:
    t = k * DT
    return np.stack([np.sin(0.5 * t + phase), np.cos(0.3 * t + phase), 0.5 * np.sin(0.7 * t + phase)], axis=-1)


def _sent(k: int) -> bool:
    return k < 50 or k % 5 == 0


def snn_single(n: int, steps: int = 2000, literal: bool = False) -> dict[str, float]:
    """Median us of quiet and active steps of one network at N = n (flock6's Table 5 parameters)."""
    from common.snn import LiteralSpikeCodingNetwork, SpikeCodingNetwork

    params = dataclasses.replace(load_builtin("flock6").snn, neurons=n)
    cls = LiteralSpikeCodingNetwork if literal else SpikeCodingNetwork
    net = cls(params, DT, 3, seed=1)
    quiet, active = [], []
    for k in range(steps):
        u = _paper_signal(k) if _sent(k) else None
        before = net.spikes_total
        t0 = time.perf_counter()
        net.step(u)
        el = time.perf_counter() - t0
        if k < 100:
            continue
        if u is not None:
            active.append(el)
        elif net.spikes_total == before:
            quiet.append(el)
    return {"quiet_us": 1e6 * float(np.median(quiet)), "active_us": 1e6 * float(np.median(active)),
            "mean_us": 1e6 * float(np.mean(quiet + active))}


def snn_batch(n: int, m: int, steps: int = 1000) -> dict[str, float]:
    """Per-network us of quiet and active steps of a batch of m networks at N = n."""
    from common.snn_batch import SpikeCodingNetworkBatch

    params = dataclasses.replace(load_builtin("flock6").snn, neurons=n)
    batch = SpikeCodingNetworkBatch(params, DT, [[1, i] for i in range(m)])
    phase = 0.1 * np.arange(m)
    quiet, active = [], []
    for k in range(steps):
        u = _paper_signal(k, phase) if _sent(k) else None
        t0 = time.perf_counter()
        batch.step(u)
        el = (time.perf_counter() - t0) / m
        if k >= 100:
            (active if u is not None else quiet).append(el)
    # the paper's schedule after the learning phase: 4 quiet steps, then 1 active
    q, a = float(np.median(quiet)), float(np.median(active))
    return {"quiet_us": 1e6 * q, "active_us": 1e6 * a, "schedule_mean_us": 1e6 * (4 * q + a) / 5}


# --------------------------------------------------------------------------- cloud


def cloud_steps(scenario: Scenario, steps: int) -> dict[str, float]:
    """Plan time (Lloyd + assignment) and median us of `CloudCore.step` over ``steps`` steps (twin open loop)."""
    from cloud_service.core import CloudCore
    from cloud_service.formation import FormationPlan

    t0 = time.perf_counter()
    plan = FormationPlan.build(scenario)
    plan_s = time.perf_counter() - t0
    cloud = CloudCore(scenario, plan=plan)
    times = []
    for k in range(steps):
        t0 = time.perf_counter()
        cloud.step(k)
        times.append(time.perf_counter() - t0)
    return {"plan_s": plan_s, "step_us": 1e6 * float(np.median(times)), "step_mean_us": 1e6 * float(np.mean(times)),
            "steps": steps}


def matlab_case_study_2() -> Scenario:
    """The authors' MATLAB cloud run, redone: 8 UAVs, 4 obstacles, 1426 steps of 0.1 s, Lloyd
    1000 samples x 100 iterations (flock6's gains and region; obstacles on the flock's path)."""
    sc = load_builtin("flock6")
    starts = [[-2.0 - 1.5 * (i % 2), 0.5 + 1.0 * (i // 2), 4.0] for i in range(8)]
    obstacles = (Obstacle((6.0, 0.86, 5.0), 0.3), Obstacle((7.5, 3.15, 5.0), 0.3),
                 Obstacle((9.0, 2.0, 5.0), 0.3), Obstacle((11.0, 1.2, 5.0), 0.3))
    return dataclasses.replace(
        sc, name="matlab-cs2", n_uavs=8, dt=0.1, duration_s=142.6, obstacles=obstacles,
        start=dataclasses.replace(sc.start, positions=tuple(tuple(p) for p in starts)),
        lloyd=dataclasses.replace(sc.lloyd, samples=1000, iterations=100), source_text="")


def matlab_row() -> dict[str, float]:
    sc = matlab_case_study_2()
    r = cloud_steps(sc, sc.steps)
    total = r["plan_s"] + r["steps"] * r["step_mean_us"] * 1e-6
    return {**r, "total_s": total}


# --------------------------------------------------------------------------- sim and fleet


def sim_run(scenario: Scenario) -> dict[str, float]:
    from deploy.launcher.sim import run_sim

    t0 = time.perf_counter()
    result = run_sim(scenario)
    wall = time.perf_counter() - t0
    step = result.timings["stepping_s"]
    return {"wall_s": wall, "setup_s": result.timings["setup_s"], "stepping_s": step, "steps": scenario.steps,
            "sim_per_wall": scenario.steps * scenario.dt / step}


def _edge_memory_kb() -> tuple[list[int], list[int]]:
    """VmRSS and Pss (kB) of the edge-agent processes among this process's descendants: started
    as ``python -m deploy.launcher.process edge``, or forked from the zygote (``comm`` ``edge<id>``). Pss
    splits pages shared with the zygote and the other services among them; RSS counts them whole."""
    me = os.getpid()
    parents: dict[int, int] = {}
    edges: set[int] = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            pid = int(entry)
            with open(f"/proc/{entry}/stat") as f:
                parents[pid] = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                line = f.read().replace(b"\0", b" ").decode(errors="replace")
            with open(f"/proc/{entry}/comm") as f:
                comm = f.read().strip()
        except (OSError, IndexError, ValueError):
            continue
        if ("deploy.launcher.process" in line and " edge " in f" {line} ") or comm.startswith("edge"):
            edges.add(pid)

    def descends(pid: int) -> bool:
        for _ in range(10):
            pid = parents.get(pid, 0)
            if pid == me:
                return True
            if pid <= 1:
                return False
        return False

    rss, pss = [], []
    for pid in sorted(p for p in edges if descends(p)):
        for path, key, into in ((f"/proc/{pid}/status", "VmRSS:", rss), (f"/proc/{pid}/smaps_rollup", "Pss:", pss)):
            try:
                with open(path) as f:
                    for row in f:
                        if row.startswith(key):
                            into.append(int(row.split()[1]))
                            break
            except OSError:
                pass
    return rss, pss


# issue 3's targets, set on a 2-vCPU machine for one edge process per UAV: seconds
FLEET_GOALS: dict[str, dict[str, float]] = {
    "flock6": {"startup_s": 2.0, "stepping_s": 4.0},
    "deploy15": {"startup_s": 2.0, "stepping_s": 2.0},
}


def fleet_run(scenario: Scenario, agents_per_process: int = 1) -> dict[str, float]:
    """`run_fleet` plus the report writing of `neurotwin fleet up`, timed in parts."""
    from deploy.launcher.fleet import run_fleet
    from deploy.outputs.summary import finish_run

    rss: list[int] = []
    pss: list[int] = []

    def sample(done: int, _rec) -> None:
        if not rss and done >= min(100, scenario.steps):
            r, p = _edge_memory_kb()
            rss.extend(r)
            pss.extend(p)

    with tempfile.TemporaryDirectory(prefix="neurotwin-bench-") as tmp:
        run_dir = Path(tmp) / "run"
        t0 = time.perf_counter()
        result = run_fleet(scenario, run_dir, on_batch=sample, agents_per_process=agents_per_process)
        t_fleet = time.perf_counter() - t0
        t1 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            finish_run(scenario, result, "fleet", t_fleet, None, True, run_dir=run_dir, exit_on_violation=False)
        t_report = time.perf_counter() - t1
    step = float(result.timings["stepping_s"])
    startup = float(result.timings["startup_s"])
    return {"wall_s": t_fleet + t_report, "startup_s": startup, "stepping_s": step,
            "stop_s": t_fleet - startup - step, "report_s": t_report, "steps": scenario.steps,
            "sim_per_wall": scenario.steps * scenario.dt / step,
            "edge_rss_mb": (float(np.median(rss)) / 1024.0) if rss else math.nan,
            "edge_pss_mb": (float(np.median(pss)) / 1024.0) if pss else math.nan}


_SPREAD_KEYS = ("startup_s", "stepping_s")


def fleet_summary(runs: list[dict[str, float]]) -> dict[str, float]:
    """The median of every number over ``runs`` (`fleet_run` results), plus ``runs`` and the
    min / max of start-up and stepping (``<key>_min``, ``<key>_max``)."""
    if not runs:
        raise ValueError("no fleet runs to summarise")
    out: dict[str, float] = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    for k in _SPREAD_KEYS:
        out[f"{k}_min"] = min(r[k] for r in runs)
        out[f"{k}_max"] = max(r[k] for r in runs)
    out["runs"] = len(runs)
    return out


def edge_core_memory(name: str = "flock6") -> float:
    """kB allocated (tracemalloc) by one EdgeCore and a few of its steps."""
    from edge_agent.agent import EdgeCore

    sc = load_builtin(name)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    core = EdgeCore(sc, 1, sc.start_positions()[0])
    for k in range(60):
        core.step(_paper_signal(k) if _sent(k) else None)
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    del core
    return (after - before) / 1024.0


# --------------------------------------------------------------------------- the table


@dataclasses.dataclass
class Row:
    group: str
    what: str
    value: float
    unit: str
    goal: str = ""
    ok: bool | None = None


def run(quick: bool = False, progress=None, agents_per_process: int = 1,
        fleet_only: bool = False, repeat: int = 3) -> tuple[list[Row], dict]:
    """Measure everything (``fleet_only``: the sims and the fleets); returns the table rows and
    the raw numbers. ``agents_per_process``: edge agents hosted in each fleet edge process;
    ``repeat``: runs of each fleet (medians shown)."""
    if quick and fleet_only:
        raise ValueError("--quick skips the fleets and --fleet-only measures only them: choose one")
    if agents_per_process < 1:
        raise ValueError(f"--agents-per-process must be >= 1 (got {agents_per_process})")
    if repeat < 1:
        raise ValueError(f"--repeat must be >= 1 (got {repeat})")
    rows: list[Row] = []
    raw: dict = {}

    def say(msg: str) -> None:
        if progress is not None:
            progress(msg)

    if not fleet_only:
        _snn_rows(rows, raw, quick, say)
        _cloud_rows(rows, raw, quick, say)

    # sim
    say("in-process sims")
    for name in ("flock6", "deploy15"):
        r = raw[f"sim_{name}"] = sim_run(load_builtin(name))
        rows.append(Row("sim", f"{name} in-process wall", r["wall_s"], "s", "< 2" if name == "flock6" else "",
                        r["wall_s"] < 2 if name == "flock6" else None))
        rows.append(Row("sim", f"{name} simulated s per wall s", r["sim_per_wall"], "x"))
    rows.append(Row("edge", "one EdgeCore (flock6, N=150), tracemalloc", edge_core_memory(), "kB"))

    # fleet
    if not quick:
        names = ("flock6", "deploy15")
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in names}
        for i in range(repeat):
            for name in names:  # in turns: a slow spell of the machine falls on both
                say(f"fleet {name} over Zenoh" + (f" (run {i + 1} of {repeat})" if repeat > 1 else ""))
                runs[name].append(fleet_run(load_builtin(name), agents_per_process))
        for name in names:
            r = raw[f"fleet_{name}"] = fleet_summary(runs[name])
            r["agents_per_process"] = agents_per_process
            raw[f"fleet_{name}_runs"] = runs[name]
            rows += fleet_rows(name, r, raw[f"sim_{name}"], load_builtin(name).steps, agents_per_process)
    return rows, raw


def _snn_rows(rows: list[Row], raw: dict, quick: bool, say) -> None:
    """The SNN rows: single networks, the literal reference, batches."""
    say("SNN: single networks")
    for n in (100, 150) if quick else (100, 150, 1000):
        r = raw[f"snn_single_N{n}"] = snn_single(n)
        goal = "anchors: literal ~20, incremental ~13, dispatch floor ~10" if n == 150 else ""
        rows.append(Row("SNN", f"N={n}, one network, quiet step", r["quiet_us"], "us", goal))
        rows.append(Row("SNN", f"N={n}, one network, active step", r["active_us"], "us",
                        "anchors: literal ~52 with learning" if n == 150 else ""))
    lit = raw["snn_literal_N150"] = snn_single(150, steps=1000, literal=True)
    rows.append(Row("SNN", "N=150, literal reference, mean step", lit["mean_us"], "us", "anchor: literal numpy ~20-52"))
    say("SNN: batches")
    for n, m in ((150, 25), (150, 100)) if quick else ((150, 25), (150, 100), (100, 100), (1000, 100), (150, 1000)):
        r = raw[f"snn_batch_N{n}_M{m}"] = snn_batch(n, m, steps=600 if m >= 1000 else 1000)
        rows.append(Row("SNN", f"N={n}, batch of {m}, per network, quiet", r["quiet_us"], "us"))
        rows.append(Row("SNN", f"N={n}, batch of {m}, per network, active", r["active_us"], "us"))
        rows.append(Row("SNN", f"N={n}, batch of {m}, per network, schedule mean", r["schedule_mean_us"], "us",
                        "<= 5 at N=150 (compiled anchor ~2.2)" if n == 150 else "",
                        r["schedule_mean_us"] <= 5 if n == 150 else None))


def _cloud_rows(rows: list[Row], raw: dict, quick: bool, say) -> None:
    """The cloud rows: `CloudCore.step` and the plan by fleet size, the MATLAB case study redone."""
    say("cloud: control steps")
    sizes = [("flock6", 600), ("deploy15", 600), ("swarm100", 300)] + ([] if quick else [("swarm1000", 100)])
    for name, steps in sizes:
        sc = load_builtin(name)
        r = raw[f"cloud_{name}"] = cloud_steps(sc, steps)
        goal = "<= 10000" if sc.n_uavs >= 1000 else ("MATLAB anchor 2650 (n=8)" if sc.n_uavs <= 15 else "")
        rows.append(Row("cloud", f"n={sc.n_uavs} ({name}), CloudCore.step", r["step_us"], "us", goal,
                        r["step_us"] <= 10_000 if sc.n_uavs >= 1000 else None))
        rows.append(Row("cloud", f"n={sc.n_uavs} ({name}), plan (Lloyd {sc.lloyd.samples} x {sc.lloyd.iterations})",
                        r["plan_s"], "s", "seconds" if sc.n_uavs >= 1000 else ""))
    say("cloud: the MATLAB case study 2 redone")
    mr = raw["matlab_cs2"] = matlab_row()
    rows.append(Row("cloud", "MATLAB cs2 redone: total (Lloyd + 1426 steps)", mr["total_s"], "s",
                    "<= 0.6 (Octave 12 s / 20)", mr["total_s"] <= 0.6))
    rows.append(Row("cloud", "MATLAB cs2 redone: Lloyd 1000 x 100", mr["plan_s"], "s", "<= 0.415 (Octave 8.3 s / 20)",
                    mr["plan_s"] <= 0.415))
    rows.append(Row("cloud", "MATLAB cs2 redone: per control step", mr["step_mean_us"], "us",
                    "<= 132 (Octave 2650 us / 20)", mr["step_mean_us"] <= 132))


def fleet_rows(name: str, fleet: dict[str, float], sim: dict[str, float], steps: int,
               agents_per_process: int = 1) -> list[Row]:
    """The table rows of one fleet run (``fleet``: `fleet_run`'s numbers, ``sim``: `sim_run`'s).
    Adds ``zenoh_overhead_us_per_step`` to ``fleet``. Start-up and stepping are judged against
    `FLEET_GOALS`, which hold for one process per UAV only: with more, the goal is shown, unjudged."""
    overhead = 1e6 * (fleet["stepping_s"] - sim["stepping_s"]) / steps
    fleet["zenoh_overhead_us_per_step"] = overhead
    hosting = "" if agents_per_process == 1 else f" ({agents_per_process} agents a process)"
    goals = FLEET_GOALS.get(name, {})

    n_runs = int(fleet.get("runs", 1))
    if n_runs > 1:
        spread = {k: f" (median of {n_runs}: {fleet[k + '_min']:.2f}-{fleet[k + '_max']:.2f})" for k in _SPREAD_KEYS}
    else:
        spread = {}

    def judged(key: str, what: str) -> Row:
        what = what + spread.get(key, "")
        goal = goals.get(key)
        if goal is None:
            return Row("fleet", f"{name} {what}{hosting}", fleet[key], "s")
        if agents_per_process != 1:
            return Row("fleet", f"{name} {what}{hosting}", fleet[key], "s", f"(<= {goal:g} at 1 a process)")
        return Row("fleet", f"{name} {what}", fleet[key], "s", f"<= {goal:g} (issue 3)", fleet[key] <= goal)

    return [
        Row("fleet", f"{name} wall (start-up + stepping + report)", fleet["wall_s"], "s"),
        judged("startup_s", "start-up"),
        judged("stepping_s", "stepping"),
        Row("fleet", f"{name} stop and collect (processes, summaries)", fleet["stop_s"], "s"),
        Row("fleet", f"{name} report writing", fleet["report_s"], "s"),
        Row("fleet", f"{name} Zenoh overhead per lockstep step", overhead, "us",
            "anchor: round trip ~97 us, put ~2-3 us"),
        Row("fleet", f"{name} simulated s per wall s", fleet["sim_per_wall"], "x"),
        Row("fleet", f"{name} edge process RSS (median)", fleet["edge_rss_mb"], "MB"),
        Row("fleet", f"{name} edge process PSS (median; shared pages split)", fleet.get("edge_pss_mb", math.nan), "MB"),
    ]


def render(rows: list[Row], title: str = "neurotwin bench"):
    from rich.table import Table

    table = Table(title=title)
    for col, justify in (("layer", "left"), ("what", "left"), ("measured", "right"), ("unit", "left"),
                         ("goal / anchor", "left"), ("ok", "center")):
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    last = None
    for r in rows:
        if last is not None and r.group != last:
            table.add_section()
        last = r.group
        v = r.value
        text = "n/a" if not math.isfinite(v) else (f"{v:.3g}" if abs(v) < 100 else f"{v:,.0f}")
        ok = "" if r.ok is None else ("yes" if r.ok else "NO")
        table.add_row(r.group, r.what, text, r.unit, r.goal, ok)
    return table


def main(quick: bool = False, json_path: Path | None = None, console=None, agents_per_process: int = 1,
         fleet_only: bool = False, repeat: int = 3) -> int:
    from rich.console import Console

    console = console or Console()
    if not console.is_terminal and console.width < 140:
        console = Console(width=140)  # a piped or captured table keeps its rows on one line
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    rows, raw = run(quick=quick, progress=lambda m: console.print(f"[dim]measuring {m} ...[/]"),
                    agents_per_process=agents_per_process, fleet_only=fleet_only, repeat=repeat)
    flags = "".join((" --quick" if quick else "", " --fleet-only" if fleet_only else "",
                     f" --repeat {repeat}" if repeat != 3 and not quick else "",
                     f" --agents-per-process {agents_per_process}" if agents_per_process != 1 else ""))
    console.print(render(rows, f"neurotwin bench{flags} ({os.cpu_count()} cores, "
                               f"1-min load {load0:.1f} at start, {os.getloadavg()[0]:.1f} at end)"))
    console.print(f"[dim]{time.perf_counter() - t0:.0f} s in all[/]")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps({"rows": [dataclasses.asdict(r) for r in rows], "raw": raw, "quick": quick,
                                         "fleet_only": fleet_only, "agents_per_process": agents_per_process,
                                         "repeat": repeat, "load": os.getloadavg()}, indent=2, default=float))
        console.print(f"saved {json_path}")
    return 0
