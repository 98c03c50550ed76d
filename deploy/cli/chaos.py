"""``neurotwin chaos``: runtime fault injection, chaos experiments and the resilience matrix.

- ``chaos list`` / ``chaos show NAME``: the built-in experiments (``chaos/experiments/*.toml``);
- ``chaos inject KIND [params] [--uav N] [--duration D]`` / ``chaos clear [--id X]``: publish a
  `chaos.commands.ChaosCommand` on ``neurotwin/<fleet>/chaos/cmd`` of a running fleet and print the
  chaos links' acknowledgements (``chaos/ack/<role>``). In lockstep the command names the step it
  applies from (``--at-step``, default: a little ahead of the clock's last tick), for replay;
- ``chaos run FILE|NAME``: run an experiment on a fresh fleet (`deploy.launcher.fleet.run_fleet` with the
  plan and the process faults), write report.json (mode ``chaos``, with a ``chaos`` section) and
  exit 1 when the hypothesis did not hold;
- ``chaos replay FILE|NAME [--runs N]``: run it N times with the same seeds and compare the runs
  (report.json but for wall times, the flight record bit for bit); ``chaos compare A B`` compares
  two run folders;
- ``chaos soak --minutes M --seed S``: the fleet in realtime under a seeded schedule of every
  fault kind (`chaos.soak`), each fault checked, every process's memory and descriptors watched;
- ``chaos matrix``: run the sweeps and write ``resilience.md``, ``resilience.json`` and
  ``resilience.png``.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
import uuid
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from chaos.faults import ChaosError
from deploy.cli.options import (
    CONNECT_TIMEOUT_S,
    ConnectTimeout,
    ZenohConfig,
    check_connect,
    console,
    err_console,
    fail,
    path_text,
    zenoh_failures,
)

chaos_app = typer.Typer(help="Chaos: inject faults into a running fleet, run experiments, build the resilience matrix.",
                        no_args_is_help=True)

Connect = Annotated[str, typer.Option("--connect", "-c", help="Router endpoint of the running fleet.")]
Fleet = Annotated[str, typer.Option("--fleet", help="Fleet name (keys under neurotwin/<fleet>/).")]
Timeout = Annotated[float, typer.Option("--timeout", help="Seconds to wait for acknowledgements.")]
AtStep = Annotated[int | None, typer.Option("--at-step", min=0,
                                            help="Lockstep: the step the command applies from (default: "
                                                 "--ahead steps past the clock's last tick; none seen: now).")]
Ahead = Annotated[int, typer.Option("--ahead", min=0, help="Default --at-step margin past the last tick.")]


# --------------------------------------------------------------------------- list / show


@chaos_app.command("list")
def chaos_list() -> None:
    """List the built-in experiments."""
    from chaos.experiment import builtin_names, load_experiment

    table = Table("name", "runs", "steps", "title")
    for name in builtin_names():
        exp = load_experiment(name)
        table.add_row(name, str(len(exp.points())), str(exp.steps or "all"), exp.title)
    console.print(table)


@chaos_app.command("show")
def chaos_show(name: Annotated[str, typer.Argument(help="Built-in experiment name.")]) -> None:
    """Print a built-in experiment's TOML (copy it to write your own)."""
    from chaos.experiment import builtin_names, builtin_path

    path = builtin_path(name)
    if path is None:
        fail(f"no built-in experiment {name!r} (built-ins: {', '.join(builtin_names())})")
    typer.echo(path.read_text(encoding="utf-8"), nl=False)


# --------------------------------------------------------------------------- inject / clear


def _last_tick_end(transport: Any, fleet: str, wait_s: float) -> int | None:
    """The end step of the newest clock tick seen within ``wait_s`` (None: no tick)."""
    from common import protocol

    seen: list[int] = []

    def on_tick(key: str, payload: bytes) -> None:
        try:
            ticks = protocol.decode_ticks(payload)
        except protocol.ProtocolError:
            return
        seen.extend(t.step0 + t.n for t in ticks)

    sub = transport.subscribe(protocol.tick_key(fleet), on_tick)
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and not seen:
        time.sleep(0.02)
    time.sleep(0.05 if seen else 0)
    sub.undeclare()
    return max(seen) if seen else None


