"""Integration: the live view as a Foxglove client sees it. A real router, `neurotwin view` and a
fleet as OS processes; a WebSocket client speaking the Foxglove protocol (`tests.foxglove_ws`)
subscribes, receives messages and decodes them by the advertised schema. And a lockstep fleet flies
the same numbers with a viewer (and a client) attached."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.records import load_record
from common.transport import free_loopback_port
from tests.foxglove_ws import FoxgloveClient, check_against_schema
from tests.helpers import ROOT, start_router, stop_process

pytestmark = pytest.mark.integration

CLI = [sys.executable, "-m", "deploy.cli.main"]


def connect_client(port: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> FoxgloveClient:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return FoxgloveClient(f"ws://127.0.0.1:{port}")
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"no view on port {port}: {proc.stdout.read() if proc.stdout else ''}") from None
            time.sleep(0.1)


def test_a_foxglove_client_watches_a_fleet_live(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    port = free_loopback_port()
    steps = 1500
    router = start_router("--listen", endpoint)
    view = fleet = None
    clients: list[FoxgloveClient] = []
    try:
        stats_path = tmp_path / "view.json"
        view = subprocess.Popen([*CLI, "view", "--connect", endpoint, "--port", str(port), "--stats", str(stats_path)],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        t0 = time.time()
        fleet = subprocess.Popen([*CLI, "fleet", "up", "--scenario", "flock6", "--steps", str(steps), "--connect",
                                  endpoint, "--out", str(tmp_path / "run"), "--quiet", "--no-report"],
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        client = connect_client(port, view)  # the view listens once it has the scenario from the cloud
        clients.append(client)
        assert client.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
        channels = client.wait_channels({"/uav/2/control", "/uav/2/edge_pose", "/scene", "/fleet/tracks"})
        assert len(client.channels) == 6 * 4 + 5
        assert all(c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema" for c in channels.values())
        client.subscribe("/uav/2/control", "/uav/2/edge_pose", "/scene")
        got = client.messages(600, timeout_s=90)
        out, _ = fleet.communicate(timeout=120)
        assert fleet.returncode == 0, out
        topics = {t for t, _, _ in got}
        assert topics == {"/uav/2/control", "/uav/2/edge_pose", "/scene"}
        record, _ = load_record(tmp_path / "run" / "flight.npz")
        for topic, log_time, data in got:
            msg = json.loads(data)
            check_against_schema(msg, json.loads(channels[topic]["schema"]))
            assert channels[topic]["schemaName"] == json.loads(channels[topic]["schema"])["title"]
            stamp = msg["entities"][0]["timestamp"] if topic == "/scene" else msg["timestamp"]
            assert stamp["sec"] * 10**9 + stamp["nsec"] == log_time
            assert t0 - 5 < log_time / 1e9 < time.time() + steps * record.dt  # wall clock of the run
            if topic == "/uav/2/control":  # what the fleet flew, to the bit
                k = msg["step"]
                assert [msg["u"][a] for a in "xyz"] == record.u[k, 1].tolist()
                assert [msg["u_hat"][a] for a in "xyz"] == record.u_hat[k, 1].tolist()
        first_scene = next(json.loads(d) for t, _, d in got if t == "/scene")
        assert {e["id"] for e in first_scene["entities"]} == {"obstacles", "walls"}  # the static scene first

        late = FoxgloveClient(f"ws://127.0.0.1:{port}")  # after the run: the scene comes at once
        clients.append(late)
        late.wait_channels({"/scene"})
        late.subscribe("/scene", "/fleet/tracks")
        scene = late.messages(3, timeout_s=10)
        ids = {e["id"] for t, _, d in scene for e in json.loads(d)["entities"]}
        assert {"obstacles", "walls", "targets", "cvt_cells", "uav/1", "uav/6"} <= ids
    finally:
        for c in clients:
            c.close()
        for p in (fleet, view):
            if p is not None:
                stop_process(p)
        stop_process(router)
    stats = json.loads(stats_path.read_text())
    assert "/uav/1/edge_pose" not in stats["topics"]  # nobody subscribed: never built
    assert 0 < stats["topics"]["/uav/2/edge_pose"]["messages"] <= steps + 1
    assert 0 < stats["topics"]["/uav/2/control"]["messages"] <= steps
    assert stats["decode"]["rejected"] == 0 and stats["queue_dropped"] == 0


def _fleet(run_dir: Path, steps: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*CLI, "fleet", "up", "--scenario", "flock6", "--steps", str(steps), "--out", str(run_dir),
                             "--quiet", "--no-report", *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def test_a_lockstep_fleet_flies_the_same_numbers_with_a_viewer_attached(tmp_path):
    steps, port = 600, free_loopback_port()
    with_view = _fleet(tmp_path / "view", steps, "--view", "--view-port", str(port))
    client = connect_client(port, with_view)
    try:
        client.wait_channels({"/uav/1/edge_pose"})
        client.subscribe(*[c["topic"] for c in client.channels.values()])
        seen = client.messages(10**6, timeout_s=5)
        out, _ = with_view.communicate(timeout=120)
        assert with_view.returncode == 0, out
    finally:
        client.close()
        stop_process(with_view)
    assert len(seen) > 100  # the client did receive the flight while the fleet flew
    plain = _fleet(tmp_path / "plain", steps)
    out, _ = plain.communicate(timeout=120)
    assert plain.returncode == 0, out
    a = np.load(tmp_path / "view" / "flight.npz")
    b = np.load(tmp_path / "plain" / "flight.npz")
    assert set(a.files) == set(b.files)
    for name in a.files:
        assert np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == "f"), name
    assert (tmp_path / "view" / "view_stats.json").is_file() and not (tmp_path / "plain" / "view_stats.json").exists()
