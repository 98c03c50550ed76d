"""What every `neurotwin` command shares: the option types, the scenario loader and the one-line failure.

Every command that takes a scenario accepts ``--scenario NAME`` (a built-in) or
``--scenario-file PATH`` (a TOML file) and ``--seed`` to override the scenario's seed. Bad input
gives a one-line message naming what is wrong and exit status 2, never a traceback.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from common import scenario as scenario_mod
from common.endpoints import DEFAULT_CONNECT_TIMEOUT_S, ConnectError, EndpointError, check_endpoint
from common.scenario import Scenario, ScenarioError
from deploy.outputs.terminal import console, err_console

__all__ = ["console", "err_console"]

ScenarioName = Annotated[
    str | None, typer.Option("--scenario", "-s", help="Built-in scenario name (see `neurotwin scenarios list`).")
]
ScenarioFile = Annotated[Path | None, typer.Option("--scenario-file", "-f", help="Scenario TOML file.")]
Seed = Annotated[int | None, typer.Option("--seed", min=0, help="Override the scenario's seed.")]
Steps = Annotated[int | None, typer.Option("--steps", min=1, help="Run only the first N steps (quick runs; at "
                                           "most the scenario's own).")]
Out = Annotated[Path | None, typer.Option("--out", "-o", help="Run folder (default runs/<mode>-<scenario>-<time>).")]
NoReport = Annotated[bool, typer.Option("--no-report", help="Skip report.md and the plots (report.json is kept).")]
Connect = Annotated[str | None, typer.Option("--connect", "-c", help="Router endpoint, e.g. tcp/127.0.0.1:7447.")]
Fleet = Annotated[str, typer.Option("--fleet", help="Fleet name: key expressions live under neurotwin/<fleet>/.")]
FleetKeyFile = Annotated[Path | None, typer.Option(
    "--fleet-key-file", envvar="NEUROTWIN_FLEET_KEY_FILE",
    help="Fleet key (hex, mode 0600; `neurotwin certs` makes one): the cloud signs every reference, edges "
         "reject unsigned, forged and replayed ones. Without it references are not authenticated.")]
ZenohConfig = Annotated[Path | None, typer.Option(
    "--zenoh-config", help="Zenoh client json5 (credentials, TLS), e.g. from `neurotwin certs`.")]
ConnectTimeout = Annotated[float, typer.Option(
    "--connect-timeout", min=0.1, help="Seconds to wait for the router at start; then exit 1 with a message.")]
CONNECT_TIMEOUT_S = DEFAULT_CONNECT_TIMEOUT_S


def fail(message: str, code: int = 2) -> None:
    """Print a clear error and exit non-zero (the message is text, not Rich markup: ``[plots]`` stays)."""
    err_console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)  # a line is not cut at 80 columns
    raise typer.Exit(code)


@contextlib.contextmanager
def zenoh_failures(what: str = "") -> Iterator[None]:
    """A malformed endpoint or Zenoh config: one line, exit 2; a router that does not answer (or
    cannot listen): one line, exit 1 (`common.endpoints`)."""
    try:
        yield
    except EndpointError as exc:
        fail(str(exc))
    except ConnectError as exc:
        fail(f"{what}{exc}", code=1)


def check_connect(endpoint: str | None, option: str = "--connect", zenoh_config: Path | None = None) -> None:
    """Refuse a malformed ``--connect`` or ``--zenoh-config`` before anything starts."""
    from common.endpoints import load_config

    try:
        if endpoint is not None:
            check_endpoint(endpoint)
        if zenoh_config is not None:
            load_config(zenoh_config)
    except EndpointError as exc:
        fail(f"{option}: {exc}" if endpoint is not None and str(endpoint) in str(exc) else str(exc))


def load_scenario(name: str | None, path: Path | None, seed: int | None, steps: int | None = None) -> Scenario:
    """The scenario of ``--scenario``/``--scenario-file``/``--seed``, cut to ``--steps`` (which may
    shorten the run, never lengthen it: a longer run is a scenario with a longer ``duration_s``)."""
    try:
        sc = scenario_mod.resolve(name, path, seed)
    except ScenarioError as exc:
        fail(str(exc))
        raise  # unreachable, for type checkers
    if steps is not None and steps > sc.steps:
        fail(f"--steps {steps}: scenario {sc.name} runs {sc.steps} steps ({sc.duration_s:g} s at dt {sc.dt:g} s); "
             "for a longer run raise duration_s in a --scenario-file")
    return sc.with_steps(steps)


def progress_bar(label: str):
    """The transient progress bar of a run (steps done, elapsed time, a live info field)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn(f"[bold]{label}[/] {{task.description}}"), BarColumn(),
               TextColumn("{task.completed}/{task.total} steps"), TimeElapsedColumn(),
               TextColumn("{task.fields[info]}"))
    return Progress(*columns, console=console, transient=True)


def protocol_fleet_ok(fleet: str) -> None:
    from common.protocol import validate_fleet

    validate_fleet(fleet)


def path_text(p: Path | None) -> str | None:
    return str(p) if p is not None else None


def endpoints(connect: str, zenoh_config: Path | None) -> list[str]:
    """``--connect``, except that the default endpoint gives way to a ``--zenoh-config``'s own."""
    return [] if zenoh_config is not None and connect == "tcp/127.0.0.1:7447" else [connect]


def fleet_key(path: Path | None) -> bytes | None:
    from deploy.launcher.process import load_fleet_key

    try:
        return load_fleet_key(path_text(path))
    except ValueError as exc:
        fail(str(exc))
        raise


def uav_ids(spec: str, option: str = "--uavs", count: bool = True) -> list[int]:
    """``N`` (1..N, N >= 1; with ``count`` False the id N), ``A-B`` or a comma list of those, as
    sorted unique UAV ids."""
    spec = spec.strip()
    if spec.isdigit() and count:
        if int(spec) < 1:
            raise ValueError(f"{option} {spec}: need at least 1 UAV")
        return list(range(1, int(spec) + 1))
    ids: list[int] = []
    for part in spec.split(","):
        a, _, b = part.strip().partition("-")
        if not a.isdigit() or (b and not b.isdigit()):
            raise ValueError(f"{option} {spec!r}: use N, A-B or a comma list of ids")
        if b and int(b) < int(a):
            raise ValueError(f"{option} {spec!r}: {part.strip()!r} is an empty range")
        ids += list(range(int(a), int(b) + 1)) if b else [int(a)]
    if not ids or min(ids) < 1:
        raise ValueError(f"{option} {spec!r}: no UAV ids (ids start at 1)")
    return sorted(set(ids))
