"""The encoding is fixed: random messages of every kind encode to the bytes of plain ``msgpack.packb``
of the documented maps (docs/wire.md; the maps are built here, independently of common.protocol),
to golden digests recorded from the encoder before it changed, and decode back to themselves."""

from __future__ import annotations

import hashlib

import msgpack
import numpy as np
import pytest

from common import auth
from common import protocol as P

SEED = 20261220
COUNT = 150  # messages of each kind
# sha256 of the concatenated encodings of `_messages(SEED)[kind]`, recorded with the hand-written encoder
GOLDEN = {
    "ref": "371fb887bea549b1a9d6743a7590e0ed10afeb94b8465d9576e83c78366a8459",
    "state": "0ce02925d34cf806ac775543a4d9f620226a524237e711827126833d92e4cc24",
    "tick": "faba6831b95f786389ec7d4ecc632c8ba6e5d72963715dd07861aa1a470005a1",
    "ticks": "73dc1b9102f0b5d47f4e99bfb105e86e0f3112805230f1d6856ea82329c5c58d",
    "ack": "746a3fd889b30ce023020e3eb79fe3067d17c450fe48f6d60daff36994cc684e",
}


def _floats(rng: np.random.Generator, *shape: int) -> np.ndarray:
    scale = rng.choice([1e-300, 1e-3, 1.0, 1e3, P.MAX_ABS])
    a = np.clip(rng.normal(size=shape) * scale, -P.MAX_ABS, P.MAX_ABS)
    a.flat[rng.integers(a.size)] = rng.choice([0.0, -0.0, 5e-324, P.MAX_ABS, -P.MAX_ABS])
    return a


def _int(rng: np.random.Generator, lo: int, hi: int) -> int:
    """Small or large (every msgpack int width) in [lo, hi]."""
    top = int(rng.choice([min(hi, 2**k) for k in (0, 4, 7, 8, 15, 16, 31, 32, 62)]))
    return int(lo + rng.integers(0, max(1, top - lo + 1))) if top > lo else lo


def _text(rng: np.random.Generator) -> str:
    alphabet = "cloud-edge_0123456789éß☃"
    return "".join(rng.choice(list(alphabet), size=int(rng.integers(1, P.MAX_STR + 1))))


def _tick(rng: np.random.Generator, seq: int, stop: bool = False) -> P.Tick:
    ids = sorted({_int(rng, 1, P.MAX_UAV) for _ in range(int(rng.integers(0, 20)))})
    need = [{u: _int(rng, -1, P.MAX_INT) for u in ids if rng.random() < 0.7} for _ in range(2)]
    return P.Tick(seq=seq, step0=_int(rng, 0, P.MAX_INT), n=_int(rng, 0, P.MAX_BATCH), need_refs=need[0],
                  need_states=need[1], stop=stop, active=tuple(ids) if rng.random() < 0.5 else (),
                  cloud_up=bool(rng.random() < 0.8), cloud_epoch=_int(rng, 0, P.MAX_INT))


def _messages(seed: int) -> dict[str, list]:
    rng = np.random.default_rng(seed)
    out: dict[str, list] = {k: [] for k in GOLDEN}
    for _ in range(COUNT):
        out["ref"].append(P.Reference(
            uav=_int(rng, 1, P.MAX_UAV), step=_int(rng, 0, P.MAX_INT), seq=_int(rng, 0, P.MAX_INT),
            u=_floats(rng, 3), sender=_text(rng), twin=_floats(rng, 6) if rng.random() < 0.5 else None,
            mac=rng.bytes(int(rng.integers(1, P.MAX_MAC + 1))) if rng.random() < 0.5 else None))
        n = int(rng.choice([1, 2, 5, 25, 300]))
        out["state"].append(P.StateBatch(
            uav=_int(rng, 1, P.MAX_UAV), seq=_int(rng, 0, P.MAX_INT), step0=_int(rng, 0, P.MAX_INT), n=n,
            p=_floats(rng, n + 1, 3), v=_floats(rng, n + 1, 3), u_hat=_floats(rng, n, 3),
            spikes=rng.integers(0, 2**31, n), weight_updates=_int(rng, 0, P.MAX_INT),
            mode=str(rng.choice(P.MODES)), ref_seq=_int(rng, -1, P.MAX_INT), rejected=_int(rng, 0, P.MAX_INT)))
        seq = _int(rng, 0, P.MAX_INT - P.MAX_TICKS_PER_BUNDLE)
        out["tick"].append(_tick(rng, seq, stop=bool(rng.random() < 0.2)))
        count = int(rng.integers(1, P.MAX_TICKS_PER_BUNDLE + 1))
        stop = bool(rng.random() < 0.3)
        out["ticks"].append(P.TickBundle(tuple(_tick(rng, seq + i, stop and i == count - 1) for i in range(count))))
        out["ack"].append(P.Ack(name=_text(rng), tick_seq=_int(rng, 0, P.MAX_INT)))
    return out


