"""What the live view costs a fleet: lockstep stepping time with and without `fleet up --view`
(with a Foxglove WebSocket client subscribed to every channel), in interleaved runs, and the
rate of every live channel.

    python benchmarks/view_overhead.py                         # flock6, 3000 steps, 3 pairs
    python benchmarks/view_overhead.py --scenario deploy15 --steps 2000 --pairs 4
    python benchmarks/view_overhead.py --no-client             # a viewer nobody watches

Pairs alternate which run goes first, so a slow spell of the machine falls on both. Stepping is
``report.json``'s ``timings.stepping_s`` (the clock's first tick to the last record). Rates are
messages served per second of stepping (``view_stats.json`` of the run). The numbers must be
bit-identical with and without the view (checked on every pair).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def free_port() -> int:
    from common.transport import free_loopback_port

    return free_loopback_port()


def watch(port: int, stop: threading.Event, seen: list[int]) -> None:
    """A Foxglove client subscribed to every channel, counting messages until ``stop``."""
    from tests.foxglove_ws import FoxgloveClient

    deadline = time.monotonic() + 60
    while not stop.is_set():
        try:
            client = FoxgloveClient(f"ws://127.0.0.1:{port}")
            break
        except OSError:
            if time.monotonic() > deadline:
                return
            time.sleep(0.05)
    else:
        return
    try:
        client.wait_channels({"/scene"})
        client.subscribe(*[c["topic"] for c in client.channels.values()])
        while not stop.is_set() and not client.closed:
            seen[0] += len(client.messages(10**9, timeout_s=0.5))
    finally:
        client.close()


def run(sc: str, steps: int, out: Path, view: bool, client: bool) -> dict:
    cmd = [sys.executable, "-m", "deploy.cli.main", "fleet", "up", "--scenario", sc, "--steps", str(steps),
           "--out", str(out), "--quiet", "--no-report"]
    seen, stop, thread = [0], threading.Event(), None
    if view:
        port = free_port()
        cmd += ["--view", "--view-port", str(port)]
        if client:
            thread = threading.Thread(target=watch, args=(port, stop, seen), daemon=True)
            thread.start()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    stop.set()
    if thread is not None:
        thread.join(5)
    if proc.returncode != 0:
        raise SystemExit(f"fleet failed:\n{proc.stdout}\n{proc.stderr}")
    report = json.loads((out / "report.json").read_text())
    stats = json.loads((out / "view_stats.json").read_text()) if view else None
    return {"stepping_s": report["timings"]["stepping_s"], "startup_s": report["timings"]["startup_s"],
            "stats": stats, "client_msgs": seen[0]}


def same(a: Path, b: Path) -> bool:
    x, y = np.load(a / "flight.npz"), np.load(b / "flight.npz")
    return set(x.files) == set(y.files) and all(
        np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind == "f") for k in x.files)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="flock6")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--no-client", action="store_true", help="No Foxglove client attached to the view.")
    args = ap.parse_args()
    rows = {"view": [], "plain": []}
    last_stats, client_msgs = None, []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.pairs):
            order = ("view", "plain") if i % 2 == 0 else ("plain", "view")
            dirs = {}
            for kind in order:
                dirs[kind] = Path(tmp) / f"{kind}{i}"
                r = run(args.scenario, args.steps, dirs[kind], kind == "view", not args.no_client)
                rows[kind].append(r["stepping_s"])
                if kind == "view":
                    last_stats = r["stats"]
                    client_msgs.append(r["client_msgs"])
                print(f"pair {i + 1} {kind:5s}: stepping {r['stepping_s']:.3f} s (start-up {r['startup_s']:.2f} s)"
                      + (f", client got {r['client_msgs']} messages" if kind == "view" and not args.no_client else ""),
                      flush=True)
            print(f"pair {i + 1}: flight.npz identical: {same(dirs['view'], dirs['plain'])}", flush=True)
    v, p = statistics.median(rows["view"]), statistics.median(rows["plain"])
    slower = sum(a > b for a, b in zip(rows["view"], rows["plain"], strict=True))
    print(f"\n{args.scenario}, {args.steps} steps: stepping median with view {v:.3f} s, without {p:.3f} s "
          f"({100 * (v - p) / p:+.1f} %; view slower in {slower} of {args.pairs} pairs)")
    if last_stats:
        step_s = rows["view"][-1]
        print(f"\nlive channels of the last view run (messages / {step_s:.2f} s of stepping):")
        print("| topic | messages | per s |\n| --- | --- | --- |")
        for topic, t in last_stats["topics"].items():
            print(f"| `{topic}` | {t['messages']} | {t['messages'] / step_s:.0f} |")


if __name__ == "__main__":
    main()
