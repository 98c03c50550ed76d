"""Lockstep harness messages (key expressions under ``sim/**``; not control-link traffic).

- `CloudManifest` (``sim/cloud/batch``): after a tick the cloud says which steps of the batch carry
  a reference for which UAV, so an edge knows exactly which references it must hold before it
  steps (arrival order between publishers is not guaranteed, see DESIGN.md).
- `CloudRecord` (``sim/cloud/record``): the cloud's per-step ``u``, targets, twin states and send
  mask for the batch, for the fleet's recorder (the twin side of the flight record).
- `EdgeLog` (``sim/edge/<id>/log``): the edge's full per-step flight log in chunks (its states,
  outputs, spikes and modes, and the telemetry it put on the control link), while the control
  link (``uav/<id>/state``) carries only `telemetry` of each batch;
- the edges' `common.protocol.Ack` (``sim/edge/<id>/ack``): an edge finished a tick -- sent only
  while the cloud is down (while it is up, the cloud's manifest marks the fleet's progress);
- `EdgeSummary` (``sim/edge/<id>/summary``): an edge's totals at the end of a run (spikes, ops,
  weight updates, rejections) and its spike raster.

Validation reuses the wire protocol's decoders: invalid payloads raise `ProtocolError`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from common.protocol import (
    MAX_INT,
    MAX_PAYLOAD_BYTES,
    MAX_UAV,
    MODES,
    SCHEMA_VERSION,
    ProtocolError,
    StateBatch,
    _bin,
    _int,
    _int_array_fast,
    _Message,
    _pack,
    _set,
    _str,
    _unpack,
    decode_state,
    uav_id_from_key,
)

_F8 = np.dtype("<f8")
_I4 = np.dtype("<i4")
_I8 = np.dtype("<i8")
_U1 = np.dtype("u1")
MAX_STEPS_PER_BATCH = 10_000


def manifest_key(fleet: str) -> str:
    from common.protocol import sim_key

    return sim_key(fleet, "cloud", "batch")


def progress_key(fleet: str) -> str:
    """Harness key of the cloud's progress (``sim/cloud/progress``): its manifest of the first tick
    of every tick bundle it received and of any tick with none pending after it -- all the clock
    needs (with nobody subscribed to every manifest on ``sim/cloud/batch``, Zenoh keeps those
    off the network)."""
    from common.protocol import sim_key

    return sim_key(fleet, "cloud", "progress")


def edge_manifest_key(fleet: str, uav: int | str) -> str:
    """Harness key of the cloud's manifest for one edge (``sim/edge/<id>/batch``): sent for a tick
    only when its references alone do not settle it (see `cloud_service.service`)."""
    from common.protocol import sim_key

    return sim_key(fleet, "edge", str(uav), "batch")


def cloud_record_key(fleet: str) -> str:
    from common.protocol import sim_key

    return sim_key(fleet, "cloud", "record")


def edge_summary_key(fleet: str, uav: int | str) -> str:
    from common.protocol import sim_key

    return sim_key(fleet, "edge", str(uav), "summary")


def _ref_steps(x: Any) -> Mapping[int, tuple[int, ...]]:
    if not isinstance(x, Mapping):
        raise ProtocolError("must be a map uav -> [steps]", "ref_steps")
    out: dict[int, tuple[int, ...]] = {}
    for k, steps in x.items():
        uav = _int("ref_steps.key", k, 1, MAX_UAV)
        if not isinstance(steps, list | tuple):
            raise ProtocolError("must be a list of steps", f"ref_steps[{uav}]")
        for s in steps:  # fast path: plain ints in range; the general form below gives the precise error
            if not (type(s) is int and 0 <= s <= MAX_INT):
                out[uav] = tuple(_int(f"ref_steps[{uav}]", s, 0) for s in steps)
                break
        else:
            out[uav] = tuple(steps)
    return MappingProxyType(out)


@dataclass(frozen=True, eq=False)
class CloudManifest(_Message):
    """Which steps of tick ``tick_seq``'s batch carry a reference for which UAV."""

    tick_seq: int
    step0: int
    n: int
    ref_steps: Mapping[int, tuple[int, ...]]

    @staticmethod
    def _check(tick_seq: Any, step0: Any, n: Any, ref_steps: Any) -> dict[str, Any]:
        return {"tick_seq": _int("tick_seq", tick_seq, 0), "step0": _int("step0", step0, 0),
                "n": _int("n", n, 0, MAX_STEPS_PER_BATCH), "ref_steps": _ref_steps(ref_steps)}

    def encode(self) -> bytes:
        return _pack({"v": SCHEMA_VERSION, "k": "manifest", "tick_seq": self.tick_seq, "step0": self.step0,
                      "n": self.n, "ref_steps": {k: list(v) for k, v in self.ref_steps.items()}})