def _tick_map(t: P.Tick) -> dict:
    return {"v": 1, "k": "tick", "seq": t.seq, "step0": t.step0, "n": t.n, "need_refs": dict(t.need_refs),
            "need_states": dict(t.need_states), "stop": t.stop, "active": list(t.active), "cloud_up": t.cloud_up,
            "cloud_epoch": t.cloud_epoch}


def _documented_map(kind: str, m) -> dict:
    """The map docs/wire.md describes, field by field and in its order."""
    if kind == "ref":
        out = {"v": 1, "k": "ref", "uav": m.uav, "step": m.step, "seq": m.seq, "u": m.u.astype("<f8").tobytes(),
               "sender": m.sender}
        if m.twin is not None:
            out["twin"] = m.twin.astype("<f8").tobytes()
        if m.mac is not None:
            out["mac"] = m.mac
        return out
    if kind == "state":
        return {"v": 1, "k": "state", "uav": m.uav, "seq": m.seq, "step0": m.step0, "n": m.n,
                "p": m.p.astype("<f8").tobytes(), "vel": m.v.astype("<f8").tobytes(),
                "u_hat": m.u_hat.astype("<f8").tobytes(), "spikes": m.spikes.astype("<i4").tobytes(),
                "weight_updates": m.weight_updates, "mode": m.mode, "ref_seq": m.ref_seq, "rejected": m.rejected}
    if kind == "tick":
        return _tick_map(m)
    if kind == "ticks":
        return {"v": 1, "k": "ticks", "ticks": [_tick_map(t) for t in m.ticks]}
    return {"v": 1, "k": "ack", "name": m.name, "tick_seq": m.tick_seq}


DECODE = {"ref": P.decode_reference, "state": P.decode_state, "tick": P.decode_tick, "ticks": P.decode_tick_bundle,
          "ack": P.decode_ack}


@pytest.fixture(scope="module")
def messages() -> dict[str, list]:
    return _messages(SEED)


@pytest.mark.parametrize("kind", sorted(GOLDEN))
def test_encodings_are_plain_msgpack_of_the_documented_maps(messages: dict[str, list], kind: str) -> None:
    for m in messages[kind]:
        assert m.encode() == msgpack.packb(_documented_map(kind, m), use_bin_type=True)


@pytest.mark.parametrize("kind", sorted(GOLDEN))
def test_encodings_match_the_golden_digests(messages: dict[str, list], kind: str) -> None:
    digest = hashlib.sha256(b"".join(m.encode() for m in messages[kind])).hexdigest()
    assert digest == GOLDEN[kind]


@pytest.mark.parametrize("kind", sorted(GOLDEN))
def test_decoding_gives_back_the_message_and_its_bytes(messages: dict[str, list], kind: str) -> None:
    for m in messages[kind]:
        payload = m.encode()
        out = DECODE[kind](payload)
        assert out == m and out.encode() == payload
        assert P.decode_any(payload) == m


def test_fast_reference_encoders_give_the_same_bytes(messages: dict[str, list]) -> None:
    key = bytes(range(32))
    for m in messages["ref"]:
        plain = P.Reference(uav=m.uav, step=m.step, seq=m.seq, u=m.u, sender=m.sender)
        assert P.encode_reference(m.uav, m.step, m.seq, m.u, m.sender) == plain.encode()
        assert auth.signed_reference(m.uav, m.step, m.seq, m.u, m.sender, key) == auth.sign(plain, key).encode()
