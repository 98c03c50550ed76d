"""Zenoh access control, user/password auth and mutual TLS (issue 6), against a real router process.

A kit from `deploy.tools.certs.make_kit` (what `neurotwin certs` writes) in a temporary folder, a router
``python -m deploy.launcher.router --config router.json5`` on a free 127.0.0.1 port, and clients in this
process with the kit's per-role configs. Checks: a client without credentials (or certificate)
cannot even connect; only the cloud's puts on ``uav/*/ref`` get through the router; an edge's
puts get through only on its own keys; and a short flock6 runs through the secured router with
every service using its own role config.
"""

from __future__ import annotations

import faulthandler
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common import protocol as P
from common.transport import Inbox, ZenohTransport, free_loopback_port, zenoh_client_config
from deploy.tools.certs import make_kit, shipped_configs
from tests import helpers

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _watchdog():
    faulthandler.dump_traceback_later(50, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def wait_for(pred, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def start_router(config: Path) -> subprocess.Popen:
    return helpers.start_router("--config", str(config))


stop = helpers.stop_process


@pytest.fixture(scope="module", params=["tls", "tcp"])
def secured(request, tmp_path_factory):
    """(kit, endpoint) with a running secured router: mTLS + usrpwd + ACL, or tcp + usrpwd + ACL."""
    tls = request.param == "tls"
    port = free_loopback_port()
    kit = make_kit(tmp_path_factory.mktemp(f"kit-{request.param}"), range(1, 7), port=port, listen_host="127.0.0.1",
                   tls=tls)
    router = start_router(kit.out_dir / "router.json5")
    yield kit, f"{request.param}/127.0.0.1:{port}"
    stop(router)


def client(kit, role: str) -> ZenohTransport:
    return ZenohTransport(zenoh_client_config([], config_file=str(kit.client(role)), connect_timeout_ms=5000))


def test_client_without_credentials_cannot_connect(secured):
    kit, endpoint = secured
    with pytest.raises(Exception, match="no Zenoh router answered"):
        ZenohTransport(zenoh_client_config([endpoint], connect_timeout_ms=1500))
    bad = json.loads((kit.client("edge-1")).read_text().split("\n", 1)[1])  # json5 header comment, then JSON
    with pytest.raises(Exception, match="no Zenoh router answered"):  # right user, wrong password
        ZenohTransport(zenoh_client_config([endpoint], connect_timeout_ms=1500, user="edge-1", password="guess",
                                           extra={"transport/link/tls": bad["transport"].get("link", {}).get("tls",
                                                                                                             {})}))


def test_tls_without_client_certificate_is_refused(secured):
    kit, endpoint = secured
    if not endpoint.startswith("tls/"):
        pytest.skip("tcp kit")
    with pytest.raises(Exception, match="no Zenoh router answered"):
        ZenohTransport(zenoh_client_config([endpoint], connect_timeout_ms=1500, user="cloud",
                                           password=kit.passwords["cloud"], tls_root_ca=str(kit.out_dir / "ca.pem")))


def test_only_the_cloud_may_command_and_edges_only_their_own_keys(secured):
    kit, _ = secured
    # the watcher's own puts would reach it inside its session: the rogue monitor is another session
    mon, cloud, edge2, launcher, rogue = (client(kit, r) for r in ("monitor", "cloud", "edge-2", "launcher", "monitor"))
    try:
        got = Inbox()
        mon.subscribe("neurotwin/**", got)
        time.sleep(0.3)
        for who, t in (("edge2", edge2), ("launcher", launcher), ("monitor", rogue)):
            t.put(P.ref_key("default", 1), f"{who}->ref1".encode())
            t.put(P.ref_key("default", 2), f"{who}->ref2".encode())
        edge2.put(P.state_key("default", 1), b"edge2->state1")
        edge2.put(P.state_key("default", 2), b"edge2->state2")
        edge2.put(P.tick_key("default"), b"edge2->tick")
        launcher.put(P.tick_key("default"), b"launcher->tick")
        cloud.put(P.state_key("default", 3), b"cloud->state3")
        cloud.put(P.ref_key("default", 1), b"cloud->ref1")
        assert wait_for(lambda: len(got) >= 3)
        time.sleep(0.5)
        seen = sorted(p.decode() for _, p in got.drain())
        assert seen == ["cloud->ref1", "edge2->state2", "launcher->tick"]
    finally:
        for t in (mon, cloud, edge2, launcher, rogue):
            t.close()


def test_shipped_configs_are_the_generators_and_parse():
    import zenoh

    for name, text in shipped_configs().items():
        path = ROOT / "deploy" / "zenoh" / name
        assert path.read_text() == text, f"deploy/zenoh/{name} is stale: run deploy.tools.certs.write_shipped"
        zenoh.Config.from_file(str(path))


def test_short_fleet_through_the_secured_router(secured, tmp_path):
    """`fleet up --zenoh-config launcher.json5`: the launcher uses the kit's launcher role and every
    service its own role config beside it (cloud.json5, edge-<i>.json5): the run completes and equals
    the sim (the ACL lets the real traffic through)."""
    kit, _ = secured
    import deploy.launcher.fleet as fleet_mod
    from common.scenario import load_builtin
    from deploy.launcher.sim import run_sim

    sc = load_builtin("flock6").with_steps(60)
    result = fleet_mod.run_fleet(sc, tmp_path, zenoh_config=kit.client("launcher"))
    sim = run_sim(sc)
    np.testing.assert_allclose(result.record.edge_p, sim.record.edge_p, rtol=0, atol=1e-12)
    assert np.array_equal(result.counters.ref_bytes, sim.counters.ref_bytes)
    assert result.timings["edge_rejected"] == 0
    logs = {p.name: p.read_text() for p in (tmp_path / "logs").glob("*.log")}
    assert "router.log" not in logs  # the kit's router, not an embedded one


def test_fleet_view_table_from_liveliness_and_telemetry():
    """deploy.tools.status.FleetView on a LocalBus: tokens, telemetry and references make the rows."""
    from common import auth
    from common.transport import LocalBus
    from deploy.tools.status import FleetView

    bus = LocalBus()
    view = FleetView(bus.transport(), "f", clock=lambda: 10.0)
    t = bus.transport()
    t.declare_token(P.cloud_alive_key("f"))
    token = t.declare_token(P.uav_alive_key("f", 2))
    t.put(P.state_key("f", 2), P.StateBatch(uav=2, seq=0, step0=4, n=1, p=np.ones((2, 3)), v=np.zeros((2, 3)),
                                            u_hat=np.zeros((1, 3)), spikes=[3], rejected=5).encode())
    t.put(P.ref_key("f", 2), auth.sign(P.Reference(uav=2, step=4, seq=0, u=np.zeros(3)), bytes(32)).encode())
    t.put(P.state_key("f", 2), b"garbage")
    assert view.up(0) and not view.up(2)
    row = view.uavs[2]
    assert row.alive and row.step == 5 and row.rejected == 5 and row.ref_msgs == 1 and row.signed
    token.undeclare()
    assert not view.uavs[2].alive and view.uavs[2].seen_alive
    from rich.console import Console

    console = Console(record=True, width=200)
    console.print(view.table(expect=3))
    text = console.export_text()
    assert "cloud up" in text and "uav 2" in text and "gone" in text and "not seen" in text
    assert "1 undecodable" in text
    view.close()


def test_cli_fleet_status_once_with_monitor_role(secured):
    kit, _ = secured
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "fleet", "status", "--zenoh-config",
                           str(kit.client("monitor")), "--once", "--duration", "0.5", "--expect", "2"],
                          capture_output=True, text=True, timeout=30, cwd=ROOT,
                          env={**__import__("os").environ, "COLUMNS": "200"})
    assert proc.returncode == 1, proc.stdout + proc.stderr  # nothing runs: the cloud and UAVs 1-2 are not up
    assert "cloud DOWN" in proc.stdout and "uav 2" in proc.stdout
