"""One fleet, one owner, against a real router and real service processes: a second cloud on a fleet
name and a second edge with a UAV id that is alive are refused at start, naming the holder; an edge
whose token (and so whose puts) the router's access control refuses says so and exits instead of
logging "up"."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.transport import free_loopback_port
from deploy.tools.certs import make_kit
from tests import helpers

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "COLUMNS": "80"}


def service(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "deploy.launcher.process", *argv, "--log-level", "INFO"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)


def wait_line(proc: subprocess.Popen, text: str, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        seen.append(line)
        if text in line:
            return
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"no {text!r} from the service: {''.join(seen)}")


def neurotwin(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli.main", *argv], capture_output=True, text=True,
                          timeout=90, cwd=ROOT, env=ENV)


def error_line(proc: subprocess.CompletedProcess) -> str:
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return errors[0]


def test_a_second_cloud_or_edge_on_a_live_token_is_refused_naming_the_holder():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = helpers.start_router("--listen", endpoint)
    cloud = edge = None
    try:
        cloud = service("cloud", "--connect", endpoint, "--fleet", "sa", "--scenario", "flock6")
        edge = service("edge", "--connect", endpoint, "--fleet", "sa", "--scenario", "flock6", "--uav", "3")
        wait_line(cloud, "cloud up")
        wait_line(edge, "edge 3 up")
        second = neurotwin("cloud", "--connect", endpoint, "--fleet", "sa", "-s", "flock6")
        assert second.returncode == 1
        line = error_line(second)
        assert "fleet 'sa' already has a cloud" in line and "scenario 'flock6'" in line, line
        assert "cloud up" not in second.stderr
        second = neurotwin("edge", "--connect", endpoint, "--fleet", "sa", "-s", "flock6", "--uav", "2-3")
        assert second.returncode == 1
        line = error_line(second)
        assert "UAV 3 of fleet 'sa' is already alive" in line and "held by an edge agent" in line, line
        assert cloud.poll() is None and edge.poll() is None  # the holders fly on
    finally:
        for p in (cloud, edge):
            if p is not None:
                helpers.stop_process(p)
        helpers.stop_process(router)


def test_an_edge_with_another_uavs_credentials_says_so_instead_of_up(tmp_path):
    port = free_loopback_port()
    kit = make_kit(tmp_path / "kit", range(1, 4), port=port, listen_host="127.0.0.1", tls=False)
    router = helpers.start_router("--config", str(kit.out_dir / "router.json5"))
    try:
        wrong = neurotwin("edge", "--zenoh-config", str(kit.client("edge-2")), "-s", "flock6", "--uav", "3")
        assert wrong.returncode == 1, wrong.stderr
        line = error_line(wrong)
        assert "does not accept the liveliness token neurotwin/default/uav/3/alive" in line, line
        assert "edge 3 up" not in wrong.stderr  # and it stopped by itself (`neurotwin` would time out otherwise)
    finally:
        helpers.stop_process(router)