def _live_fleet(transport: Any, fleet: str, wait_s: float = 0.5) -> tuple[list[int], bool]:
    """The UAV ids whose edge's liveliness token is up, and whether the cloud's is (a short look)."""
    from common import protocol

    alive: set[str] = set()
    lock = threading.Lock()

    def on_change(key: str, up: bool) -> None:
        with lock:
            (alive.add if up else alive.discard)(key)

    sub = transport.watch_liveliness(protocol.fleet_wildcard(fleet), on_change)
    time.sleep(wait_s)
    sub.undeclare()
    with lock:
        keys = set(alive)
    uavs = sorted(u for u in (protocol.uav_id_from_key(k) for k in keys if k.endswith("/alive")) if u is not None)
    return uavs, protocol.cloud_alive_key(fleet) in keys


def check_against_fleet(uavs: list[int], roles: list[str], live: list[int], cloud_up: bool) -> str | None:
    """Why a runtime command does not fit the live fleet (None: it does): a targeted UAV or a
    ``--role`` that is not up. Pure."""
    listed = ", ".join(map(str, live)) if live else "none"
    unknown = sorted(set(uavs) - set(live))
    if unknown:
        return (f"--uav {', '.join(map(str, unknown))}: no such UAV in the running fleet "
                f"(live UAVs: {listed})")
    known = {f"edge{u}" for u in live} | ({"cloud"} if cloud_up else set())
    bad = sorted(set(roles) - known)
    if bad:
        return f"--role {', '.join(bad)}: no such chaos link up (live: {', '.join(sorted(known)) or 'none'})"
    return None


def _target_uavs(uavs: list[int] | None, key: str | None) -> list[int]:
    """The UAV ids a fault names: ``--uav`` and a concrete ``uav/<id>/...`` key."""
    out = list(uavs or [])
    if key:
        parts = key.split("/")
        if len(parts) >= 2 and parts[0] == "uav" and parts[1].isdigit():
            out.append(int(parts[1]))
    return out


def _send_command(cmd_builder: Any, connect: str, fleet: str, at_step: int | None, ahead: int, timeout: float,
                  now: bool, zenoh_config: Path | None = None, connect_timeout: float = CONNECT_TIMEOUT_S,
                  uavs: list[int] | None = None, roles: list[str] | None = None) -> None:
    from chaos import commands as C
    from common.protocol import ProtocolError, validate_fleet
    from common.transport import ZenohTransport, zenoh_client_config

    try:
        validate_fleet(fleet)
    except ProtocolError as exc:
        fail(str(exc))
    check_connect(connect)
    # a --zenoh-config (the launcher role of a kit) names its own router unless --connect differs from the default
    endpoints = [] if zenoh_config is not None and connect == "tcp/127.0.0.1:7447" else [connect]
    with zenoh_failures(f"cannot connect to {connect}: " if endpoints else ""):
        transport = ZenohTransport(zenoh_client_config(endpoints, config_file=path_text(zenoh_config),
                                                       connect_timeout_ms=int(connect_timeout * 1000)))
    acks: list[C.ChaosAck] = []
    try:
        live, cloud_up = _live_fleet(transport, fleet)  # refuse what does not fit the live fleet
        if not live and not cloud_up:
            fail(f"no service of fleet {fleet!r} is up at {connect} (no liveliness token seen)", code=1)
        why = check_against_fleet(uavs or [], roles or [], live, cloud_up)
        if why is not None:
            fail(why)
        sub = transport.subscribe(C.ack_key(fleet), lambda k, p: _collect(acks, p))
        from_step = -1
        if at_step is not None:
            from_step = at_step
        elif not now:
            end = _last_tick_end(transport, fleet, 1.0)
            if end is None:
                err_console.print("[yellow]note:[/] no clock tick seen (realtime fleet or idle): applies now, "
                                  "not replayable")
            else:
                from_step = end + ahead
        try:
            cmd = cmd_builder(from_step)
        except ProtocolError as exc:
            fail(str(exc))
        transport.put(C.cmd_key(fleet), cmd.encode())
        console.print(f"sent {cmd.op} {cmd.id} on {C.cmd_key(fleet)}"
                      + (f", from step {from_step}" if from_step >= 0 else ", from now"))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    finally:
        transport.close()
    mine = [a for a in acks if a.id == cmd.id]
    if not mine:
        fail(f"no chaos link acknowledged within {timeout:g} s (is the fleet running with the chaos layer?)",
              code=1)
    table = Table("role", "ok", "from step", "note")
    for a in sorted(mine, key=lambda a: a.role):
        note = a.error or ("late: messages of that step were already sent (not an exact replay)" if a.late else "")
        table.add_row(a.role, "yes" if a.ok else "[red]no[/]", str(a.applied_from), note)
    console.print(table)
    if not all(a.ok for a in mine):
        raise typer.Exit(1)


def _collect(acks: list, payload: bytes) -> None:
    from chaos import commands as C

    with contextlib.suppress(Exception):  # a bad ack is ignored, never raised in a callback
        acks.append(C.decode_ack(payload))


