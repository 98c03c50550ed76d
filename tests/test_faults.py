"""Fault models and chaos plans (pure): rates, replay, burstiness, delay distribution, windows, TOML."""

from __future__ import annotations

import math

import numpy as np
import pytest

from chaos.faults import (
    PASS,
    Bandwidth,
    ChaosError,
    Corrupt,
    Delay,
    Draw,
    Duplicate,
    Fate,
    GilbertElliott,
    Loss,
    Partition,
    Reorder,
    burst_lengths,
    corrupt_bytes,
)
from chaos.plan import ChaosPlan, Target, Window, link_of_key
from common import protocol as P

N = 20_000


def fates(model, n: int = N, seed: int = 1, link: str = "uav/1/ref", fault: str = "f0") -> list[Fate]:
    return [model.decide(Draw(seed, fault, link, s), float(s), 100) for s in range(n)]


def within(observed: float, p: float, n: int, sigmas: float = 4.5) -> bool:
    return abs(observed - p) <= sigmas * math.sqrt(max(p * (1 - p), 1e-12) / n) + 1e-12


# --------------------------------------------------------------------------- randomness


def test_draw_is_uniform_and_depends_on_every_input() -> None:
    u = np.array([Draw(3, "f0", "uav/1/ref", s).u() for s in range(N)])
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.003
    hist, _ = np.histogram(u, bins=10, range=(0, 1))
    assert hist.min() > 0.9 * N / 10 and hist.max() < 1.1 * N / 10
    base = Draw(3, "f0", "uav/1/ref", 7)
    others = [Draw(4, "f0", "uav/1/ref", 7), Draw(3, "f1", "uav/1/ref", 7), Draw(3, "f0", "uav/2/ref", 7),
              Draw(3, "f0", "uav/1/state", 7), Draw(3, "f0", "uav/1/ref", 8)]
    assert all(o.u() != base.u() for o in others)
    assert base.u(0) != base.u(1)
    assert Draw(3, "f0", "uav/1/ref", 7).u() == base.u()  # pure


# --------------------------------------------------------------------------- loss


@pytest.mark.parametrize("rate", [0.0, 0.05, 0.2, 0.5, 1.0])
def test_loss_rate_within_tolerance(rate: float) -> None:
    lost = np.mean([f.drop for f in fates(Loss(rate))])
    assert within(lost, rate, N)


def test_loss_replays_exactly_from_the_seed() -> None:
    a = [f.drop for f in fates(Loss(0.3), 2000, seed=11)]
    b = [f.drop for f in fates(Loss(0.3), 2000, seed=11)]
    c = [f.drop for f in fates(Loss(0.3), 2000, seed=12)]
    assert a == b and a != c
    # decisions for a seq do not depend on which other seqs were asked, nor in which order
    rev = [Loss(0.3).decide(Draw(11, "f0", "uav/1/ref", s), 0.0, 1).drop for s in reversed(range(2000))]
    assert rev[::-1] == a


def test_bernoulli_loss_is_independent_between_messages() -> None:
    lost = [f.drop for f in fates(Loss(0.3))]
    bursts = burst_lengths(lost)
    assert abs(np.mean(bursts) - 1 / (1 - 0.3)) < 0.05  # geometric runs


# --------------------------------------------------------------------------- Gilbert-Elliott


@pytest.mark.parametrize(("p_enter", "p_exit"), [(0.02, 0.2), (0.05, 0.5), (0.01, 0.05)])
def test_gilbert_elliott_rate_and_mean_burst_length(p_enter: float, p_exit: float) -> None:
    n = 60_000
    lost = [f.drop for f in fates(GilbertElliott(p_enter, p_exit), n)]
    rate = float(np.mean(lost))
    stationary = p_enter / (p_enter + p_exit)
    bursts = burst_lengths(lost)
    # bursts are correlated, so the rate's tolerance is wider than a Bernoulli one (by sqrt(mean burst))
    assert abs(rate - stationary) < 5 * math.sqrt(stationary * (1 - stationary) / n / p_exit)
    assert abs(np.mean(bursts) - 1 / p_exit) < 0.15 / p_exit
    # burstier than independent loss at the same rate
    assert np.mean(bursts) > 1.5 * (1 / (1 - stationary))


def test_gilbert_elliott_is_a_pure_function_of_seed_link_seq() -> None:
    seqs = [500, 3, 499, 1000, 0, 2]
    fresh = [GilbertElliott(0.05, 0.3).decide(Draw(5, "f0", "uav/2/state", s), 0.0, 1).drop for s in seqs]
    ge = GilbertElliott(0.05, 0.3)
    in_order = {s: ge.decide(Draw(5, "f0", "uav/2/state", s), 0.0, 1).drop for s in range(1001)}
    assert fresh == [in_order[s] for s in seqs]
    # the chain of another link is independent
    other = [ge.decide(Draw(5, "f0", "uav/3/state", s), 0.0, 1).drop for s in range(1001)]
    assert other != [in_order[s] for s in range(1001)]