def decode_manifest(payload: bytes) -> CloudManifest:
    m = _unpack(payload, "manifest", ("tick_seq", "step0", "n", "ref_steps"))
    return CloudManifest._from_checked(CloudManifest._check(tick_seq=m["tick_seq"], step0=m["step0"], n=m["n"],
                                                            ref_steps=m["ref_steps"]))


@dataclass(frozen=True, eq=False)
class CloudRecord(_Message):
    """The cloud's side of the flight record for one batch of ``n`` steps and ``uavs`` UAVs.
    ``twin_p``/``twin_v`` (n+1, uavs, 3): row 0 after re-anchoring at ``step0``, row j after step
    ``step0 + j - 1``; ``u``, ``targets`` (n, uavs, 3); ``sent`` (n, uavs) bool; ``ref_bytes``
    (n, uavs) the payload size of each reference sent (0: none) -- the recorder counts the
    control link's cloud -> edge traffic from it rather than subscribing to every reference;
    ``ref_seq`` (n, uavs) the sequence number of each (-1: none), so the record holds the stream
    the chaos links decided on (`chaos.link.replay_stats`)."""

    tick_seq: int
    step0: int
    n: int
    uavs: int
    u: np.ndarray
    targets: np.ndarray
    twin_p: np.ndarray
    twin_v: np.ndarray
    sent: np.ndarray
    ref_bytes: np.ndarray | None = None  # None: (n, uavs) zeros
    ref_seq: np.ndarray | None = None  # None: not sent (an older cloud)

    def encode(self) -> bytes:
        ref_bytes = np.zeros(np.shape(self.sent), _I4) if self.ref_bytes is None else self.ref_bytes
        extra = {} if self.ref_seq is None else {"ref_seq": np.ascontiguousarray(self.ref_seq, _I8).tobytes()}
        return _pack({
            "v": SCHEMA_VERSION, "k": "cloud_record", "tick_seq": self.tick_seq, "step0": self.step0, "n": self.n,
            "uavs": self.uavs, "u": np.ascontiguousarray(self.u, _F8).tobytes(),
            "targets": np.ascontiguousarray(self.targets, _F8).tobytes(),
            "twin_p": np.ascontiguousarray(self.twin_p, _F8).tobytes(),
            "twin_v": np.ascontiguousarray(self.twin_v, _F8).tobytes(),
            "sent": np.ascontiguousarray(self.sent, _U1).tobytes(),
            "ref_bytes": np.ascontiguousarray(ref_bytes, _I4).tobytes(), **extra,
        })


def decode_cloud_record(payload: bytes) -> CloudRecord:
    m = _unpack(payload, "cloud_record", ("tick_seq", "step0", "n", "uavs", "u", "targets", "twin_p", "twin_v",
                                          "sent", "ref_bytes"), ("ref_seq",))
    n = _int("n", m["n"], 0, MAX_STEPS_PER_BATCH)
    uavs = _int("uavs", m["uavs"], 1, MAX_UAV)
    return CloudRecord(
        tick_seq=_int("tick_seq", m["tick_seq"], 0), step0=_int("step0", m["step0"], 0), n=n, uavs=uavs,
        u=_bin("u", m["u"], _F8, n, uavs, 3),
        targets=_bin("targets", m["targets"], _F8, n, uavs, 3),
        twin_p=_bin("twin_p", m["twin_p"], _F8, n + 1, uavs, 3),
        twin_v=_bin("twin_v", m["twin_v"], _F8, n + 1, uavs, 3),
        sent=_bin("sent", m["sent"], _U1, n, uavs).astype(bool),
        ref_bytes=_ref_bytes(_bin("ref_bytes", m["ref_bytes"], _I4, n, uavs)),
        ref_seq=_ref_seq(_bin("ref_seq", m["ref_seq"], _I8, n, uavs)) if "ref_seq" in m else None,
    )


def _ref_seq(a: np.ndarray) -> np.ndarray:
    if a.size and a.min() < -1:
        raise ProtocolError("entries must be sequence numbers >= 0, or -1 (none)", "ref_seq")
    return a


def _ref_bytes(a: np.ndarray) -> np.ndarray:
    if a.size and (a.min() < 0 or a.max() > MAX_PAYLOAD_BYTES):
        raise ProtocolError(f"entries must be in [0, {MAX_PAYLOAD_BYTES}]", "ref_bytes")
    return a


