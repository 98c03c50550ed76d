"""How well the edge SNN (common/snn.py, eq. 1-3) reproduces the cloud's control u, and at what cost.

Test signals: the cloud's PD control u = -Kp (p - c) - Kv (v - v_ref) of a double integrator (eq.
4-5) from a random start 1-5 m from its target, flown in closed loop on the SNN's output u_hat
(the edge integrates u_hat; the synchronised twin computes u from that same state):

- deploy15-like: Kp = 1, Kv = diag(2, 2, 3.5), 1000 steps, N = 100, Table 3 SNN parameters;
- flock6-like: Kp = 1, Kv = 2, 5000 steps, N = 150, Table 5; the target starts moving +0.3 m/s in
  x at 15 s and makes a smooth lateral 0.5-1 m detour around t = 30 s (an obstacle).

Schedule (the paper's): a reference every step for 50 steps, then every 5th step. The hold coder
(u_hold = last received u, on the same stream) is the floor the SNN is compared with. Targets:
utilization <= 3 %, RMSE and max of |u - u_hat| after 1 s <= 1.5x the hold coder's.

    python benchmarks/snn_tracking.py            # the table and the us/step figures
    python benchmarks/snn_tracking.py --literal-costs   # nu' = nu, mu' = mu (shows the floor)
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from common.dynamics import integrate
from common.scenario import SNN, load_builtin
from common.snn import SpikeCodingNetwork

DT = 0.01
U_MAX, V_MAX = 5.0, 2.0  # the envelope the built-in scenarios' decoder scales are derived from


def target(kind: str, t: float, bump: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Target position and velocity at time t (c, v_ref)."""
    c, v = np.zeros(3), np.zeros(3)
    if kind == "flock6" and t > 15.0:
        c[0], v[0] = 0.3 * (t - 15.0), 0.3
        amp, t0, width = bump
        if t0 <= t <= t0 + width:  # raised-cosine lateral detour
            w = 2 * np.pi / width
            c[1] = amp * 0.5 * (1 - np.cos(w * (t - t0)))
            v[1] = amp * 0.5 * w * np.sin(w * (t - t0))
    return c, v


def run_signal(kind: str, seed: int, params: SNN, literal_costs: bool = False) -> dict[str, float]:
    rng = np.random.default_rng([seed, 7])
    steps = 1000 if kind == "deploy15" else 5000
    kv = np.array([2.0, 2.0, 3.5]) if kind == "deploy15" else np.full(3, 2.0)
    direction = rng.standard_normal(3)
    p = rng.uniform(1.0, 5.0) * direction / np.linalg.norm(direction)
    v = np.zeros(3)
    bump = (rng.uniform(0.5, 1.0) * rng.choice([-1.0, 1.0]), rng.uniform(28.0, 30.0), rng.uniform(2.0, 4.0))
    net = SpikeCodingNetwork(params, DT, 3, seed=[seed, 11], literal_costs=literal_costs, n_in=3, u_scale=U_MAX)
    err = np.zeros(steps)
    err_hold = np.zeros(steps)
    u_hold = np.zeros(3)
    for k in range(steps):
        c, v_ref = target(kind, k * DT, bump)
        u = -(p - c) - kv * (v - v_ref)
        sent = k < 50 or k % 5 == 0
        if sent:
            u_hold = u
        u_hat = net.step(u if sent else None, v / V_MAX)  # predict mode: the velocity as input current
        err[k] = np.linalg.norm(u - u_hat)
        err_hold[k] = np.linalg.norm(u - u_hold)
        p, v = integrate(p, v, u_hat, DT)
    settled = slice(int(round(1.0 / DT)), steps)
    rmse = float(np.sqrt(np.mean(err[settled] ** 2)))
    rmse_h = float(np.sqrt(np.mean(err_hold[settled] ** 2)))
    return dict(util=net.spikes_total / (params.neurons * steps), rmse=rmse, rmse_hold=rmse_h,
                max=float(err[settled].max()), max_hold=float(err_hold[settled].max()),
                updates=net.weight_updates,
                saving=1 - net.ops_total / (steps * net.dense_ann_ops_per_step()))


def us_per_step(n: int, params: SNN, steps: int = 3000) -> tuple[float, float, float, float]:
    """Median wall time and mean counted ops of quiet steps (no reference, no spike) and of active
    steps (a reference arrived) at N neurons, tracking a smooth signal on the paper's schedule."""
    net = SpikeCodingNetwork(dataclasses.replace(params, neurons=n), DT, 3, seed=1, n_in=3, u_scale=U_MAX)
    quiet_t, active_t, quiet_ops, active_ops = [], [], [], []
    for k in range(steps):
        t = k * DT
        sent = k < 50 or k % 5 == 0
        u = np.array([np.sin(0.5 * t), np.cos(0.3 * t), 0.5 * np.sin(0.7 * t)])
        t0 = time.perf_counter()
        net.step(u if sent else None, np.zeros(3))
        elapsed = time.perf_counter() - t0
        if k < 100:
            continue
        if sent:
            active_t.append(elapsed)
            active_ops.append(net.ops_last_step)
        elif net.spikes_last_step == 0:
            quiet_t.append(elapsed)
            quiet_ops.append(net.ops_last_step)
    return (1e6 * float(np.median(quiet_t)), 1e6 * float(np.median(active_t)),
            float(np.mean(quiet_ops)), float(np.mean(active_ops)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--deploy", type=int, default=15, help="number of deploy15-like signals")
    ap.add_argument("--flock", type=int, default=6, help="number of flock6-like signals")
    ap.add_argument("--literal-costs", action="store_true", help="use nu' = nu, mu' = mu")
    args = ap.parse_args()
    scen = {name: load_builtin(name).snn for name in ("deploy15", "flock6")}
    print(f"{'signal':<12}{'util%':>7}{'rmse':>9}{'hold':>9}{'ratio':>7}{'max':>8}{'hold':>8}{'ratio':>7}"
          f"{'upd':>6}{'save%':>7}  ok")
    n_ok = 0
    rows = [("deploy15", s) for s in range(args.deploy)] + [("flock6", s) for s in range(args.flock)]
    for kind, s in rows:
        m = run_signal(kind, s, scen[kind], args.literal_costs)
        rr, mr = m["rmse"] / m["rmse_hold"], m["max"] / m["max_hold"]
        ok = m["util"] <= 0.03 and rr <= 1.5 and mr <= 1.5
        n_ok += ok
        print(f"{kind}-{s:<3}{100 * m['util']:>7.2f}{m['rmse']:>9.4f}{m['rmse_hold']:>9.4f}{rr:>7.2f}"
              f"{m['max']:>8.3f}{m['max_hold']:>8.3f}{mr:>7.2f}{m['updates']:>6}{100 * m['saving']:>7.1f}"
              f"  {'yes' if ok else 'NO'}")
    print(f"met the target on {n_ok} of {len(rows)} signals")
    print("\nN      quiet us/step  active us/step  quiet ops  active ops  dense-ANN ops  (median us, mean ops)")
    for n in (100, 150, 1000):
        q, a, qo, ao = us_per_step(n, scen["flock6"])
        dense = SpikeCodingNetwork(dataclasses.replace(scen["flock6"], neurons=n), DT).dense_ann_ops_per_step()
        print(f"{n:<7}{q:>13.1f}{a:>16.1f}{qo:>11.0f}{ao:>12.0f}{dense:>15}")


if __name__ == "__main__":
    main()
