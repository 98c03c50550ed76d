"""``neurotwin scenarios list|show``: the built-in scenarios."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from common import scenario as scenario_mod
from common.scenario import ScenarioError
from deploy.cli.options import console, fail

scenarios_app = typer.Typer(help="List and show the built-in scenarios.", no_args_is_help=True)


@scenarios_app.command("list")
def scenarios_list() -> None:
    """List the built-in scenarios."""
    table = Table("name", "UAVs", "duration", "steps", "description")
    for name in scenario_mod.builtin_names():
        sc = scenario_mod.load_builtin(name)
        table.add_row(name, str(sc.n_uavs), f"{sc.duration_s:g} s", str(sc.steps), sc.description)
    console.print(table)


@scenarios_app.command("show")
def scenarios_show(name: Annotated[str, typer.Argument(help="Built-in scenario name.")]) -> None:
    """Print a built-in scenario's TOML (copy it to make your own `--scenario-file`)."""
    try:
        text = scenario_mod.builtin_text(name)
    except ScenarioError as exc:
        fail(str(exc))
    typer.echo(text, nl=False)