@dataclass(frozen=True, eq=False)
class EdgeSummary(_Message):
    """An edge's totals at the end of a run, and its raster (step and neuron index of every spike)."""

    uav: int
    neurons: int
    spikes: int
    weight_updates: int
    snn_ops: int
    ann_ops_per_step: int
    rejected: int
    raster_steps: np.ndarray
    raster_neurons: np.ndarray
    stats: Mapping[str, int]

    def encode(self) -> bytes:
        return _pack({
            "v": SCHEMA_VERSION, "k": "edge_summary", "uav": self.uav, "neurons": self.neurons, "spikes": self.spikes,
            "weight_updates": self.weight_updates, "snn_ops": self.snn_ops,
            "ann_ops_per_step": self.ann_ops_per_step, "rejected": self.rejected,
            "raster_steps": np.ascontiguousarray(self.raster_steps, _I4).tobytes(),
            "raster_neurons": np.ascontiguousarray(self.raster_neurons, _I4).tobytes(),
            "stats": {str(k): int(v) for k, v in self.stats.items()},
        })


def decode_edge_summary(payload: bytes) -> EdgeSummary:
    m = _unpack(payload, "edge_summary", ("uav", "neurons", "spikes", "weight_updates", "snn_ops",
                                          "ann_ops_per_step", "rejected", "raster_steps", "raster_neurons",
                                          "stats"))
    for f in ("raster_steps", "raster_neurons"):
        if not isinstance(m[f], bytes) or len(m[f]) % 4:
            raise ProtocolError("must be int32 bin", f)
    count = len(m["raster_steps"]) // 4
    stats = m["stats"]
    if not isinstance(stats, Mapping):
        raise ProtocolError("must be a map", "stats")
    return EdgeSummary(
        uav=_int("uav", m["uav"], 1, MAX_UAV), neurons=_int("neurons", m["neurons"], 1),
        spikes=_int("spikes", m["spikes"], 0), weight_updates=_int("weight_updates", m["weight_updates"], 0),
        snn_ops=_int("snn_ops", m["snn_ops"], 0), ann_ops_per_step=_int("ann_ops_per_step", m["ann_ops_per_step"], 0),
        rejected=_int("rejected", m["rejected"], 0),
        raster_steps=_bin("raster_steps", m["raster_steps"], _I4, count),
        raster_neurons=_bin("raster_neurons", m["raster_neurons"], _I4, count),
        stats={str(k): _int(f"stats.{k}", v, 0) for k, v in stats.items()},
    )


def flight_log_key(fleet: str, uav: int | str) -> str:
    """Harness key of an edge's full per-step flight log (for the recorder; not control-link traffic)."""
    from common.protocol import sim_key

    return sim_key(fleet, "edge", str(uav), "log")


def edge_ack_key(fleet: str, uav: int | str) -> str:
    """Harness key of an edge's `common.protocol.Ack` (``sim/edge/<id>/ack``, under the keys the
    router's access control lets that edge put): it finished a tick, sent while the cloud is down."""
    from common.protocol import sim_key

    return sim_key(fleet, "edge", str(uav), "ack")


def edge_ack_name(uav: int) -> str:
    """The name in an edge's `common.protocol.Ack`."""
    return f"edge-{uav}"