@chaos_app.command("inject")
def chaos_inject(
    kind: Annotated[str, typer.Argument(help="loss | gilbert_elliott | delay | duplicate | reorder | corrupt | "
                                              "bandwidth | partition")],
    rate: Annotated[float | None, typer.Option(help="loss/duplicate/reorder/corrupt probability, "
                                                     "or bandwidth bytes per unit")] = None,
    delay: Annotated[float | None, typer.Option(help="delay (units)")] = None,
    jitter: Annotated[float | None, typer.Option(help="delay jitter (units)")] = None,
    gap: Annotated[float | None, typer.Option(help="reorder hold-back (units)")] = None,
    copies: Annotated[int | None, typer.Option(help="duplicate: extra copies")] = None,
    p_enter: Annotated[float | None, typer.Option(help="gilbert_elliott: P(good -> bad)")] = None,
    p_exit: Annotated[float | None, typer.Option(help="gilbert_elliott: P(bad -> good)")] = None,
    nbytes: Annotated[int | None, typer.Option(help="corrupt: bytes flipped")] = None,
    max_delay: Annotated[float | None, typer.Option(help="bandwidth: tail-drop beyond this queueing delay")] = None,
    uav: Annotated[list[int] | None, typer.Option("--uav", "-u", help="Target UAV (repeatable; default all).")] = None,
    key: Annotated[str | None, typer.Option(help="Target key expression, e.g. uav/3/ref.")] = None,
    direction: Annotated[str, typer.Option(help="both | to_uav | from_uav")] = "both",
    start: Annotated[float, typer.Option(help="Start, relative to the application point (units).")] = 0.0,
    duration: Annotated[float | None, typer.Option(help="Duration (units); default: until cleared.")] = None,
    units: Annotated[str, typer.Option(help="steps (lockstep) or seconds")] = "steps",
    fault_id: Annotated[str | None, typer.Option("--id", help="Fault id (default: a fresh one).")] = None,
    role: Annotated[list[str] | None, typer.Option("--role", help="Only these chaos links (e.g. cloud, edge3).")]
    = None,
    at_step: AtStep = None,
    ahead: Ahead = 50,
    now: Annotated[bool, typer.Option("--now", help="Apply at once (realtime; no replay guarantee).")] = False,
    connect: Connect = "tcp/127.0.0.1:7447",
    fleet: Fleet = "default",
    timeout: Timeout = 2.0,
    zenoh_config: ZenohConfig = None,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT_S,
) -> None:
    """Inject one fault into a running fleet's chaos links; prints every link's acknowledgement."""
    from chaos import commands as C
    from chaos.plan import Reader, fault_from_table

    table: dict[str, Any] = {"kind": kind, "direction": direction, "start": start}
    for name, value in (("rate", rate), ("delay", delay), ("jitter", jitter), ("gap", gap), ("copies", copies),
                        ("p_enter", p_enter), ("p_exit", p_exit), ("nbytes", nbytes), ("max_delay", max_delay),
                        ("duration", duration), ("key", key)):
        if value is not None:
            table[name] = value
    if uav:
        table["uavs"] = list(uav)
    cid = fault_id or f"cli-{uuid.uuid4().hex[:8]}"
    try:
        fault_from_table(Reader(dict(table), "fault"), cid)  # fail fast, with the field named
    except ChaosError as exc:
        fail(str(exc).replace("fault.", "--").replace("_", "-") if "fault." in str(exc) else str(exc))
    if units not in ("steps", "seconds"):
        fail(f"--units: must be steps or seconds (got {units!r})")

    def build(from_step: int) -> C.ChaosCommand:
        return C.ChaosCommand(id=cid, op="inject", fault=table, from_step=from_step, units=units,
                              roles=tuple(role or ()))

    _send_command(build, connect, fleet, at_step, ahead, timeout, now, zenoh_config, connect_timeout,
                  _target_uavs(uav, key), list(role or ()))


@chaos_app.command("clear")
def chaos_clear(
    fault_id: Annotated[list[str] | None, typer.Option("--id", help="Fault id to clear (repeatable; default all).")]
    = None,
    role: Annotated[list[str] | None, typer.Option("--role", help="Only these chaos links.")] = None,
    at_step: AtStep = None,
    ahead: Ahead = 50,
    now: Annotated[bool, typer.Option("--now", help="Clear at once (no replay guarantee).")] = False,
    connect: Connect = "tcp/127.0.0.1:7447",
    fleet: Fleet = "default",
    timeout: Timeout = 2.0,
    zenoh_config: ZenohConfig = None,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT_S,
) -> None:
    """End faults (plan and injected) on a running fleet's chaos links."""
    from chaos import commands as C

    cid = f"clear-{uuid.uuid4().hex[:8]}"

    def build(from_step: int) -> C.ChaosCommand:
        return C.ChaosCommand(id=cid, op="clear", ids=tuple(fault_id or ()), from_step=from_step,
                              roles=tuple(role or ()))

    _send_command(build, connect, fleet, at_step, ahead, timeout, now, zenoh_config, connect_timeout,
                  roles=list(role or ()))