def test_gilbert_elliott_with_partial_loss_in_each_state() -> None:
    lost = np.mean([f.drop for f in fates(GilbertElliott(0.1, 0.1, loss_bad=0.5, loss_good=0.1), 40_000)])
    assert abs(lost - (0.5 * 0.5 + 0.5 * 0.1)) < 0.02


# --------------------------------------------------------------------------- delay, reorder, duplicate


def test_uniform_delay_distribution() -> None:
    d = np.array([f.delay for f in fates(Delay(20, jitter=5))])
    assert d.min() >= 15 and d.max() <= 25
    assert abs(d.mean() - 20) < 0.1 and abs(d.std() - 5 / math.sqrt(3)) < 0.05
    hist, _ = np.histogram(d, bins=5, range=(15, 25))
    assert hist.min() > 0.9 * N / 5


def test_normal_delay_distribution_is_clipped_at_zero() -> None:
    d = np.array([f.delay for f in fates(Delay(0.2, jitter=0.05, distribution="normal"))])
    assert abs(d.mean() - 0.2) < 0.002 and abs(d.std() - 0.05) < 0.002
    clipped = np.array([f.delay for f in fates(Delay(0.0, jitter=1.0, distribution="normal"))])
    assert clipped.min() == 0.0 and abs(np.mean(clipped == 0.0) - 0.5) < 0.02


def test_constant_delay_and_no_other_effect() -> None:
    assert {f for f in fates(Delay(7), 100)} == {Fate(delay=7.0)}


def test_reorder_holds_back_a_fraction_by_gap() -> None:
    fs = fates(Reorder(0.25, gap=3))
    held = [f for f in fs if f.delay]
    assert within(len(held) / N, 0.25, N)
    assert all(f.delay == 3 and f.reordered and not f.drop for f in held)
    # a held message is overtaken: sort by (seq + delay) and count inversions
    arrival = sorted(range(N), key=lambda s: (s + fs[s].delay, s))
    assert arrival != list(range(N)) and sorted(arrival) == list(range(N))


def test_duplicate_rate_and_copies() -> None:
    fs = fates(Duplicate(0.1, copies=2))
    dup = [f for f in fs if f.copies > 1]
    assert within(len(dup) / N, 0.1, N)
    assert all(f.copies == 3 for f in dup)


def test_fate_composition() -> None:
    a = Fate(delay=2, copies=2)
    b = Fate(delay=3, corrupt=True)
    assert a.then(b) == Fate(delay=5, copies=2, corrupt=True)
    assert PASS.then(Fate(drop=True)).drop
    assert PASS.then(PASS).intact


# --------------------------------------------------------------------------- corruption


def _ref(seq: int) -> bytes:
    return P.Reference(uav=1, step=seq, seq=seq, u=np.array([0.1, -0.2, 0.3]) * seq).encode()


def test_corrupt_rate_and_frame_corruption_always_rejected() -> None:
    fs = fates(Corrupt(0.2))
    assert within(np.mean([f.corrupt for f in fs]), 0.2, N)
    for s in range(500):
        bad = corrupt_bytes(_ref(s), Draw(1, "f0", "uav/1/ref", s), nbytes=3, frame=True)
        assert bad != _ref(s) and len(bad) == len(_ref(s))
        with pytest.raises(P.ProtocolError):
            P.decode_reference(bad)


def test_corrupt_bytes_is_deterministic_and_flips_n_bytes() -> None:
    payload = _ref(9)
    a = corrupt_bytes(payload, Draw(2, "c", "uav/1/ref", 9), nbytes=4, frame=False)
    assert a == corrupt_bytes(payload, Draw(2, "c", "uav/1/ref", 9), nbytes=4, frame=False)
    assert sum(x != y for x, y in zip(a, payload, strict=True)) == 4
    assert a != corrupt_bytes(payload, Draw(3, "c", "uav/1/ref", 9), nbytes=4, frame=False)


# --------------------------------------------------------------------------- bandwidth, partition


def test_bandwidth_under_the_cap_adds_only_transmission_time() -> None:
    bw = Bandwidth(rate=1000.0)  # bytes per step
    delays = [bw.decide(Draw(0, "bw", "uav/1/ref", s), float(5 * s), 100).delay for s in range(100)]
    assert max(delays) == pytest.approx(0.1)


def test_bandwidth_over_the_cap_queues_and_tail_drops() -> None:
    bw = Bandwidth(rate=50.0)  # 100-byte messages every step: twice the cap
    delays = [bw.decide(Draw(0, "bw", "uav/1/ref", s), float(s), 100).delay for s in range(50)]
    assert delays[0] == pytest.approx(2.0) and np.all(np.diff(delays) == pytest.approx(1.0))
    # throughput: the last of 50 messages leaves at 50 * 100 / 50 = 100 steps
    assert 49 + delays[-1] == pytest.approx(100.0)
    capped = Bandwidth(rate=50.0, max_delay=10.0)
    fs = [capped.decide(Draw(0, "bw", "uav/1/ref", s), float(s), 100) for s in range(200)]
    assert any(f.drop for f in fs) and max(f.delay for f in fs) <= 10.0
    kept = [s for s, f in enumerate(fs) if not f.drop]
    assert abs(len(kept) / 200 - 0.5) < 0.05  # the link carries its cap, the rest is dropped


