"""What a user hits at the command line: tables that are never cut, --steps bounded by the
scenario, a report without the plots extra, and the service commands' options."""

from __future__ import annotations

import io
import sys

import pytest
from rich.console import Console
from typer.testing import CliRunner

from deploy.cli.main import app
from deploy.outputs.terminal import print_table

HEADERS = ("UAV", *(f"column{i}" for i in range(10)))
ROWS = [(str(u), *(f"{1234.5678 * u * i:.4f}" for i in range(10))) for u in range(1, 4)]


def _printed(**console_args) -> str:
    buf = io.StringIO()
    print_table(Console(file=buf, color_system=None, **console_args), HEADERS, ROWS, "t")
    return buf.getvalue()


def test_a_narrow_terminal_gets_column_groups_with_every_number_whole():
    out = _printed(force_terminal=True, width=60)
    assert max(len(line) for line in out.splitlines()) <= 60
    assert "…" not in out
    for cell in {c for row in ROWS for c in row} | set(HEADERS):
        assert cell in out, cell
    assert out.count("UAV") >= 3  # the key column leads every group


def test_piped_output_keeps_the_table_whole_on_one_line_per_row():
    out = _printed(force_terminal=False, width=80)
    assert out.count("UAV") == 1 and "…" not in out
    for row in ROWS:
        assert any(all(c in line for c in row) for line in out.splitlines()), row


def test_steps_beyond_the_scenario_are_refused_in_one_line(tmp_path):
    res = CliRunner().invoke(app, ["sim", "--scenario", "flock6", "--steps", "10000000", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2
    assert "--steps 10000000" in res.output and "duration_s" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "r").exists()


def test_report_without_matplotlib_names_the_extra(tmp_path, monkeypatch):
    run = tmp_path / "run"
    res = CliRunner().invoke(app, ["sim", "--scenario", "flock6", "--steps", "40", "--out", str(run), "-q",
                                   "--no-report"])
    assert res.exit_code == 0, res.output
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails as if not installed
    monkeypatch.delitem(sys.modules, "deploy.outputs.plots", raising=False)
    res = CliRunner().invoke(app, ["report", str(run), "--no-timing"])
    assert res.exit_code == 2, res.output
    assert "neurotwin[plots]" in res.output and "Traceback" not in res.output


@pytest.mark.parametrize("command", ["cloud", "edge"])
def test_service_commands_take_steps_and_realtime(command):
    res = CliRunner().invoke(app, [command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0 and "--realtime" in res.output
    if command == "cloud":
        assert "--steps" in res.output
