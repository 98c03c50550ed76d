"""common.auth: HMAC signing of references, key files, the replay guard; and the edge's `_on_ref` check.

Property-based (hypothesis): a signed reference verifies after an encode/decode round trip; any
change to any signed field, or to the MAC, or another key, fails; `verify` never raises on
arbitrary decoded input; the replay guard accepts each seq at most once and never lets seq or
step go backwards past its window.
"""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import auth
from common import protocol as P
from common.scenario import load_builtin
from common.transport import LocalBus
from edge_agent.service import EdgeService

KEY = bytes(range(32))
finite = st.floats(min_value=-P.MAX_ABS, max_value=P.MAX_ABS, allow_nan=False, allow_infinity=False)


@st.composite
def references(draw) -> P.Reference:
    twin = draw(st.none() | st.lists(finite, min_size=6, max_size=6))
    return P.Reference(
        uav=draw(st.integers(1, P.MAX_UAV)), step=draw(st.integers(0, P.MAX_INT)), seq=draw(st.integers(0, P.MAX_INT)),
        u=np.array(draw(st.lists(finite, min_size=3, max_size=3))), sender=draw(st.text(min_size=1, max_size=8)),
        twin=None if twin is None else np.array(twin))


# --------------------------------------------------------------------------- MAC


@given(references())
@settings(max_examples=200, deadline=None)
def test_signed_reference_verifies_after_round_trip(ref):
    signed = auth.sign(ref, KEY)
    assert len(signed.mac) == auth.MAC_BYTES and ref.mac is None  # the input is left alone
    decoded = P.decode_reference(signed.encode())
    assert auth.verify(decoded, KEY)
    assert decoded.unsigned_bytes() == ref.unsigned_bytes()
    assert not auth.verify(ref, KEY)  # unsigned
    assert not auth.verify(decoded, bytes(32))  # another key


@given(references(), st.sampled_from(["uav", "step", "seq", "u", "sender", "twin"]), st.data())
@settings(max_examples=200, deadline=None)
def test_any_changed_field_fails(ref, name, data):
    signed = auth.sign(ref, KEY)
    fields = {f: getattr(signed, f) for f in ("uav", "step", "seq", "u", "sender", "twin", "mac")}
    if name in ("uav", "step", "seq"):
        lo = 1 if name == "uav" else 0
        hi = P.MAX_UAV if name == "uav" else P.MAX_INT
        new = data.draw(st.integers(lo, hi).filter(lambda x: x != fields[name]))
    elif name == "u":
        new = fields["u"].copy()
        new[data.draw(st.integers(0, 2))] = data.draw(finite.filter(lambda x: x not in fields["u"]))
    elif name == "sender":
        new = data.draw(st.text(min_size=1, max_size=8).filter(lambda s: s != fields["sender"]))
    else:
        new = None if fields["twin"] is not None else np.zeros(6)
    fields[name] = new
    assert not auth.verify(P.Reference(**fields), KEY)


@given(references(), st.binary(min_size=1, max_size=P.MAX_MAC))
@settings(max_examples=200, deadline=None)
def test_forged_mac_fails(ref, mac):
    forged = P.Reference(uav=ref.uav, step=ref.step, seq=ref.seq, u=ref.u, sender=ref.sender, twin=ref.twin, mac=mac)
    assert auth.verify(forged, KEY) == (mac == auth.mac_of(ref, KEY))


def test_mac_size_and_bytes_added():
    ref = P.Reference(uav=6, step=1200, seq=1200, u=np.zeros(3))
    assert len(auth.sign(ref, KEY).encode()) - len(ref.encode()) == 22


# --------------------------------------------------------------------------- key files


