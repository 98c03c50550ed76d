"""The SNN's spike budget and tracking on scenarios nobody tuned for: seeded variations of the two
paper scenarios (fleet size, network size, envelope, gains, schedule period), both network modes.

Each variant takes deploy15 or flock6 and draws, from one seed: (deploy) 2-40 UAVs on pads spread
over a hall scaled to the fleet, N in 100-200 neurons (the paper's 100 and 150, and 200),
u_max in 2-10 m/s^2, v_max in 1-3 m/s, Kp in 0.5-2, Kv in 1.5-4 (Tables 3/5 ranges and around),
the paper's schedule with period 5 or 10 (flock: the built-in 6 UAVs, the flight starting at a
third of the run). The decoder scale and the learning threshold are left to
the derivation from the envelope (`common.scenario.derived_decoder_scale`). Per variant and mode it
prints the worst UAV's utilization, RMSE and max error after 1 s as ratios to the hold-coder floor,
the saturated-dendrite fraction and the fleet-mean RMSE; then the worst of each over all variants.

    python benchmarks/snn_budget.py --count 24 --seconds 10   # deploys 10 s, flocks 15 s
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from common.scenario import Scenario, ScenarioError, from_dict, load_builtin, to_dict


def variant(seed: int, seconds: float) -> Scenario:
    """One seeded variation (resampled until the scenario model accepts it)."""
    rng = np.random.default_rng([seed, 17])
    for _ in range(100):
        base = "deploy15" if rng.random() < 0.5 else "flock6"
        data = to_dict(load_builtin(base))
        u_max, v_max = float(rng.uniform(2.0, 10.0)), float(rng.uniform(1.0, 3.0))
        kp, kv = float(rng.uniform(0.5, 2.0)), float(rng.uniform(1.5, 4.0))
        data["control"].update(u_max=u_max, v_max=v_max, kp=[kp] * 3, kv=[kv, kv, kv * 1.5])
        data["snn"]["neurons"] = int(rng.choice([100, 150, 200]))
        data["schedule"]["period"] = int(rng.choice([5, 10]))
        duration = seconds if base == "deploy15" else 1.5 * seconds  # a flock: settle, then fly
        data["name"], data["seed"], data["duration_s"] = f"{base}-v{seed}", seed, duration
        if base == "deploy15":
            n = int(rng.integers(2, 41))
            w, h = math.sqrt(n * 16.0) * 1.5, math.sqrt(n * 16.0) / 1.5  # ~16 m^2 per UAV, as the built-ins
            data["n_uavs"] = n
            data["region"] = {"lo": [0.0, 0.0, 2.0], "hi": [w, h, 2.0]}
            data["room"] = {"lo": [-2.0, -2.0, 0.0], "hi": [w + 2.0, h + 2.0, 4.5]}
            data["start"] = {"kind": "random_box", "lo": [1.0, 1.0, 0.5], "hi": [w - 1.0, h - 1.0, 0.5],
                             "min_spacing": 2.0}
            data["lloyd"]["samples"] = max(data["lloyd"]["samples"], 100 * n)
        else:
            data["flock"]["start_s"] = seconds / 3
        try:
            return from_dict(data, source=data["name"])
        except ScenarioError:
            continue
    raise RuntimeError(f"seed {seed}: no valid variant in 100 draws")


def measure(sc: Scenario) -> dict[str, float]:
    from deploy.launcher.sim import run_sim
    from deploy.tools.sweep import report_of

    report = report_of(sc, run_sim(sc, sign=False), 0.0)
    uavs = report["uavs"]

    def ratio(a: str, b: str) -> float:
        return max(u[a] / u[b] if u[b] > 0 else (1.0 if u[a] == 0 else math.inf) for u in uavs)

    return {"util": max(u["utilization"] for u in uavs), "rmse": ratio("tracking_rmse_settled", "floor_rmse_settled"),
            "max": ratio("tracking_max_settled", "floor_max_settled"),
            "sat": max(u["saturated_dendrite_fraction"] or 0.0 for u in uavs),
            "fleet_rmse": float(np.mean([u["tracking_rmse_settled"] for u in uavs])),
            "violations": report["fleet"]["safety_violations"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=12)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--first-seed", type=int, default=1)
    args = ap.parse_args()
    worst: dict[str, dict[str, tuple[float, str]]] = {"predict": {}, "hold": {}}
    print(f"{'variant':<16} {'n':>3} {'N':>4} {'u_max':>5} {'mode':<8} {'util %':>7} {'rmse x':>7} {'max x':>6} "
          f"{'sat %':>6} {'fleet rmse':>10}")
    for seed in range(args.first_seed, args.first_seed + args.count):
        sc = variant(seed, args.seconds)
        for mode in ("predict", "hold"):
            m = measure(sc.with_overrides(snn={"mode": mode}))
            print(f"{sc.name:<16} {sc.n_uavs:>3} {sc.snn.neurons:>4} {sc.control.u_max:>5.1f} {mode:<8} "
                  f"{100 * m['util']:>7.2f} {m['rmse']:>7.2f} {m['max']:>6.2f} {100 * m['sat']:>6.1f} "
                  f"{m['fleet_rmse']:>10.4f}", flush=True)
            for key in ("util", "rmse", "max", "sat"):
                if m[key] > worst[mode].get(key, (-1.0, ""))[0]:
                    worst[mode][key] = (m[key], sc.name)
    for mode, w in worst.items():
        print(f"worst ({mode}): " + ", ".join(f"{k} {v:.3g} ({name})" for k, (v, name) in w.items()))


if __name__ == "__main__":
    main()
