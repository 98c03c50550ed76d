"""Hand validation (common/protocol.py) against msgspec Structs, per message kind: decode + validate.

The msgspec side states each kind as a Struct (msgpack encoding, strict types, ``Meta`` bounds,
unknown fields refused, the kind as its tag) and adds in ``__post_init__`` what a schema cannot
say: array sizes that depend on ``n``, finite floats within MAX_ABS (the arrays are raw
little-endian bytes, opaque to msgspec), sorted UAV ids. Both sides decode the same payloads,
encoded by common.protocol, and must agree on them and on a few hostile ones.

    pip install msgspec && python benchmarks/msgspec_validation.py [--repeat 7] [--number 20000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Annotated, Literal

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import protocol as P  # noqa: E402

try:
    import msgspec
    from msgspec import Meta, Struct
except ImportError:
    sys.exit("this benchmark needs msgspec: pip install msgspec")

Uav = Annotated[int, Meta(ge=1, le=P.MAX_UAV)]
Count = Annotated[int, Meta(ge=0, le=P.MAX_INT)]
F8x3 = Annotated[bytes, Meta(min_length=24, max_length=24)]
_F8, _I4 = np.dtype("<f8"), np.dtype("<i4")


def _floats(field: str, raw: bytes, *shape: int) -> np.ndarray:
    a = np.ndarray(shape, _F8, raw)  # the same checks as common.protocol: small arrays in Python, else numpy
    ok = (sum(map(abs, a.ravel().tolist())) <= P.MAX_ABS / 2 if a.size <= 64
          else bool(a.max() <= P.MAX_ABS) and bool(a.min() >= -P.MAX_ABS))
    if not ok and not all(-P.MAX_ABS <= x <= P.MAX_ABS for x in a.ravel().tolist()):  # NaN fails every test
        raise msgspec.ValidationError(f"{field}: non-finite or |value| > {P.MAX_ABS:g}")
    return a


class Ref(Struct, tag_field="k", tag="ref", forbid_unknown_fields=True):
    v: Literal[1]
    uav: Uav
    step: Count
    seq: Count
    u: F8x3
    sender: Annotated[str, Meta(min_length=1, max_length=P.MAX_STR)]
    twin: Annotated[bytes, Meta(min_length=48, max_length=48)] | None = None
    mac: Annotated[bytes, Meta(min_length=1, max_length=P.MAX_MAC)] | None = None

    def __post_init__(self) -> None:
        _floats("u", self.u, 3)
        if self.twin is not None:
            _floats("twin", self.twin, 6)


class State(Struct, tag_field="k", tag="state", forbid_unknown_fields=True):
    v: Literal[1]
    uav: Uav
    seq: Count
    step0: Count
    n: Annotated[int, Meta(ge=1, le=P.MAX_BATCH)]
    p: bytes
    vel: bytes
    u_hat: bytes
    spikes: bytes
    weight_updates: Count
    mode: Literal["track", "hold", "failsafe"]
    ref_seq: Annotated[int, Meta(ge=-1, le=P.MAX_INT)]
    rejected: Count

    def __post_init__(self) -> None:
        n = self.n
        for name, raw, rows in (("p", self.p, n + 1), ("vel", self.vel, n + 1), ("u_hat", self.u_hat, n)):
            if len(raw) != rows * 24:
                raise msgspec.ValidationError(f"{name}: expected {rows * 24} bytes")
            _floats(name, raw, rows, 3)
        if len(self.spikes) != 4 * n or np.frombuffer(self.spikes, _I4).min() < 0:
            raise msgspec.ValidationError("spikes: expected n non-negative <i4")


class TickS(Struct, tag_field="k", tag="tick", forbid_unknown_fields=True):
    v: Literal[1]
    seq: Count
    step0: Count
    n: Annotated[int, Meta(ge=0, le=P.MAX_BATCH)]
    need_refs: dict[Uav, Annotated[int, Meta(ge=-1, le=P.MAX_INT)]]
    need_states: dict[Uav, Annotated[int, Meta(ge=-1, le=P.MAX_INT)]]
    stop: bool
    active: list[Uav] = []
    cloud_up: bool = True
    cloud_epoch: Count = 0

    def __post_init__(self) -> None:
        if any(a >= b for a, b in zip(self.active, self.active[1:], strict=False)):
            self.active = sorted(set(self.active))


def payloads() -> dict[str, tuple[bytes, object, type]]:
    rng = np.random.default_rng(0)
    ref = P.Reference(uav=3, step=1200, seq=400, u=rng.normal(size=3), sender="cloud", mac=bytes(16)).encode()

    def state(n: int) -> bytes:
        return P.StateBatch(uav=3, seq=40, step0=1200, n=n, p=rng.normal(size=(n + 1, 3)),
                            v=rng.normal(size=(n + 1, 3)), u_hat=rng.normal(size=(n, 3)),
                            spikes=rng.integers(0, 9, n).astype(np.int32), weight_updates=7).encode()

    ids = tuple(range(1, 16))
    tick = P.Tick(seq=40, step0=1200, n=1, need_refs=dict.fromkeys(ids, 399), need_states=dict.fromkeys(ids, 39),
                  active=ids).encode()
    return {"ref (signed)": (ref, P.decode_reference, Ref), "state n=1": (state(1), P.decode_state, State),
            "state n=25": (state(25), P.decode_state, State), "tick, 15 UAVs": (tick, P.decode_tick, TickS)}


def per_call_us(fn, payload: bytes, number: int, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn(payload)
        times.append((time.perf_counter() - t0) / number * 1e6)
    return min(times)  # best of the repeats: the least disturbed by other load on the machine


def agree_on_hostile() -> list[str]:
    """Payloads both must refuse; the names of those one side accepted."""
    import msgpack

    ok = P.Reference(uav=1, step=0, seq=0, u=np.zeros(3), sender="cloud")._map()
    bad = {"NaN u": {**ok, "u": np.array([np.nan, 0, 0]).tobytes()}, "bool uav": {**ok, "uav": True},
           "short u": {**ok, "u": b"\0" * 16}, "extra field": {**ok, "x": 1}, "uav 0": {**ok, "uav": 0},
           "version 2": {**ok, "v": 2}, "huge u": {**ok, "u": np.array([1e7, 0, 0]).tobytes()}}
    dec = msgspec.msgpack.Decoder(Ref)
    wrong = []
    for name, m in bad.items():
        raw = msgpack.packb(m, use_bin_type=True)
        for side, fn, errs in (("hand", P.decode_reference, P.ProtocolError),
                               ("msgspec", dec.decode, (msgspec.ValidationError, msgspec.DecodeError))):
            try:
                fn(raw)
                wrong.append(f"{side} accepted {name}")
            except errs:
                pass
    return wrong


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--number", type=int, default=20000)
    a = ap.parse_args()
    print(f"msgspec {msgspec.__version__}, best of {a.repeat} x {a.number} calls; us per decode + validate")
    print(f"{'kind':16} {'bytes':>6} {'hand':>8} {'msgspec':>8} {'ratio':>6}")
    for name, (payload, hand, struct) in payloads().items():
        dec = msgspec.msgpack.Decoder(struct)
        dec.decode(payload)  # the same payload passes both
        h = per_call_us(hand, payload, a.number, a.repeat)
        m = per_call_us(dec.decode, payload, a.number, a.repeat)
        print(f"{name:16} {len(payload):6d} {h:8.2f} {m:8.2f} {h / m:6.2f}")
    wrong = agree_on_hostile()
    print("hostile references: both refuse all" if not wrong else "hostile references: " + "; ".join(wrong))
    return 1 if wrong else 0


if __name__ == "__main__":
    raise SystemExit(main())
