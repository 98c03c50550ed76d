"""The floor of the fleet's lockstep message pattern on this machine: what a batch costs with raw
Zenoh and no services' work, to compare `neurotwin bench`'s fleet rows with.

A router process, a "cloud" process and N "edge" processes on 127.0.0.1. Each round (one batch)
the cloud busy-waits ``--cloud-us`` and puts one reference per edge (``f/uav/<id>/ref``); each
edge busy-waits ``--edge-us`` and answers one state (``f/uav/<id>/state``); the cloud starts the
next round when all N states are in. Callbacks do the work inline, as the fleet's services do
(`common.shell.ServiceShell._pump`). No validation, no HMAC, no chaos layer, no ticks.

    python benchmarks/message_floor.py                                  # 6 edges, 1000 rounds, no work
    python benchmarks/message_floor.py --edge-us 250 --cloud-us 500     # ~flock6's Python per batch
    python benchmarks/message_floor.py --edges 15 --rounds 240 --edge-us 330 --cloud-us 2400  # ~deploy15
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _session(endpoint: str):
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", f'["{endpoint}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def _busy(us: float) -> None:
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def run_edge(endpoint: str, uav: int, work_us: float) -> None:
    import zenoh

    session = _session(endpoint)
    pub = session.declare_publisher(f"f/uav/{uav}/state", congestion_control=zenoh.CongestionControl.BLOCK)
    done = threading.Event()

    def on_ref(sample) -> None:
        payload = sample.payload.to_bytes()
        if payload == b"stop":
            done.set()
            return
        _busy(work_us)
        pub.put(payload * 2)  # ~ a telemetry message's size

    sub = session.declare_subscriber(f"f/uav/{uav}/ref", on_ref)
    token = session.liveliness().declare_token(f"f/uav/{uav}/alive")
    done.wait()
    print(f"edge{uav} cpu {_cpu_s():.2f}", flush=True)
    sub.undeclare()
    token.undeclare()
    session.close()


def run_cloud(endpoint: str, n: int, rounds: int, work_us: float) -> None:
    import zenoh

    session = _session(endpoint)
    pubs = [session.declare_publisher(f"f/uav/{u}/ref", congestion_control=zenoh.CongestionControl.BLOCK)
            for u in range(1, n + 1)]
    alive: set[str] = set()
    cond = threading.Condition()

    def on_alive(sample) -> None:
        with cond:
            alive.add(str(sample.key_expr))
            cond.notify_all()

    watch = session.liveliness().declare_subscriber("f/uav/*/alive", on_alive, history=True)
    with cond:
        while len(alive) < n:
            cond.wait(1)
    lock, done, state = threading.Lock(), threading.Event(), {"got": 0, "round": 0}

    def send_round() -> None:
        _busy(work_us)
        for pub in pubs:
            pub.put(b"r" * 93)  # a signed reference's size

    def on_state(sample) -> None:
        with lock:
            state["got"] += 1
            if state["got"] < n:
                return
            state["got"] = 0
            state["round"] += 1
            if state["round"] >= rounds:
                done.set()
                return
        send_round()

    sub = session.declare_subscriber("f/uav/*/state", on_state)
    time.sleep(0.3)  # the subscriptions reach the router
    t0, c0 = time.perf_counter(), _cpu_s()
    send_round()
    done.wait()
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    print(f"{rounds} rounds in {wall:.2f} s = {1e6 * wall / rounds:.0f} us a round; cloud cpu {cpu:.2f} s", flush=True)
    for pub in pubs:
        pub.put(b"stop")
    time.sleep(0.3)
    sub.undeclare()
    watch.undeclare()
    session.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--edges", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--edge-us", type=float, default=0.0, help="busy work per edge and round")
    ap.add_argument("--cloud-us", type=float, default=0.0, help="busy work of the cloud per round")
    ap.add_argument("--role", choices=("main", "edge", "cloud"), default="main", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--uav", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.edges < 1 or a.rounds < 1 or a.edge_us < 0 or a.cloud_us < 0:
        ap.error("--edges and --rounds must be >= 1, the work >= 0")
    if a.role == "edge":
        return run_edge(a.endpoint, a.uav, a.edge_us)
    if a.role == "cloud":
        return run_cloud(a.endpoint, a.edges, a.rounds, a.cloud_us)
    sys.path.insert(0, str(ROOT))
    from common.transport import free_loopback_port

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = subprocess.Popen([sys.executable, "-m", "deploy.launcher.router", "--listen", endpoint], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    me = [sys.executable, __file__, "--endpoint", endpoint, "--edges", str(a.edges), "--rounds", str(a.rounds),
          "--edge-us", str(a.edge_us), "--cloud-us", str(a.cloud_us)]
    children: list[subprocess.Popen] = []
    try:
        router.stdout.readline()
        children = [subprocess.Popen([*me, "--role", "edge", "--uav", str(u)], stdout=subprocess.PIPE, text=True)
                    for u in range(1, a.edges + 1)]
        cloud = subprocess.Popen([*me, "--role", "cloud"], stdout=subprocess.PIPE, text=True)
        children.append(cloud)
        print(cloud.communicate(timeout=600)[0].strip())
        edge_cpu = [float(c.communicate(timeout=30)[0].split()[-1]) for c in children[:-1]]
        print(f"edge cpu (whole process) median {sorted(edge_cpu)[len(edge_cpu) // 2]:.2f} s")
    finally:
        for c in children:
            if c.poll() is None:
                c.kill()
                c.wait()
        router.terminate()
        router.wait(10)


if __name__ == "__main__":
    main()