@dataclass(frozen=True, eq=False)
class EdgeLog(_Message):
    """A chunk of an edge's flight log (``sim/edge/<id>/log``), for the recorder.

    ``batch``: the per-step states, outputs and spike counts of the chunk's steps (a `StateBatch`);
    ``modes`` (n,) the edge's mode at each step (`common.records.MODE_CODES`); ``tick_seq`` the last
    lockstep tick the edge had completed (-1: none, or realtime) -- the clock's progress when the
    cloud is down; ``tele_msgs``/``tele_bytes`` the control-link telemetry messages and payload
    bytes the edge put since its previous chunk (the recorder counts edge -> cloud traffic from
    them rather than subscribing to every edge's telemetry); ``tele_sizes`` (n,) the payload size
    of the telemetry first put at each step (a batch's last step; 0: none; re-sends not counted),
    so the record holds the stream the chaos links decided on."""

    batch: StateBatch
    modes: np.ndarray
    tick_seq: int = -1
    tele_msgs: int = 0
    tele_bytes: int = 0
    tele_sizes: np.ndarray | None = None  # None: not sent (an older edge)

    @staticmethod
    def _check(batch: Any, modes: Any, tick_seq: Any, tele_msgs: Any, tele_bytes: Any,
               tele_sizes: Any = None) -> dict[str, Any]:
        if not isinstance(batch, StateBatch):
            raise ProtocolError("must be a StateBatch", "batch")
        if tele_sizes is not None:
            tele_sizes = np.asarray(tele_sizes)
            if tele_sizes.shape != (batch.n,) or (tele_sizes.size and (
                    tele_sizes.dtype.kind not in "iu" or tele_sizes.min() < 0
                    or tele_sizes.max() > MAX_PAYLOAD_BYTES)):
                raise ProtocolError(f"must be {batch.n} payload sizes in [0, {MAX_PAYLOAD_BYTES}]", "tele_sizes")
            tele_sizes = tele_sizes.astype(_I4, copy=False)
        return {"batch": batch, "modes": _modes(modes, batch.n), "tick_seq": _int("tick_seq", tick_seq, -1),
                "tele_msgs": _int("tele_msgs", tele_msgs, 0), "tele_bytes": _int("tele_bytes", tele_bytes, 0),
                "tele_sizes": tele_sizes}

    def encode(self) -> bytes:
        extra = {} if self.tele_sizes is None else {
            "tele_sizes": np.ascontiguousarray(self.tele_sizes, _I4).tobytes()}
        return _pack({"v": SCHEMA_VERSION, "k": "edge_log", "batch": self.batch.encode(),
                      "modes": self.modes.tobytes(), "tick_seq": self.tick_seq, "tele_msgs": self.tele_msgs,
                      "tele_bytes": self.tele_bytes, **extra})


def decode_edge_log(payload: bytes, uav: int | None = None) -> EdgeLog:
    """Decode an `EdgeLog`; if ``uav`` is given, its batch must be that UAV's."""
    m = _unpack(payload, "edge_log", ("batch", "modes", "tick_seq", "tele_msgs", "tele_bytes"), ("tele_sizes",))
    if not isinstance(m["batch"], bytes):
        raise ProtocolError("must be an encoded StateBatch (msgpack bin)", "batch")
    batch = decode_state(m["batch"], uav=uav)
    sizes = _bin("tele_sizes", m["tele_sizes"], _I4, batch.n) if "tele_sizes" in m else None
    return EdgeLog._from_checked(EdgeLog._check(batch=batch, modes=_bin("modes", m["modes"], _U1, batch.n),
                                                tick_seq=m["tick_seq"], tele_msgs=m["tele_msgs"],
                                                tele_bytes=m["tele_bytes"], tele_sizes=sizes))


def _modes(x: Any, n: int) -> np.ndarray:
    """``n`` mode codes (`common.records.MODE_CODES`) as a read-only ``u1`` array."""
    fast = _int_array_fast(x, (n,), _U1, 0, len(MODES) - 1)
    if fast is not None:
        return fast
    modes = np.asarray(x)
    if modes.shape != (n,) or (modes.size and (modes.dtype.kind not in "iu" or modes.min() < 0
                                               or modes.max() >= len(MODES))):
        raise ProtocolError(f"must be {n} mode codes in [0, {len(MODES)})", "modes")
    modes = modes.astype(_U1)
    modes.setflags(write=False)
    return modes


def telemetry(uav: int, seq: int, step0: int, p: np.ndarray, v: np.ndarray, u_hat: np.ndarray, spikes: np.ndarray,
              *, weight_updates: int, mode: str, ref_seq: int, rejected: int) -> StateBatch:
    """The control-link telemetry an edge sends once per batch, from the batch's per-step arrays
    (``p``, ``v``: n+1 rows; ``u_hat``, ``spikes``: n rows, the batch starting at ``step0``): its
    last step only -- the state before and after it, its ``u_hat`` and spike count -- with the
    batch's sequence number. The cloud re-anchors its twin to the final row; the full per-step log
    goes to the harness. The sim and the edge service both build it here."""
    end = step0 + len(u_hat)
    last = spikes[-1:]
    if type(last) is not np.ndarray or last.dtype.kind not in "iu":  # (an integer array is copied by the check)
        last = np.asarray(last, dtype=np.int64)
    return StateBatch._from_checked(StateBatch._check(
        uav=uav, seq=seq, step0=end - 1, n=1, p=p[-2:], v=v[-2:], u_hat=u_hat[-1:], spikes=last,
        weight_updates=weight_updates, mode=mode, ref_seq=ref_seq, rejected=rejected))


# --------------------------------------------------------------------------- chaos fate notes

