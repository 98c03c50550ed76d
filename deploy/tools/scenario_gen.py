"""Seeded random scenarios: rooms, fleets, pads, obstacles and gains nobody tuned for.

`generate(seed, profile)` draws one whole scenario from ``numpy.random.default_rng([seed, p, k])``
(``p`` the profile's index in `PROFILES`, ``k`` counts the attempts, see below) and returns it as a
validated `common.scenario.Scenario` (built with `common.scenario.from_dict`, so it passes every
field check and the layout check), with the draws that shaped it (`Generated`). The same seed and
profile always give the same scenario.

What is drawn (each range is a choice; the gains' ranges are the span of the paper's Tables 3
and 5):

- gains: r_s in [0.5, 1] m, r_d in [max(1.5, 2 r_s), 3] m (Tables 3/5: r_s 1 / 0.5, r_d 3 / 1.5);
  Kp = 1 (both tables); Kv per axis in [2, 3.5] (Table 3: 2, 2, 3.5; Table 5: 2, 2, 2);
  kc1 in [3, 10], kc2 = 1, FOV 60 deg (both); SNN: N in [100, 150], mu in [1e-4, 1e-3],
  lambda in [1e-4, 5e-3], nu in [1e-4, 1e-3], eta in [1e-3, 1e-2] (log-uniform), k = 500.
  The SNN's decoder scale and learning threshold are not drawn: the scenario's defaults apply;
- the envelope: half the scenarios fly the defaults (5 m/s^2, 2 m/s), the others u_max in
  [3, 10] m/s^2 and v_max in [1, 3] m/s; in every one v_max is capped so that a UAV at v_max stops
  within half of (r_d - r_s) (v_max^2 / (2 u_max) <= (r_d - r_s) / 2), the range in which the
  surface and neighbour safety terms build up -- an envelope that cannot stop there is not one a
  safe controller can be asked to fly;
- mission: ``deploy`` (hover in the CVT) or ``flock`` (the CVT region moves at 0.1-0.8 m/s,
  below v_max / 2, along the room's length, from 30-60 % of the run);
- fleet: 2-40 UAVs (log-uniform in the profile's range); the CVT region Q (a plane, or a box one
  time in four) sized for a nominal cell spacing in [1.4 r_d, 2 r_d] (half the draws: a CVT's
  closest pair is ~0.7 of that, so eq. 9 mostly leaves the formation alone) or in [1.2 r_s, r_d]
  (the formation is pushed apart);
- room: floor at z = 0 (one in five at a height in [-2, 2]), walls r_o + [0.2, 2] m beyond the
  region's sweep (r_o = `common.scenario.surface_range`, so no face's spring-damper acts on a
  target), a ceiling r_o + [0.2, 2.5] m above the region seven times in ten (else none), the
  room's corner anywhere in [-20, 20] m;
- pads: a grid or uniform random with a minimum spacing, the spacing r_s x [0.4, 3] (log-uniform:
  a third of the pad sets are closer than r_s), on the floor (four in five) or airborne, under the
  region or in a zone at one end of the room;
- obstacles: 0-6, each a sphere, a vertical cylinder (a pillar, floor to ceiling) or an
  axis-aligned box (on the floor or floating), half of them in the way (in the box spanned by the
  pads and the region's sweep); every one inside the room, at least ``PAD_CLEARANCE_M`` from every
  pad, and together leaving at least ``MIN_FREE_FRACTION`` of the region free;
- reference schedule: the paper's (6 in 10), periodic or send-on-delta, with random parameters.

Profiles (`PROFILES`) set the fleet sizes and how long a run is: ``quick`` (2-8 UAVs, 1.5-2.5 s),
``crowd`` (9-40 UAVs, 1-1.5 s), ``settle`` (2-6 UAVs deploying, long enough to arrive) and
``bench`` (2-40 UAVs; a deployment long enough to arrive, up to 20 s; a flock 5-12 s). A run is
long enough to arrive (`Generated.arrives`) when its duration covers `arrival_time_s`: the time the
formation law alone (eq. 7 inside the envelope) takes to bring every UAV within 0.05 m of its
assigned CVT target, plus 2 s per extra take-off wave and 2 s; such a run lasts
``ARRIVAL_MARGIN`` times that (neighbours met on the way slow a UAV down), rounded up to whole
seconds, up to the profile's ``max_duration_s``.

A draw the scenario checks refuse (a rare corner: pads that do not fit the room) is drawn again
from the next attempt's generator; `generate` raises `ScenarioError` only if
``ATTEMPTS`` draws in a row fail.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import geometry
from common.scenario import Control, Obstacle, Region, Room, Scenario, ScenarioError, from_dict, surface_range, to_dict

MISSIONS = ("deploy", "flock")
PAD_LAYOUTS = ("grid", "random")
SHAPES = ("sphere", "cylinder", "box")
DT = 0.01  # the paper's step (Tables 3, 5)
PAD_CLEARANCE_M = 0.2  # an obstacle's surface keeps at least this far from every pad
MIN_FREE_FRACTION = 0.6  # the obstacles leave at least this much of Q at r_o from every surface
ARRIVAL_TOLERANCE_M = 0.05  # `arrival_time_s`: within this of the target on every axis
TAKEOFF_WAVE_S = 2.0  # `arrival_time_s`: allowance per extra take-off wave (cloud_service/takeoff.py)
ARRIVAL_MARGIN = 1.5  # a run that must arrive lasts this many times its arrival estimate
ATTEMPTS = 20
NO_CEILING_TOP_M = 3.0  # without a ceiling, floating obstacles and airborne pads stay this far above Q


@dataclass(frozen=True)
class Profile:
    """Fleet sizes and run lengths of one family of generated scenarios."""

    name: str
    min_uavs: int
    max_uavs: int
    duration_s: tuple[float, float]  # drawn uniformly; a deployment that must arrive (``arrive``) is then lengthened
    mission: str | None = None  # None: drawn
    arrive: bool = False  # a deployment runs long enough to arrive (`arrival_time_s`), up to max_duration_s
    max_duration_s: float = 25.0


PROFILES: dict[str, Profile] = {p.name: p for p in (
    Profile("quick", 2, 8, (1.5, 2.5)),
    Profile("crowd", 9, 40, (1.0, 1.5)),
    Profile("settle", 2, 6, (1.0, 1.0), mission="deploy", arrive=True),
    Profile("bench", 2, 40, (5.0, 12.0), arrive=True, max_duration_s=20.0),
)}


@dataclass(frozen=True)
class Generated:
    """One generated scenario and the draws that shaped it."""

    seed: int
    profile: str
    scenario: Scenario
    mission: str
    pads: str  # "grid" | "random"
    pad_spacing_m: float
    pads_on_floor: bool
    arrival_s: float | None  # `arrival_time_s` of a deployment that was asked to arrive, else None
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def arrives(self) -> bool:
        """A deployment whose run covers its estimated arrival time."""
        return self.arrival_s is not None and self.scenario.duration_s >= self.arrival_s

    def label(self) -> str:
        sc = self.scenario
        shapes = ",".join(o.shape for o in sc.obstacles) or "none"
        return (f"{self.profile}:{self.seed} {self.mission} n={sc.n_uavs} {self.pads} pads "
                f"{self.pad_spacing_m / sc.control.r_s:.2f} r_s, obstacles {shapes}, {sc.duration_s:g} s")


# --------------------------------------------------------------------------- drawing helpers


def _loguniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _fleet_size(rng: np.random.Generator, lo: int, hi: int) -> int:
    """Log-uniform integer in [lo, hi] (small fleets are common, large ones present)."""
    return int(min(hi, max(lo, math.floor(_loguniform(rng, lo, hi + 1)))))


def _r(x: float) -> float:
    """A coordinate rounded to 0.1 mm (short, exact TOML)."""
    return round(float(x), 4)


def grid_pads(n: int, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) pad offsets on a cols x rows grid of ``spacing`` (the first n points in row order of
    a grid of aspect 1-3), from (0, 0)."""
    cols = max(1, math.ceil(math.sqrt(n * rng.uniform(1.0, 3.0))))
    rows = math.ceil(n / cols)
    pts = np.array([(c * spacing, r * spacing) for r in range(rows) for c in range(cols)])[:n]
    return pts


