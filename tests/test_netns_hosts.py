"""A fleet across real separate hosts: Linux network namespaces joined by veth pairs to a bridge.

Topology (per test run, unique names; addresses exist only inside these namespaces)::

    <p>-br : bridge br0 ------------------------------------------------------------
              |  veth       |  veth        |  veth          ...      |  veth
    <p>-rt 10.200.0.1   <p>-cl 10.200.0.2   <p>-e1 10.200.0.11  ...  <p>-e6 10.200.0.16
    router + launcher   cloud               edge 1                   edge 6

The router (``python -m deploy.launcher.router``) and the launcher (clock + recorder: `deploy.launcher.fleet.run_fleet`
with ``connect=`` the router, this file run as a script) live in the router host; the cloud and
every edge are started by the launcher with ``ip netns exec <host> python -m deploy.launcher.process ...``,
so each is a separate host reaching the router only over its veth. A short flock6 must give
exactly the sim's numbers. The kernel-level case adds ``iptables -m statistic`` random loss on
one edge host (10 %, incoming) and a full partition (DROP everything) of another edge host for 1.5 s: TCP and
the lockstep waits ride it out, and the numbers are still the sim's.

Everything made is removed by the fixture's finalizer (processes by pid, then the namespaces),
also on failure. Skipped with the reason when not root or ``ip netns`` is unavailable.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUBNET = "10.200.0"
ROUTER_IP = f"{SUBNET}.1"
PORT = 7447
STEPS = 120


def _sh(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(argv), capture_output=True, text=True, check=check, timeout=20)


def _netns_reason() -> str | None:
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is missing"
    probe = f"ntprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


_REASON = _netns_reason()
pytestmark = [pytest.mark.integration, pytest.mark.skipif(_REASON is not None, reason=str(_REASON))]


class Hosts:
    """The namespaces of one test run; `close` removes all of them and kills what runs inside."""

    def __init__(self, n_edges: int) -> None:
        self.prefix = f"nt{uuid.uuid4().hex[:6]}"
        self.bridge = f"{self.prefix}-br"
        self.router = f"{self.prefix}-rt"
        self.cloud = f"{self.prefix}-cl"
        self.edges = {u: f"{self.prefix}-e{u}" for u in range(1, n_edges + 1)}
        self.made: list[str] = []
        self.procs: list[subprocess.Popen] = []

    def all_hosts(self) -> list[tuple[str, str]]:
        hosts = [(self.router, ROUTER_IP), (self.cloud, f"{SUBNET}.2")]
        return hosts + [(ns, f"{SUBNET}.{10 + u}") for u, ns in self.edges.items()]

    def build(self) -> None:
        _sh("ip", "netns", "add", self.bridge)
        self.made.append(self.bridge)
        _sh("ip", "-n", self.bridge, "link", "add", "br0", "type", "bridge")
        _sh("ip", "-n", self.bridge, "link", "set", "br0", "up")
        for i, (ns, ip) in enumerate(self.all_hosts()):
            _sh("ip", "netns", "add", ns)
            self.made.append(ns)
            port = f"p{i}"
            # the veth pair is created inside the host namespace, its peer goes straight to the bridge namespace
            _sh("ip", "-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", port, "netns", self.bridge)
            _sh("ip", "-n", self.bridge, "link", "set", port, "master", "br0")
            _sh("ip", "-n", self.bridge, "link", "set", port, "up")
            _sh("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", "eth0")
            _sh("ip", "-n", ns, "link", "set", "eth0", "up")
            _sh("ip", "-n", ns, "link", "set", "lo", "up")

    def popen(self, ns: str, argv: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as out:
            p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, env=dict(os.environ, PYTHONPATH=str(ROOT),
                                                                    PYTHONUNBUFFERED="1"))
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        for ns in reversed(self.made):
            # anything still running inside one of our namespaces was started by this test: end it by pid
            pids = _sh("ip", "netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), 9)
            _sh("ip", "netns", "del", ns, check=False)
        self.made.clear()


@pytest.fixture
def hosts(request):
    h = Hosts(6)
    request.addfinalizer(h.close)
    h.build()
    return h


def _ping_ok(h: Hosts) -> None:
    r = _sh("ip", "netns", "exec", h.edges[6], "ping", "-c", "1", "-W", "2", ROUTER_IP, check=False)
    if shutil.which("ping") and r.returncode != 0:
        pytest.fail(f"no connectivity inside the namespaces: {r.stdout} {r.stderr}")


def run_across_hosts(h: Hosts, run_dir: Path, during=None, timeout_s: float = 30.0) -> dict:
    """Router + launcher in the router host, cloud and edges in theirs; returns the launcher's result."""
    run_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/{ROUTER_IP}:{PORT}"
    router = h.popen(h.router, [sys.executable, "-m", "deploy.launcher.router", "--listen", endpoint],
                     run_dir / "router.log")
    deadline = time.monotonic() + 10
    while "router ready" not in (run_dir / "router.log").read_text():
        assert router.poll() is None and time.monotonic() < deadline, (run_dir / "router.log").read_text()
        time.sleep(0.05)
    hostmap = {"cloud": h.cloud, **{str(u): ns for u, ns in h.edges.items()}}
    launcher = h.popen(h.router, [sys.executable, str(Path(__file__).resolve()), "--launch", str(run_dir), endpoint,
                                  json.dumps(hostmap)], run_dir / "launcher.log")
    t0 = time.monotonic()
    while launcher.poll() is None:
        if during is not None:
            during(run_dir, time.monotonic() - t0)
        if time.monotonic() - t0 > timeout_s:
            log = (run_dir / "launcher.log").read_text()
            pytest.fail(f"fleet across hosts did not finish in {timeout_s} s:\n{log}")
        time.sleep(0.05)
    assert launcher.returncode == 0, (run_dir / "launcher.log").read_text()[-3000:]
    return json.loads((run_dir / "result.json").read_text())


