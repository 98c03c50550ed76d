"""Eq. 3 does measurable work (predict mode): a UAV flying its SNN's output under a PD law toward a
moving target, with a reference every 20 steps, tracks the law between references better with
learning on than with learning off (learn_gain = 0: the same network, eq. 3 off)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.envelope import Envelope, fly_one
from common.scenario import SNN, Control, derived_decoder_scale
from common.snn import SpikeCodingNetwork

DT, U_MAX, V_MAX, N = 0.01, 5.0, 2.0, 100
LAW = Control(r_d=3.0, r_s=1.0, kp=(1.0, 1.0, 1.0), kv=(2.0, 2.0, 2.0), kc1=10.0, kc2=1.0, fov_deg=60.0,
              u_max=U_MAX, v_max=V_MAX)
PARAMS = SNN(neurons=N, dendrites=30, mu=1e-4, lam=1e-4, nu=1e-4, k=500.0, eta=0.01,
             decoder_scale=derived_decoder_scale(LAW, DT, N), mode="predict")


def fly(params: SNN, period: int, steps: int, seed: int) -> tuple[float, float, int]:
    """(RMSE of u - u_hat after 1 s, the hold coder's RMSE, weight updates) of one closed-loop flight:
    the law u = -(p - c(t)) - 2 v (c on a slow circle), sent every ``period`` steps after 50
    continuous ones; the plant flies u_hat inside the envelope."""
    net = SpikeCodingNetwork(params, DT, seed=[seed, 1], n_in=3, u_scale=U_MAX)
    env = Envelope(U_MAX, V_MAX, -1e9)
    p, v, held = np.zeros(3), np.zeros(3), np.zeros(3)
    err, floor = [], []
    for k in range(steps):
        t = k * DT
        c = 2.0 * np.array([np.cos(0.7 * t + seed), np.sin(0.7 * t + seed), 0.3 * np.sin(0.4 * t)])
        u = -(p - c) - 2.0 * v
        send = k < 50 or k % period == 0
        held = u if send else held
        u_hat = net.step(u if send else None, v / V_MAX)
        if k >= 100:
            err.append(np.linalg.norm(u - u_hat))
            floor.append(np.linalg.norm(u - held))
        p, v, _ = fly_one(p, v, u_hat, DT, env)
    return float(np.sqrt(np.mean(np.square(err)))), float(np.sqrt(np.mean(np.square(floor)))), net.weight_updates


@pytest.mark.parametrize("seed", [0, 1])
def test_learning_on_beats_learning_off(seed: int) -> None:
    on, floor_on, updates = fly(PARAMS, period=20, steps=2000, seed=seed)
    off, floor_off, _ = fly(dataclasses.replace(PARAMS, learn_gain=0.0), period=20, steps=2000, seed=seed)
    assert updates > 10
    assert on * 1.5 < off  # eq. 3 learned how u evolves between references
    assert on < 0.7 * floor_on  # and the network predicts, not holds: below the hold coder's floor
    assert off > 0.9 * floor_off  # without learning it is a sample-and-hold (at best the floor)
