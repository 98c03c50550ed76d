"""How far a UAV cut off from the cloud strays from the path it flies without the fault.

The cloud and edge cores run in one process as `neurotwin sim` does (lockstep batches, twin
re-anchored to each batch's telemetry); from ``--at`` for ``--for`` seconds one UAV gets no
reference and its telemetry is lost (the cloud's twin follows the edge's link-loss rules, as with
a partition on the fleet). Printed: the UAV's largest distance from its fault-free path, at the
heal and at the end, the twin-edge gap, the fleet's min separation from the cut on, and how many
steps the edge spent in the failsafe.

    python benchmarks/link_loss_path.py --scenario flock6 --uav 3 --at 20 --for 5
    python benchmarks/link_loss_path.py --uav 3 --at 20 --for 5 --snn-mode hold --silence 10
"""

from __future__ import annotations

import argparse

import numpy as np

from cloud_service.core import CloudCore
from common import protocol
from common.clock import batch_plan
from common.records import min_separation_series
from common.scenario import Scenario, load_builtin
from edge_agent.agent import EdgeCore


def fly(sc: Scenario, cut: int | None = None, lo: int = 0, hi: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """Edge positions (steps+1, n, 3), twin positions, and the cut UAV's failsafe steps."""
    n = sc.n_uavs
    cloud, pads = CloudCore(sc), sc.start_positions()
    edges = [EdgeCore(sc, i + 1, pads[i]) for i in range(n)]
    p = np.zeros((sc.steps + 1, n, 3))
    twin = np.zeros_like(p)
    p[0] = twin[0] = pads
    reports: list[protocol.StateBatch | None] = [None] * n
    failsafe = 0
    for k0, nb in batch_plan(sc.schedule, sc.steps):
        for i, rep in enumerate(reports):
            if rep is not None:
                cloud.twin.reanchor(i, rep.p[-1], rep.v[-1])
        for k in range(k0, k0 + nb):
            cs = cloud.step(k)
            for i, edge in enumerate(edges):
                if cs.send[i]:
                    cloud.take_ref_seq(i, k)
                lost = i == cut and lo <= k < hi
                step = edge.step(cs.u[i] if cs.send[i] and not lost else None)
                failsafe += i == cut and step.mode == "failsafe"
                p[k + 1, i] = edge.p
            twin[k + 1] = cloud.twin.p
        for i, edge in enumerate(edges):
            if i == cut and lo <= k0 + nb - 1 < hi:
                cloud.lost(i)
                reports[i] = None
                continue
            seq = int(cloud.next_ref_seq[i] - 1)
            reports[i] = protocol.StateBatch(uav=i + 1, seq=0, step0=k0 + nb - 1, n=1, p=np.array([edge.p, edge.p]),
                                             v=np.array([edge.v, edge.v]), u_hat=edge.snn.u_hat[None],
                                             spikes=np.zeros(1, dtype=np.int64), weight_updates=0, mode=edge.mode,
                                             ref_seq=seq, rejected=0)
            cloud.heard(i, edge.snn.u_hat, seq, k0 + nb)
    return p, twin, failsafe


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="flock6")
    ap.add_argument("--uav", type=int, default=3)
    ap.add_argument("--at", type=float, default=20.0, help="start of the cut (s)")
    ap.add_argument("--for", dest="duration", type=float, default=5.0, help="length of the cut (s)")
    ap.add_argument("--snn-mode", choices=("predict", "hold"), default=None)
    ap.add_argument("--silence", type=float, default=None, help="failsafe.silence_s (s)")
    args = ap.parse_args()
    sc = load_builtin(args.scenario)
    if args.snn_mode:
        sc = sc.with_overrides(snn={"mode": args.snn_mode})
    if args.silence:
        sc = sc.with_overrides(failsafe={"silence_s": args.silence})
    lo, hi, i = int(round(args.at / sc.dt)), int(round((args.at + args.duration) / sc.dt)), args.uav - 1
    free, _, _ = fly(sc)
    cut, twin, failsafe = fly(sc, i, lo, hi)
    dist = np.linalg.norm(cut[:, i] - free[:, i], axis=1)
    print(f"{sc.name} ({sc.snn.mode}, failsafe after {sc.failsafe.silence_s:g} s), UAV {args.uav} cut "
          f"{args.at:g}-{args.at + args.duration:g} s: distance from its fault-free path max {dist.max():.3f} m "
          f"(at {dist.argmax() * sc.dt:.2f} s), {dist[hi]:.3f} m at the heal, {dist[-1]:.3f} m at the end; "
          f"twin-edge max {np.linalg.norm(cut[lo:, i] - twin[lo:, i], axis=1).max():.3f} m; min separation "
          f"{min_separation_series(cut)[lo:].min():.3f} m; {failsafe} failsafe steps")


if __name__ == "__main__":
    main()