def random_pads(n: int, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) pad offsets uniform in a rectangle of area n spacing^2 x [1.5, 4], at least
    ``spacing`` apart (rejection sampling; the rectangle grows when it is too tight)."""
    area = n * spacing * spacing * rng.uniform(1.5, 4.0)
    aspect = rng.uniform(1.0, 3.0)
    for _ in range(50):
        w = math.sqrt(area * aspect)
        h = area / w
        pts: list[np.ndarray] = []
        for _ in range(200 * n):
            q = rng.random(2) * (w, h)
            if all(np.hypot(*(q - x)) >= spacing for x in pts):
                pts.append(q)
                if len(pts) == n:
                    return np.array(pts)
        area *= 1.3
    raise ScenarioError(f"generator: cannot place {n} random pads {spacing:.3f} m apart")


def arrival_time_s(pads: np.ndarray, targets: np.ndarray, kp: np.ndarray, kv: np.ndarray, u_max: float,
                   v_max: float, dt: float, horizon_s: float, floor: float = -math.inf) -> float:
    """When the formation law alone brings every UAV within `ARRIVAL_TOLERANCE_M` of its target
    on every axis: eq. 7 (u = -Kp (p - c) - Kv v, v_ref = 0) flown inside the envelope
    (`common.envelope.fly`) from ``pads`` to ``targets`` (n, 3). ``horizon_s`` if never."""
    from common.envelope import Envelope, fly

    env = Envelope(u_max=u_max, v_max=v_max, floor=floor)
    p, v = np.array(pads, dtype=float), np.zeros_like(pads, dtype=float)
    for k in range(int(round(horizon_s / dt))):
        if np.all(np.abs(p - targets) < ARRIVAL_TOLERANCE_M) and np.all(np.abs(v) < ARRIVAL_TOLERANCE_M):
            return k * dt
        u = -kp * (p - targets) - kv * v
        p, v, _ = fly(p, v, u, dt, env)
    return horizon_s


# --------------------------------------------------------------------------- the draw


def _gains(rng: np.random.Generator) -> dict[str, Any]:
    r_s = round(rng.uniform(0.5, 1.0), 3)
    r_d = round(rng.uniform(max(1.5, 2.0 * r_s), 3.0), 3)
    if rng.random() < 0.5:
        u_max, v_max = 5.0, 2.0
    else:
        u_max, v_max = round(rng.uniform(3.0, 10.0), 3), rng.uniform(1.0, 3.0)
    v_max = min(v_max, math.sqrt(u_max * (r_d - r_s)))  # v^2 / (2 u_max) <= (r_d - r_s) / 2
    return {
        "r_d": r_d, "r_s": r_s, "kp": [1.0, 1.0, 1.0],
        "kv": [round(rng.uniform(2.0, 3.5), 3) for _ in range(3)], "kc1": round(rng.uniform(3.0, 10.0), 3),
        "kc2": 1.0, "fov_deg": 60.0, "obstacle_step_m": 0.05, "u_max": u_max,
        "v_max": math.floor(v_max * 1000) / 1000,
        "collision_profile": "literal" if rng.random() < 0.2 else "shifted", "obstacle_repulsion": True,
    }


def _snn(rng: np.random.Generator) -> dict[str, Any]:
    return {"neurons": int(rng.integers(100, 151)), "dendrites": 30, "mu": _loguniform(rng, 1e-4, 1e-3),
            "lam": _loguniform(rng, 1e-4, 5e-3), "nu": _loguniform(rng, 1e-4, 1e-3), "k": 500.0,
            "eta": _loguniform(rng, 1e-3, 1e-2)}


def _schedule(rng: np.random.Generator) -> dict[str, Any]:
    x = rng.random()
    if x < 0.6:
        return {"kind": "paper", "continuous_steps": int(rng.integers(0, 101)), "period": int(rng.integers(1, 11))}
    if x < 0.8:
        return {"kind": "periodic", "period": int(rng.integers(1, 11))}
    return {"kind": "event", "threshold": round(rng.uniform(0.02, 0.2), 3), "max_silence": int(rng.integers(10, 101))}


def _obstacle(rng: np.random.Generator, zone_lo: np.ndarray, zone_hi: np.ndarray, room_lo: np.ndarray,
              room_hi: np.ndarray) -> dict[str, Any] | None:
    """One obstacle of a random shape centred in the zone, or None when it does not fit the room."""
    shape = SHAPES[int(rng.integers(len(SHAPES)))]
    c = zone_lo + (zone_hi - zone_lo) * rng.random(3)
    if shape == "sphere":
        r = rng.uniform(0.2, 1.0)
        lo, hi = c - r, c + r
        ob = {"shape": "sphere", "center": [_r(x) for x in c], "radius": round(r, 3)}
    elif shape == "cylinder":
        r = rng.uniform(0.15, 0.6)
        lo, hi = np.array([c[0] - r, c[1] - r, room_lo[2]]), np.array([c[0] + r, c[1] + r, room_hi[2]])
        ob = {"shape": "cylinder", "center": [_r(c[0]), _r(c[1])], "radius": round(r, 3)}
    else:
        size = rng.uniform(0.3, 2.5, 3)
        lo, hi = c - size / 2, c + size / 2
        if rng.random() < 0.5:  # furniture: stands on the floor
            lo[2], hi[2] = room_lo[2], room_lo[2] + size[2]
        ob = {"shape": "box", "lo": [_r(x) for x in lo], "hi": [_r(x) for x in hi]}
    if np.any(lo[:2] <= room_lo[:2]) or np.any(hi[:2] >= room_hi[:2]) or lo[2] < room_lo[2] or hi[2] > room_hi[2]:
        return None
    return ob


def _draw(seed: int, attempt: int, profile: Profile) -> tuple[dict[str, Any], dict[str, Any]]:
    """One draw: (the scenario's TOML table, the draws for `Generated`)."""
    rng = np.random.default_rng([seed, list(PROFILES).index(profile.name), attempt])
    control = _gains(rng)
    r_s, r_d = control["r_s"], control["r_d"]
    r_o = _surface_range(control)
    mission = profile.mission or MISSIONS[int(rng.integers(2))]
    n = _fleet_size(rng, profile.min_uavs, profile.max_uavs)
    duration = rng.uniform(*profile.duration_s)

    # the CVT region Q, in its own frame (x from 0), and the flock's motion
    cell = rng.uniform(1.4 * r_d, 2.0 * r_d) if rng.random() < 0.5 else rng.uniform(1.2 * r_s, r_d)
    box_region = rng.random() < 0.25
    height = rng.uniform(0.5, 2.5) if box_region else 0.0
    layers = max(1.0, height / cell)
    area = n * (cell / 1.07) ** 2 / layers  # a CVT's nearest neighbours sit ~1.07 sqrt(A / n) apart
    aspect = rng.uniform(1.0, 3.0)
    qx, qy = math.sqrt(area * aspect), math.sqrt(area / aspect)
    if rng.random() < 0.5:
        qx, qy = qy, qx
    flock: dict[str, Any] = {}
    sweep = np.zeros(2)
    if mission == "flock":
        start_s = duration * rng.uniform(0.3, 0.6)
        speed = rng.uniform(0.1, min(0.8, 0.5 * control["v_max"]))
        angle = rng.uniform(-0.35, 0.35) + (math.pi if rng.random() < 0.5 else 0.0)
        vel = np.array([speed * math.cos(angle), speed * math.sin(angle)])
        flock = {"start_s": round(start_s, 3), "velocity": [_r(vel[0]), _r(vel[1]), 0.0]}
        sweep = vel * (duration - start_s)

    # pads, in their own frame
    layout = PAD_LAYOUTS[int(rng.integers(2))]
    spacing = r_s * _loguniform(rng, 0.4, 3.0)
    pads2 = grid_pads(n, spacing, rng) if layout == "grid" else random_pads(n, spacing, rng)
    pad_size = pads2.max(axis=0) - pads2.min(axis=0)
    pads2 = pads2 - pads2.min(axis=0)
    on_floor = rng.random() < 0.8

    # the layout along x: Q's sweep, and the pads under it or at one end
    q_lo = 0.0 - np.minimum(sweep, 0.0)  # Q starts where its sweep stays at x, y >= 0
    sweep_lo, sweep_hi = q_lo + np.minimum(sweep, 0.0), q_lo + np.array([qx, qy]) + np.maximum(sweep, 0.0)
    below = rng.random() < 0.5
    if below:
        pad_lo = q_lo + np.array([qx, qy]) / 2 - pad_size / 2
    else:  # at the end the flock leaves from (or the -x end), a gap of 0.3-3 m
        gap = rng.uniform(0.3, 3.0)
        pad_lo = np.array([sweep_lo[0] - gap - pad_size[0], q_lo[1] + qy / 2 - pad_size[1] / 2])
        if sweep[0] < 0:
            pad_lo[0] = sweep_hi[0] + gap
    pad_hi = pad_lo + pad_size
    wall = np.array([rng.uniform(0.2, 2.0) for _ in range(4)])
    inner_lo = np.minimum(sweep_lo - r_o - wall[[0, 2]], pad_lo - 0.1 - wall[[0, 2]] * 0.5)
    inner_hi = np.maximum(sweep_hi + r_o + wall[[1, 3]], pad_hi + 0.1 + wall[[1, 3]] * 0.5)
    corner = rng.uniform(-20.0, 20.0, 2)
    shift = corner - inner_lo
    floor = 0.0 if rng.random() < 0.8 else rng.uniform(-2.0, 2.0)
    z_lo = floor + r_o + rng.uniform(0.2, 3.0)
    z_hi = z_lo + height
    has_ceiling = rng.random() < 0.7
    ceiling = z_hi + r_o + rng.uniform(0.2, 2.5) if has_ceiling else math.inf
    top = ceiling if has_ceiling else z_hi + NO_CEILING_TOP_M
    room_lo = np.array([*(inner_lo + shift), floor])
    room_hi = np.array([*(inner_hi + shift), top])
    q_lo3 = np.array([*(q_lo + shift), z_lo])
    q_hi3 = np.array([*(q_lo + shift + (qx, qy)), z_hi])
    pads = np.column_stack([pads2 + pad_lo + shift, np.full(n, floor)])
    if not on_floor:
        pads[:, 2] = rng.uniform(floor + 0.3, max(floor + 0.3, min(z_hi, top - 0.3)))

    # obstacles: half in the way (between the pads and Q's sweep), half anywhere
    way_lo = np.minimum(np.array([*(sweep_lo + shift), floor]), pads.min(axis=0))
    way_hi = np.maximum(np.array([*(sweep_hi + shift), z_hi + 0.5]), pads.max(axis=0))
    room = Room(lo=tuple(room_lo), hi=(*room_hi[:2], ceiling))
    region = Region(lo=tuple(q_lo3), hi=tuple(q_hi3))
    obstacles: list[dict[str, Any]] = []
    for _ in range(int(rng.integers(0, 7))):
        for _try in range(30):
            in_way = rng.random() < 0.5
            zone_lo, zone_hi = (way_lo, way_hi) if in_way else (room_lo, room_hi)
            ob = _obstacle(rng, zone_lo, zone_hi, room_lo, room_hi)
            if ob is None:
                continue
            shape = _as_obstacle(ob)
            if geometry.obstacle_distances(pads, [shape]).min() < PAD_CLEARANCE_M:
                continue
            trial = [*map(_as_obstacle, obstacles), shape]
            if geometry.free_fraction(region, trial, room, r_o) < MIN_FREE_FRACTION:
                continue
            obstacles.append(ob)
            break

    data: dict[str, Any] = {
        "name": f"gen-{profile.name}-{seed}",
        "description": f"generated ({profile.name}, seed {seed}): {mission}, {n} UAVs, {layout} pads "
                       f"{spacing:.2f} m apart, {len(obstacles)} obstacle(s)",
        "seed": int(seed), "n_uavs": n, "duration_s": round(duration, 2), "dt": DT,
        "region": {"lo": [_r(x) for x in q_lo3], "hi": [_r(x) for x in q_hi3]},
        "room": {"lo": [_r(x) for x in room_lo], "hi": [_r(x) for x in room_hi], "ceiling": has_ceiling},
        "start": {"kind": "explicit", "positions": [[_r(x) for x in p] for p in pads]},
        "control": control, "snn": _snn(rng), "lloyd": {"samples": max(1000, 50 * n), "iterations": 100},
        "schedule": _schedule(rng), "twin": {"sync": True},
        "obstacles": obstacles,
    }
    if flock:
        data["flock"] = flock
    draws = {"mission": mission, "pads": layout, "pad_spacing_m": spacing, "pads_on_floor": on_floor,
             "notes": {"cell_m": cell, "box_region": box_region, "pads_below": below}}
    return data, draws


def _surface_range(control: dict[str, Any]) -> float:
    """`common.scenario.surface_range` of a drawn [control] table."""
    return surface_range(Control(**{k: tuple(v) if isinstance(v, list) else v for k, v in control.items()}))


def _as_obstacle(ob: dict[str, Any]) -> Obstacle:
    if ob["shape"] == "box":
        return Obstacle(shape="box", lo=tuple(ob["lo"]), hi=tuple(ob["hi"]))
    c = ob["center"]
    return Obstacle(shape=ob["shape"], center=(c[0], c[1], c[2] if len(c) == 3 else 0.0), radius=ob["radius"])


def _arrival(scenario: Scenario) -> float:
    """`arrival_time_s` of a scenario's plan, plus `TAKEOFF_WAVE_S` per extra take-off wave and 2 s."""
    from cloud_service.formation import FormationPlan
    from cloud_service.takeoff import waves

    pads = scenario.start_positions()
    targets = FormationPlan.build(scenario).base_targets
    c = scenario.control
    travel = arrival_time_s(pads, targets, np.array(c.kp), np.array(c.kv), c.u_max, c.v_max, scenario.dt,
                            horizon_s=60.0, floor=scenario.room.floor)
    extra_waves = int(waves(pads, c.r_s).max()) if len(pads) else 0
    return travel + TAKEOFF_WAVE_S * extra_waves + 2.0


def generate(seed: int, profile: str = "bench") -> Generated:
    """The scenario of ``seed`` in ``profile`` (`PROFILES`), validated, deterministic."""
    if profile not in PROFILES:
        raise ScenarioError(f"generator: unknown profile {profile!r}; profiles: {', '.join(PROFILES)}")
    prof = PROFILES[profile]
    last: Exception | None = None
    for attempt in range(ATTEMPTS):
        try:
            data, draws = _draw(seed, attempt, prof)
            scenario = from_dict(data, source=data["name"])
        except ScenarioError as exc:
            last = exc
            continue
        arrival = None
        if prof.arrive and draws["mission"] == "deploy":
            arrival = _arrival(scenario)
            duration = min(prof.max_duration_s, math.ceil(ARRIVAL_MARGIN * arrival))
            scenario = from_dict({**to_dict(scenario), "duration_s": float(duration)}, source=scenario.name)
        return Generated(seed=seed, profile=profile, scenario=scenario, arrival_s=arrival, **draws)
    raise ScenarioError(f"generator: seed {seed} ({profile}): no valid draw in {ATTEMPTS} attempts ({last})")
