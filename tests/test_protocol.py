"""Wire protocol: keys, exact round trips, and hostile payloads rejected with a named field."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import protocol as P
from common.protocol import (
    Ack,
    DecodeStats,
    ProtocolError,
    Reference,
    StateBatch,
    Tick,
    decode_ack,
    decode_any,
    decode_reference,
    decode_state,
    decode_tick,
)
from tests.helpers import msgpack_values

DECODERS = (decode_reference, decode_state, decode_tick, P.decode_ticks, P.decode_tick_bundle, decode_ack, decode_any)
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --------------------------------------------------------------------------- keys


def test_keys() -> None:
    assert P.ref_key("default", 3) == "neurotwin/default/uav/3/ref"
    assert P.state_key("f-1", 12) == "neurotwin/f-1/uav/12/state"
    assert P.uav_alive_key("f", 1) == "neurotwin/f/uav/1/alive"
    assert P.cloud_alive_key("f") == "neurotwin/f/cloud/alive"
    assert P.scenario_key("f") == "neurotwin/f/scenario"
    assert P.sim_key("f", "tick") == P.tick_key("f") == "neurotwin/f/sim/tick"
    assert P.ack_key("f", "edge-3") == "neurotwin/f/sim/ack/edge-3"
    assert P.sim_key("f") == "neurotwin/f/sim/**"
    assert P.chaos_key("f", "cmd") == "neurotwin/f/chaos/cmd"
    assert P.states_wildcard("f") == "neurotwin/f/uav/*/state"
    assert P.refs_wildcard("f") == "neurotwin/f/uav/*/ref"
    assert P.uav_alive_wildcard("f") == "neurotwin/f/uav/*/alive"


@pytest.mark.parametrize("fleet", ["", "a/b", "a b", "*", "é", "x" * 65, None, 3])
def test_bad_fleet_names(fleet: object) -> None:
    with pytest.raises(ProtocolError, match="fleet"):
        P.ref_key(fleet, 1)  # type: ignore[arg-type]


@pytest.mark.parametrize("uav", [0, -1, True, 1.0, "1", P.MAX_UAV + 1])
def test_bad_uav_in_key(uav: object) -> None:
    with pytest.raises(ProtocolError, match="uav"):
        P.state_key("f", uav)  # type: ignore[arg-type]


def test_bad_sim_parts() -> None:
    for part in ("a/b", "", "$*", "a b"):
        with pytest.raises(ProtocolError, match="sim"):
            P.sim_key("f", part)


@pytest.mark.parametrize(
    "key, uav",
    [
        ("neurotwin/f/uav/3/ref", 3),
        ("neurotwin/f/uav/12/state", 12),
        ("neurotwin/f/uav/1/alive", 1),
        ("neurotwin/f/uav/0/ref", None),
        ("neurotwin/f/uav/03/ref", None),
        ("neurotwin/f/uav/x/ref", None),
        ("neurotwin/f/uav/3", None),
        ("other/f/uav/3/ref", None),
        ("neurotwin/f/cloud/alive", None),
        ("neurotwin/f/uav/-3/ref", None),
        ("neurotwin/f/uav/٣/ref", None),
        ("", None),
    ],
)
def test_uav_id_from_key(key: str, uav: int | None) -> None:
    assert P.uav_id_from_key(key) == uav


@given(st.text(max_size=40))
def test_uav_id_from_key_never_raises(key: str) -> None:
    P.uav_id_from_key(key)


def test_key_intersects() -> None:
    ki = P.key_intersects
    assert ki("a/*/c", "a/b/c") and not ki("a/*/c", "a/b/d/c")
    assert ki("a/**", "a") and ki("a/**", "a/b/c") and ki("**", "x/y")
    assert ki("a/**/c", "a/c") and ki("a/**/c", "a/b/d/c") and not ki("a/**/c", "a/b/d")
    assert ki("a/*/c", "a/**") and not ki("a/b", "a/c")


# --------------------------------------------------------------------------- strategies

floats = st.floats(min_value=-P.MAX_ABS, max_value=P.MAX_ABS, allow_nan=False, allow_infinity=False)
ids = st.integers(1, P.MAX_UAV)
counters = st.integers(0, P.MAX_INT)


def vec(n: int):
    return st.lists(floats, min_size=n, max_size=n)


references = st.builds(
    Reference,
    uav=ids,
    step=counters,
    seq=counters,
    u=vec(3),
    sender=st.text(min_size=1, max_size=P.MAX_STR),
    twin=st.none() | vec(6),
    mac=st.none() | st.binary(min_size=1, max_size=P.MAX_MAC),
)


@st.composite
def state_batches(draw):
    n = draw(st.integers(1, 12))
    return StateBatch(
        uav=draw(ids),
        seq=draw(counters),
        step0=draw(counters),
        n=n,
        p=np.array(draw(vec(3 * (n + 1)))).reshape(n + 1, 3),
        v=np.array(draw(vec(3 * (n + 1)))).reshape(n + 1, 3),
        u_hat=np.array(draw(vec(3 * n))).reshape(n, 3),
        spikes=draw(st.lists(st.integers(0, 2**31 - 1), min_size=n, max_size=n)),
        weight_updates=draw(counters),
        mode=draw(st.sampled_from(P.MODES)),
        ref_seq=draw(st.integers(-1, P.MAX_INT)),
        rejected=draw(counters),
    )


needs = st.dictionaries(ids, st.integers(-1, P.MAX_INT), max_size=20)
ticks = st.builds(
    Tick, seq=counters, step0=counters, n=st.integers(0, 100), need_refs=needs, need_states=needs, stop=st.booleans()
)
acks = st.builds(Ack, name=st.text(min_size=1, max_size=P.MAX_STR), tick_seq=counters)


def bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


# --------------------------------------------------------------------------- round trips


@FAST
@given(references)
def test_reference_round_trip(ref: Reference) -> None:
    out = decode_reference(ref.encode(), uav=ref.uav)
    assert out == ref and decode_any(ref.encode()) == ref
    assert bits(out.u) == bits(ref.u) and (ref.twin is None) == (out.twin is None)
    if ref.twin is not None:
        assert bits(out.twin) == bits(ref.twin)
    assert (out.uav, out.step, out.seq, out.sender, out.mac) == (ref.uav, ref.step, ref.seq, ref.sender, ref.mac)


@FAST
@given(state_batches())
def test_state_round_trip(s: StateBatch) -> None:
    out = decode_state(s.encode(), uav=s.uav)
    assert out == s and decode_any(s.encode()) == s
    for f in ("p", "v", "u_hat", "spikes"):
        assert bits(getattr(out, f)) == bits(getattr(s, f)), f
        assert getattr(out, f).shape == getattr(s, f).shape
    for f in ("uav", "seq", "step0", "n", "weight_updates", "mode", "ref_seq", "rejected"):
        assert getattr(out, f) == getattr(s, f), f


@FAST
@given(ticks)
def test_tick_round_trip(t: Tick) -> None:
    out = decode_tick(t.encode())
    assert out == t and dict(out.need_refs) == dict(t.need_refs) and out.stop is t.stop


@FAST
@given(acks)
def test_ack_round_trip(a: Ack) -> None:
    assert decode_ack(a.encode()) == a


@FAST
@given(st.integers(0, 1000), st.integers(1, P.MAX_TICKS_PER_BUNDLE), st.booleans())
def test_tick_bundle_round_trip(seq0: int, count: int, ends_with_stop: bool) -> None:
    ticks = tuple(Tick(seq=seq0 + i, step0=5 * (seq0 + i), n=5, need_states={1: seq0 + i - 1},
                       active=(1, 2), stop=ends_with_stop and i == count - 1) for i in range(count))
    payload = P.TickBundle(ticks).encode()
    assert P.decode_ticks(payload) == ticks and decode_any(payload) == P.TickBundle(ticks)
    assert P.decode_ticks(ticks[0].encode()) == (ticks[0],)  # a single tick is a bundle of one


def test_bad_tick_bundles_are_rejected() -> None:
    t = [Tick(seq=i, step0=i, n=1) for i in range(3)]
    for bad in ((), (t[0], t[2]), (Tick(seq=0, step0=0, n=0, stop=True), t[1]),
                tuple(Tick(seq=i, step0=i) for i in range(P.MAX_TICKS_PER_BUNDLE + 1))):
        with pytest.raises(ProtocolError):
            P.TickBundle(bad)
    good = msgpack.unpackb(P.TickBundle(tuple(t)).encode(), strict_map_key=False)
    for ticks_field in ([], "x", [1, 2], [{**good["ticks"][0], "seq": -1}], [good["ticks"][0], good["ticks"][0]]):
        with pytest.raises(ProtocolError):
            P.decode_ticks(msgpack.packb({**good, "ticks": ticks_field}, use_bin_type=True))


def test_negative_zero_and_extremes_are_bit_exact() -> None:
    u = np.array([-0.0, 5e-324, P.MAX_ABS])
    out = decode_reference(Reference(1, 0, 0, u).encode())
    assert bits(out.u) == bits(u) and math.copysign(1, out.u[0]) == -1


def test_messages_are_immutable_and_own_their_arrays() -> None:
    u = np.array([1.0, 2.0, 3.0])
    ref = Reference(1, 0, 0, u)
    u[0] = 99.0
    assert ref.u[0] == 1.0
    with pytest.raises(ValueError):
        ref.u[0] = 5.0
    with pytest.raises(AttributeError):
        ref.seq = 3  # type: ignore[misc]


def test_mac_hook() -> None:
    ref = Reference(1, 2, 3, [0.0, 0.0, 1.0])
    assert "mac" not in msgpack.unpackb(ref.encode())
    signed = Reference(1, 2, 3, [0.0, 0.0, 1.0], mac=b"\x01" * 32)
    assert signed.unsigned_bytes() == ref.encode()
    assert decode_reference(signed.encode()).mac == b"\x01" * 32


def test_sizes() -> None:
    ref = Reference(uav=3, step=1000, seq=999, u=[0.1, 0.2, 0.3])
    n = 5
    batch = StateBatch(
        uav=3,
        seq=200,
        step0=1000,
        n=n,
        p=np.zeros((n + 1, 3)),
        v=np.zeros((n + 1, 3)),
        u_hat=np.zeros((n, 3)),
        spikes=[3] * n,
        weight_updates=10,
        mode="track",
        ref_seq=999,
    )
    # arrays as bin: 24 B of u; 2*18*8 + 15*8 + 5*4 = 428 B of arrays in the batch
    assert len(ref.encode()) < 80
    assert 428 < len(batch.encode()) < 540


# --------------------------------------------------------------------------- hostile input


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_only_raise_protocol_error(data: bytes) -> None:
    for dec in DECODERS:
        with contextlib.suppress(ProtocolError):
            dec(data)


@settings(max_examples=300, deadline=None)
@given(msgpack_values)
def test_arbitrary_msgpack_objects_only_raise_protocol_error(obj: object) -> None:
    data = msgpack.packb(obj, use_bin_type=True)
    for dec in DECODERS:
        with contextlib.suppress(ProtocolError):
            dec(data)


def _valid_maps() -> dict[str, dict]:
    n = 2
    return {
        "ref": msgpack.unpackb(Reference(2, 5, 1, [0.0, 1.0, 2.0], twin=np.zeros(6), mac=b"m").encode()),
        "state": msgpack.unpackb(
            StateBatch(2, 0, 5, n, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((n, 3)), [1, 2]).encode()
        ),
        "tick": msgpack.unpackb(Tick(1, 5, 1, {2: 1}, {2: 0}).encode(), strict_map_key=False),
        "ack": msgpack.unpackb(Ack("edge-2", 1).encode()),
    }


DECODER_BY_KIND = {"ref": decode_reference, "state": decode_state, "tick": decode_tick, "ack": decode_ack}


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(DECODER_BY_KIND)), st.data())
def test_corrupting_one_field_is_rejected_or_valid(kind: str, data: st.DataObject) -> None:
    """Replacing any field of a valid map by an arbitrary value raises only ProtocolError."""
    m = _valid_maps()[kind]
    field = data.draw(st.sampled_from(sorted(m, key=str)))
    m[field] = data.draw(msgpack_values)
    try:
        DECODER_BY_KIND[kind](msgpack.packb(m, use_bin_type=True))
    except ProtocolError as e:
        assert e.field  # always names something


def _ref_map(**changes) -> bytes:
    m = _valid_maps()["ref"]
    m.update(changes)
    return msgpack.packb(m, use_bin_type=True)


def _state_map(**changes) -> bytes:
    m = _valid_maps()["state"]
    m.update(changes)
    return msgpack.packb(m, use_bin_type=True)


def f8(*xs: float) -> bytes:
    return np.array(xs, dtype="<f8").tobytes()


@pytest.mark.parametrize(
    "payload, field",
    [
        (_ref_map(u=f8(math.nan, 0, 0)), "u"),
        (_ref_map(u=f8(math.inf, 0, 0)), "u"),
        (_ref_map(u=f8(0, -math.inf, 0)), "u"),
        (_ref_map(u=f8(1e6 + 1, 0, 0)), "u"),
        (_ref_map(u=f8(0, 0)), "u"),
        (_ref_map(u=[0.0, 0.0, 0.0]), "u"),  # a list, not bin
        (_ref_map(twin=f8(*[0.0] * 5)), "twin"),
        (_ref_map(twin=f8(*[0.0] * 5, math.nan)), "twin"),
        (_ref_map(uav=0), "uav"),
        (_ref_map(uav=-1), "uav"),
        (_ref_map(uav=True), "uav"),
        (_ref_map(uav=2.0), "uav"),
        (_ref_map(seq=-1), "seq"),
        (_ref_map(step=-5), "step"),
        (_ref_map(step=2**64 - 1), "step"),
        (_ref_map(sender=""), "sender"),
        (_ref_map(sender=b"cloud"), "sender"),
        (_ref_map(mac=""), "mac"),
        (_ref_map(extra=1), "extra"),
        (_ref_map(v=2), "v"),
        (_ref_map(v="1"), "v"),
        (_ref_map(k="state"), "k"),
        (msgpack.packb({"v": 1, "k": "ref", "uav": 1}), "step"),
        (msgpack.packb([1, "ref"]), "payload"),
        (b"\x81", "payload"),  # truncated
        (b"", "payload"),
        (b"\xc1", "payload"),  # reserved byte
        (_ref_map() + b"\x00", "payload"),  # trailing data
        (b"\x00" * (P.MAX_PAYLOAD_BYTES + 1), "payload"),
        (_state_map(n=0), "n"),
        (_state_map(n=3), "spikes"),  # arrays sized for n=2
        (_state_map(p=f8(*[0.0] * 6)), "p"),
        (_state_map(vel=f8(*[0.0] * 8, math.nan)), "v"),
        (_state_map(u_hat=f8(*[0.0] * 5, 1e300)), "u_hat"),
        (_state_map(spikes=np.array([1, -1], "<i4").tobytes()), "spikes"),
        (_state_map(spikes=b"\x00" * 7), "spikes"),
        (_state_map(mode="crash"), "mode"),
        (_state_map(ref_seq=-2), "ref_seq"),
        (_state_map(rejected=-1), "rejected"),
        (_state_map(weight_updates=1.5), "weight_updates"),
    ],
)
def test_hostile_values_name_the_field(payload: bytes, field: str) -> None:
    kind = (
        "state"
        if field in ("n", "p", "v", "u_hat", "spikes", "mode", "ref_seq", "rejected", "weight_updates")
        else "ref"
    )
    decoder = decode_state if kind == "state" else decode_reference
    with pytest.raises(ProtocolError) as e:
        decoder(payload)
    assert e.value.field == field, str(e.value)
    assert str(e.value).startswith(field + ":")


def test_wrong_uav_for_key() -> None:
    data = Reference(3, 0, 0, [0, 0, 0]).encode()
    with pytest.raises(ProtocolError, match="uav: expected UAV 4"):
        decode_reference(data, uav=4)


def test_hostile_ticks() -> None:
    good = msgpack.unpackb(Tick(1, 5, 1, {2: 1}, {}).encode(), strict_map_key=False)
    for change, field in [
        ({"need_refs": {0: 1}}, "need_refs.key"),
        ({"need_refs": {2: -2}}, "need_refs[2]"),
        ({"need_states": [1, 2]}, "need_states"),
        ({"stop": 1}, "stop"),
        ({"n": -1}, "n"),
        ({"need_refs": {"2": 1}}, "need_refs.key"),
    ]:
        m = dict(good, **change)
        with pytest.raises(ProtocolError) as e:
            decode_tick(msgpack.packb(m))
        assert e.value.field == field


def test_constructors_validate_too() -> None:
    with pytest.raises(ProtocolError, match="u:"):
        Reference(1, 0, 0, [0.0, 1.0])
    with pytest.raises(ProtocolError, match="p:"):
        StateBatch(1, 0, 0, 2, np.zeros((2, 3)), np.zeros((3, 3)), np.zeros((2, 3)), [0, 0])
    with pytest.raises(ProtocolError, match="spikes:"):
        StateBatch(1, 0, 0, 1, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((1, 3)), [0.5])
    with pytest.raises(ProtocolError, match="mode:"):
        StateBatch(1, 0, 0, 1, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((1, 3)), [0], mode="x")
    assert Reference(np.int64(2), np.int32(1), 0, (0, 0, 0)).uav == 2


def test_decode_stats_counts_by_field() -> None:
    stats = DecodeStats()
    good = Reference(1, 0, 0, [0, 0, 0]).encode()
    assert stats.decode(decode_reference, good) is not None
    assert stats.decode(decode_reference, good, uav=2) is None
    assert stats.decode(decode_reference, b"junk") is None
    assert stats.decode(decode_reference, _ref_map(u=f8(math.nan, 0, 0))) is None
    assert stats.accepted == 1 and stats.rejected_total == 3
    assert stats.rejected == {"uav": 1, "payload": 1, "u": 1}
    assert stats.as_dict()["rejected_by_field"]["u"] == 1
    assert stats.last_error is not None and stats.last_error.field == "u"
