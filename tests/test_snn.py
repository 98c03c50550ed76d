"""The edge SNN core (common/snn.py, eq. 1-3): exactness, tracking, stability, cost, checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.scenario import SNN
from common.snn import LiteralSpikeCodingNetwork, SpikeCodingNetwork

DT = 0.01
# Tables 3 and 5 with the decoder scales of deploy15.toml / flock6.toml (spelled out so these tests
# do not move when a scenario file is edited)
TABLE3 = SNN(neurons=100, dendrites=30, mu=1e-4, lam=1e-4, nu=1e-4, k=500.0, eta=0.01, decoder_scale=0.002,
             error_threshold=0.05)
TABLE5 = SNN(neurons=150, dendrites=30, mu=1e-3, lam=5e-3, nu=1e-3, k=500.0, eta=0.001, decoder_scale=0.003,
             error_threshold=0.05)


def paper_sent(k: int) -> bool:
    """The paper's schedule: every step for 50 steps, then every 5th."""
    return k < 50 or k % 5 == 0


def signal(k: int) -> np.ndarray:
    t = k * DT
    return np.array([1.5 * np.sin(1.3 * t), -0.8 + np.cos(0.7 * t), 0.4 * np.sin(2.1 * t + 1.0)])


def run(net: SpikeCodingNetwork, steps: int, start: int = 0) -> np.ndarray:
    return np.array([net.step(signal(k) if paper_sent(k) else None) for k in range(start, start + steps)])


@pytest.mark.parametrize("params", [
    TABLE5,
    # strong learning (slow drive fires spikes between references) and a fast leak (exercises the
    # renormalisation of the lazy r scale)
    dataclasses.replace(TABLE5, eta=200.0, error_threshold=0.01, lam=30.0, mu=0.5, dendrite_scale=0.05),
])
def test_fast_matches_literal(params: SNN) -> None:
    fast = SpikeCodingNetwork(params, DT, seed=3)
    slow = LiteralSpikeCodingNetwork(params, DT, seed=3)
    between = 0
    for k in range(400):
        u = signal(k) if paper_sent(k) else None
        before = fast.spikes_total
        np.testing.assert_allclose(fast.step(u), slow.step(u), rtol=0, atol=1e-9)
        between += u is None and fast.spikes_total > before
    assert fast.spikes_total == slow.spikes_total
    assert fast.weight_updates == slow.weight_updates > 0
    np.testing.assert_allclose(fast.r, slow.r, atol=1e-9)
    np.testing.assert_allclose(fast.V, slow.V, atol=1e-9)
    np.testing.assert_allclose(fast.Omega_s, slow.Omega_s, atol=1e-9)
    if params.eta > 1:
        assert between > 0  # the learned drive alone made neurons fire


def test_one_spike_per_neuron_per_step() -> None:
    """A large jump of u: the refractory rule spreads the spikes over steps, never two per neuron."""
    fast = SpikeCodingNetwork(TABLE5, DT, seed=8)
    slow = LiteralSpikeCodingNetwork(TABLE5, DT, seed=8)
    u = np.array([3.0, -2.0, 1.0])
    counts = []
    for _ in range(40):
        np.testing.assert_allclose(fast.step(u), slow.step(u), rtol=0, atol=1e-9)
        fired = fast.fired_last_step
        assert len(np.unique(fired)) == fired.size == fast.spikes_last_step
        counts.append(fast.spikes_last_step)
    assert fast.spikes_total == slow.spikes_total
    assert counts[0] < TABLE5.neurons and sum(c > 0 for c in counts) > 3  # spread over several steps
    assert np.linalg.norm(u - fast.u_hat) < 0.02  # and still reaches u


