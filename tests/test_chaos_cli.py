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
from chaos.matrix import axis_unit, matrix_markdown, matrix_row, write_matrix
from common import protocol as P
from common.transport import ZenohTransport
from deploy.cli.chaos import check_against_fleet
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
    # the loss rate is shown in % in the table and the plot, as the experiment's title says it
    assert rows[2]["shown"] == pytest.approx(20.0) and rows[2]["unit"] == "%"
    assert "## loss_sweep" in md and "| rate (%) | verdict |" in md and "| 20 | deviated |" in md and "never" in md
    assert axis_unit("delay", "delay", "seconds") == (1000.0, "ms")
    assert axis_unit("delay", "delay", "steps")[1] == "steps"
    assert axis_unit("bandwidth", "rate", "seconds") == (1.0, "")  # bytes per second, not a probability
    paths = write_matrix(rows, tmp_path)
    assert {p.name for p in paths} >= {"resilience.json", "resilience.md"}
    assert json.loads((tmp_path / "resilience.json").read_text())["rows"][2]["dropped"] == 20


# --------------------------------------------------------------------------- integration


@pytest.fixture
def zenoh_router():
    """A router as its own process (``python -m deploy.launcher.router``), stopped with SIGTERM."""
    with helpers.loopback_router(grace_s=10) as endpoint:
        yield endpoint


def test_runtime_commands_are_checked_against_the_live_fleet() -> None:
    assert check_against_fleet([2], ["cloud", "edge2"], [1, 2, 3], True) is None
    why = check_against_fleet([999, 2], [], [1, 2, 3], True)
    assert why == "--uav 999: no such UAV in the running fleet (live UAVs: 1, 2, 3)"
    assert "--role edge7" in check_against_fleet([], ["edge7"], [1, 2], True)
    assert "(live: edge1)" in check_against_fleet([], ["cloud"], [1], False)


@pytest.mark.integration
def test_inject_and_clear_over_zenoh(zenoh_router: str) -> None:
    cloud = ChaosTransport(ZenohTransport.connect([zenoh_router], connect_timeout_ms=5000), None, "cloud")
    edge = ChaosTransport(ZenohTransport.connect([zenoh_router], connect_timeout_ms=5000), None, "edge1")
    tokens = [cloud.declare_token(P.cloud_alive_key("default")), edge.declare_token(P.uav_alive_key("default", 1))]
    try:
        res = runner.invoke(app, ["chaos", "inject", "partition", "--uav", "999", "--connect", zenoh_router,
                                  "--timeout", "1.0"])
        assert res.exit_code == 2 and "no such UAV in the running fleet (live UAVs: 1)" in res.output
        assert not cloud.faults and not edge.faults  # refused before anything was sent
        res = runner.invoke(app, ["chaos", "inject", "loss", "--rate", "0.1", "--role", "edge4", "--connect",
                                  zenoh_router, "--timeout", "1.0"])
        assert res.exit_code == 2 and "--role edge4" in res.output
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
        for t in tokens:
            t.undeclare()
        cloud.close()
        edge.close()
