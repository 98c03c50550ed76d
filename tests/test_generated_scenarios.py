"""Rooms nobody tuned for: generated scenarios (deploy/tools/scenario_gen.py) flown in-process with the
real cloud core, edge cores and SNNs (deploy/launcher/sim.py), checked against deploy/tools/invariants.py.

`CASES`: 200 seeds -- 140 ``quick`` (2-8 UAVs, 1.5-2.5 s), 40 ``crowd`` (9-40 UAVs, 1-1.5 s),
20 ``settle`` (2-6 UAVs deploying long enough to arrive, so the formation invariant applies).
Every case asserts the safety (separation after take-off, obstacles, walls, floor/ceiling),
envelope (|u| and |v| of cloud, twin and edge) and formation invariants.

Failures found are kept in ``generated_regressions.toml`` beside this file: each entry is run
here too; an ``open`` entry (a known failure, with its diagnosis) is expected to fail and fails
the suite once it passes (strict xfail: move it to ``fixed``), a ``fixed`` one must pass.

The SNN's utilization and tracking invariants are measured on the same runs by
`test_generated_snn_budget`, which is skipped until ``ENFORCE_SNN_BUDGET`` is True (marker
``snn_budget``; the decoder scale derived from u_max is what makes them hold).
"""

from __future__ import annotations

import functools
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from common import geometry
from common.scenario import dumps, loads, surface_range
from deploy.tools.invariants import GROUPS, Measure, failures, run_generated
from deploy.tools.scenario_gen import PAD_CLEARANCE_M, PROFILES, generate

#: Flip to True once the SNN's decoder scale follows from u_max (utilization <= 3 %, tracking <= 1.5x).
ENFORCE_SNN_BUDGET = False

REGRESSIONS = Path(__file__).with_name("generated_regressions.toml")
JUDGED = GROUPS["safety"] + GROUPS["envelope"] + GROUPS["formation"]
CASES = ([("quick", s) for s in range(140)] + [("crowd", s) for s in range(40)]
         + [("settle", s) for s in range(20)])


def regressions() -> list[dict]:
    return tomllib.loads(REGRESSIONS.read_text(encoding="utf-8")).get("case", [])


def _known() -> dict[tuple[str, int], dict]:
    return {(c["profile"], int(c["seed"])): c for c in regressions() if c.get("status") == "open"}


def _params() -> list:
    known = _known()
    cases = list(CASES) + [(c["profile"], int(c["seed"])) for c in regressions()
                           if (c["profile"], int(c["seed"])) not in set(CASES)]
    out = []
    for profile, seed in cases:
        marks = []
        if (profile, seed) in known:
            marks.append(pytest.mark.xfail(strict=True, reason=known[(profile, seed)]["diagnosis"]))
        out.append(pytest.param(profile, seed, marks=marks, id=f"{profile}-{seed}"))
    return out


@functools.cache
def measured(profile: str, seed: int) -> dict[str, Measure]:
    """The invariants of one generated run (flown once, shared by the tests below)."""
    return run_generated(generate(seed, profile))


@pytest.mark.parametrize(("profile", "seed"), _params())
def test_generated_scenario_is_safe(profile: str, seed: int) -> None:
    bad = failures(measured(profile, seed), JUDGED)
    assert not bad, f"{generate(seed, profile).label()}: " + "; ".join(m.line() for m in bad)


@pytest.mark.snn_budget
@pytest.mark.skipif(not ENFORCE_SNN_BUDGET, reason="SNN budget not enforced yet (ENFORCE_SNN_BUDGET)")
@pytest.mark.parametrize(("profile", "seed"), CASES, ids=[f"{p}-{s}" for p, s in CASES])
def test_generated_snn_budget(profile: str, seed: int) -> None:
    bad = failures(measured(profile, seed), GROUPS["snn"])
    assert not bad, f"{generate(seed, profile).label()}: " + "; ".join(m.line() for m in bad)


# --------------------------------------------------------------------------- the generator


