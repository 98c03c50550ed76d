"""How much an edge's checkpoint helps a restarted edge, and which part of the state matters.

An edge flies flock6's reference stream (from an in-process sim run); its process "crashes" at
step C and restarts D steps later (the UAV hovered meanwhile). The restarted SNN is either fresh,
restored from the full checkpoint (learned weights + filtered rates r + membrane), or restored in
part (weights only; rates only). Printed per variant: the spikes it needs and the time until its
tracking error |u - u_hat| stays below a threshold again.

    python benchmarks/restart_reconvergence.py [--scenario flock6] [--crash 1500] [--down 200]
"""

from __future__ import annotations

import argparse

import numpy as np

from common.scenario import load_builtin
from deploy.launcher.sim import run_sim
from edge_agent.agent import EdgeCore


def replay(core: EdgeCore, u: np.ndarray, sent: np.ndarray, k0: int, k1: int) -> tuple[np.ndarray, int]:
    """Feed references u[k] (when sent) for steps k0..k1-1; returns (|u - u_hat| per step, spikes)."""
    errs = np.empty(k1 - k0)
    spikes = 0
    for k in range(k0, k1):
        step = core.step(u[k] if sent[k] else None)
        errs[k - k0] = np.linalg.norm(u[k] - step.u_hat)
        spikes += step.spikes
    return errs, spikes


def settle_time(errs: np.ndarray, threshold: float, dt: float) -> float:
    """Seconds until the error stays below ``threshold`` for the rest of the window."""
    above = np.flatnonzero(errs > threshold)
    return 0.0 if above.size == 0 else float((above[-1] + 1) * dt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="flock6")
    ap.add_argument("--uav", type=int, default=2)
    ap.add_argument("--crash", type=int, default=1500, help="step at which the edge process dies")
    ap.add_argument("--down", type=int, default=200, help="steps until it is back")
    ap.add_argument("--window", type=int, default=500, help="steps measured after the restart")
    ap.add_argument("--threshold", type=float, default=0.05, help="|u - u_hat| bound for 'converged'")
    args = ap.parse_args()
    sc = load_builtin(args.scenario)
    steps = min(sc.steps, args.crash + args.down + args.window)
    sim = run_sim(sc.with_steps(steps))
    i = args.uav - 1
    u, sent = sim.record.u[:, i], sim.record.ref_sent[:, i]
    p0 = sc.start_positions()[i]

    original = EdgeCore(sc, args.uav, p0)
    replay(original, u, sent, 0, args.crash)
    state = original.snn.state_dict()
    back = args.crash + args.down

    def restarted(keys: set[str] | None) -> EdgeCore:
        core = EdgeCore(sc, args.uav, p0)
        if keys is not None:
            fresh = core.snn.state_dict()
            core.snn.load_state_dict({k: (state[k] if k in keys or k not in fresh else fresh[k]) for k in fresh}
                                     if keys else state)
        return core

    # common/snn.py state: learned slow weights W (Omega_s = D^T W) and the `learned` flag;
    # filtered rates r = s * rb (with M^T r = s * xb and u_hat = s * uhb) and the membrane
    # V = c * V0 + D^T Q; D, M, theta are fixed by the seed (the same in a fresh network)
    weight_keys = {"W", "learned"}
    rate_keys = {"rb", "xb", "uhb", "s", "V0", "Q", "c", "rho"}
    variants = {
        "fresh start": None,
        "full checkpoint": set(),  # empty set = everything
        "weights only": weight_keys,
        "rates/membrane only": rate_keys,
    }
    print(f"{args.scenario} UAV {args.uav}: crash at step {args.crash}, back at {back}, "
          f"{args.window} steps measured, converged = |u - u_hat| < {args.threshold}")
    print(f"state keys: {sorted(state)}")
    print(f"{'variant':22} {'spikes':>7} {'settle s':>9} {'rmse':>8} {'max err':>8}")
    for name, keys in variants.items():
        core = restarted(keys)
        errs, spikes = replay(core, u, sent, back, min(steps, back + args.window))
        print(f"{name:22} {spikes:7d} {settle_time(errs, args.threshold, sc.dt):9.2f} "
              f"{float(np.sqrt(np.mean(errs ** 2))):8.4f} {float(errs.max()):8.3f}")
    print(f"learned slow weights at the crash: |W| = {float(np.linalg.norm(state['W'])):.3g} "
          f"after {int(state['weight_updates'])} threshold-triggered updates; |u_hat| held in r: "
          f"{float(np.linalg.norm(state['uhb']) * float(state['s'])):.3f}")


if __name__ == "__main__":
    main()
