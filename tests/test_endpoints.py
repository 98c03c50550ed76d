"""Endpoints, Zenoh configs and kits as an operator meets them: a malformed endpoint or config is one
line naming it and exit 2 in every command that takes one; nothing listening is a timeout and one
line (exit 1), not a hang; the router says "listening" only once it listens; `neurotwin certs`
validates --uavs, never overwrites a kit by accident and adds UAVs with the kit's CA.

The malformed cases run in-process (Typer's runner: nothing reaches Zenoh); the connection cases
start real processes against a closed port or a real router on loopback.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from common.endpoints import EndpointError, check_endpoint, load_config, zenoh_error_text
from deploy.cli.main import app
from tests import helpers

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "COLUMNS": "80"}  # a narrow terminal: the message must still be one line


def one_line_error(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert "Traceback" not in text and ".rs:" not in text and "/root/.cargo" not in text, text
    assert lines[0].startswith("error: "), text
    return lines[0]


# --------------------------------------------------------------------------- pure checks


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tls/router.example:7447", "tcp/[::1]:7447",
                                      "udp/10.0.0.1:7447?iface=eth0", "unixsock-stream//tmp/z.sock",
                                      "tls/h:7447#a=b"])
def test_good_endpoints_pass(endpoint):
    assert check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize("endpoint, why", [
    ("foo", "<protocol>/<address>"), ("tcp/127.0.0.1", "host:port"), ("tcp/127.0.0.1:70000", "host:port"),
    ("tcp/:7447", "host:port"), ("xyz/1.2.3.4:1", "unknown protocol"), ("tcp/127.0.0.1:1:2", "malformed host"),
    ("tcp/127.0.0.1:0", "only for listening"), ("", "empty"), ("tcp/", "<protocol>/<address>"),
])
def test_malformed_endpoints_are_named(endpoint, why):
    with pytest.raises(EndpointError, match=why) as exc:
        check_endpoint(endpoint)
    assert repr(endpoint) in str(exc.value)


def test_port_zero_is_fine_to_listen_on():
    assert check_endpoint("tcp/127.0.0.1:0", listen=True)


def test_zenoh_errors_lose_their_rust_paths(tmp_path):
    import zenoh

    bad = tmp_path / "bad.json5"
    for text in ("{ mode: 'client', connect: {endpoints: ['foo']}}", "{ mode: 'client' ", "{ nosuch: 1 }"):
        bad.write_text(text)
        with pytest.raises(zenoh.ZError) as exc:
            zenoh.Config.from_file(str(bad))
        assert ".rs:" in str(exc.value)  # what Zenoh says
        line = zenoh_error_text(exc.value)
        assert ".rs:" not in line and "\n" not in line and line


def test_load_config_names_the_file_and_what_is_wrong(tmp_path):
    cfg = tmp_path / "c.json5"
    with pytest.raises(EndpointError, match="no such file"):
        load_config(cfg)
    cfg.write_text("{ mode: 'client', connect: {endpoints: ['tcp/127.0.0.1']}}")  # Zenoh takes it, and waits forever
    with pytest.raises(EndpointError, match=r"c\.json5.*host:port"):
        load_config(cfg)
    cfg.write_text("{ mode: 'client', connect: {endpoints: ['tls/127.0.0.1:7447']},"
                   " transport: {link: {tls: {root_ca_certificate: 'missing-ca.pem'}}}}")
    with pytest.raises(EndpointError, match="root_ca_certificate missing-ca.pem"):
        load_config(cfg)
    (tmp_path / "missing-ca.pem").write_text("x")  # relative to the config's folder
    load_config(cfg)


# --------------------------------------------------------------------------- every command, malformed input

MALFORMED = [
    ["cloud", "-s", "flock6", "--connect", "foo"],
    ["edge", "--uav", "1", "-s", "flock6", "--connect", "tcp/127.0.0.1"],
    ["router", "--listen", "foo"],
    ["router", "--connect", "tcp/host"],
    ["fleet", "up", "-s", "flock6", "--connect", "foo"],
    ["fleet", "status", "--connect", "foo", "--once"],
    ["chaos", "inject", "loss", "--rate", "0.1", "--connect", "foo"],
    ["chaos", "clear", "--connect", "udp/x"],
]


@pytest.mark.parametrize("argv", MALFORMED, ids=lambda a: " ".join(a[:2]))
def test_every_command_refuses_a_malformed_endpoint_in_one_line(argv):
    result = CliRunner().invoke(app, argv, env={"COLUMNS": "80"})
    assert result.exit_code == 2, result.output
    line = one_line_error(result.output)
    endpoint = next(a for a in argv if "/" in a or a == "foo")
    assert f"endpoint {endpoint!r}" in line


@pytest.mark.parametrize("argv", [["cloud", "-s", "flock6"], ["edge", "--uav", "1"], ["fleet", "up", "-s", "flock6"],
                                  ["fleet", "status", "--once"], ["chaos", "clear"]], ids=lambda a: " ".join(a[:2]))
def test_every_command_refuses_a_bad_zenoh_config_in_one_line(argv, tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'client', connect: {endpoints: ['foo']} ")  # a syntax error
    result = CliRunner().invoke(app, [*argv, "--zenoh-config", str(bad)], env={"COLUMNS": "80"})
    assert result.exit_code == 2, result.output
    assert str(bad) in one_line_error(result.output)


def test_router_refuses_a_bad_config_in_one_line(tmp_path):
    bad = tmp_path / "router.json5"
    bad.write_text("{ mode: 'router', listen: {endpoints: ['tcp/0.0.0.0']}}")
    result = CliRunner().invoke(app, ["router", "--config", str(bad)], env={"COLUMNS": "80"})
    assert result.exit_code == 2 and "host:port" in one_line_error(result.output)


# --------------------------------------------------------------------------- real processes

def neurotwin(*argv: str, timeout: float = 40) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli.main", *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=ENV)


def closed_port() -> int:
    with socket.socket() as s:  # bound, then closed: nothing listens there
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.integration
@pytest.mark.parametrize("argv", [
    ["fleet", "status", "--once"], ["cloud", "-s", "flock6"], ["edge", "--uav", "1", "-s", "flock6"],
    ["fleet", "up", "-s", "flock6", "--steps", "5", "--no-fork"],
], ids=lambda a: " ".join(a[:2]))
def test_nothing_listening_is_a_timeout_and_one_line(argv, tmp_path):
    endpoint = f"tcp/127.0.0.1:{closed_port()}"
    extra = ["--out", str(tmp_path / "run")] if argv[:2] == ["fleet", "up"] else []
    proc = neurotwin(*argv, *extra, "--connect", endpoint, "--connect-timeout", "1")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    err = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and f"no Zenoh router answered at {endpoint} within 1 s" in err[0], proc.stderr
    assert "Traceback" not in proc.stderr and ".rs:" not in proc.stderr
    if argv[:2] == ["fleet", "up"]:  # it never started a service against a router it could not reach
        assert not list((tmp_path / "run" / "logs").glob("cloud*.log"))


@pytest.mark.integration
def test_router_says_listening_only_once_it_listens():
    port = closed_port()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", port))
        taken.listen()
        proc = neurotwin("router", "--listen", f"tcp/127.0.0.1:{port}", timeout=30)
    assert proc.returncode == 1 and "listening" not in proc.stdout, proc.stdout
    assert "Address already in use" in one_line_error(proc.stderr) and f"127.0.0.1:{port}" in proc.stderr
    router = subprocess.Popen([sys.executable, "-m", "deploy.cli.main", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)
    try:
        assert router.stdout.readline().startswith(f"router listening on tcp/127.0.0.1:{port}")
        with socket.create_connection(("127.0.0.1", port), timeout=2):  # it does listen
            pass
    finally:
        helpers.stop_process(router)


# --------------------------------------------------------------------------- certs


def test_certs_validates_uavs_and_never_overwrites_a_kit(tmp_path):
    kit = tmp_path / "kit"
    run = CliRunner().invoke
    for bad in ("0", "3-1", "x"):
        result = run(app, ["certs", str(kit), "--uavs", bad, "--no-tls"], env={"COLUMNS": "80"})
        assert result.exit_code == 2 and "--uavs" in one_line_error(result.output)
    assert run(app, ["certs", str(kit), "--uavs", "3", "--no-tls"]).exit_code == 0
    before = {p.name: p.read_bytes() for p in kit.iterdir()}
    result = run(app, ["certs", str(kit), "--uavs", "2", "--no-tls"], env={"COLUMNS": "80"})
    assert result.exit_code == 2 and "--force" in one_line_error(result.output)
    assert {p.name: p.read_bytes() for p in kit.iterdir()} == before
    assert run(app, ["certs", str(kit), "--uavs", "2", "--no-tls", "--force"]).exit_code == 0
    assert not (kit / "edge-3.json5").exists()  # no stale file of the old kit
    assert (kit / "fleet.key").read_bytes() != before["fleet.key"]


@pytest.mark.integration
def test_certs_adds_uavs_with_the_kits_ca_and_the_router_lets_them_in(tmp_path):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    from common import protocol as P
    from common.transport import Inbox, ZenohTransport, free_loopback_port, zenoh_client_config
    from deploy.tools.certs import kit_uavs

    kit, port = tmp_path / "kit", free_loopback_port()
    run = CliRunner().invoke
    made = run(app, ["certs", str(kit), "--uavs", "2", "--port", str(port), "--listen-host", "127.0.0.1"])
    assert made.exit_code == 0, made.output
    before = {p.name: p.read_bytes() for p in kit.iterdir()}
    result = run(app, ["certs", str(kit), "--add-uavs", "2"], env={"COLUMNS": "80"})
    assert result.exit_code == 2 and "UAV 2 is already in the kit" in one_line_error(result.output)
    result = run(app, ["certs", str(kit), "--add-uavs", "7"])
    assert result.exit_code == 0, result.output
    assert kit_uavs(kit) == [1, 2, 7]
    after = {p.name: p.read_bytes() for p in kit.iterdir()}
    changed = {n for n in before if after[n] != before[n]}
    assert changed == {"credentials.txt", "router.json5"}  # CA, fleet key, other roles untouched
    assert set(after) - set(before) == {"edge-7.pem", "edge-7-key.pem", "edge-7.json5"}
    ca = x509.load_pem_x509_certificate(after["ca.pem"])
    cert = x509.load_pem_x509_certificate(after["edge-7.pem"])
    ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
    assert (kit / "edge-7.json5").stat().st_mode & 0o777 == 0o600
    router = helpers.start_router("--config", str(kit / "router.json5"))
    try:
        def client(role: str) -> ZenohTransport:
            return ZenohTransport(zenoh_client_config([], config_file=str(kit / f"{role}.json5"),
                                                      connect_timeout_ms=10000))

        mon, edge7 = client("monitor"), client("edge-7")
        try:
            got = Inbox()
            mon.subscribe(P.states_wildcard("default"), got)
            seen = []
            for _ in range(50):  # until the subscription has reached the router
                edge7.put(P.state_key("default", 1), b"1")  # not its key: the router drops it
                edge7.put(P.state_key("default", 7), b"7")
                first = got.get(0.1)
                if first is not None:
                    seen.append(first[1])
                    break
            time.sleep(0.3)
            seen += [p for _, p in got.drain()]
            assert seen and set(seen) == {b"7"}
        finally:
            mon.close()
            edge7.close()
    finally:
        helpers.stop_process(router)


@pytest.mark.parametrize("argv, code", [
    (["deploy.launcher.process", "cloud", "--scenario", "flock6", "--connect", "foo"], 2),
    (["deploy.launcher.router", "--listen", "tcp/127.0.0.1"], 2),
])
def test_the_unit_commands_refuse_a_malformed_endpoint_in_one_line(argv, code):
    """What the systemd units run (`python -m deploy.launcher.process|router`) answers as the CLI does."""
    proc = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=30, cwd=ROOT, env=ENV)
    assert proc.returncode == code, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip() and "WARNING" not in line]
    assert len(lines) == 1 and "endpoint" in lines[0] and "Traceback" not in proc.stderr, proc.stderr
