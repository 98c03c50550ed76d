"""`neurotwin chaos` commands: list/show, input errors, the resilience matrix files, and (integration)
inject/clear against chaos links on a real Zenoh router."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from chaos.experiment import load_experiment
from chaos.link import ChaosTransport
from chaos.matrix import matrix_markdown, matrix_row, write_matrix
from common import protocol as P
from common.transport import ZenohTransport, free_loopback_port
from deploy.cli.main import app
from tests import helpers

runner = CliRunner()


def test_list_and_show() -> None:
    res = runner.invoke(app, ["chaos", "list"])
    assert res.exit_code == 0 and "loss_sweep" in res.output and "router_restart" in res.output
    res = runner.invoke(app, ["chaos", "show", "partition_one"])
    assert res.exit_code == 0 and 'kind = "partition"' in res.output
    res = runner.invoke(app, ["chaos", "show", "nope"])
    assert res.exit_code == 2 and "no built-in experiment" in res.output


def test_run_rejects_a_bad_experiment_naming_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('scenario = "flock6"\n[[method.faults]]\nkind = "loss"\nrate = 7\n', encoding="utf-8")
    res = runner.invoke(app, ["chaos", "run", str(bad)])
    assert res.exit_code == 2 and "method.faults[0].rate" in res.output
    res = runner.invoke(app, ["chaos", "inject", "loss", "--rate", "3"])
    assert res.exit_code == 2 and "rate" in res.output


def test_matrix_files(tmp_path: Path) -> None:
    points = load_experiment("loss_sweep").points()[:3]
    rows = []
    for i, p in enumerate(points):
        report = {"fleet": {"min_separation_m": 1.0 - 0.1 * i}, "uavs": [{"deviation_max_m": 0.1 * i}],
                  "chaos": {"verdict": "held" if i < 2 else "deviated", "ok": i < 2,
                            "checks": [{"name": "max_deviation_m", "value": 0.01 * i}],
                            "recovery": [{"recovery_s": 0.5 * i if i < 2 else None}],
                            "totals": {"sent": 100, "dropped": 10 * i}}}
        rows.append(matrix_row("loss_sweep", p, report, tmp_path / p.name))
    assert rows[1]["value"] == 0.1 and rows[1]["recovery_s"] == 0.5 and rows[2]["recovered"] is False
    md = matrix_markdown(rows)
    assert "## loss_sweep" in md and "| 0.2 | deviated |" in md and "never" in md
    paths = write_matrix(rows, tmp_path)
    assert {p.name for p in paths} >= {"resilience.json", "resilience.md"}
    assert json.loads((tmp_path / "resilience.json").read_text())["rows"][2]["dropped"] == 20


# --------------------------------------------------------------------------- integration


@pytest.fixture
def zenoh_router():
    """A router as its own process (``python -m deploy.launcher.router``), stopped with SIGTERM."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc = helpers.start_router("--listen", endpoint)
    try:
        yield endpoint
    finally:
        helpers.stop_process(proc, grace_s=10)


@pytest.mark.integration
def test_inject_and_clear_over_zenoh(zenoh_router: str) -> None:
    cloud = ChaosTransport(ZenohTransport.connect([zenoh_router], connect_timeout_ms=5000), None, "cloud")
    edge = ChaosTransport(ZenohTransport.connect([zenoh_router], connect_timeout_ms=5000), None, "edge1")
    try:
        res = runner.invoke(app, ["chaos", "inject", "partition", "--uav", "1", "--duration", "100", "--at-step", "40",
                                  "--id", "cut", "--connect", zenoh_router, "--timeout", "1.0"])
        assert res.exit_code == 0, res.output
        assert "cloud" in res.output and "edge1" in res.output
        fault = cloud.faults[0]
        assert fault.id == "cut" and (fault.window.start, fault.window.end) == (40.0, 140.0)
        assert fault.target.uavs == {1}
        res = runner.invoke(app, ["chaos", "clear", "--id", "cut", "--at-step", "60", "--connect", zenoh_router,
                                  "--timeout", "1.0"])
        assert res.exit_code == 0, res.output
        assert cloud.faults[0].window.end == 60.0 and edge.faults[0].window.end == 60.0
        res = runner.invoke(app, ["chaos", "clear", "--id", "nope", "--now", "--connect", zenoh_router,
                                  "--timeout", "1.0"])
        assert res.exit_code == 1 and "no fault with id nope" in res.output
        cloud.put(P.ref_key("default", 1), P.Reference(uav=1, step=50, seq=0, u=np.zeros(3)).encode())
        assert cloud.counts("uav/1/ref")["dropped"] == 1
    finally:
        cloud.close()
        edge.close()
