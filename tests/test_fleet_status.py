"""`neurotwin fleet status`: cumulative spikes (each step once), counters labelled with the time they
count from, and the mission's state (lockstep clock, realtime start, or services waiting).

`FleetView` alone on a `LocalBus`; then the command against a real router, fed by real Zenoh sessions
that publish what a fleet publishes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from common import harness
from common import protocol as P
from common.transport import LocalBus, ZenohTransport, free_loopback_port
from deploy.tools.status import FleetView, Mission, mission_text
from tests import helpers

ROOT = Path(__file__).resolve().parents[1]


def batch(uav: int, step0: int, spikes: list[int], seq: int = 0) -> bytes:
    n = len(spikes)
    return P.StateBatch(uav=uav, seq=seq, step0=step0, n=n, p=np.zeros((n + 1, 3)), v=np.zeros((n + 1, 3)),
                        u_hat=np.zeros((n, 3)), spikes=spikes, weight_updates=7).encode()


def text_of(view: FleetView, expect: int = 0) -> str:
    console = Console(record=True, width=250)
    console.print(view.table(expect))
    return console.export_text()


def test_spikes_are_summed_over_every_step_once():
    bus = LocalBus()
    view = FleetView(bus.transport(), "f", clock=lambda: 5.0, wall=lambda: 0.0)
    t = bus.transport()
    t.put(P.state_key("f", 1), batch(1, 10, [1, 2, 3]))
    t.put(P.state_key("f", 1), batch(1, 13, [4, 0], seq=1))
    t.put(P.state_key("f", 1), batch(1, 13, [4, 0], seq=1))  # a duplicate: counted once
    t.put(P.state_key("f", 1), batch(1, 14, [0, 5], seq=2))  # overlaps step 14: only step 15 is new
    row = view.uavs[1]
    assert row.spikes == 1 + 2 + 3 + 4 + 0 + 5 and row.spikes_from == 10 and row.counted_to == 16
    assert row.state_msgs == 4 and row.weight_updates == 7
    text = text_of(view)
    assert "15" in text.split("uav 1", 1)[1].split("\n", 1)[0]  # the row shows the sum, not the last step's 5
    assert "seen since 00:00:00 UTC" in text and "from step 10" in text and "the edge's own totals" in text


def test_mission_state_from_clock_start_and_telemetry():
    m = Mission()
    assert "no cloud" in mission_text(m, None, False, 0.0, 0.0)
    assert "wait for a start" in mission_text(m, None, True, 0.0, 0.0)
    m.scenario, m.steps, m.dt = "flock6", 600, 0.05
    assert "running (telemetry at step 120/600" in mission_text(m, 120, True, 0.0, 0.0)
    assert "ended (telemetry at step 600/600" in mission_text(m, 600, True, 0.0, 0.0)
    m.start = harness.RealtimeStart(epoch=100.0, speed=2.0, steps=600)
    assert "realtime, started 00:01:40 UTC at speed 2, telemetry at step 30/600" in mission_text(m, 30, True, 0, 101.0)
    assert "ended" in mission_text(m, 30, True, 0.0, 100.0 + 600 * 0.05 / 2)
    m.tick_end, m.tick_seen = 240, 1.0
    assert "lockstep, clock at step 240/600 (last tick 2.0 s ago)" in mission_text(m, 200, True, 3.0, 0.0)
    m.stopped = True
    assert "lockstep, ended at step 240/600" in mission_text(m, 200, True, 3.0, 0.0)


def test_view_follows_the_clock_ticks():
    bus = LocalBus()
    view = FleetView(bus.transport(), "f", clock=lambda: 5.0)
    t = bus.transport()
    t.put(P.tick_key("f"), P.TickBundle((P.Tick(seq=0, step0=0, n=4), P.Tick(seq=1, step0=4, n=4))).encode())
    assert view.mission.tick_end == 8 and not view.mission.stopped
    t.put(P.tick_key("f"), P.Tick(seq=2, step0=8, n=0, stop=True).encode())
    assert view.mission.stopped
    t.put(P.tick_key("f"), b"junk")
    assert view.stats.rejected_total == 1


@pytest.mark.integration
def test_cli_status_over_a_real_router_shows_cumulative_spikes_and_the_mission():
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = helpers.start_router("--listen", endpoint)
    fleet = ZenohTransport.connect([endpoint], connect_timeout_ms=5000)
    try:
        fleet.declare_token(P.cloud_alive_key("s"))
        fleet.declare_token(P.uav_alive_key("s", 2))
        status = subprocess.Popen([sys.executable, "-m", "deploy.cli.main", "fleet", "status", "--connect", endpoint,
                                   "--fleet", "s", "--once", "--duration", "3", "--expect", "2"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                  env={**os.environ, "COLUMNS": "250"})
        deadline = time.monotonic() + 20
        step = 0
        while status.poll() is None and time.monotonic() < deadline:  # a fleet at work until the snapshot
            fleet.put(P.tick_key("s"), P.Tick(seq=step // 4, step0=step, n=4).encode())
            fleet.put(P.state_key("s", 2), batch(2, step, [1, 1, 1, 1], seq=step // 4))
            step += 4
            time.sleep(0.05)
        out, err = status.communicate(timeout=20)
    finally:
        fleet.close()
        helpers.stop_process(router)
    assert status.returncode == 1, out + err  # UAV 1 is not up
    row = next(line for line in out.splitlines() if "uav 2" in line)
    spikes = [int(w) for w in row.split() if w.isdigit()]
    assert any(s > 4 for s in spikes), row  # a sum over many batches, not the last batch's
    assert "mission: lockstep, clock at step" in out and "seen since" in out, out
