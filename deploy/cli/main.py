"""`neurotwin`: the command line of the project (Typer). Each command group lives in its own module
of `deploy.cli`; this one only assembles them into ``app``."""

from __future__ import annotations

import typer

from deploy.cli import outputs, services, sim, tools, view
from deploy.cli.chaos import chaos_app
from deploy.cli.fleet import fleet_app
from deploy.cli.scenarios import scenarios_app

app = typer.Typer(
    help="NeuroTwin: neuromorphic digital-twin control of UAV fleets (cloud twin + spiking edge agents over Zenoh).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(scenarios_app, name="scenarios")
app.command("sim")(sim.sim)
app.add_typer(fleet_app, name="fleet")
app.command("certs")(tools.certs)
app.command("router")(services.router)
app.command("cloud")(services.cloud)
app.command("edge")(services.edge)
app.command("report")(outputs.report_cmd)
app.command("export")(outputs.export_cmd)
app.command("view")(view.view)
app.command("sweep")(tools.sweep_cmd)
app.command("bench")(tools.bench)
app.add_typer(chaos_app, name="chaos")


def main() -> None:  # pragma: no cover - console-script entry
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