FATES = ("dropped", "delayed", "corrupted")
MAX_KEY = 256


def fate_key(fleet: str) -> str:
    """Harness key of the chaos layer's `FateNote` s (lockstep only)."""
    from common.protocol import sim_key

    return sim_key(fleet, "fate")


@dataclass(frozen=True, eq=False)
class FateNote(_Message):
    """The chaos layer's word, in lockstep, on one control-link message it did not deliver intact
    and on time (key ``sim/fate``), published on the sender's session before (or instead of) it.

    ``key`` is the message's key (``.../uav/<id>/ref`` or ``.../state``), ``kind`` ``"ref"`` or
    ``"state"``; ``seq`` and ``step`` are the message's (``Reference.step``, or the last step of a
    `StateBatch`, ``step0 + n - 1``). ``fate``: ``"dropped"`` (never comes), ``"corrupted"`` (comes,
    fails validation), ``"delayed"`` (comes once the sender reaches ``release_step``; -1 otherwise).
    A receiver treats a note as satisfying a lockstep wait; a delayed message is waited for at
    ``release_step``.
    """

    key: str
    uav: int
    kind: str
    seq: int
    step: int
    fate: str
    release_step: int = -1

    @staticmethod
    def _check(key: Any, uav: Any, kind: Any, seq: Any, step: Any, fate: Any, release_step: Any) -> dict[str, Any]:
        if not isinstance(key, str) or not 1 <= len(key) <= MAX_KEY:
            raise ProtocolError(f"must be a key of 1..{MAX_KEY} characters", "key")
        uav = _int("uav", uav, 1, MAX_UAV)
        if uav_id_from_key(key) != uav:
            raise ProtocolError(f"key {key[:80]!r} is not a key of UAV {uav}", "key")
        kind = _str("kind", kind, ("ref", "state"))
        if not key.endswith("/" + kind):
            raise ProtocolError(f"key must end with /{kind}", "key")
        seq = _int("seq", seq, 0)
        step = _int("step", step, 0)
        fate = _str("fate", fate, FATES)
        release_step = _int("release_step", release_step, -1)
        if (fate == "delayed") != (release_step >= 0):
            raise ProtocolError("must be >= 0 exactly when fate is 'delayed'", "release_step")
        if fate == "delayed" and release_step < step:
            raise ProtocolError(f"must be >= step {step} (got {release_step})", "release_step")
        return {"key": key, "uav": uav, "kind": kind, "seq": seq, "step": step, "fate": fate,
                "release_step": release_step}

    def encode(self) -> bytes:
        return _pack({"v": SCHEMA_VERSION, "k": "fate", "key": self.key, "uav": self.uav, "kind": self.kind,
                      "seq": self.seq, "step": self.step, "fate": self.fate, "release_step": self.release_step})


def decode_fate(payload: bytes) -> FateNote:
    """Decode a `FateNote`."""
    m = _unpack(payload, "fate", ("key", "uav", "kind", "seq", "step", "fate", "release_step"))
    return FateNote._from_checked(FateNote._check(key=m["key"], uav=m["uav"], kind=m["kind"], seq=m["seq"],
                                                  step=m["step"], fate=m["fate"], release_step=m["release_step"]))


# --------------------------------------------------------------------------- realtime start


def start_key(fleet: str) -> str:
    """Harness key of the realtime start signal."""
    from common.protocol import sim_key

    return sim_key(fleet, "start")


@dataclass(frozen=True, eq=False)
class RealtimeStart(_Message):
    """Realtime runs: step ``k`` of the run happens at wall time ``epoch + k * dt / speed`` on every
    host (clocks assumed synchronised, e.g. by NTP); ``steps`` steps in all."""

    epoch: float
    speed: float
    steps: int

    def __post_init__(self) -> None:
        for name in ("epoch", "speed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
                raise ProtocolError("must be a finite number", name)
            _set(self, name, float(value))
        if self.speed <= 0 or self.speed > 1000:
            raise ProtocolError(f"must be in (0, 1000] (got {self.speed})", "speed")
        _set(self, "steps", _int("steps", self.steps, 1))

    def encode(self) -> bytes:
        return _pack({"v": SCHEMA_VERSION, "k": "rt_start", "epoch": self.epoch, "speed": self.speed,
                      "steps": self.steps})


def decode_start(payload: bytes) -> RealtimeStart:
    m = _unpack(payload, "rt_start", ("epoch", "speed", "steps"))
    return RealtimeStart(epoch=m["epoch"], speed=m["speed"], steps=m["steps"])