def test_regression_entries_are_well_formed() -> None:
    for c in regressions():
        assert c["profile"] in PROFILES and int(c["seed"]) >= 0 and c["status"] in ("open", "fixed")
        assert c["diagnosis"] and set(c["fails"]) <= set(JUDGED)


def test_generation_is_deterministic_and_round_trips_through_toml() -> None:
    for profile in PROFILES:
        a, b = generate(7, profile), generate(7, profile)
        assert a.scenario == b.scenario
        assert loads(dumps(a.scenario)) == a.scenario  # a scenario file that validates (layout checks too)
    assert generate(7, "quick").scenario != generate(8, "quick").scenario


def test_generated_scenarios_cover_the_ranges_and_are_valid() -> None:
    """300 draws: fleets, pads, missions, shapes, ceilings in their ranges; obstacles in the room,
    clear of the pads, leaving the region free."""
    seen = {"shapes": set(), "missions": set(), "pads": set(), "n": set(), "ceiling": set(), "close_pads": 0,
            "obstacles": set(), "region": set()}
    for seed in range(300):
        g = generate(seed, ("quick", "crowd", "bench")[seed % 3])
        sc = g.scenario
        c = sc.control
        prof = PROFILES[g.profile]
        assert prof.min_uavs <= sc.n_uavs <= prof.max_uavs
        assert 0.5 <= c.r_s <= 1.0 and max(1.5, 2 * c.r_s) <= c.r_d <= 3.0 and 3.0 <= c.kc1 <= 10.0
        assert all(2.0 <= k <= 3.5 for k in c.kv) and c.kp == (1.0, 1.0, 1.0)
        assert c.v_max ** 2 / (2 * c.u_max) <= (c.r_d - c.r_s) / 2 + 1e-9
        pads = sc.start_positions()
        if sc.n_uavs > 1:
            d = np.linalg.norm(pads[:, None] - pads[None], axis=-1) + np.eye(sc.n_uavs) * 1e9
            assert d.min() >= g.pad_spacing_m - 1e-3 and g.pad_spacing_m >= 0.4 * c.r_s
            if g.pads == "grid":
                assert d.min() == pytest.approx(g.pad_spacing_m, abs=1e-3)
            seen["close_pads"] += d.min() < c.r_s
        assert np.all(geometry.face_distances(pads, sc.room) >= 0)
        if g.pads_on_floor:
            assert np.all(pads[:, 2] == sc.room.floor)
        assert len(sc.obstacles) <= 6
        if sc.obstacles:
            assert geometry.obstacle_distances(pads, sc.obstacles).min() >= PAD_CLEARANCE_M
            assert geometry.free_fraction(sc.region, sc.obstacles, sc.room, surface_range(c)) >= 0.6
        for ob in sc.obstacles:
            lo, hi = ob.bounds(sc.room.floor, sc.room.ceiling)
            assert np.all(lo >= np.array(sc.room.lo)) and np.all(hi[:2] <= np.array(sc.room.hi[:2]))
        seen["shapes"] |= {o.shape for o in sc.obstacles}
        seen["obstacles"].add(len(sc.obstacles))
        seen["missions"].add(g.mission)
        seen["pads"].add(g.pads)
        seen["n"].add(sc.n_uavs)
        seen["ceiling"].add(math.isfinite(sc.room.ceiling))
        seen["region"].add(sc.region.is_plane)
        assert (g.mission == "flock") == math.isfinite(sc.flock.start_s)
    assert seen["shapes"] == {"sphere", "cylinder", "box"} and seen["obstacles"] == set(range(7))
    assert seen["missions"] == {"deploy", "flock"} and seen["pads"] == {"grid", "random"}
    assert min(seen["n"]) == 2 and max(seen["n"]) >= 30
    assert seen["ceiling"] == {True, False} and seen["region"] == {True, False}
    assert 30 <= seen["close_pads"] <= 270


def test_settle_runs_are_long_enough_to_arrive() -> None:
    for seed in range(5):
        g = generate(seed, "settle")
        assert g.mission == "deploy" and g.arrival_s is not None
        assert g.arrives == (g.scenario.duration_s >= g.arrival_s)
    assert generate(0, "quick").arrival_s is None and not generate(0, "quick").arrives
