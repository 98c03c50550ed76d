"""cloud_service.twin: the twin flies inside the envelope; a silent UAV's twin does what its edge
does by the edge's own rules (edge_agent/agent.py), step by step: hold the last u_hat, then the
failsafe brake after failsafe.silence_s."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloud_service.core import CloudCore
from cloud_service.twin import EdgeModel, VirtualTwin
from common.envelope import Envelope, fly
from common.scenario import Failsafe, load_builtin
from edge_agent.agent import EdgeCore

BASE = load_builtin("flock6")
FLOCK = dataclasses.replace(BASE, failsafe=Failsafe(silence_s=0.3, kv_hold=2.0),
                            lloyd=dataclasses.replace(BASE.lloyd, samples=300, iterations=10))
ENV = Envelope.of(FLOCK)

comp = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=100, deadline=None)
@given(u=st.lists(st.tuples(comp, comp, comp), min_size=3, max_size=3),
       v=st.lists(st.tuples(*[st.floats(-2.0, 2.0)] * 3), min_size=3, max_size=3))
def test_the_twin_flies_inside_the_envelope(u, v):
    p0 = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.02], [2.0, 0.0, 3.0]])
    v0 = np.array(v)
    v0 = v0 * np.minimum(1.0, ENV.v_max / np.maximum(np.linalg.norm(v0, axis=1), 1e-12))[:, None]
    twin = VirtualTwin(p0, ENV, v0)
    u = np.array(u)
    flown = twin.step(u, FLOCK.dt)
    ep, ev, eu = fly(p0, v0, u, FLOCK.dt, ENV)
    np.testing.assert_array_equal(twin.p, ep)
    np.testing.assert_array_equal(twin.v, ev)
    np.testing.assert_array_equal(flown, eu)
    assert np.all(np.linalg.norm(flown, axis=1) <= ENV.u_max * (1 + 1e-12))
    assert np.all(np.linalg.norm(twin.v, axis=1) <= ENV.v_max * (1 + 1e-12))
    assert np.all(twin.p[:, 2] >= ENV.floor)


def test_reanchor_replaces_one_row_and_the_twin_owns_its_arrays():
    p0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    twin = VirtualTwin(p0, ENV)
    assert twin.p is not p0 and np.all(twin.v == 0.0)
    twin.reanchor(1, np.array([5.0, 6.0, 7.0]), np.array([0.1, 0.2, 0.3]))
    np.testing.assert_array_equal(twin.p, [[0.0, 0.0, 1.0], [5.0, 6.0, 7.0]])
    np.testing.assert_array_equal(twin.v, [[0.0, 0.0, 0.0], [0.1, 0.2, 0.3]])
    assert p0[1, 0] == 1.0


def test_edge_model_hold_then_brake_hand_computed():
    model = EdgeModel(3, failsafe_steps=4, kv_hold=2.0)
    u = np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [3.0, 3.0, 3.0]])
    v = np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5]])
    assert model.apply(10, u, v) is u  # nobody silent: the cloud's u as is
    model.heard(1, np.array([0.1, 0.2, 0.3]), last_ref_step=6)
    model.lost(1)
    np.testing.assert_array_equal(model.apply(10, u, v)[1], [0.1, 0.2, 0.3])  # 4 steps without a reference
    np.testing.assert_array_equal(model.apply(11, u, v)[1], [0.0, -1.0, 0.0])  # 5 > 4: the brake, -kv_hold v
    out = model.apply(11, u, v)
    np.testing.assert_array_equal(out[[0, 2]], u[[0, 2]])  # the others fly the cloud's u
    assert u[1, 0] == 2.0  # the input is not modified
    model.heard(1, np.array([0.0, 0.0, 0.0]), last_ref_step=11)
    assert model.apply(12, u, v) is u  # heard again: tracking


@pytest.mark.parametrize("silence_s", [0.004, 0.015, 0.025, 0.3, 2.0])
def test_the_cloud_counts_the_failsafe_delay_as_the_edge_does(silence_s):
    sc = dataclasses.replace(FLOCK, failsafe=Failsafe(silence_s=silence_s, kv_hold=2.0))
    edge = EdgeCore(sc, 1, sc.start_positions()[0])
    assert CloudCore(sc).edges.failsafe_steps == edge.failsafe_after


def _reference(k: int) -> np.ndarray:
    return np.array([0.8 * np.sin(k / 15.0), 0.5, 0.1 * np.cos(k / 7.0)])


@pytest.mark.parametrize("resync", [True, False], ids=["resync", "open_loop"])
def test_a_silent_uavs_twin_follows_its_edge_step_by_step(resync):
    """The edge hears references for 60 steps, then nothing; the cloud hears its telemetry, then
    loses it. With ``resync`` the twin is given the edge's state before every silent step (so the
    step's law is compared alone); without, the twin flies open loop from the last sync."""
    sc = FLOCK
    p0 = np.array([0.0, 0.0, 4.0])
    edge = EdgeCore(sc, 1, p0)
    twin = VirtualTwin(p0[None], ENV)
    model = EdgeModel(1, edge.failsafe_after, sc.failsafe.kv_hold)
    heard_steps = 60
    for k in range(heard_steps):
        es = edge.step(_reference(k))
        assert es.mode == "track"
        model.heard(0, es.u_hat, last_ref_step=k)
        twin.reanchor(0, edge.p, edge.v)
    last_u_hat = es.u_hat.copy()
    cloud_u = np.array([[3.0, -3.0, 3.0]])  # what the cloud computes and sends, which never arrives
    modes = []
    for k in range(heard_steps, heard_steps + edge.failsafe_after + 150):
        if resync:
            twin.reanchor(0, edge.p, edge.v)
        model.lost(0)
        v_before = twin.v.copy()
        command = model.apply(k, cloud_u, twin.v)
        flown = twin.step(command, sc.dt)
        es = edge.step(None)
        modes.append(es.mode)
        brake = -sc.failsafe.kv_hold * v_before[0]
        if es.mode == "failsafe":
            np.testing.assert_array_equal(command[0], brake)
            if resync:  # the same state and the same brake: the same bits
                assert flown[0].tobytes() == es.u_applied.tobytes()
                assert twin.p[0].tobytes() == edge.p.tobytes() and twin.v[0].tobytes() == edge.v.tobytes()
        else:
            np.testing.assert_array_equal(command[0], last_u_hat)  # hold: the last u_hat it reported
    first_brake = modes.index("failsafe")
    assert first_brake == edge.failsafe_after  # silent for failsafe_after + 1 steps
    assert set(modes[:first_brake]) <= {"track", "hold"} and set(modes[first_brake:]) == {"failsafe"}
    # both brake to a hover
    assert np.linalg.norm(edge.v) < 0.1 and np.linalg.norm(twin.v[0]) < 0.1
    if not resync:
        # open loop the twin ends within 1 cm of its edge (measured 0.1 mm: the SNN's output drifts a
        # little in hold); had it flown the cloud's u for the 30 silent steps it would be 0.2 m off
        assert np.linalg.norm(twin.p[0] - edge.p) < 0.01


def test_the_core_flies_a_silent_uav_on_its_last_u_hat_then_brakes():
    sc = FLOCK
    core = CloudCore(sc)
    assert core.takeoff.done  # flock6's pads are >= r_s apart and above the climb height
    seq = core.take_ref_seq(0, step=5)
    u_hat = np.array([0.3, -0.2, 0.1])
    core.heard(0, u_hat, seq, step=9)  # its telemetry acknowledged the reference for step 5
    assert core.edges.last_ref_step[0] == 5
    core.lost(0)
    fs = core.edges.failsafe_steps
    for k in range(10, 5 + fs + 40):
        v = core.twin.v[0].copy()
        core.step(k)
        if k - 5 <= fs:
            np.testing.assert_array_equal(core.twin.v[0], v + sc.dt * u_hat)
        else:
            np.testing.assert_array_equal(core.twin.v[0], v + sc.dt * (-sc.failsafe.kv_hold * v))
    core.heard(0, u_hat, 999, step=200)  # an unknown reference: counted from the telemetry's step
    assert core.edges.last_ref_step[0] == 200 and not core.edges.silent[0]
