"""Property-based tests of the lockstep harness decoders (common/harness.py), as tests/test_protocol.py
does for the wire protocol: round trips, and hostile input (arbitrary bytes, arbitrary msgpack,
one field of a valid message replaced by anything) raises only `ProtocolError`, never anything
else, and whatever decodes is a well-formed message (finite arrays where they are validated,
shapes consistent, counts in range).
"""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import harness as H
from common.protocol import MAX_INT, MAX_UAV, MODES, ProtocolError, StateBatch, key_intersects, ref_key, state_key
from tests.helpers import msgpack_values

DECODERS = [H.decode_manifest, H.decode_cloud_record, H.decode_edge_summary, H.decode_fate, H.decode_edge_log]

small = st.integers(0, 1000)
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@st.composite
def manifests(draw) -> H.CloudManifest:
    ref_steps = draw(st.dictionaries(st.integers(1, MAX_UAV), st.lists(st.integers(0, MAX_INT), max_size=5),
                                     max_size=5))
    return H.CloudManifest(tick_seq=draw(small), step0=draw(small), n=draw(st.integers(0, H.MAX_STEPS_PER_BATCH)),
                           ref_steps=ref_steps)


@st.composite
def cloud_records(draw) -> H.CloudRecord:
    n, u = draw(st.integers(0, 4)), draw(st.integers(1, 4))
    arr = lambda *shape: np.array(draw(st.lists(finite, min_size=int(np.prod(shape)),  # noqa: E731
                                                max_size=int(np.prod(shape))))).reshape(shape)
    return H.CloudRecord(tick_seq=draw(small), step0=draw(small), n=n, uavs=u, u=arr(n, u, 3), targets=arr(n, u, 3),
                         twin_p=arr(n + 1, u, 3), twin_v=arr(n + 1, u, 3),
                         sent=np.array(draw(st.lists(st.booleans(), min_size=n * u, max_size=n * u))).reshape(n, u))


@st.composite
def summaries(draw) -> H.EdgeSummary:
    k = draw(st.integers(0, 6))
    ints = st.lists(st.integers(0, 2**31 - 1), min_size=k, max_size=k)
    return H.EdgeSummary(uav=draw(st.integers(1, MAX_UAV)), neurons=draw(st.integers(1, 10_000)), spikes=draw(small),
                         weight_updates=draw(small), snn_ops=draw(small), ann_ops_per_step=draw(small),
                         rejected=draw(small), raster_steps=np.array(draw(ints), dtype=np.int32),
                         raster_neurons=np.array(draw(ints), dtype=np.int32),
                         stats=draw(st.dictionaries(st.text(max_size=8), small, max_size=4)))


@st.composite
def fates(draw) -> H.FateNote:
    uav, kind = draw(st.integers(1, MAX_UAV)), draw(st.sampled_from(["ref", "state"]))
    fate, step = draw(st.sampled_from(H.FATES)), draw(small)
    release = step + draw(small) if fate == "delayed" else -1
    key = (ref_key if kind == "ref" else state_key)(draw(st.sampled_from(["default", "f-1"])), uav)
    return H.FateNote(key=key, uav=uav, kind=kind, seq=draw(small), step=step, fate=fate, release_step=release)


@st.composite
def edge_logs(draw) -> H.EdgeLog:
    n = draw(st.integers(1, 5))
    arr = lambda *shape: np.array(draw(st.lists(finite, min_size=int(np.prod(shape)),  # noqa: E731
                                                max_size=int(np.prod(shape))))).reshape(shape)
    batch = StateBatch(uav=draw(st.integers(1, MAX_UAV)), seq=draw(small), step0=draw(small), n=n, p=arr(n + 1, 3),
                       v=arr(n + 1, 3), u_hat=arr(n, 3), spikes=np.array(draw(st.lists(small, min_size=n, max_size=n))))
    modes = np.array(draw(st.lists(st.integers(0, len(MODES) - 1), min_size=n, max_size=n)), dtype=np.uint8)
    return H.EdgeLog(batch=batch, modes=modes, tick_seq=draw(st.integers(-1, 1000)), tele_msgs=draw(small),
                     tele_bytes=draw(small))


def _same(a, b) -> None:
    assert a.encode() == b.encode()


@settings(max_examples=150, deadline=None)
@given(manifests())
def test_manifest_round_trip(m):
    _same(H.decode_manifest(m.encode()), m)


@settings(max_examples=100, deadline=None)
@given(cloud_records())
def test_cloud_record_round_trip(c):
    d = H.decode_cloud_record(c.encode())
    _same(d, c)
    assert d.twin_p.shape == (c.n + 1, c.uavs, 3) and d.sent.dtype == bool


@settings(max_examples=100, deadline=None)
@given(summaries())
def test_edge_summary_round_trip(s):
    d = H.decode_edge_summary(s.encode())
    _same(d, s)
    assert len(d.raster_steps) == len(d.raster_neurons)