def test_tracks_known_signal_sparsely() -> None:
    """Bounded error (within 1.5x of a coder that holds each received u) at < 10 % utilization."""
    net = SpikeCodingNetwork(TABLE3, DT, seed=1)
    steps = 1000
    u_hat = run(net, steps)
    u = np.array([signal(k) for k in range(steps)])
    held = np.array([signal(k - (k % 5 if k >= 50 else 0)) for k in range(steps)])
    err = np.linalg.norm(u - u_hat, axis=1)[100:]
    err_hold = np.linalg.norm(u - held, axis=1)[100:]
    assert err.max() < 1.5 * err_hold.max() and err.max() < 0.1
    assert np.sqrt(np.mean(err**2)) < 1.5 * np.sqrt(np.mean(err_hold**2))
    assert net.spikes_total / (TABLE3.neurons * steps) < 0.10


def test_quiet_steps_cost_little() -> None:
    """Counted ops: a quiet step (no reference, no spike) is a small fraction of an active one."""
    net = SpikeCodingNetwork(dataclasses.replace(TABLE5, error_threshold=1e9), DT, seed=2)
    for _ in range(10):  # at most one spike per neuron per step: u_hat reaches u in a few steps
        net.step(np.array([0.3, -0.2, 0.1]))
    net.step(None)
    assert net.spikes_last_step == 0 and net.ops_last_step <= 5  # W == 0: only the scalar decays
    net = SpikeCodingNetwork(TABLE5, DT, seed=2)
    for _ in range(30):
        net.step(np.array([1.0, -1.0, 0.5]))
    assert net.weight_updates >= 1 and net.W.any()  # learning happened: the slow drive is live
    active = net.ops_last_step
    net.step(None)
    assert net.spikes_last_step == 0
    assert net.ops_last_step < 0.25 * active
    assert net.dense_ann_ops_per_step() > 50 * net.ops_last_step


def test_ops_total_is_sum_of_steps() -> None:
    net = SpikeCodingNetwork(TABLE5, DT, seed=4)
    total = 0
    for k in range(200):
        net.step(signal(k) if paper_sent(k) else None)
        total += net.ops_last_step
    assert net.ops_total == total


