"""Integration: faults injected at runtime (`neurotwin chaos inject`) into a running lockstep fleet
(router, cloud, edge processes) are recorded with their time, target and parameters: in
report.json (``runtime_faults``, with what each did), report.md, the fault timeline and the MCAP
export. A command naming a UAV the fleet does not have is refused before it is sent."""

from __future__ import annotations

import json

import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from common.scenario import load_builtin
from deploy.cli.main import app
from deploy.launcher.fleet import run_fleet
from deploy.outputs import report as R
from deploy.outputs.export import export_mcap
from deploy.outputs.render import generate
from deploy.outputs.report import load_run
from deploy.outputs.summary import finish_run
from tests import helpers

pytestmark = pytest.mark.integration
runner = CliRunner()


@pytest.fixture
def router():
    with helpers.loopback_router() as endpoint:
        yield endpoint


def test_runtime_faults_reach_report_markdown_timeline_and_mcap(router, tmp_path):
    sc = load_builtin("flock6").with_steps(600)
    answers: dict[str, object] = {}

    def on_batch(done: int, rec) -> None:  # the clock waits while the CLI talks to the fleet
        if done >= 100 and "loss" not in answers:
            answers["loss"] = runner.invoke(app, [
                "chaos", "inject", "loss", "--rate", "0.5", "--uav", "2", "--at-step", "300", "--duration", "100",
                "--id", "rt-loss", "--connect", router, "--timeout", "1.0"])
            answers["bad"] = runner.invoke(app, ["chaos", "inject", "partition", "--uav", "999", "--connect", router,
                                                 "--timeout", "0.5"])

    result = run_fleet(sc, tmp_path / "run", connect=router, on_batch=on_batch)
    assert answers["loss"].exit_code == 0, answers["loss"].output
    assert answers["bad"].exit_code == 2 and "live UAVs: 1, 2, 3, 4, 5, 6" in answers["bad"].output
    report = finish_run(sc, result, "fleet", 1.0, None, True, run_dir=tmp_path / "run", exit_on_violation=False)
    (row,) = report["runtime_faults"]  # the refused one was never sent
    assert (row["id"], row["op"], row["kind"], row["target"], row["params"]) == ("rt-loss", "inject", "loss",
                                                                                 "uav 2", {"rate": 0.5})
    assert (row["from_step"], row["t_s"], row["start_s"], row["end_s"]) == (300, 3.0, 3.0, 4.0)
    assert row["roles_ok"] == ["cloud"] + [f"edge{u}" for u in range(1, 7)] and not row["refused"]
    assert 0 < row["counts"]["dropped"] < row["counts"]["seen"] == 2 * 20  # 1 s of refs + telemetry of UAV 2
    assert row["heard_step"] >= 100 and row["wall_t"] > 0
    on_disk = json.loads((tmp_path / "run" / "report.json").read_text())
    assert on_disk["runtime_faults"][0]["id"] == "rt-loss"
    # the timeline, report.md and the MCAP export
    run = load_run(tmp_path / "run")
    (f,) = R.faults(run.report)
    assert (f.kind, f.source, f.id, f.start_s, f.end_s, f.target) == ("loss", "runtime", "rt-loss", 3.0, 4.0, "uav 2")
    md = generate(tmp_path / "run", timing=False).read_text()
    assert "### Injected at runtime" in md and "| rt-loss | inject | loss | rate 0.5 | uav 2 | 3 s (step 300) |" in md
    assert (tmp_path / "run" / "safety.png").exists()
    path = export_mcap(tmp_path / "run", stride=10)
    with open(path, "rb") as fh:
        lines = [json.loads(m.data)["message"] for _, ch, m in make_reader(fh).iter_messages(topics=["/faults"])]
    assert lines == ["loss on uav 2 (injected at runtime as rt-loss: rate 0.5): starts at 3.00 s",
                     "loss on uav 2 (injected at runtime as rt-loss: rate 0.5): ends at 4.00 s"]