# --------------------------------------------------------------------------- run


def run_point(exp: Any, run_dir: Path, *, steps: int | None = None, log_level: str = "WARNING",
              quiet: bool = True, make_report: bool = False) -> dict[str, Any]:
    """Run one experiment point on a fresh fleet; returns its report (with the ``chaos`` section),
    written to ``run_dir/report.json``."""
    from chaos.accounting import count_differences, replay_stats
    from chaos.experiment import ProcessFault, chaos_section, evaluate, resolve_experiment
    from common import protocol
    from common.clock import batch_plan
    from common.records import write_json_atomic
    from common.scenario import resolve
    from deploy.launcher.fleet import FleetError, run_fleet
    from deploy.outputs.summary import finish_run, render_report

    sc = resolve(exp.scenario, Path(exp.scenario_file) if exp.scenario_file else None, None)
    sc = sc.with_steps(steps or exp.steps)
    plan, pfs = resolve_experiment(exp, sc.dt, sc.steps, sc.n_uavs)
    run_dir.mkdir(parents=True, exist_ok=True)
    plan_path = run_dir / "chaos_plan.toml"
    plan_path.write_text(plan.dumps(), encoding="utf-8")
    names = ["router", "cloud"] + [f"edge{u}" for u in sc.uav_ids]
    seen: dict[str, Any] = {}

    def on_batch(done: int, rec: Any) -> None:
        with rec.cond:
            alive = set(rec.alive)
        seen["alive"] = {"router": bool(alive), "cloud": protocol.cloud_alive_key("default") in alive,
                         **{f"edge{u}": protocol.uav_alive_key("default", u) in alive for u in sc.uav_ids}}

    t0 = time.perf_counter()
    error = None
    try:
        result = run_fleet(sc, run_dir, chaos_plan=plan_path, process_faults=pfs, on_batch=on_batch,
                           log_level=log_level)
    except FleetError as exc:
        error = str(exc)
        result = None
    wall = time.perf_counter() - t0
    report = None
    if result is not None:
        try:
            report = finish_run(sc, result, "chaos", wall, None, quiet, run_dir=run_dir, exit_on_violation=False)
        except ValueError as exc:  # e.g. no flight data at all: the report has NaN where numbers belong
            error = f"no usable flight record ({exc}); see {run_dir / 'logs'}"
    if report is None:
        report = {"schema": 1, "scenario": sc.name, "mode": "chaos", "seed": sc.seed, "dt": sc.dt, "steps": sc.steps,
                  "n_uavs": sc.n_uavs, "wall_s": wall,
                  "chaos": {"experiment": exp.name, "verdict": "error", "ok": False, "error": error,
                            "faults": [f.to_table() for f in plan.faults]}}
        write_json_atomic(run_dir / "report.json", report)
        console.print(f"[red]{exp.name}: the fleet failed:[/] {error}")
        return report
    assert result is not None
    applied = result.timings.get("process_faults") or []
    runtime = result.timings.get("runtime_faults") or []
    # what the faults did, twice: as the links counted it on the wire, and replayed from the record
    replayed = replay_stats(plan, result.record, batch_plan(sc.schedule, sc.steps), applied, runtime)
    raw = result.timings.get("chaos_stats")
    if raw:
        from chaos.commands import ChaosStats, merge_stats

        stats = merge_stats([ChaosStats(**s) if isinstance(s, dict) else s for s in raw])
        stats["source"] = "links"
    else:
        stats = replayed
    # the faults as the launcher applied them (at the end of the batch each was due in)
    done = [ProcessFault(int(a["step"]), a["action"], a["target"]) for a in applied] or pfs
    alive = result.timings.get("alive_at_end") or seen.get("alive")
    verdict = evaluate(exp.hypothesis, report, result.record, r_s=sc.control.r_s, plan=plan, process_faults=done,
                       alive=alive, expected=names)
    report["chaos"] = chaos_section(exp, plan, done, verdict, stats, sc.dt)
    report["chaos"]["replay"] = {"faults": replayed["faults"], "totals": replayed["totals"],
                                 "differences": count_differences(stats, replayed)}
    report["chaos"]["replay"]["match"] = not report["chaos"]["replay"]["differences"]
    report["chaos"]["alive_source"] = "launcher" if result.timings.get("alive_at_end") else "liveliness at last batch"
    write_json_atomic(run_dir / "report.json", report)
    if make_report:
        render_report(run_dir)
    return report


