"""`neurotwin view` and `fleet up --view` refuse bad input with one clear line and a non-zero exit."""

from __future__ import annotations

import socket

from typer.testing import CliRunner

from deploy.cli.main import app


def test_view_needs_an_endpoint():
    res = CliRunner().invoke(app, ["view"])
    assert res.exit_code == 2 and "need --connect" in res.output


def test_a_taken_port_is_refused_before_anything_starts(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        runner = CliRunner()
        res = runner.invoke(app, ["view", "--connect", "tcp/127.0.0.1:1", "--port", str(port)])
        assert res.exit_code == 2 and f"port {port}" in res.output
        res = runner.invoke(app, ["fleet", "up", "--scenario", "flock6", "--steps", "10", "--out", str(tmp_path / "r"),
                                  "--view", "--view-port", str(port)])
        assert res.exit_code == 2 and "--view-port" in res.output
        assert not (tmp_path / "r").exists()  # refused before the run folder was made


def test_view_rejects_a_bad_fleet_name():
    res = CliRunner().invoke(app, ["view", "--connect", "tcp/127.0.0.1:1", "--fleet", "a/b"])
    assert res.exit_code == 2 and "error" in res.output