def test_key_file_round_trip_mode_0600(tmp_path):
    path = tmp_path / "fleet.key"
    key = auth.write_key_file(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert auth.load_key_file(path) == key and len(key) == auth.KEY_BYTES
    with pytest.raises(FileExistsError):
        auth.write_key_file(path)  # never overwrite a fleet's key
    assert auth.new_key() != auth.new_key()


@pytest.mark.parametrize("text,mode,match", [
    ("zz" * 32, 0o600, "not a hex"),
    ("ab" * 8 + "a", 0o600, "not a hex"),
    ("ab" * 4, 0o600, "at least"),
    ("ab" * 32, 0o644, "group/others"),
])
def test_bad_key_files_are_refused(tmp_path, text, mode, match):
    path = tmp_path / "k"
    path.write_text(text)
    os.chmod(path, mode)
    with pytest.raises(auth.AuthError, match=match):
        auth.load_key_file(path)


def test_missing_key_file(tmp_path):
    with pytest.raises(auth.AuthError, match="nope"):
        auth.load_key_file(tmp_path / "nope")


def test_process_rejects_bad_key_file(tmp_path, capsys):
    from deploy.launcher.process import main

    bad = tmp_path / "k"
    bad.write_text("ab" * 32)
    os.chmod(bad, 0o644)
    code = main(["edge", "--uav", "1", "--connect", "tcp/127.0.0.1:1", "--fleet-key-file", str(bad)])
    assert code == 2 and "group/others" in capsys.readouterr().err


# --------------------------------------------------------------------------- replay guard


def test_replay_guard_rules():
    g = auth.ReplayGuard(window=4)
    assert g.check(0, 0) is None
    assert g.check(0, 0) is not None  # duplicate
    assert g.check(2, 5) is None
    assert g.check(1, 3) is None  # late but new (reordered), step below the highest
    assert g.check(1, 3) is not None  # replay of the late one
    assert g.check(3, 5) is not None  # seq advances, step does not
    assert g.check(9, 20) is None
    assert g.check(5, 10) is not None  # older than the window
    assert g.check(8, 21) is not None  # late seq with a step above the highest


@given(st.lists(st.tuples(st.integers(0, 200), st.integers(0, 200)), max_size=200), st.integers(1, 70))
@settings(max_examples=200, deadline=None)
def test_replay_guard_properties(msgs, window):
    g = auth.ReplayGuard(window=window)
    accepted: list[tuple[int, int]] = []
    for seq, step in msgs:
        high = max((s for s, _ in accepted), default=-1)
        ok = g.check(seq, step) is None
        if ok:
            accepted.append((seq, step))
            assert seq > high - window
    seqs = [s for s, _ in accepted]
    assert len(seqs) == len(set(seqs))  # each seq at most once
    by_seq = sorted(accepted)
    steps = [st_ for _, st_ in by_seq]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)  # seq order == step order, strictly


def test_replay_guard_in_order_stream_all_accepted():
    g = auth.ReplayGuard()
    assert all(g.check(k, 2 * k + 1) is None for k in range(10_000))


# --------------------------------------------------------------------------- the edge's check


@pytest.fixture
def edge():
    bus = LocalBus()
    sc = load_builtin("flock6").with_steps(20)
    svc = EdgeService(bus.transport(), sc, 2, "t", fleet_key=KEY)
    yield svc, bus.transport()
    svc.close()


def _ref(seq: int, step: int, uav: int = 2, key: bytes | None = KEY, u=(0.1, 0.2, 0.3)) -> P.Reference:
    ref = P.Reference(uav=uav, step=step, seq=seq, u=np.array(u))
    return auth.sign(ref, key) if key is not None else ref


def test_edge_accepts_signed_rejects_forged_replayed_unsigned(edge):
    svc, rogue = edge
    key = P.ref_key("t", 2)
    rogue.put(key, _ref(0, 0).encode())
    rogue.put(key, _ref(1, 1, key=None).encode())  # unsigned
    rogue.put(key, _ref(1, 1, key=bytes(32)).encode())  # signed with the wrong key
    forged = _ref(1, 1)
    rogue.put(key, P.Reference(uav=2, step=1, seq=1, u=np.array([9.0, 9.0, 9.0]), mac=forged.mac).encode())
    rogue.put(key, _ref(0, 0).encode())  # replay of the first one
    rogue.put(key, _ref(1, 1).encode())
    assert sorted(svc._refs) == [0, 1]
    assert np.array_equal(svc._refs[1].u, [0.1, 0.2, 0.3])
    assert svc.stats.rejected == {"mac": 3, "replay": 1}
    assert svc.stats.rejected_total == 4


def test_edge_rejects_other_uav_and_hostile_numbers(edge):
    svc, rogue = edge
    key = P.ref_key("t", 2)
    rogue.put(key, _ref(0, 0, uav=3).encode())  # for another UAV, even though signed
    bad = _ref(0, 0).encode().replace(np.array([0.1, 0.2, 0.3]).tobytes(), np.array([np.nan, 1e300, 0.0]).tobytes())
    rogue.put(key, bad)
    rogue.put(key, b"\xff" * 40)
    assert svc._refs == {} and svc.stats.rejected_total == 3


def test_edge_without_key_accepts_unsigned():
    bus = LocalBus()
    svc = EdgeService(bus.transport(), load_builtin("flock6").with_steps(20), 1, "t")
    try:
        bus.transport().put(P.ref_key("t", 1), _ref(0, 0, uav=1, key=None).encode())
        assert list(svc._refs) == [0] and svc.stats.rejected_total == 0
    finally:
        svc.close()