def print_verdict(report: dict[str, Any]) -> None:
    ch = report["chaos"]
    colour = "green" if ch.get("ok") else "red"
    console.print(f"[bold {colour}]{ch['experiment']}: hypothesis {ch['verdict']}[/]")
    if "checks" not in ch:
        return
    table = Table("check", "bound", "value", "ok", "detail")
    for c in ch["checks"]:
        value = c["value"]
        table.add_row(c["name"], str(c["bound"]), f"{value:.4g}" if isinstance(value, float) else str(value),
                      "yes" if c["ok"] else "[red]no[/]", c["detail"])
    console.print(table)
    tot = ch.get("totals", {})
    if tot:
        console.print("messages: " + ", ".join(f"{k} {v}" for k, v in tot.items() if v)
                      + f" ({ch.get('counts_source')})")
    rp = ch.get("replay")
    if rp is not None:
        console.print("fault counts equal the plan replayed over the recorded stream" if rp.get("match") else
                      "[yellow]fault counts differ from the plan replayed over the record:[/] "
                      + "; ".join(rp.get("differences", [])[:5]))
    for f in ch.get("faults", []):
        if f.get("counts"):
            console.print(f"fault {f.get('id')} ({f['kind']}, {f.get('target')}): "
                          + ", ".join(f"{k} {v}" for k, v in f["counts"].items()))
    for r in ch.get("recovery", []):
        if r["recovery_s"] is not None:
            rs = f"recovered in {r['recovery_s']:.2f} s"
        elif r.get("interrupted_by"):
            rs = f"not recovered before {r['interrupted_by']} began"
        else:
            rs = "never recovered"
        fresh = "" if r.get("fresh_s") is None else f"; fresh references after {r['fresh_s']:.2f} s"
        uavs = r.get("uavs") or []
        console.print(f"heal at {r['heal_s']:.2f} s ({r['cause']}, UAVs {','.join(map(str, uavs))}): {rs}{fresh}")


