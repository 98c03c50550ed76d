"""Every invariant on many generated scenarios (deploy/tools/scenario_gen.py, deploy/tools/invariants.py).

Each seed's scenario is flown in-process (`deploy.launcher.sim.run_sim`: the real cloud core, edge cores
and SNNs) and measured; the table gives, per invariant, in how many runs it applied, how many
failed, and the worst case over all runs with its seed and where it happened.

    python benchmarks/generated_scenarios.py --count 1000            # the bench profile, seeds 0..999
    python benchmarks/generated_scenarios.py --count 200 --profile quick --jobs 2
    python benchmarks/generated_scenarios.py --seeds 12,29 --profile quick --verbose

Exit status 1 when a safety, envelope or formation invariant failed in some run (the SNN's
utilization and tracking rows are reported, not judged); 0 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.records import json_safe  # noqa: E402
from deploy.tools.invariants import GROUPS, INVARIANTS, UNITS, Measure, run_generated  # noqa: E402
from deploy.tools.scenario_gen import PROFILES, generate  # noqa: E402

JUDGED = GROUPS["safety"] + GROUPS["envelope"] + GROUPS["formation"]


def one(args: tuple[int, str]) -> dict[str, Any]:
    """Generate, fly and measure one seed (in a worker process)."""
    seed, profile = args
    t0 = time.perf_counter()
    g = generate(seed, profile)
    measures = run_generated(g)
    return {"seed": seed, "label": g.label(), "wall_s": time.perf_counter() - t0,
            "measures": {k: vars(m) for k, m in measures.items()}}


def table(results: list[dict[str, Any]]) -> list[str]:
    """The markdown table: per invariant, applied runs, failures, worst value and its seed."""
    lines = ["| invariant | applied | failed | worst (its limit) | seed | where |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name in INVARIANTS:
        rows = [(r["seed"], Measure(**r["measures"][name])) for r in results]
        applied = [(s, m) for s, m in rows if m.applies]
        failed = [(s, m) for s, m in applied if not m.ok]
        if applied:
            seed, worst = max(applied, key=lambda x: (x[1].excess, -x[0]))
            unit = UNITS[name]
            sign = ">=" if name in GROUPS["safety"] else "<="
            value = f"{worst.value:.4g} {unit} ({sign} {worst.limit:.4g})".replace("  ", " ")
            lines.append(f"| {name} | {len(applied)} | {len(failed)} | {value} | {seed} | {worst.where} |")
        else:
            lines.append(f"| {name} | 0 | 0 | - | - | - |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=1000, help="number of seeds (from --start)")
    ap.add_argument("--start", type=int, default=0, help="first seed")
    ap.add_argument("--seeds", default="", help="comma-separated seeds instead of --start/--count")
    ap.add_argument("--profile", default="bench", choices=sorted(PROFILES), help="generator profile")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--json", type=Path, help="write every run's measures to this file")
    ap.add_argument("--verbose", action="store_true", help="print each failing run's failures")
    a = ap.parse_args(argv)
    try:
        seeds = ([int(s) for s in a.seeds.split(",") if s.strip()] if a.seeds
                 else list(range(a.start, a.start + a.count)))
    except ValueError:
        print(f"--seeds: not a list of integers: {a.seeds!r}", file=sys.stderr)
        return 2
    if not seeds or a.jobs < 1 or any(s < 0 for s in seeds):
        print("need at least one seed >= 0 and --jobs >= 1", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    work = [(s, a.profile) for s in seeds]
    results: list[dict[str, Any]] = []

    def progress(r: dict[str, Any]) -> None:
        results.append(r)
        if len(results) % max(1, len(work) // 20) == 0 or len(results) == len(work):
            print(f"  {len(results)}/{len(work)} runs, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    if a.jobs == 1:
        for w in work:
            progress(one(w))
    else:
        with ProcessPoolExecutor(a.jobs) as pool:
            for r in pool.map(one, work, chunksize=1):
                progress(r)
    wall = time.perf_counter() - t0
    bad_runs = 0
    for r in results:
        fails = [Measure(**m) for m in r["measures"].values()]
        fails = [m for m in fails if not m.ok and m.name in JUDGED]
        bad_runs += bool(fails)
        if a.verbose and fails:
            print(f"seed {r['seed']}: {r['label']}")
            for m in fails:
                print(f"    {m.line()}")
    print(f"{len(results)} generated scenarios (profile {a.profile}, seeds {seeds[0]}..{seeds[-1]}), "
          f"{wall:.0f} s wall ({sum(r['wall_s'] for r in results):.0f} s of runs, {a.jobs} job(s))")
    print(f"runs with a safety/envelope/formation failure: {bad_runs}")
    print("\n".join(table(results)))
    if a.json:
        a.json.write_text(json.dumps(json_safe(results), indent=1), encoding="utf-8")
    return 1 if bad_runs else 0


if __name__ == "__main__":
    raise SystemExit(main())
