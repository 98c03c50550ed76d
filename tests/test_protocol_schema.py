"""Decoding through the typed msgpack schemas: what the schema refuses is a `ProtocolError` naming
the field (nested fields by their path), the framing checks come first, and a map must carry its
version and kind."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common import protocol as P
from common.protocol import ProtocolError, Reference, Tick, TickBundle


def _pack(m: object) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def _raises(field: str, decoder, payload: object) -> ProtocolError:
    with pytest.raises(ProtocolError) as e:
        decoder(payload)
    assert e.value.field == field, str(e.value)
    assert str(e.value).startswith(f"{field}: ")
    return e.value


REF = msgpack.unpackb(Reference(2, 5, 1, [0.0, 1.0, 2.0]).encode())
BUNDLE = msgpack.unpackb(TickBundle((Tick(0, 0, need_refs={2: 1}), Tick(1, 1))).encode(), strict_map_key=False)


@pytest.mark.parametrize("drop", ["v", "k", "uav", "step", "seq", "u", "sender"])
def test_every_required_field_is_required(drop: str) -> None:
    err = _raises(drop, P.decode_reference, _pack({f: x for f, x in REF.items() if f != drop}))
    assert err.reason == "missing field"


@pytest.mark.parametrize("decoder, valid", [(P.decode_reference, _pack(REF)), (P.decode_any, _pack(REF)),
                                            (P.decode_ticks, _pack(BUNDLE))])
def test_framing_errors_name_the_payload(decoder, valid: bytes) -> None:
    decoder(valid)
    for payload in (b"", b"\x81", b"\xc1", valid + b"\x00", valid[:-1], _pack([1, 2]), _pack({1: 2}), _pack("ref"),
                    "text", None, b"\x00" * (P.MAX_PAYLOAD_BYTES + 1)):
        _raises("payload", decoder, payload)


def test_byte_buffers_decode_like_bytes() -> None:
    payload = Reference(2, 5, 1, [0.0, 1.0, 2.0]).encode()
    for buf in (bytearray(payload), memoryview(payload)):
        assert P.decode_reference(buf) == P.decode_reference(payload)


def test_wrong_versions_and_kinds() -> None:
    for v in (2, 0, "1", True, None, 1.0):
        _raises("v", P.decode_reference, _pack({**REF, "v": v}))
        _raises("v", P.decode_any, _pack({**REF, "v": v}))
    for k in ("state", "tick", "ticks", "Ref", 1, None):
        _raises("k", P.decode_reference, _pack({**REF, "k": k}))
    _raises("k", P.decode_any, _pack({**REF, "k": "nope"}))
    _raises("k", P.decode_ticks, _pack({**REF}))  # neither a tick nor a bundle
    assert P.peek_kind(_pack({**REF, "k": "nope"})) is None and P.peek_kind(_pack(REF)) == "ref"


def test_unknown_fields_are_named() -> None:
    _raises("extra", P.decode_reference, _pack({**REF, "extra": 1}))
    _raises("payload", P.decode_reference, _pack({**REF, 7: 1}))  # a map key that is not a field name
    long = "x" * 100
    assert len(_raises(long[: P.MAX_STR], P.decode_reference, _pack({**REF, long: 1})).field) == P.MAX_STR


def test_nested_tick_errors_name_their_path() -> None:
    ticks = BUNDLE["ticks"]
    _raises("ticks[1].seq", P.decode_ticks, _pack({**BUNDLE, "ticks": [ticks[0], {**ticks[1], "seq": -1}]}))
    _raises("ticks[0].k", P.decode_ticks, _pack({**BUNDLE, "ticks": [{**ticks[0], "k": "ack"}]}))
    _raises("ticks[0].stop", P.decode_ticks,
            _pack({**BUNDLE, "ticks": [{f: x for f, x in ticks[0].items() if f != "stop"}]}))
    _raises("ticks[0].need_refs.key", P.decode_ticks,
            _pack({**BUNDLE, "ticks": [{**ticks[0], "need_refs": {"2": 1}}]}))
    _raises("ticks[0].active[0]", P.decode_ticks, _pack({**BUNDLE, "ticks": [{**ticks[0], "active": [0]}]}))
    _raises("ticks", P.decode_ticks, _pack({**BUNDLE, "ticks": [ticks[0]] * (P.MAX_TICKS_PER_BUNDLE + 1)}))
    _raises("ticks", P.decode_ticks, _pack({**BUNDLE, "ticks": [ticks[1], ticks[0]]}))  # not consecutive


def test_strings_and_bins_are_bounded() -> None:
    _raises("sender", P.decode_reference, _pack({**REF, "sender": "x" * (P.MAX_STR + 1)}))
    assert P.decode_reference(_pack({**REF, "sender": "☃" * P.MAX_STR})).sender == "☃" * P.MAX_STR  # characters
    _raises("mac", P.decode_reference, _pack({**REF, "mac": b"\x00" * (P.MAX_MAC + 1)}))
    _raises("mac", P.decode_reference, _pack({**REF, "mac": b""}))
    assert P.decode_reference(_pack({**REF, "mac": None, "twin": None})) == Reference(2, 5, 1, [0.0, 1.0, 2.0])
    err = _raises("u", P.decode_reference, _pack({**REF, "u": "abc"}))
    assert "msgpack bin" in err.reason


def test_ints_are_exact_and_bounded() -> None:
    for bad in (P.MAX_INT + 1, 2**64 - 1, -1, 1.0, True, "1", None):
        _raises("step", P.decode_reference, _pack({**REF, "step": bad}))
    assert P.decode_reference(_pack({**REF, "step": P.MAX_INT})).step == P.MAX_INT
    assert type(P.decode_reference(_pack({**REF, "step": np.uint64(7).item()})).step) is int


def test_deeply_nested_values_are_refused_not_raised() -> None:
    deep = b"\x91" * 200_000 + b"\x01"  # an array in an array in ... (more levels than the stack allows)
    for payload in (deep, b"\x82\xa1v" + deep + b"\xa1k\xa3ref", b"\x82\xa1v\x01\xa1k" + deep):
        for decoder in (P.decode_any, P.decode_reference, P.decode_ticks, P.decode_ack, P._load):
            with pytest.raises(ProtocolError):
                decoder(payload)
        assert P.peek_kind(payload) is None
