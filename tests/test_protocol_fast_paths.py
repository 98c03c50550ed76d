"""The fast paths of the wire protocol's validation (common/protocol.py, common/harness.py) against
what they short-cut: hostile values still rejected with the same field and message, numpy and bool
values where an int is required, arrays copied unless they view immutable payload bytes, and the
wire format unchanged (encodings compared with maps packed here by hand)."""

from __future__ import annotations

import math
from types import MappingProxyType

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import auth
from common import harness as H
from common import protocol as P
from common.protocol import MAX_ABS, ProtocolError, Reference, StateBatch, Tick, TickBundle

HOSTILE = [math.nan, -math.nan, math.inf, -math.inf, 1e300, -1e300, np.nextafter(MAX_ABS, math.inf), -2e6]


def _batch(n: object = 1, **changes) -> StateBatch:
    k = int(n) if isinstance(n, int | np.integer) else 1  # array sizes (n itself may be hostile)
    fields = dict(uav=3, seq=7, step0=10, n=n, p=np.zeros((k + 1, 3)), v=np.ones((k + 1, 3)),
                  u_hat=np.full((k, 3), 0.5), spikes=np.arange(k), weight_updates=2, mode="hold", ref_seq=6,
                  rejected=1)
    return StateBatch(**{**fields, **changes})


def _state_payload(**changes) -> bytes:
    m = msgpack.unpackb(_batch(2).encode())
    m.update(changes)
    return msgpack.packb(m, use_bin_type=True)


def _raises(field: str, call, *args, match: str | None = None, **kwargs) -> ProtocolError:
    with pytest.raises(ProtocolError) as e:
        call(*args, **kwargs)
    assert e.value.field == field, str(e.value)
    if match is not None:
        assert match in e.value.reason, e.value.reason
    return e.value


# --------------------------------------------------------------------------- floats


@pytest.mark.parametrize("bad", HOSTILE)
@pytest.mark.parametrize("wire, field, count", [("p", "p", 9), ("vel", "v", 9), ("u_hat", "u_hat", 6)])
def test_decoded_state_rejects_hostile_floats(bad: float, wire: str, field: str, count: int) -> None:
    for i in (0, count - 1):  # first and last entry (the fast sum and the exact test differ by position)
        a = np.zeros(count)
        a[i] = bad
        err = _raises(field, P.decode_state, _state_payload(**{wire: a.tobytes()}))
        assert err.reason in ("non-finite value (NaN or inf)", f"|value| exceeds {MAX_ABS:g}")


@pytest.mark.parametrize("bad", HOSTILE)
def test_constructors_reject_hostile_floats(bad: float) -> None:
    for field, shape in (("p", (2, 3)), ("v", (2, 3)), ("u_hat", (1, 3))):
        a = np.zeros(shape)
        a.flat[-1] = bad
        _raises(field, _batch, **{field: a})
    _raises("u", Reference, 1, 0, 0, np.array([0.0, bad, 0.0]))
    _raises("twin", Reference, 1, 0, 0, np.zeros(3), twin=np.array([0.0] * 5 + [bad]))
    m = msgpack.unpackb(Reference(1, 0, 0, [0, 0, 0], twin=np.zeros(6)).encode())
    _raises("u", P.decode_reference, msgpack.packb({**m, "u": np.array([bad, 0, 0]).tobytes()}))
    _raises("twin", P.decode_reference, msgpack.packb({**m, "twin": np.array([0] * 5 + [bad], "<f8").tobytes()}))


def test_large_finite_values_within_the_bound_are_accepted() -> None:
    """Values whose sum(|x|) exceeds the fast test's bound take the exact test, which accepts them."""
    big = np.array([[MAX_ABS, -MAX_ABS, MAX_ABS], [-MAX_ABS, 5e-324, -0.0]])
    b = _batch(p=big)
    assert np.array_equal(b.p, big)
    out = P.decode_state(b.encode())
    assert out.p.tobytes() == big.tobytes() and out == b
    ref = Reference(1, 0, 0, [MAX_ABS, MAX_ABS, -MAX_ABS], twin=np.full(6, MAX_ABS))
    assert P.decode_reference(ref.encode()) == ref


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=6, max_size=6))
def test_float_checks_agree_with_numpy(values: list[float]) -> None:
    a = np.array(values).reshape(2, 3)
    ok = bool(np.isfinite(a).all() and (np.abs(a) <= MAX_ABS).all())
    payload = _state_payload(p=np.concatenate([a.ravel(), np.zeros(3)]).tobytes())
    for build in (lambda: _batch(p=a), lambda: Reference(1, 0, 0, [0, 0, 0], twin=a.ravel()),
                  lambda: P.decode_state(_state_payload(p=np.concatenate([a.ravel(), np.zeros(3)]).tobytes()))):
        if ok:
            build()
        else:
            with pytest.raises(ProtocolError):
                build()
    if not ok:
        _raises("p", P.decode_state, payload)