@chaos_app.command("run")
def chaos_run(
    experiment: Annotated[str, typer.Argument(help="Experiment TOML file or built-in name (chaos list).")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder (default runs/chaos-<name>-<time>).")]
    = None,
    steps: Annotated[int | None, typer.Option("--steps", min=1, help="Override the experiment's steps.")] = None,
    log_level: Annotated[str, typer.Option(help="Log level of the service processes.")] = "WARNING",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No summary tables.")] = False,
    no_report: Annotated[bool, typer.Option("--no-report", help="Skip report.md and the plots.")] = False,
) -> None:
    """Run an experiment on a fresh fleet; exit 1 when its hypothesis did not hold, 3 when a safety
    violation happened that the hypothesis did not allow."""
    from chaos.experiment import load_experiment
    from common.scenario import ScenarioError
    from deploy.outputs.loud import SAFETY_EXIT

    try:
        exp = load_experiment(experiment)
    except ChaosError as exc:
        fail(str(exc))
    base = out or Path("runs") / f"chaos-{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    points = exp.points()
    failed: list[str] = []
    unsafe: list[str] = []
    for point in points:
        run_dir = base if len(points) == 1 else base / point.name.replace("@", "_")
        try:
            report = run_point(point, run_dir, steps=steps, log_level=log_level, quiet=quiet,
                               make_report=not no_report)
        except (ChaosError, ScenarioError) as exc:
            fail(str(exc))
        print_verdict(report)
        if not report["chaos"].get("ok"):
            failed.append(point.name)
        if report.get("fleet", {}).get("violations") and not violations_expected(point):
            unsafe.append(point.name)
    if len(points) > 1:
        console.print(f"{len(points) - len(failed)} of {len(points)} runs held; folders under {base}")
    if unsafe:
        raise typer.Exit(SAFETY_EXIT)
    if failed:
        raise typer.Exit(1)


def compare_run_dirs(a: Path, b: Path) -> tuple[list[str], list[str]]:
    """What differs between two run folders: report.json (wall times left out) and flight.npz
    (bit for bit); two empty lists: the second run is an exact replay of the first."""
    from chaos.replay import record_differences, report_differences
    from common.records import load_record

    reports = [json.loads((d / "report.json").read_text(encoding="utf-8")) for d in (a, b)]
    records = [load_record(d / "flight.npz")[0] for d in (a, b)]
    return report_differences(*reports), record_differences(*records)


@chaos_app.command("replay")
def chaos_replay(
    experiment: Annotated[str, typer.Argument(help="Experiment TOML file or built-in name (chaos list).")],
    runs: Annotated[int, typer.Option("--runs", min=2, help="Runs of every point, each compared with the first.")]
    = 2,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder (default runs/replay-<name>-<time>).")]
    = None,
    steps: Annotated[int | None, typer.Option("--steps", min=1, help="Override the experiment's steps.")] = None,
    log_level: Annotated[str, typer.Option(help="Log level of the service processes.")] = "WARNING",
) -> None:
    """Run an experiment several times with the same seeds and compare: the same report.json (but
    for wall times) and the same flight record, bit for bit? Exit 1 when a run differs."""
    from chaos.experiment import load_experiment
    from common.records import write_json_atomic
    from common.scenario import ScenarioError

    try:
        exp = load_experiment(experiment)
    except ChaosError as exc:
        fail(str(exc))
    base = out or Path("runs") / f"replay-{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    summary: dict[str, Any] = {}
    for point in exp.points():
        folder = base / point.name.replace("@", "_")
        dirs = [folder / f"run{i + 1}" for i in range(runs)]
        for d in dirs:
            try:
                report = run_point(point, d, steps=steps, log_level=log_level, quiet=True)
            except (ChaosError, ScenarioError) as exc:
                fail(str(exc))
            if report["chaos"].get("verdict") == "error":
                fail(f"{point.name}: the fleet failed: {report['chaos'].get('error')}", code=1)
        diffs = [compare_run_dirs(dirs[0], d) for d in dirs[1:]]
        same = all(not r and not f for r, f in diffs)
        summary[point.name] = {"runs": runs, "identical": same, "verdict": report["chaos"]["verdict"],
                               "differences": [{"report": r, "record": f} for r, f in diffs]}
        console.print(f"[bold]{point.name}[/]: {runs} runs "
                      + ("[green]identical[/] (report.json but for wall times, flight record bit for bit)" if same
                         else "[red]differ[/]"))
        for i, (r, f) in enumerate(diffs):
            for line in (r + f)[:10]:
                console.print(f"  run {i + 2}: {line}")
    write_json_atomic(base / "replay.json", {"experiment": exp.name, "points": summary})
    console.print(f"comparison: {base / 'replay.json'}")
    if not all(p["identical"] for p in summary.values()):
        raise typer.Exit(1)


@chaos_app.command("compare")
def chaos_compare(
    first: Annotated[Path, typer.Argument(help="A run folder.")],
    second: Annotated[Path, typer.Argument(help="Another run folder (of the same experiment and seeds).")],
) -> None:
    """Is one run an exact replay of another? report.json but for wall times, the flight record
    bit for bit; lists what differs and exits 1 if anything does."""
    for d in (first, second):
        if not (d / "report.json").is_file() or not (d / "flight.npz").is_file():
            fail(f"{d}: not a run folder (no report.json and flight.npz)")
    r, f = compare_run_dirs(first, second)
    if not r and not f:
        console.print("[green]identical[/]: report.json (but for wall times) and the flight record, bit for bit")
        return
    for line in r + f:
        console.print(line)
    raise typer.Exit(1)


@chaos_app.command("soak")
def chaos_soak(
    minutes: Annotated[float, typer.Option("--minutes", "-m", min=0.5, max=24 * 60,
                                           help="Flight time of the soak.")] = 20.0,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the fault schedule and of every fault.")] = 0,
    scenario: Annotated[str, typer.Option("--scenario", help="Built-in scenario whose fleet soaks.")] = "flock6",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder (default runs/soak-<time>).")] = None,
    speed: Annotated[float, typer.Option("--speed", min=0.1, max=10, help="Simulated seconds per wall second.")]
    = 1.0,
    kinds: Annotated[list[str] | None, typer.Option("--kind", help="Only these fault kinds (repeatable; "
                                                    "default every one).")] = None,
    max_recovery: Annotated[float, typer.Option(help="Hypothesis: recovery after every fault (s).")] = 5.0,
    max_deviation: Annotated[float, typer.Option(help="Hypothesis: twin-edge deviation outside faults (m).")] = 0.05,
    max_tracking: Annotated[float, typer.Option(help="Hypothesis: rolling RMS |u - u_hat| outside faults.")] = 1.5,
    sample_every: Annotated[float, typer.Option(help="Seconds between memory samples.")] = 30.0,
    log_level: Annotated[str, typer.Option(help="Log level of the service processes.")] = "WARNING",
    no_report: Annotated[bool, typer.Option("--no-report", help="Skip report.md and the plots.")] = False,
) -> None:
    """A soak: the fleet in realtime under a seeded random schedule of every fault kind (partitions
    of one or several UAVs, loss and delay bursts, duplicates, reordering, corruption, a bandwidth
    cap, edges killed or paused, the cloud killed, the router restarted), one fault at a time,
    each checked against the hypothesis; reports each process's memory and file descriptors at
    start and end. Writes report.json (with a ``soak`` section) and soak.md; exit 1 when a fault
    did not hold, 3 on a safety violation."""
    import dataclasses
    import math

    from chaos.experiment import Experiment, Hypothesis, ProcessFault, chaos_section, evaluate
    from chaos.soak import NEMESES, fault_verdicts, memory_table, soak_markdown, soak_schedule, soak_summary
    from common.records import write_json_atomic
    from common.scenario import Flock, ScenarioError, resolve
    from deploy.launcher.fleet import FleetError
    from deploy.launcher.soak import run_soak
    from deploy.outputs.loud import SAFETY_EXIT
    from deploy.outputs.summary import finish_run, render_report

    bad = [k for k in kinds or [] if k not in NEMESES]
    if bad:
        fail(f"--kind {', '.join(bad)}: not a fault kind (kinds: {', '.join(NEMESES)})")
    try:
        base = resolve(scenario, None, None)
    except ScenarioError as exc:
        fail(str(exc))
    # the scenario's fleet, room, gains, SNN and schedule, hovering in its formation: a mission
    # that moves (flock6's flock flies +x at 0.3 m/s) would leave its room long before the end
    sc = dataclasses.replace(base, duration_s=60.0 * minutes, flock=Flock(), source_text="")
    plan, timed, schedule = soak_schedule(seed, sc.duration_s, sc.n_uavs, kinds=tuple(kinds or NEMESES))
    pfs = sorted((ProcessFault(int(math.floor(p.at / sc.dt + 0.5)), p.action, p.target) for p in timed),
                 key=lambda f: f.step)
    hyp = Hypothesis(min_separation_m="r_s", max_deviation_m=max_deviation, max_tracking_error=max_tracking,
                     max_recovery_s=max_recovery, alive_at_end=True, settle_s=10.0)
    run_dir = out or Path("runs") / f"soak-{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    console.print(f"soak: {sc.name}'s fleet hovering, {minutes:g} min in realtime x{speed:g}, {len(schedule)} "
                  f"faults (seed {seed}) -> {run_dir}")
    t0 = time.perf_counter()
    last = [0.0]

    def progress(done: int, rec: Any) -> None:
        now = time.monotonic()
        if now - last[0] >= 60.0:
            last[0] = now
            console.print(f"  {done * sc.dt / 60:.1f} of {minutes:g} min")

    try:
        result, samples = run_soak(sc, run_dir, plan, pfs, speed=speed, sample_every_s=sample_every,
                                   log_level=log_level, on_batch=progress)
    except FleetError as exc:
        fail(f"the fleet failed: {exc}\n(logs in {run_dir / 'logs'})", code=1)
    except KeyboardInterrupt:
        fail("interrupted; every process was stopped", code=130)
    report = finish_run(sc, result, "soak", time.perf_counter() - t0, None, True, run_dir=run_dir,
                        exit_on_violation=False)
    applied = result.timings.get("process_faults") or []
    done = [ProcessFault(int(a["step"]), a["action"], a["target"]) for a in applied]
    steps_plan = plan.in_units("steps", sc.dt)
    verdict = evaluate(hyp, report, result.record, r_s=sc.control.r_s, plan=steps_plan, process_faults=done,
                       alive=result.timings.get("alive_at_end"),
                       expected=["router", "cloud"] + [f"edge{u}" for u in sc.uav_ids])
    from chaos.commands import ChaosStats, merge_stats

    stats = merge_stats([ChaosStats(**x) for x in result.timings.get("chaos_stats") or []])
    stats["source"] = "links"
    exp = Experiment(name=f"soak-{seed}", title=f"soak of {minutes:g} min", plan=steps_plan, hypothesis=hyp)
    report["chaos"] = chaos_section(exp, steps_plan, done, verdict, stats, sc.dt)
    verdicts = fault_verdicts(schedule, verdict.heals, sc.dt, max_recovery)
    for v in verdicts:  # what each link fault did, as the links counted it
        v["counts"] = dict(stats["faults"].get(v["fault_id"], {})) if v["fault_id"] else {}
    memory = memory_table(samples)
    violations = len(report.get("fleet", {}).get("violations") or [])
    soak = {"scenario": sc.name, "minutes": minutes, "seed": seed, "speed": speed,
            "note": f"{sc.name}'s fleet (room, gains, SNN, schedule) hovering in its CVT formation, in realtime; "
                    "one fault at a time, then a quiet gap to recover.",
            "hypothesis": f"recovery <= {max_recovery:g} s after every fault; outside faults deviation <= "
                          f"{max_deviation:g} m and tracking <= {max_tracking:g}; no pair below r_s "
                          f"{sc.control.r_s:g} m; every process alive at the end",
            "checks": report["chaos"]["checks"], "faults": verdicts, "memory": memory, "samples": samples,
            "summary": soak_summary(verdicts, memory, violations)}
    report["soak"] = soak
    write_json_atomic(run_dir / "report.json", report)
    (run_dir / "soak.md").write_text(soak_markdown(soak), encoding="utf-8")
    if not no_report:
        render_report(run_dir, timing=False)
    s = soak["summary"]
    table = Table("kind", "applied", "held", "worst recovery s")
    for kind, k in sorted(s["by_kind"].items()):
        table.add_row(kind, str(k["applied"]), str(k["held"]),
                      "-" if k["worst_recovery_s"] is None else f"{k['worst_recovery_s']:.2f}")
    console.print(table)
    mem = Table("process", "pid", "RSS start MB", "RSS end MB", "growth MB", "fds start", "fds end")
    for m in memory:
        mem.add_row(m["name"], str(m["pid"]), f"{m['rss_start_mb']:.1f}", f"{m['rss_end_mb']:.1f}",
                    f"{m['rss_growth_mb']:+.1f}", str(m["fds_start"]), str(m["fds_end"]))
    console.print(mem)
    console.print(f"{s['faults']} faults, {s['held']} held; {s['violations']} safety violations; checks: "
                  + ", ".join(f"{c['name']} {'ok' if c['ok'] else 'FAILED'}" for c in soak["checks"])
                  + f"; soak.md in {run_dir}")
    if violations:
        raise typer.Exit(SAFETY_EXIT)
    if s["held"] < s["faults"] or not verdict.ok:
        raise typer.Exit(1)