@settings(max_examples=150, deadline=None)
@given(fates())
def test_fate_round_trip(f):
    _same(H.decode_fate(f.encode()), f)


@settings(max_examples=100, deadline=None)
@given(edge_logs())
def test_edge_log_round_trip(g):
    d = H.decode_edge_log(g.encode(), uav=g.batch.uav)
    _same(d, g)
    assert np.array_equal(d.modes, g.modes) and d.tick_seq == g.tick_seq and d.tele_bytes == g.tele_bytes


def test_edge_log_rejects_bad_modes_and_another_uavs_batch():
    batch = StateBatch(uav=2, seq=0, step0=0, n=2, p=np.zeros((3, 3)), v=np.zeros((3, 3)), u_hat=np.zeros((2, 3)),
                       spikes=np.zeros(2, np.int64))
    for modes in (np.array([0, len(MODES)]), np.array([0]), np.array([0.0, 1.0])):
        with pytest.raises(ProtocolError, match="modes"):
            H.EdgeLog(batch=batch, modes=modes)
    payload = H.EdgeLog(batch=batch, modes=np.array([0, 2])).encode()
    with pytest.raises(ProtocolError):
        H.decode_edge_log(payload, uav=3)
    assert H.decode_edge_log(payload, uav=2).batch.uav == 2


def test_an_edges_ack_goes_where_the_routers_access_control_lets_it_put():
    from deploy.tools.certs import access_control

    rules = {r["id"]: r for r in access_control([7])["rules"]}
    allowed = rules["edge-7-send"]["key_exprs"]
    assert any(key_intersects(k, H.edge_ack_key("f", 7)) for k in allowed)
    assert not any(key_intersects(k, H.edge_ack_key("f", 8)) for k in allowed)


# --------------------------------------------------------------------------- hostile input


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_only_raise_protocol_error(data: bytes) -> None:
    for dec in DECODERS:
        with contextlib.suppress(ProtocolError):
            dec(data)


@settings(max_examples=300, deadline=None)
@given(msgpack_values)
def test_arbitrary_msgpack_objects_only_raise_protocol_error(obj) -> None:
    data = msgpack.packb(obj, use_bin_type=True)
    for dec in DECODERS:
        with contextlib.suppress(ProtocolError):
            dec(data)


def _valid_maps() -> dict[str, dict]:
    rec = H.CloudRecord(tick_seq=1, step0=2, n=1, uavs=2, u=np.zeros((1, 2, 3)), targets=np.zeros((1, 2, 3)),
                        twin_p=np.zeros((2, 2, 3)), twin_v=np.zeros((2, 2, 3)), sent=np.ones((1, 2), bool))
    summ = H.EdgeSummary(uav=2, neurons=10, spikes=3, weight_updates=1, snn_ops=5, ann_ops_per_step=7, rejected=0,
                         raster_steps=np.array([1, 2], np.int32), raster_neurons=np.array([0, 3], np.int32),
                         stats={"accepted": 4})
    fate = H.FateNote(key=ref_key("default", 2), uav=2, kind="ref", seq=3, step=4, fate="delayed", release_step=6)
    log = H.EdgeLog(batch=StateBatch(uav=2, seq=0, step0=3, n=1, p=np.zeros((2, 3)), v=np.zeros((2, 3)),
                                     u_hat=np.zeros((1, 3)), spikes=np.zeros(1, np.int64)),
                    modes=np.array([1]), tick_seq=4, tele_msgs=2, tele_bytes=400)
    unpack = lambda m: msgpack.unpackb(m.encode(), strict_map_key=False)  # noqa: E731
    return {"manifest": unpack(H.CloudManifest(1, 0, 5, {2: (0, 3)})), "cloud_record": unpack(rec),
            "edge_summary": unpack(summ), "fate": unpack(fate), "edge_log": unpack(log)}


DECODER_BY_KIND = {"manifest": H.decode_manifest, "cloud_record": H.decode_cloud_record,
                   "edge_summary": H.decode_edge_summary, "fate": H.decode_fate, "edge_log": H.decode_edge_log}


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(DECODER_BY_KIND)), st.data())
def test_corrupting_one_field_is_rejected_or_valid(kind: str, data) -> None:
    """Replacing any field of a valid map by an arbitrary value raises only ProtocolError, naming a field."""
    m = _valid_maps()[kind]
    field = data.draw(st.sampled_from(sorted(m, key=str)))
    m[field] = data.draw(msgpack_values)
    try:
        msg = DECODER_BY_KIND[kind](msgpack.packb(m, use_bin_type=True))
    except ProtocolError as e:
        assert e.field
    else:
        DECODER_BY_KIND[kind](msg.encode())  # what decodes re-encodes and decodes again


def test_valid_maps_decode():
    for kind, m in _valid_maps().items():
        DECODER_BY_KIND[kind](msgpack.packb(m, use_bin_type=True))
