"""`SpikeCodingNetworkBatch` (common/snn_batch.py) against M separate `SpikeCodingNetwork`s: bit-for-bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.scenario import SNN
from common.snn import SpikeCodingNetwork
from common.snn_batch import SpikeCodingNetworkBatch

DT = 0.01
TABLE3 = SNN(neurons=100, dendrites=30, mu=1e-4, lam=1e-4, nu=1e-4, k=500.0, eta=0.01, decoder_scale=0.002,
             error_threshold=0.05)
TABLE5 = SNN(neurons=150, dendrites=30, mu=1e-3, lam=5e-3, nu=1e-3, k=500.0, eta=0.001, decoder_scale=0.003,
             error_threshold=0.05)
# strong learning (the slow drive alone fires spikes), a fast leak (renormalisation of the lazy r scale)
WILD = dataclasses.replace(TABLE5, eta=200.0, error_threshold=0.01, lam=30.0, mu=0.5, dendrite_scale=0.05)

# predict mode: the learned dynamics with and without decay, an error clip that binds often
PREDICT = dataclasses.replace(TABLE5, mode="predict", error_threshold=None)
PREDICT_WILD = dataclasses.replace(PREDICT, learn_gain=1.5, learn_decay=0.0, lam=30.0, mu=0.5)

STATE = ("D", "M", "theta", "A", "rb", "xb", "uhb", "V0", "Q", "W", "z", "s", "c", "rho", "steps", "spikes_total",
         "spikes_last_step", "weight_updates", "ops_total", "ops_last_step", "learned", "fired_last_step",
         "dendrite_steps", "saturated_steps", "sat_last")


def sensed(k: int, m: int) -> np.ndarray:
    t = k * DT
    return np.array([0.6 * np.cos(0.9 * t + m), -0.3 * np.sin(0.5 * t), 0.2 * np.cos(1.7 * t + 0.2 * m)])


def signal(k: int, m: int) -> np.ndarray:
    t = k * DT
    return np.array([1.5 * np.sin(1.3 * t + m), -0.8 + np.cos(0.7 * t + 0.3 * m), 0.4 * np.sin(2.1 * t + 1.0)])


def _compare(nets: list[SpikeCodingNetwork], batch: SpikeCodingNetworkBatch) -> None:
    for m, net in enumerate(nets):
        a, b = net.state_dict(), batch.state_dict(m)
        for key in STATE:
            assert np.array_equal(a[key], b[key]), (m, key)


@pytest.mark.parametrize("params,cap,store", [(TABLE5, None, True), (TABLE3, None, True), (WILD, None, True),
                                              (TABLE5, 2, True), (TABLE5, None, False), (WILD, None, False),
                                              (PREDICT, None, True), (PREDICT_WILD, None, False), (PREDICT, 3, True)])
def test_batch_equals_separate_networks_bit_for_bit(params: SNN, cap: int | None, store: bool) -> None:
    m_count, steps = 7, 500
    seeds = [[11, 3, m] for m in range(m_count)]
    nets = [SpikeCodingNetwork(params, DT, seed=s, max_spikes_per_step=cap, n_in=3, u_scale=5.0) for s in seeds]
    batch = SpikeCodingNetworkBatch(params, DT, seeds, max_spikes_per_step=cap, store_fast_weights=store, n_in=3,
                                    u_scale=5.0)
    assert (batch.G is not None) == store
    rng = np.random.default_rng(0)
    spikes_between = 0
    for k in range(steps):
        # the paper's schedule for most rows, random drops (a lossy link) for the others
        got = np.array([(k < 50 or k % 5 == 0) if m < 4 else rng.random() < 0.3 for m in range(m_count)])
        u = np.array([signal(k, m) if got[m] else np.full(3, np.nan) for m in range(m_count)])
        x = np.array([sensed(k, m) for m in range(m_count)])
        drive = np.array([k % 100 < 70 or m % 2 == 0 for m in range(m_count)])  # some rows hold for a while
        expect = np.array([net.step(u[m] if got[m] else None, x[m], bool(drive[m])) for m, net in enumerate(nets)])
        out = batch.step(u, got, x, drive)
        assert np.array_equal(out, expect), k
        assert np.array_equal(batch.spikes_last_step, [net.spikes_last_step for net in nets])
        for m, net in enumerate(nets):
            assert np.array_equal(batch.fired(m), net.fired_last_step)
        spikes_between += int(batch.spikes_last_step[~got].sum())
        if k % 97 == 0:
            _compare(nets, batch)
    _compare(nets, batch)
    assert batch.weight_updates.min() > 0 and batch.spikes_total.min() > 0
    if params in (WILD, PREDICT, PREDICT_WILD):
        assert spikes_between > 0  # the slow drive alone made neurons fire between references
    if cap is not None:
        assert batch.spikes_last_step.max() <= cap


def test_no_reference_steps_and_none() -> None:
    seeds = [1, 2, 3]
    nets = [SpikeCodingNetwork(TABLE5, DT, seed=s) for s in seeds]
    batch = SpikeCodingNetworkBatch(TABLE5, DT, seeds)
    for k in range(120):
        if k % 10 < 3:
            u = np.array([signal(k, m) for m in range(3)])
            expect = np.array([net.step(u[m]) for m, net in enumerate(nets)])
            out = batch.step(u)  # no mask: every row got its reference
        else:
            expect = np.array([net.step(None) for net in nets])
            out = batch.step(None)
        assert np.array_equal(out, expect)
    _compare(nets, batch)


def test_from_networks_and_network_round_trip() -> None:
    nets = [SpikeCodingNetwork(TABLE5, DT, seed=s) for s in (5, 6)]
    for k in range(80):
        for m, net in enumerate(nets):
            net.step(signal(k, m) if k % 3 == 0 else None)
    batch = SpikeCodingNetworkBatch.from_networks(nets)
    _compare(nets, batch)
    for k in range(80, 200):
        got = np.array([k % 3 == 0, k % 4 == 0])
        u = np.array([signal(k, m) for m in range(2)])
        expect = np.array([net.step(u[m] if got[m] else None) for m, net in enumerate(nets)])
        assert np.array_equal(batch.step(u, got), expect)
    single = batch.network(1)
    a, b = single.state_dict(), nets[1].state_dict()
    for key in STATE:
        assert np.array_equal(a[key], b[key]), key
    assert np.array_equal(single.step(signal(200, 1)), nets[1].step(signal(200, 1)))
    assert batch.dense_ann_ops_per_step() == nets[0].dense_ann_ops_per_step()


def test_rejects_bad_input() -> None:
    batch = SpikeCodingNetworkBatch(TABLE5, DT, [1, 2])
    with pytest.raises(ValueError, match="shape"):
        batch.step(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        batch.step(np.array([[0.0, np.nan, 0.0], [0.0, 0.0, 0.0]]))
    batch.step(np.array([[0.0, np.nan, 0.0], [0.0, 0.0, 0.0]]), np.array([False, True]))  # masked row ignored
    with pytest.raises(ValueError):
        SpikeCodingNetworkBatch(TABLE5, DT, [])


@pytest.mark.parametrize("n_out,params", [(1, WILD), (2, TABLE5), (4, WILD), (3, dataclasses.replace(WILD, mu=0.0))])
def test_single_network_scratch_paths_match_batch(n_out: int, params: SNN) -> None:
    """The single network keeps its n_out-sized state in Python floats and its reference step in
    scratch arrays; the batch (plain array form) is its bit-for-bit reference for other n_out and mu' = 0."""
    seeds = [[4, 3, m] for m in range(3)]
    nets = [SpikeCodingNetwork(params, DT, n_out=n_out, seed=s) for s in seeds]
    batch = SpikeCodingNetworkBatch(params, DT, seeds, n_out=n_out)
    for k in range(300):
        got = np.array([k % (2 + m) == 0 for m in range(3)])
        u = np.array([np.resize(signal(k, m), n_out) for m in range(3)])
        expect = np.array([net.step(u[m] if got[m] else None) for m, net in enumerate(nets)])
        assert np.array_equal(batch.step(u, got), expect), k
        assert np.array_equal(batch.u_hat, np.array([net.u_hat for net in nets]))
    _compare(nets, batch)
    assert batch.weight_updates.min() > 0 and batch.spikes_total.min() > 0