def test_partition_drops_everything() -> None:
    assert all(f.drop for f in fates(Partition(), 100))


def test_invalid_parameters_name_the_field() -> None:
    for make, field in [(lambda: Loss(1.5), "rate"), (lambda: Delay(-1), "delay"),
                        (lambda: Duplicate(0.1, 0), "copies"),
                        (lambda: GilbertElliott(0.1, 0.0), "p_exit"), (lambda: Bandwidth(0), "rate"),
                        (lambda: Reorder(0.1, gap=0), "gap"), (lambda: Delay(1, distribution="x"), "distribution")]:
        with pytest.raises(ChaosError) as e:
            make()
        assert e.value.field == field


# --------------------------------------------------------------------------- plans


PLAN = """
seed = 42
units = "seconds"

[[faults]]
kind = "partition"
uav = 3
start = 2.0
duration = 5.0

[[faults]]
id = "slow"
kind = "delay"
delay = 0.2
jitter = 0.05
uavs = [1, 2]
direction = "to_uav"
start = 1.0
end = 4.0

[[faults]]
kind = "bandwidth"
rate = 10000.0
max_delay = 0.5
key = "uav/*/state"
"""


def test_plan_loads_and_converts_units() -> None:
    plan = ChaosPlan.loads(PLAN)
    assert plan.seed == 42 and [f.id for f in plan.faults] == ["f0", "slow", "f2"]
    part = plan.faults[0]
    assert part.window == Window(2.0, 7.0) and part.target.uavs == {3} and part.target.direction == "both"
    steps = plan.in_units("steps", dt=0.01)
    assert steps.units == "steps"
    assert steps.faults[0].window == Window(200.0, 700.0)
    assert steps.faults[1].model.delay == pytest.approx(20.0) and steps.faults[1].model.jitter == pytest.approx(5.0)
    assert steps.faults[2].model.rate == pytest.approx(100.0)  # bytes per step
    assert steps.faults[2].model.max_delay == pytest.approx(50.0)
    back = steps.in_units("seconds", dt=0.01)
    assert back.faults[1].model.delay == pytest.approx(0.2)
    assert ChaosPlan.loads(plan.dumps()) == plan
    with pytest.raises(ChaosError, match="needs the scenario's dt"):
        plan.in_units("steps", None)


def test_partition_window_starts_and_ends_on_time() -> None:
    w = ChaosPlan.loads(PLAN).in_units("steps", 0.01).faults[0].window
    assert [k for k in range(1000) if w.contains(k)] == list(range(200, 700))


def test_targets() -> None:
    t = Target(uavs=frozenset({1, 2}), direction="to_uav")
    assert t.matches("default", 1, "ref")
    assert not t.matches("default", 1, "state") and not t.matches("default", 3, "ref")
    k = Target(key="uav/*/state")
    assert k.matches("f", 5, "state") and not k.matches("f", 5, "ref")
    assert Target(key="neurotwin/f/uav/2/**").matches("f", 2, "ref")
    assert not Target(key="neurotwin/other/uav/2/**").matches("f", 2, "ref")
    assert Target().matches("default", 9, "ref")
    assert link_of_key("neurotwin/default/uav/12/state") == ("uav/12/state", 12, "state")
    assert link_of_key("neurotwin/default/sim/tick") is None
    assert link_of_key("neurotwin/default/uav/012/ref") is None


@pytest.mark.parametrize(("text", "field"), [
    ('[[faults]]\nkind = "loss"\nrate = 2', "faults[0].rate"),
    ('[[faults]]\nkind = "loss"', "faults[0].rate"),
    ('[[faults]]\nkind = "teleport"', "faults[0].kind"),
    ('[[faults]]\nkind = "loss"\nrate = 0.1\nspeed = 3', "faults[0]"),
    ('[[faults]]\nkind = "delay"\ndelay = 1\nstart = 5\nend = 5', "faults[0].end"),
    ('[[faults]]\nkind = "partition"\nuavs = []', "faults[0].uavs"),
    ('[[faults]]\nkind = "partition"\nuav = 0', "faults[0].uav"),
    ('[[faults]]\nkind = "partition"\ndirection = "sideways"', "faults[0].direction"),
    ('[[faults]]\nkind = "partition"\nkey = "a//b"', "faults[0].key"),
    ('units = "minutes"', "units"),
    ('seed = -1', "seed"),
    ('colour = "red"', "file"),
    ('[[faults]]\nid = "a"\nkind = "partition"\n[[faults]]\nid = "a"\nkind = "partition"', "faults"),
])
def test_plan_errors_name_the_field(text: str, field: str) -> None:
    with pytest.raises(ChaosError) as e:
        ChaosPlan.loads(text, source="p.toml")
    assert e.value.field == f"p.toml: {field}", str(e.value)