# --------------------------------------------------------------------------- binary sizes and int arrays


@pytest.mark.parametrize("wire, field, size", [("p", "p", 72), ("vel", "v", 72), ("u_hat", "u_hat", 48),
                                               ("spikes", "spikes", 8)])
def test_binary_fields_of_the_wrong_size_are_rejected(wire: str, field: str, size: int) -> None:
    for n in (0, size - 1, size + 1, size + 8, size - 8):
        _raises(field, P.decode_state, _state_payload(**{wire: b"\x00" * n}), match=f"(got {n})")
    _raises(field, P.decode_state, _state_payload(**{wire: [0.0] * (size // 8)}), match="msgpack bin")


def test_spikes_ranges_and_dtypes() -> None:
    _raises("spikes", P.decode_state, _state_payload(spikes=np.array([0, -1], "<i4").tobytes()),
            match="entries must be >= 0")
    _raises("spikes", _batch, spikes=np.array([2**31]), match="entries must be in [0, 2**31-1]")
    _raises("spikes", _batch, spikes=np.array([-1]), match="entries must be in [0, 2**31-1]")
    _raises("spikes", _batch, spikes=np.array([0.5]), match="must hold integers")
    _raises("spikes", _batch, spikes=np.array([0, 1]), match="shape must be")
    _raises("spikes", _batch, spikes=b"\x00\x00\x00\x00", match="not bytes/str")
    for ok in ([3], (3,), np.array([3], np.uint8), np.array([3], ">i8"), np.array([3], np.int64)):
        b = _batch(spikes=ok)
        assert b.spikes.dtype == P._I4 and b.spikes.tolist() == [3] and not b.spikes.flags.writeable


@pytest.mark.parametrize("field", ["uav", "seq", "step0", "n", "weight_updates", "ref_seq", "rejected"])
def test_numpy_ints_are_converted_and_bools_rejected(field: str) -> None:
    value = getattr(_batch(), field)
    b = _batch(**{field: np.int64(value)})
    assert type(getattr(b, field)) is int and b == _batch()
    for bad in (True, np.bool_(True), float(value), str(value)):
        _raises(field, _batch, **{field: bad}, match="must be an integer")
    m = msgpack.unpackb(_batch().encode())
    wire = "n" if field == "n" else field
    _raises(field, P.decode_state, msgpack.packb({**m, wire: True}))


# --------------------------------------------------------------------------- ownership of arrays


def test_writable_arrays_are_copied_and_messages_read_only() -> None:
    p, v, u_hat, spikes = np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((1, 3)), np.array([1], "<i4")  # wire dtypes
    b = StateBatch(1, 0, 0, 1, p, v, u_hat, spikes)
    ro = np.zeros(3)
    view = ro.view()
    view.setflags(write=False)  # a read-only view of a writable array: still the caller's to change
    ref = Reference(1, 0, 0, view, twin=np.zeros(6))
    for source in (p, v, u_hat, spikes, ro):
        source[...] = 7
    assert not b.p.any() and not b.v.any() and not b.u_hat.any() and b.spikes.tolist() == [1]
    assert not ref.u.any()
    for a in (b.p, b.v, b.u_hat, b.spikes, ref.u, ref.twin):
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a[0] = 1
    modes = np.array([1], np.uint8)
    log = H.EdgeLog(batch=b, modes=modes)
    modes[0] = 2
    assert log.modes.tolist() == [1] and not log.modes.flags.writeable and log.modes.dtype == np.uint8


def test_telemetry_copies_the_edges_arrays() -> None:
    p, v, u_hat, spikes = np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((3, 3)), np.array([1, 2, 3])
    t = H.telemetry(2, 5, 10, p, v, u_hat, spikes, weight_updates=0, mode="track", ref_seq=-1, rejected=0)
    for source in (p, v, u_hat, spikes):
        source[...] = 9
    assert t.step0 == 12 and t.n == 1 and t.spikes.tolist() == [3]
    assert not t.p.any() and not t.v.any() and not t.u_hat.any()
    as_list = H.telemetry(2, 5, 10, p, v, u_hat, [1, 2, 3], weight_updates=0, mode="track", ref_seq=-1, rejected=0)
    assert as_list.spikes.tolist() == [3]
    _raises("u_hat", H.telemetry, 2, 5, 10, p, v, np.full((3, 3), np.nan), spikes, weight_updates=0, mode="track",
            ref_seq=-1, rejected=0)


def test_decoded_arrays_view_the_payload() -> None:
    payload = _batch(2).encode()
    b = P.decode_state(payload)
    for a in (b.p, b.v, b.u_hat, b.spikes):
        assert P._views_bytes(a) and not a.flags.writeable
        with pytest.raises(ValueError):
            a.setflags(write=True)
    again = StateBatch(b.uav, b.seq, b.step0, b.n, b.p, b.v, b.u_hat, b.spikes)  # kept as they are
    assert again.p is b.p and again.spikes is b.spikes


# --------------------------------------------------------------------------- wire format


def test_encodings_are_the_documented_maps() -> None:
    b = _batch(2, p=np.arange(9.0).reshape(3, 3), spikes=[4, 5])
    expect = {"v": 1, "k": "state", "uav": 3, "seq": 7, "step0": 10, "n": 2,
              "p": np.arange(9.0).astype("<f8").tobytes(), "vel": np.ones(9, "<f8").tobytes(),
              "u_hat": np.full(6, 0.5, "<f8").tobytes(), "spikes": np.array([4, 5], "<i4").tobytes(),
              "weight_updates": 2, "mode": "hold", "ref_seq": 6, "rejected": 1}
    assert b.encode() == msgpack.packb(expect, use_bin_type=True) == P.decode_state(b.encode()).encode()
    t = Tick(seq=3, step0=9, n=2, need_refs={5: 1, 2: 0}, need_states=MappingProxyType({1: -1}), active=[4, 2, 4])
    expect = {"v": 1, "k": "tick", "seq": 3, "step0": 9, "n": 2, "need_refs": {2: 0, 5: 1}, "need_states": {1: -1},
              "stop": False, "active": [2, 4], "cloud_up": True, "cloud_epoch": 0}
    assert t.encode() == msgpack.packb(expect, use_bin_type=True)
    assert list(t.need_refs) == [2, 5] and t.active == (2, 4)
    ref = Reference(2, 5, 1, [0.0, 1.0, 2.0], twin=np.zeros(6), mac=b"m")
    expect = {"v": 1, "k": "ref", "uav": 2, "step": 5, "seq": 1, "u": np.array([0.0, 1.0, 2.0]).tobytes(),
              "sender": "cloud", "twin": np.zeros(6).tobytes(), "mac": b"m"}
    assert ref.encode() == msgpack.packb(expect, use_bin_type=True)


# --------------------------------------------------------------------------- ticks


def test_tick_maps_and_ids_take_numpy_ints_and_reject_bools() -> None:
    t = Tick(seq=1, step0=0, need_refs={np.int64(3): np.int32(2), 1: 0}, active=(np.int64(2), 1))
    assert list(t.need_refs.items()) == [(1, 0), (3, 2)] and all(type(k) is int for k in t.need_refs)
    assert t.active == (1, 2) and all(type(u) is int for u in t.active)
    _raises("need_refs.key", Tick, 1, 0, need_refs={True: 1})
    _raises("need_refs[2]", Tick, 1, 0, need_refs={2: True})
    _raises("need_states[0]", Tick, 1, 0, need_states={0: -2})  # the value is checked first
    _raises("need_states.key", Tick, 1, 0, need_states={0: 1})
    _raises("active", Tick, 1, 0, active=[1, True])
    _raises("active", Tick, 1, 0, active=[2, 0])
    _raises("active", Tick, 1, 0, active={1, 2})
    _raises("stop", Tick, 1, 0, stop=1)
    _raises("cloud_up", Tick, 1, 0, cloud_up=None)
    _raises("cloud_epoch", Tick, 1, 0, cloud_epoch=-1)
    _raises("cloud_epoch", Tick, 1, 0, cloud_epoch=True)
    assert Tick(1, 0, cloud_epoch=np.int64(2)).cloud_epoch == 2
    assert Tick(1, 0, stop=np.bool_(True)).stop is True
    assert Tick(1, 0, active=[3, 1, 3, 2]).active == (1, 2, 3)
    keep = [2, 3]
    t = Tick(1, 0, active=keep)
    keep.append(4)
    assert t.active == (2, 3)


def test_tick_bundle_checks() -> None:
    t = [Tick(seq=i, step0=i) for i in range(4)]
    assert TickBundle(t).ticks == tuple(t)
    _raises("ticks", TickBundle, [t[0], t[2]], match="consecutive")
    _raises("ticks", TickBundle, [Tick(0, 0, stop=True), t[1]], match="stop tick")
    _raises("ticks", TickBundle, [t[0], "tick"], match="must hold")
    _raises("ticks", TickBundle, [], match="must hold")
    _raises("ticks", TickBundle, [t[0], t[2], "tick"], match="must hold")  # the precise checks' order
    last_stop = [t[0], Tick(1, 1, stop=True)]
    assert P.decode_ticks(TickBundle(last_stop).encode()) == tuple(last_stop)


# --------------------------------------------------------------------------- harness and auth


def test_harness_messages_fast_paths() -> None:
    m = H.CloudManifest(tick_seq=1, step0=5, n=2, ref_steps={2: [np.int64(5), 6], 1: (5,)})
    assert m.ref_steps == {2: (5, 6), 1: (5,)} and all(type(s) is int for s in m.ref_steps[2])
    _raises("ref_steps[2]", H.CloudManifest, 1, 5, 2, {2: [5, True]})
    _raises("ref_steps[2]", H.CloudManifest, 1, 5, 2, {2: [5, -1]})
    b = _batch(2)
    _raises("modes", H.EdgeLog, batch=b, modes=np.array([0, len(P.MODES)]))
    _raises("modes", H.EdgeLog, batch=b, modes=np.array([0.0, 1.0]))
    _raises("modes", H.EdgeLog, batch=b, modes=np.array([0]))
    log = H.decode_edge_log(H.EdgeLog(batch=b, modes=[2, 1]).encode())
    assert log.modes.tolist() == [2, 1] and P._views_bytes(log.modes)
    m = msgpack.unpackb(H.EdgeLog(batch=b, modes=[2, 1]).encode())
    _raises("modes", H.decode_edge_log, msgpack.packb({**m, "modes": bytes([0, 3])}))
    _raises("modes", H.decode_edge_log, msgpack.packb({**m, "modes": bytes([0])}))


def test_sign_keeps_the_reference_and_adds_a_valid_mac() -> None:
    key = auth.new_key()
    ref = Reference(2, 5, 1, [0.0, 1.0, 2.0], twin=np.zeros(6))
    signed = auth.sign(ref, key)
    assert ref.mac is None and signed.mac is not None and len(signed.mac) == auth.MAC_BYTES
    assert signed.u is ref.u and signed.unsigned_bytes() == ref.encode()
    assert auth.verify(P.decode_reference(signed.encode()), key)
    assert P.decode_reference(signed.encode()) == signed


# --------------------------------------------------------------------------- outgoing references

KEY = bytes(range(32))


def _slow_ref(uav, step, seq, u, sender, key):
    ref = Reference(uav=uav, step=step, seq=seq, u=u, sender=sender)
    return (auth.sign(ref, key) if key is not None else ref).encode()


def _fast_ref(uav, step, seq, u, sender, key):
    if key is not None:
        return auth.signed_reference(uav, step, seq, u, sender, key)
    return P.encode_reference(uav, step, seq, u, sender)


@settings(max_examples=200, deadline=None)
@given(uav=st.integers(1, P.MAX_UAV), step=st.integers(0, 2**40), seq=st.integers(0, 2**40),
       u=st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3), sender=st.text(min_size=1, max_size=8),
       signed=st.booleans())
def test_outgoing_references_have_the_bytes_of_the_message_objects(uav, step, seq, u, sender, signed) -> None:
    key = KEY if signed else None
    a = np.array(u)
    assert _fast_ref(uav, step, seq, a, sender, key) == _slow_ref(uav, step, seq, a, sender, key)
    decoded = P.decode_reference(_fast_ref(uav, step, seq, a, sender, key), uav=uav)
    assert decoded.seq == seq and np.array_equal(decoded.u, a)
    assert not signed or auth.verify(decoded, KEY)


@pytest.mark.parametrize("signed", [False, True])
def test_outgoing_references_take_the_checked_way_for_anything_else(signed: bool) -> None:
    key = KEY if signed else None
    ok = np.array([0.1, -0.2, 0.3])
    same = [  # converted by the validated way, to the same bytes
        dict(uav=np.int64(3)), dict(step=np.int32(9)), dict(u=[0.1, -0.2, 0.3]), dict(u=ok.astype(np.float32)),
        dict(u=np.array([7e5, -7e5, 1.0])),  # over the fast bound, within MAX_ABS: checked precisely
    ]
    for change in same:
        args = {**dict(uav=3, step=9, seq=4, u=ok, sender="cloud"), **change}
        assert _fast_ref(key=key, **args) == _slow_ref(key=key, **args), change
    for change, field in ((dict(u=np.array([np.nan, 0, 0])), "u"), (dict(u=np.array([np.inf, 0, 0])), "u"),
                          (dict(u=np.zeros(4)), "u"), (dict(uav=0), "uav"), (dict(uav=True), "uav"),
                          (dict(seq=-1), "seq"), (dict(sender=""), "sender")):
        args = {**dict(uav=3, step=9, seq=4, u=ok, sender="cloud"), **change}
        with pytest.raises(ProtocolError) as fast:
            _fast_ref(key=key, **args)
        with pytest.raises(ProtocolError) as slow:
            _slow_ref(key=key, **args)
        assert fast.value.field == slow.value.field == field and str(fast.value) == str(slow.value)
