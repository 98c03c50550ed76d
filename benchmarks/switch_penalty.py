"""What a process switch costs the fleet's Python: one edge batch of real work, alone and in a ring.

N processes pass a token around a ring of pipes; on each token a process does one edge batch of
the services' real code (decode and verify a signed reference, five `EdgeCore` steps of flock6,
build and encode the telemetry) and passes the token on, so only one process works at a time
and the other core is mostly idle. The work's thread CPU per batch is measured in every process
(``time.thread_time``, excluding the wait for the token) and compared with the same work in a
single process that never waits (``--procs 1``).

The difference is what the fleet pays per process wake-up on this machine (caches and TLB cold
after the other processes ran), on top of the work itself: with one process per UAV every batch
wakes every edge at least once, and the cloud once per telemetry message. No network: pipes only.

    python benchmarks/switch_penalty.py                 # 1 process, then a ring of 8
    python benchmarks/switch_penalty.py --procs 16      # deploy15-sized ring
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time
from multiprocessing.connection import Connection


def _edge_batch_fn():
    """One edge batch of the services' real code, as a closure (imports here: spawned children)."""
    import numpy as np

    from common import auth, harness, protocol
    from common.scenario import load_builtin
    from edge_agent.agent import EdgeCore

    sc = load_builtin("flock6")
    key = auth.new_key()
    core = EdgeCore(sc, 3, sc.start_positions()[2])
    payload = auth.sign(protocol.Reference(uav=3, step=0, seq=0, u=np.array([0.1, -0.2, 0.05]), sender="cloud"),
                        key).encode()

    def batch() -> bytes:
        ref = protocol.decode_reference(payload, uav=3)
        if not auth.verify(ref, key):
            raise RuntimeError("MAC check failed")
        p, v, u_hat, spikes = np.empty((6, 3)), np.empty((6, 3)), np.empty((5, 3)), np.zeros(5, np.int64)
        p[0], v[0] = core.p, core.v
        for j in range(5):
            es = core.step(ref.u if j == 0 else None)
            p[j + 1], v[j + 1], u_hat[j] = core.p, core.v, es.u_hat
            spikes[j] = es.spikes
        return harness.telemetry(3, 1, 0, p[-2:], v[-2:], u_hat[-1:], spikes[-1:], weight_updates=0, mode="track",
                                 ref_seq=0, rejected=0).encode()

    return batch


def _worker(token_in: Connection | None, token_out: Connection | None, rounds: int, result: Connection) -> None:
    batch = _edge_batch_fn()
    for _ in range(50):  # warm up
        batch()
    cpu = 0.0
    for _ in range(rounds):
        if token_in is not None:
            token_in.recv_bytes()
        t = time.thread_time()
        batch()
        cpu += time.thread_time() - t
        if token_out is not None:
            token_out.send_bytes(b"t")
    result.send(1e6 * cpu / rounds)


def run(procs: int, rounds: int) -> list[float]:
    """Work CPU per batch (µs) of every process of a ring of ``procs`` (1: no ring, no waits)."""
    ctx = mp.get_context("spawn")
    results = [ctx.Pipe(duplex=False) for _ in range(procs)]
    if procs == 1:
        links: list[tuple[Connection | None, Connection | None]] = [(None, None)]
        first = None
    else:
        pipes = [ctx.Pipe(duplex=False) for _ in range(procs)]  # pipes[i]: token into process i
        links = [(pipes[i][0], pipes[(i + 1) % procs][1]) for i in range(procs)]
        first = pipes[0][1]
    workers = [ctx.Process(target=_worker, args=(tin, tout, rounds, results[i][1]), daemon=True)
               for i, (tin, tout) in enumerate(links)]
    for w in workers:
        w.start()
    time.sleep(1.0 + 0.3 * procs)  # every worker imported and warmed up (they then block on the token)
    if first is not None:
        first.send_bytes(b"t")
    out = [r.recv() for r, _ in results]
    for w in workers:
        w.join(timeout=10)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--procs", type=int, default=8, help="processes in the ring (default 8: a cloud, 6 edges, +1)")
    parser.add_argument("--rounds", type=int, default=1000, help="batches per process")
    args = parser.parse_args()
    if args.procs < 2 or args.rounds < 1:
        parser.error("--procs must be >= 2 and --rounds >= 1")
    alone = run(1, 2 * args.rounds)[0]
    ring = run(args.procs, args.rounds)
    med = statistics.median(ring)
    print(f"one edge batch of real work, thread CPU: alone {alone:.0f} us; in a ring of {args.procs} processes "
          f"{med:.0f} us (median; {min(ring):.0f}-{max(ring):.0f}): {med / alone:.2f}x, "
          f"{med - alone:+.0f} us per process wake-up")


if __name__ == "__main__":
    main()