def violations_expected(exp: Any) -> bool:
    """Whether an experiment's hypothesis allows safety violations (``max_violations`` above 0 or
    false, or a ``min_separation_m`` below the scenario's r_s, or none at all): then its verdict,
    not the safety exit, decides."""
    from common.scenario import resolve

    allowed = exp.hypothesis.max_violations
    if allowed is None or allowed > 0:
        return True
    bound = exp.hypothesis.min_separation_m
    if bound is None:
        return True
    if bound == "r_s":
        return False
    sc = resolve(exp.scenario, Path(exp.scenario_file) if exp.scenario_file else None, None)
    return float(bound) < sc.control.r_s


# --------------------------------------------------------------------------- matrix


@chaos_app.command("matrix")
def chaos_matrix(
    experiments: Annotated[list[str] | None, typer.Option("--experiment", "-e",
                                                          help="Sweep experiment (repeatable; default the loss "
                                                               "and delay sweeps).")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output folder.")] = None,
    steps: Annotated[int | None, typer.Option("--steps", min=1, help="Override every experiment's steps.")] = None,
    log_level: Annotated[str, typer.Option(help="Log level of the service processes.")] = "WARNING",
) -> None:
    """Run the sweeps; write the resilience table (resilience.md, resilience.json) and resilience.png."""
    from chaos.experiment import load_experiment
    from chaos.matrix import matrix_row, write_matrix

    base = out or Path("runs") / f"chaos-matrix-{time.strftime('%Y%m%d-%H%M%S')}"
    rows = []
    for name in experiments or ["loss_sweep", "delay_sweep"]:
        try:
            exp = load_experiment(name)
        except ChaosError as exc:
            fail(str(exc))
        for point in exp.points():
            run_dir = base / exp.name / point.name.replace("@", "_")
            console.print(f"[bold]{point.name}[/] -> {run_dir}")
            report = run_point(point, run_dir, steps=steps, log_level=log_level, quiet=True)
            rows.append(matrix_row(exp.name, point, report, run_dir))
            console.print(f"  {rows[-1]['verdict']}")
    paths = write_matrix(rows, base)
    console.print(f"resilience matrix: {', '.join(str(p) for p in paths)}")
    console.print(json.dumps({"held": sum(r["ok"] for r in rows), "runs": len(rows)}))
    if not all(r["ok"] for r in rows):
        raise typer.Exit(1)
