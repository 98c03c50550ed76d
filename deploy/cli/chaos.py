"""``neurotwin chaos``: runtime fault injection, chaos experiments and the resilience matrix.

- ``chaos list`` / ``chaos show NAME``: the built-in experiments (``chaos/experiments/*.toml``);
- ``chaos inject KIND [params] [--uav N] [--duration D]`` / ``chaos clear [--id X]``: publish a
  `chaos.commands.ChaosCommand` on ``neurotwin/<fleet>/chaos/cmd`` of a running fleet and print the
  chaos links' acknowledgements (``chaos/ack/<role>``). In lockstep the command names the step it
  applies from (``--at-step``, default: a little ahead of the clock's last tick), for replay;
- ``chaos run FILE|NAME``: run an experiment on a fresh fleet (`deploy.launcher.fleet.run_fleet` with the
  plan and the process faults), write report.json (mode ``chaos``, with a ``chaos`` section) and
  exit 1 when the hypothesis did not hold;
- ``chaos matrix``: run the sweeps and write ``resilience.md``, ``resilience.json`` and
  ``resilience.png``.
"""

from __future__ import annotations

import contextlib
import json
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


def _send_command(cmd_builder: Any, connect: str, fleet: str, at_step: int | None, ahead: int, timeout: float,
                  now: bool, zenoh_config: Path | None = None, connect_timeout: float = CONNECT_TIMEOUT_S) -> None:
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

    _send_command(build, connect, fleet, at_step, ahead, timeout, now, zenoh_config, connect_timeout)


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

    _send_command(build, connect, fleet, at_step, ahead, timeout, now, zenoh_config, connect_timeout)


# --------------------------------------------------------------------------- run


def run_point(exp: Any, run_dir: Path, *, steps: int | None = None, log_level: str = "WARNING",
              quiet: bool = True, make_report: bool = False) -> dict[str, Any]:
    """Run one experiment point on a fresh fleet; returns its report (with the ``chaos`` section),
    written to ``run_dir/report.json``."""
    from chaos.experiment import chaos_section, evaluate, resolve_experiment
    from chaos.link import replay_stats
    from common import protocol
    from common.clock import batch_plan
    from common.records import write_json_atomic
    from common.scenario import resolve
    from deploy.launcher.fleet import FleetError, run_fleet
    from deploy.outputs.summary import finish_run, render_report

    sc = resolve(exp.scenario, Path(exp.scenario_file) if exp.scenario_file else None, None)
    sc = sc.with_steps(steps or exp.steps)
    plan, pfs = resolve_experiment(exp, sc.dt, sc.steps)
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
    raw = result.timings.get("chaos_stats")
    if raw:
        from chaos.commands import ChaosStats, merge_stats

        stats = merge_stats([ChaosStats(**s) if isinstance(s, dict) else s for s in raw])
        stats["source"] = "links"
    else:
        stats = replay_stats(plan, result.record.ref_sent, batch_plan(sc.schedule, sc.steps))
    alive = result.timings.get("alive_at_end") or seen.get("alive")
    verdict = evaluate(exp.hypothesis, report, result.record, r_s=sc.control.r_s, plan=plan, process_faults=pfs,
                       alive=alive, expected=names)
    report["chaos"] = chaos_section(exp, plan, pfs, verdict, stats, sc.dt)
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
    for r in ch.get("recovery", []):
        rs = "never" if r["recovery_s"] is None else f"{r['recovery_s']:.2f} s"
        console.print(f"heal at {r['heal_s']:.2f} s ({r['cause']}): recovered in {rs}")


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