@pytest.mark.parametrize("reference", ["constant", "step"])
def test_stable_long_run(reference: str) -> None:
    """Gain g = 1 - exp(-k dt) < 1 relaxes V: no limit cycle or divergence over 20,000 steps."""
    net = SpikeCodingNetwork(TABLE5, DT, seed=5)
    errs, spikes = [], []
    for k in range(20_000):
        u = np.array([1.0, -0.5, 2.0])
        if reference == "step" and (k // 2000) % 2:
            u = -u
        u_hat = net.step(u if paper_sent(k) else None)
        assert np.all(np.isfinite(u_hat))
        if k % 2000 >= 200:
            errs.append(np.linalg.norm(u - u_hat))
            spikes.append(net.spikes_last_step)
    assert max(errs) < 0.02  # settled to the quantisation floor after every switch
    assert sum(spikes) < 0.002 * len(spikes) * TABLE5.neurons  # and quiet once settled


def test_learning_only_above_threshold() -> None:
    never = SpikeCodingNetwork(dataclasses.replace(TABLE5, error_threshold=1e9), DT, seed=6)
    run(never, 300)
    assert never.weight_updates == 0 and not never.W.any()
    net = SpikeCodingNetwork(TABLE5, DT, seed=6)
    expected = 0
    for k in range(300):
        u = signal(k) if paper_sent(k) else None
        if u is not None:
            e = u - net.u_hat * net.a  # the error eq. 3 sees: after this step's decay of r
            expected += np.linalg.norm(e) > TABLE5.error_threshold
        w_before = net.W.copy()
        net.step(u)
        if u is None:
            assert np.array_equal(net.W, w_before)  # no reference, no learning
    assert net.weight_updates == expected > 0


def test_state_dict_resumes_bit_identically() -> None:
    a = SpikeCodingNetwork(TABLE5, DT, seed=7)
    run(a, 237)
    snap = a.state_dict()
    b = SpikeCodingNetwork(TABLE5, DT, seed=99)  # a different seed: the checkpoint carries D, M, theta
    b.load_state_dict(snap)
    ya, yb = run(a, 300, start=237), run(b, 300, start=237)
    assert np.array_equal(ya, yb)
    assert (a.spikes_total, a.weight_updates, a.ops_total) == (b.spikes_total, b.weight_updates, b.ops_total)
    for key, value in a.state_dict().items():
        assert np.array_equal(value, b.state_dict()[key]), key
    with pytest.raises(ValueError, match="shape"):
        SpikeCodingNetwork(dataclasses.replace(TABLE5, neurons=10), DT).load_state_dict(snap)


def test_seeded_reproducibility() -> None:
    y1 = run(SpikeCodingNetwork(TABLE5, DT, seed=[3, 1]), 200)
    y2 = run(SpikeCodingNetwork(TABLE5, DT, seed=[3, 1]), 200)
    y3 = run(SpikeCodingNetwork(TABLE5, DT, seed=[3, 2]), 200)
    assert np.array_equal(y1, y2) and not np.array_equal(y1, y3)


def test_rejects_bad_reference() -> None:
    net = SpikeCodingNetwork(TABLE5, DT)
    with pytest.raises(ValueError, match="finite"):
        net.step(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError):
        net.step(np.zeros(2))


PREDICT = dataclasses.replace(TABLE5, mode="predict", error_threshold=None)


def sensed_signal(k: int) -> np.ndarray:
    """A velocity-like input current, smooth and bounded."""
    t = k * DT
    return np.array([0.6 * np.cos(0.9 * t), -0.3 * np.sin(0.5 * t), 0.2 * np.cos(1.7 * t)])


@pytest.mark.parametrize("params", [PREDICT, dataclasses.replace(PREDICT, learn_decay=0.0, learn_gain=1.5)])
def test_fast_matches_literal_predict(params: SNN) -> None:
    """predict mode: the fast core against the literal one (full M = D^T A, Omega_s over phi, the trace)."""
    fast = SpikeCodingNetwork(params, DT, seed=3, n_in=3, u_scale=5.0)
    slow = LiteralSpikeCodingNetwork(params, DT, seed=3, n_in=3, u_scale=5.0)
    between = 0
    for k in range(600):
        held = 300 <= k < 360  # a link loss: no references, the output held
        u = signal(k) if (k < 50 or k % 10 == 0) and not held else None
        x = sensed_signal(k)
        before = fast.spikes_total
        np.testing.assert_allclose(fast.step(u, x, not held), slow.step(u, x, not held), rtol=0, atol=1e-9)
        between += u is None and fast.spikes_total > before
    assert fast.spikes_total == slow.spikes_total
    assert fast.weight_updates == slow.weight_updates > 0
    # the fast core recounts saturation where a spike changed r, the literal one every step
    assert abs(fast.saturated_steps - slow.saturated_steps) <= 0.02 * fast.dendrite_steps
    assert between > 0  # the learned drive moved the output between references
    np.testing.assert_allclose(fast.r, slow.r, atol=1e-9)
    np.testing.assert_allclose(fast.V, slow.V, atol=1e-9)
    np.testing.assert_allclose(fast.Omega_s, slow.Omega_s, atol=1e-9)


def test_predict_holds_its_output_when_not_driving() -> None:
    """drive=False (a UAV that heard nothing for longer than its reference gap): the learned
    dynamics stop moving the output, which holds (up to the rates' leak); the next reference does
    not learn from the held stretch."""
    net = SpikeCodingNetwork(PREDICT, DT, seed=4, n_in=3, u_scale=5.0)
    for k in range(400):
        net.step(signal(k) if (k < 50 or k % 10 == 0) else None, sensed_signal(k))
    assert net.W.any()
    held = net.u_hat.copy()
    for k in range(400, 600):
        out = net.step(None, sensed_signal(k), drive=False)
    assert np.linalg.norm(out - held) <= np.linalg.norm(held) * (1 - net.a ** 200) + 1e-12
    w, updates = net.W.copy(), net.weight_updates
    net.step(signal(600), sensed_signal(600))
    assert net.weight_updates == updates and np.array_equal(net.W, w)