def _check_equals_sim(run_dir: Path, exact_bytes: bool = True) -> None:
    import numpy as np

    from common.scenario import load_builtin
    from deploy.launcher.sim import run_sim

    got = np.load(run_dir / "result.npz")
    sim = run_sim(load_builtin("flock6").with_steps(STEPS))
    for name in ("edge_p", "edge_v", "u_hat", "twin_p", "u"):
        np.testing.assert_allclose(got[name], getattr(sim.record, name), rtol=0, atol=1e-12, err_msg=name)
    assert np.array_equal(got["spikes"], sim.record.spikes)
    if exact_bytes:
        assert np.array_equal(got["ref_bytes"], sim.counters.ref_bytes)
    else:  # the clock re-sends a tick it got no answer to, and the cloud what it published for it (duplicates
        assert (got["ref_bytes"] >= sim.counters.ref_bytes).all()  # the edges reject as replays): more bytes only


def test_fleet_across_namespace_hosts(hosts, tmp_path):
    _ping_ok(hosts)
    result = run_across_hosts(hosts, tmp_path / "run")
    assert result["edge_rejected"] == 0
    _check_equals_sim(tmp_path / "run")
    logs = sorted(p.name for p in (tmp_path / "run" / "logs").iterdir())
    assert logs == sorted(["cloud.log"] + [f"edge{i}.log" for i in range(1, 7)])


@pytest.mark.skipif(shutil.which("iptables") is None, reason="iptables is not installed (apt-get install iptables)")
def test_kernel_loss_and_partition_across_hosts(hosts, tmp_path):
    """10 % random loss (iptables -m statistic) into edge host 2 for the whole run, and edge host 5 cut off
    completely (DROP in and out) for 1.5 s mid-run: the run completes with the sim's numbers."""
    lossy, cut = hosts.edges[2], hosts.edges[5]
    _sh("ip", "netns", "exec", lossy, "iptables", "-A", "INPUT", "-m", "statistic", "--mode", "random",
        "--probability", "0.1", "-j", "DROP")
    state = {"cut_at": None, "healed": False}

    def during(run_dir: Path, t: float) -> None:
        started = (run_dir / "stepping").exists()
        if started and state["cut_at"] is None:
            for chain in ("INPUT", "OUTPUT"):
                _sh("ip", "netns", "exec", cut, "iptables", "-I", chain, "-j", "DROP")
            state["cut_at"] = t
        elif state["cut_at"] is not None and not state["healed"] and t - state["cut_at"] >= 1.5:
            for chain in ("INPUT", "OUTPUT"):
                _sh("ip", "netns", "exec", cut, "iptables", "-D", chain, "-j", "DROP")
            state["healed"] = True

    result = run_across_hosts(hosts, tmp_path / "run", during=during, timeout_s=40)
    assert state["healed"], "the run finished before the partition could be applied"
    drops = _sh("ip", "netns", "exec", lossy, "iptables", "-L", "INPUT", "-v", "-n", "-x").stdout
    print(f"stepping {result['stepping_s']:.2f} s with loss + a 1.5 s partition, edge rejections "
          f"{result['edge_rejected']}\n{drops}")
    _check_equals_sim(tmp_path / "run", exact_bytes=False)


# --------------------------------------------------------------------------- the launcher (runs in the router host)


def _launch(run_dir: Path, endpoint: str, hostmap: dict[str, str]) -> int:
    """`run_fleet` with an external router, every service started in its own host namespace."""
    sys.path.insert(0, str(ROOT))
    import numpy as np

    import deploy.launcher.fleet as fleet_mod
    from common.scenario import load_builtin

    original = fleet_mod.python_argv

    def argv(module: str, *args: str) -> list[str]:
        if module != "deploy.launcher.process":
            return original(module, *args)
        ns = hostmap["cloud"] if args[0] == "cloud" else hostmap[args[args.index("--uav") + 1]]
        return ["ip", "netns", "exec", ns, *original(module, *args)]

    fleet_mod.python_argv = argv

    def on_batch(done: int, recorder) -> None:
        if done >= 20:
            (run_dir / "stepping").touch()

    sc = load_builtin("flock6").with_steps(STEPS)
    # Zenoh's default 10 s lease: a 1.5 s kernel partition plus TCP's retransmission back-off
    # (up to ~3 s) must not make the cut edge look gone (the 2 s fleet default sometimes did, and
    # the re-planned flight then differs from the sim)
    res = fleet_mod.run_fleet(sc, run_dir, connect=endpoint, on_batch=on_batch, lease_ms=10_000)
    r = res.record
    np.savez(run_dir / "result.npz", edge_p=r.edge_p, edge_v=r.edge_v, u_hat=r.u_hat, twin_p=r.twin_p, u=r.u,
             spikes=r.spikes, ref_bytes=res.counters.ref_bytes)
    (run_dir / "result.json").write_text(json.dumps({k: v for k, v in res.timings.items()
                                                     if isinstance(v, int | float)}))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--launch":
        sys.exit(_launch(Path(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4])))
    sys.exit("usage: test_netns_hosts.py --launch RUN_DIR ENDPOINT HOSTMAP_JSON (used by the tests)")
