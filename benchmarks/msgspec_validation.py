"""Decode + validate per message kind (common.protocol: msgspec schemas plus the array checks) against
plain ``msgpack.unpackb`` of the same payload, which checks nothing: the ratio is what validation costs
over bare unpacking. Also the encode time of each message. Hostile references must all be refused.

    python benchmarks/msgspec_validation.py [--repeat 7] [--number 20000]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import protocol as P  # noqa: E402


def messages() -> dict[str, tuple[P.Reference | P.StateBatch | P.Tick | P.TickBundle | P.Ack, Callable]]:
    rng = np.random.default_rng(0)
    ref = P.Reference(uav=3, step=1200, seq=400, u=rng.normal(size=3), sender="cloud", mac=bytes(16))

    def state(n: int) -> P.StateBatch:
        return P.StateBatch(uav=3, seq=40, step0=1200, n=n, p=rng.normal(size=(n + 1, 3)),
                            v=rng.normal(size=(n + 1, 3)), u_hat=rng.normal(size=(n, 3)),
                            spikes=rng.integers(0, 9, n).astype(np.int32), weight_updates=7)

    ids = tuple(range(1, 16))

    def tick(seq: int) -> P.Tick:
        return P.Tick(seq=seq, step0=1200 + seq, n=1, need_refs=dict.fromkeys(ids, 399 + seq),
                      need_states=dict.fromkeys(ids, 39 + seq), active=ids)

    return {"ref (signed)": (ref, P.decode_reference), "state n=1": (state(1), P.decode_state),
            "state n=25": (state(25), P.decode_state), "tick, 15 UAVs": (tick(0), P.decode_tick),
            "8 ticks, bundle": (P.TickBundle(tuple(tick(i) for i in range(8))), P.decode_tick_bundle),
            "ack": (P.Ack("edge-3", 40), P.decode_ack)}


def per_call_us(fn: Callable[[], object], number: int, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number * 1e6)
    return min(times)  # best of the repeats: the least disturbed by other load on the machine


def hostile_accepted() -> list[str]:
    """Hostile references; the names of those the decoder accepted."""
    ok = P.Reference(uav=1, step=0, seq=0, u=np.zeros(3), sender="cloud")._map()
    bad = {"NaN u": {**ok, "u": np.array([math.nan, 0, 0]).tobytes()}, "bool uav": {**ok, "uav": True},
           "short u": {**ok, "u": b"\0" * 16}, "extra field": {**ok, "x": 1}, "uav 0": {**ok, "uav": 0},
           "version 2": {**ok, "v": 2}, "huge u": {**ok, "u": np.array([1e7, 0, 0]).tobytes()},
           "no kind": {f: x for f, x in ok.items() if f != "k"}}
    wrong = []
    for name, m in bad.items():
        try:
            P.decode_reference(msgpack.packb(m, use_bin_type=True))
            wrong.append(name)
        except P.ProtocolError:
            pass
    return wrong


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--number", type=int, default=20000)
    a = ap.parse_args()
    versions = f"msgspec {msgspec.__version__}, msgpack {'.'.join(map(str, msgpack.version))}"
    print(f"{versions}; best of {a.repeat} x {a.number} calls, us per call")
    print(f"{'kind':16} {'bytes':>6} {'unpackb':>8} {'decode':>8} {'ratio':>6} {'encode':>8}")
    for name, (msg, decode) in messages().items():
        payload = msg.encode()
        assert decode(payload) == msg  # the same message back
        plain = per_call_us(lambda p=payload: msgpack.unpackb(p, strict_map_key=False), a.number, a.repeat)
        checked = per_call_us(lambda p=payload, d=decode: d(p), a.number, a.repeat)
        enc = per_call_us(msg.encode, a.number, a.repeat)
        print(f"{name:16} {len(payload):6d} {plain:8.2f} {checked:8.2f} {checked / plain:6.2f} {enc:8.2f}")
    wrong = hostile_accepted()
    print("hostile references: all refused" if not wrong else "hostile references accepted: " + "; ".join(wrong))
    return 1 if wrong else 0


if __name__ == "__main__":
    raise SystemExit(main())
