"""Wire protocol: key expressions and msgpack messages (schema version 1). Pure: no Zenoh here.

Keys live under ``neurotwin/<fleet>/`` (see DESIGN.md, "Wire protocol")::

    uav/<id>/ref      Reference     cloud -> edge
    uav/<id>/state    StateBatch    edge -> cloud, recorder
    uav/<id>/alive    liveliness token of an edge agent
    cloud/alive       liveliness token of the cloud service
    scenario          queryable: the scenario text
    sim/tick          Tick          lockstep clock
    sim/ack/<name>    Ack           a service finished a tick
    chaos/**          runtime fault commands

Every payload is a msgpack map ``{"v": 1, "k": <kind>, ...fields}``. Arrays travel as msgpack
``bin`` of little-endian float64 (``<f8``) or int32 (``<i4``): compact and bit-exact.

Decoders are typed msgpack schemas (msgspec Structs: exact types, bounds, required and unknown
fields, the version and kind as literals) plus what a schema cannot say: array sizes that depend
on ``n``, finite floats within MAX_ABS inside the raw arrays, sorted UAV ids. They raise only
`ProtocolError`, whose ``field`` names the offending field (``"payload"`` for framing problems).
Constructors validate Python values (numpy scalars and lists converted) to the same rules, so a
message that exists is a valid message. Services that must not raise (Zenoh callbacks) decode
through `DecodeStats`, which counts rejections by field.
"""

from __future__ import annotations

import math
import re
import threading
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from dataclasses import field as dc_field
from functools import lru_cache
from types import MappingProxyType
from typing import Annotated, Any, Literal, Self, TypeVar

import msgspec
import numpy as np
from msgspec import Meta, Struct

SCHEMA_VERSION = 1
ROOT = "neurotwin"
MAX_PAYLOAD_BYTES = 1 << 20  # 1 MiB
MAX_ABS = 1e6  # bound on |u|, |p|, |v| (and every other float on the wire)
MAX_UAV = 1_000_000
MAX_INT = 2**62  # bound on step, seq and counters
MAX_BATCH = 100_000  # steps in one StateBatch
MAX_STR = 64  # sender / ack name / mode length
MAX_MAC = 64  # bytes
MAX_TICKS_PER_BUNDLE = 64
MODES = ("track", "hold", "failsafe")

_F8 = np.dtype("<f8")
_I4 = np.dtype("<i4")
_I4_MAX = int(np.iinfo(_I4).max)
_SMALL = 64  # arrays up to this size are range-checked through tolist (cheaper than numpy reductions)
_FLEET_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
T = TypeVar("T")


class ProtocolError(ValueError):
    """An invalid key or payload. ``field`` names what is wrong, ``reason`` says why."""

    def __init__(self, reason: str, field: str = "payload") -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


# --------------------------------------------------------------------------- keys


def validate_fleet(fleet: str) -> str:
    """Return ``fleet`` if it is 1-64 letters, digits, ``-`` or ``_``; raise `ProtocolError` otherwise."""
    if not isinstance(fleet, str) or not _FLEET_RE.match(fleet):
        raise ProtocolError(f"must be 1-64 letters, digits, '-' or '_' (got {fleet!r})", "fleet")
    return fleet


def _uav_chunk(uav: int) -> str:
    return str(_int("uav", uav, 1, MAX_UAV))


def _chunks(what: str, parts: tuple[str, ...]) -> str:
    for part in parts:
        if not isinstance(part, str) or not (part in ("*", "**") or _CHUNK_RE.match(part)):
            raise ProtocolError(f"key part must be '*', '**' or 1-64 of [A-Za-z0-9_.-] (got {part!r})", what)
    return "/".join(parts)


def fleet_prefix(fleet: str) -> str:
    """``neurotwin/<fleet>``."""
    return f"{ROOT}/{validate_fleet(fleet)}"


def ref_key(fleet: str, uav: int) -> str:
    """``neurotwin/<fleet>/uav/<id>/ref``: `Reference` from the cloud to one edge."""
    return f"{fleet_prefix(fleet)}/uav/{_uav_chunk(uav)}/ref"


def state_key(fleet: str, uav: int) -> str:
    """``neurotwin/<fleet>/uav/<id>/state``: `StateBatch` telemetry from one edge."""
    return f"{fleet_prefix(fleet)}/uav/{_uav_chunk(uav)}/state"


def uav_alive_key(fleet: str, uav: int) -> str:
    """``neurotwin/<fleet>/uav/<id>/alive``: liveliness token of one edge agent."""
    return f"{fleet_prefix(fleet)}/uav/{_uav_chunk(uav)}/alive"


def cloud_alive_key(fleet: str) -> str:
    """``neurotwin/<fleet>/cloud/alive``: liveliness token of the cloud service."""
    return f"{fleet_prefix(fleet)}/cloud/alive"


def scenario_key(fleet: str) -> str:
    """``neurotwin/<fleet>/scenario``: queryable serving the scenario."""
    return f"{fleet_prefix(fleet)}/scenario"


def sim_key(fleet: str, *parts: str) -> str:
    """``neurotwin/<fleet>/sim/<parts...>`` (harness traffic; parts may be ``*`` / ``**``)."""
    return f"{fleet_prefix(fleet)}/sim/{_chunks('sim', parts or ('**',))}"


def chaos_key(fleet: str, *parts: str) -> str:
    """``neurotwin/<fleet>/chaos/<parts...>`` (fault commands; parts may be ``*`` / ``**``)."""
    return f"{fleet_prefix(fleet)}/chaos/{_chunks('chaos', parts or ('**',))}"


def tick_key(fleet: str) -> str:
    """``neurotwin/<fleet>/sim/tick``: the lockstep clock's `Tick`."""
    return sim_key(fleet, "tick")


def ack_key(fleet: str, name: str) -> str:
    """``neurotwin/<fleet>/sim/ack/<name>``: a service's `Ack` (``name='*'`` to watch all)."""
    return sim_key(fleet, "ack", name)


def refs_wildcard(fleet: str) -> str:
    """``neurotwin/<fleet>/uav/*/ref``."""
    return f"{fleet_prefix(fleet)}/uav/*/ref"


def states_wildcard(fleet: str) -> str:
    """``neurotwin/<fleet>/uav/*/state``."""
    return f"{fleet_prefix(fleet)}/uav/*/state"


def uav_alive_wildcard(fleet: str) -> str:
    """``neurotwin/<fleet>/uav/*/alive``."""
    return f"{fleet_prefix(fleet)}/uav/*/alive"


def control_wildcard(fleet: str) -> str:
    """``neurotwin/<fleet>/uav/**``: everything per-UAV (ref, state)."""
    return f"{fleet_prefix(fleet)}/uav/**"


def fleet_wildcard(fleet: str) -> str:
    """``neurotwin/<fleet>/**``."""
    return f"{fleet_prefix(fleet)}/**"


def uav_id_from_key(key: str) -> int | None:
    """The UAV id in ``neurotwin/<fleet>/uav/<id>/...``, or None if ``key`` is not such a key."""
    if not isinstance(key, str):
        return None
    parts = key.split("/")
    if len(parts) < 5 or parts[0] != ROOT or parts[2] != "uav" or not _FLEET_RE.match(parts[1]):
        return None
    chunk = parts[3]
    if not chunk.isascii() or not chunk.isdigit() or chunk.startswith("0") or len(chunk) > 7:
        return None
    uav = int(chunk)
    return uav if 1 <= uav <= MAX_UAV else None


@lru_cache(maxsize=4096)
def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a and not b:
        return True
    if a and a[0] == "**":
        return _intersects(a[1:], b) or (bool(b) and _intersects(a, b[1:]))
    if b and b[0] == "**":
        return _intersects(a, b[1:]) or (bool(a) and _intersects(a[1:], b))
    if not a or not b:
        return False
    if a[0] == b[0] or a[0] == "*" or b[0] == "*":
        return _intersects(a[1:], b[1:])
    return False


def key_intersects(a: str, b: str) -> bool:
    """Whether two key expressions share a key (``*`` = one chunk, ``**`` = zero or more chunks).

    Covers the wildcards this project uses; Zenoh's in-chunk ``$*`` is not supported.
    """
    return _intersects(tuple(a.split("/")), tuple(b.split("/")))


# --------------------------------------------------------------------------- validation helpers


def _int(field: str, x: Any, lo: int, hi: int = MAX_INT) -> int:
    if type(x) is int and lo <= x <= hi:  # fast path (the common case): a plain int in range
        return x
    if isinstance(x, bool | np.bool_) or not isinstance(x, int | np.integer):
        raise ProtocolError(f"must be an integer (got {type(x).__name__})", field)
    x = int(x)
    if not lo <= x <= hi:
        raise ProtocolError(f"out of range [{lo}, {hi}] (got {x})", field)
    return x


def _bool(field: str, x: Any) -> bool:
    if x is True or x is False:
        return x
    if not isinstance(x, bool | np.bool_):
        raise ProtocolError(f"must be a bool (got {type(x).__name__})", field)
    return bool(x)


def _str(field: str, x: Any, allowed: tuple[str, ...] | None = None) -> str:
    if not isinstance(x, str):
        raise ProtocolError(f"must be a string (got {type(x).__name__})", field)
    if allowed is not None and x not in allowed:
        raise ProtocolError(f"must be one of {allowed} (got {x[:MAX_STR]!r})", field)
    if not 1 <= len(x) <= MAX_STR:
        raise ProtocolError(f"length must be 1..{MAX_STR} (got {len(x)})", field)
    return x


def _floats(field: str, x: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A read-only ``<f8`` array of ``shape`` that nothing else can change (a copy, or a decoded
    view of immutable payload bytes), with finite entries, |x| <= MAX_ABS."""
    if type(x) is np.ndarray and x.dtype == _F8 and _views_bytes(x):
        return _check_floats(field, x, shape)  # decoded: a view of the immutable payload, no copy needed
    if isinstance(x, bytes | bytearray | memoryview | str):
        raise ProtocolError("must be an array of numbers, not bytes/str", field)
    try:
        a = np.array(x, dtype=_F8)  # a copy: nothing else can change it
    except (TypeError, ValueError, OverflowError) as e:
        raise ProtocolError(f"not a numeric array ({e})", field) from None
    return _check_floats(field, a, shape)


def _views_bytes(a: np.ndarray) -> bool:
    """Whether ``a`` is a view of an immutable ``bytes`` object (a decoded payload): such an array
    can be kept as it is -- nobody can change it (it is read-only, and numpy refuses to make it
    writeable)."""
    base = a.base
    while isinstance(base, np.ndarray):
        base = base.base
    return isinstance(base, bytes)


def _check_floats(field: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if a.shape != shape:
        raise ProtocolError(f"shape must be {shape} (got {a.shape})", field)
    a = _bounded(field, a)
    a.setflags(write=False)
    return a


def _within(a: np.ndarray) -> bool:
    """Whether every entry is finite with |x| <= MAX_ABS (NaN fails every comparison)."""
    if a.size <= _SMALL:
        xs = a.ravel().tolist()  # sum(|x|) <= MAX_ABS / 2 bounds every |x| whatever the rounding
        return sum(map(abs, xs)) <= MAX_ABS / 2 or all(-MAX_ABS <= x <= MAX_ABS for x in xs)
    return bool(a.max() <= MAX_ABS) and bool(a.min() >= -MAX_ABS)


def _bounded(field: str, a: np.ndarray) -> np.ndarray:
    """``a`` if `_within`, else a `ProtocolError` saying why."""
    if not _within(a):
        if not np.isfinite(a).all():
            raise ProtocolError("non-finite value (NaN or inf)", field)
        raise ProtocolError(f"|value| exceeds {MAX_ABS:g}", field)
    return a


def _ints(field: str, x: Any, n: int) -> np.ndarray:
    """A read-only ``<i4`` array of length ``n`` with entries >= 0."""
    a = _int_array_fast(x, (n,), _I4, 0, _I4_MAX)
    if a is not None:
        return a
    if isinstance(x, bytes | bytearray | memoryview | str):
        raise ProtocolError("must be an array of integers, not bytes/str", field)
    try:
        raw = np.array(x)
    except (TypeError, ValueError, OverflowError) as e:
        raise ProtocolError(f"not an integer array ({e})", field) from None
    if raw.shape != (n,):
        raise ProtocolError(f"shape must be {(n,)} (got {raw.shape})", field)
    if raw.size and raw.dtype.kind not in "iu":
        raise ProtocolError(f"must hold integers (got dtype {raw.dtype})", field)
    if raw.size and (raw.min() < 0 or raw.max() > np.iinfo(_I4).max):
        raise ProtocolError("entries must be in [0, 2**31-1]", field)
    a = raw.astype(_I4)
    a.setflags(write=False)
    return a


def _in_range(a: np.ndarray, lo: int, hi: int) -> bool:
    """Whether every entry of the integer array ``a`` is in [lo, hi]."""
    if a.size <= _SMALL:
        xs = a.ravel().tolist()
        return not xs or (lo <= min(xs) and max(xs) <= hi)
    return bool(a.min() >= lo) and bool(a.max() <= hi)


def _int_array_fast(x: Any, shape: tuple[int, ...], dtype: np.dtype, lo: int, hi: int) -> np.ndarray | None:
    """Fast path of an integer array check: ``x`` as a read-only array of ``dtype`` if it already is
    an integer ndarray of ``shape`` with entries in [lo, hi] (copied unless it is a ``dtype`` view
    of immutable bytes); None otherwise, for the caller's precise checks."""
    if type(x) is not np.ndarray or x.shape != shape or x.dtype.kind not in "iu" or not _in_range(x, lo, hi):
        return None
    if x.dtype == dtype and _views_bytes(x):
        return x  # decoded: a read-only view of the immutable payload
    a = x.astype(dtype)
    a.setflags(write=False)
    return a


def _bin(field: str, x: Any, dtype: np.dtype, *shape: int) -> np.ndarray:
    """A read-only array of ``dtype`` and ``shape``, a view of the msgpack bin ``x`` of exactly that size."""
    count = math.prod(shape)
    if not isinstance(x, bytes):
        raise ProtocolError(f"must be msgpack bin (got {type(x).__name__})", field)
    if len(x) != count * dtype.itemsize:
        raise ProtocolError(f"expected {count} x {dtype.str} = {count * dtype.itemsize} bytes (got {len(x)})", field)
    return np.ndarray(shape, dtype, x)


def _unpack(payload: Any, kind: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict:
    """msgpack-decode ``payload`` into a map of ``kind`` with exactly the given fields."""
    return _check_map(_load(payload), kind, required, optional)


def _load(payload: Any) -> Any:
    """msgpack-decode a payload of at most ``MAX_PAYLOAD_BYTES`` (any object; not yet checked)."""
    return _decode(Any, payload)


def _check_map(obj: Any, kind: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict:
    """``obj`` must be a map of ``kind`` (schema version, kind) with exactly the given fields."""
    if type(obj) is dict and type(obj.get("v")) is int and obj["v"] == SCHEMA_VERSION and obj.get("k") == kind:
        needed, allowed = _field_sets(required, optional)
        keys = obj.keys()
        if keys >= needed and keys <= allowed:  # fast path; the checks below give the precise error
            return obj
    if not isinstance(obj, dict):
        raise ProtocolError(f"not a msgpack map (got {type(obj).__name__})")
    if "v" not in obj:
        raise ProtocolError("missing schema version", "v")
    if obj["v"] != SCHEMA_VERSION or isinstance(obj["v"], bool):
        raise ProtocolError(f"unsupported schema version {obj['v']!r} (expected {SCHEMA_VERSION})", "v")
    if obj.get("k") != kind:
        raise ProtocolError(f"wrong message kind {obj.get('k')!r} (expected {kind!r})", "k")
    allowed = {"v", "k", *required, *optional}
    extra = [k for k in obj if k not in allowed]
    if extra:
        raise ProtocolError("unexpected field", str(extra[0])[:MAX_STR])
    for f in required:
        if f not in obj:
            raise ProtocolError("missing field", f)
    return obj


@lru_cache(maxsize=128)
def _field_sets(required: tuple[str, ...], optional: tuple[str, ...]) -> tuple[frozenset[str], frozenset[str]]:
    """The keys a map must have, and the keys it may have."""
    needed = frozenset(("v", "k", *required))
    return needed, needed | frozenset(optional)


_ENCODER = msgspec.msgpack.Encoder()


def _pack(obj: dict) -> bytes:
    """Standard msgpack, the bytes of ``msgpack.packb(obj, use_bin_type=True)`` (tests/test_wire_bytes.py)."""
    return _ENCODER.encode(obj)


# --------------------------------------------------------------------------- wire schemas

Uav = Annotated[int, Meta(ge=1, le=MAX_UAV)]
Count = Annotated[int, Meta(ge=0, le=MAX_INT)]
Text = Annotated[str, Meta(min_length=1, max_length=MAX_STR)]


class _Wire(Struct, forbid_unknown_fields=True, gc=False):
    """A message map as msgspec checks it: exact msgpack types, bounds, no unknown or missing field."""

    v: Literal[1]


class _RefWire(_Wire):
    k: Literal["ref"]
    uav: Uav
    step: Count
    seq: Count
    u: bytes
    sender: Text
    twin: bytes | None = None
    mac: Annotated[bytes, Meta(min_length=1, max_length=MAX_MAC)] | None = None


class _StateWire(_Wire):
    k: Literal["state"]
    uav: Uav
    seq: Count
    step0: Count
    n: Annotated[int, Meta(ge=1, le=MAX_BATCH)]
    p: bytes
    vel: bytes
    u_hat: bytes
    spikes: bytes
    weight_updates: Count
    mode: Literal["track", "hold", "failsafe"]
    ref_seq: Annotated[int, Meta(ge=-1, le=MAX_INT)]
    rejected: Count


class _TickWire(_Wire):
    k: Literal["tick"]
    seq: Count
    step0: Count
    n: Annotated[int, Meta(ge=0, le=MAX_BATCH)]
    need_refs: dict[int, int]  # ranges checked by `_need`, whose errors name the UAV
    need_states: dict[int, int]
    stop: bool
    active: list[Uav] = []
    cloud_up: bool = True
    cloud_epoch: Count = 0


class _TicksWire(_Wire):
    k: Literal["ticks"]
    ticks: Annotated[list[_TickWire], Meta(min_length=1, max_length=MAX_TICKS_PER_BUNDLE)]


class _AckWire(_Wire):
    k: Literal["ack"]
    name: Text
    tick_seq: Count


class _Head(Struct, gc=False):
    v: Any = None
    k: Any = None


_DECODER = {c: msgspec.msgpack.Decoder(c) for c in (_RefWire, _StateWire, _TickWire, _TicksWire, _AckWire, _Head, Any)}
_WIRE_NAME = {"vel": "v"}  # wire spelling -> message field, where they differ
_AT = " - at `"
_FIELD_ERRORS = {"Object missing required field": "missing field", "Object contains unknown field": "unexpected field"}


def _decode(schema: type[T], payload: Any) -> T:
    """``payload`` (at most MAX_PAYLOAD_BYTES of msgpack) decoded and checked against ``schema``."""
    if type(payload) is not bytes and not isinstance(payload, bytearray | memoryview):
        raise ProtocolError(f"must be bytes (got {type(payload).__name__})")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"too large ({len(payload)} > {MAX_PAYLOAD_BYTES} bytes)")
    try:
        return _DECODER[schema].decode(payload)
    except msgspec.ValidationError as e:
        raise _named(str(e)) from None
    except (msgspec.DecodeError, RecursionError) as e:  # (RecursionError: nested too deep)
        raise ProtocolError(f"not valid msgpack ({e})") from None


def _named(error: str) -> ProtocolError:
    """A msgspec validation error as a `ProtocolError` naming the field (``"Expected `int` >= 1 - at
    `$.uav`"`` -> ``uav: Expected `int` >= 1``; a bad map key of ``need_refs`` is ``need_refs.key``)."""
    reason, _, where = error.partition(_AT)
    is_key = where.startswith("key` in `")
    path = where.removeprefix("key` in `").removesuffix("`").removeprefix("$").removeprefix(".")
    path = _WIRE_NAME.get(path, path)
    for start, what in _FIELD_ERRORS.items():
        if reason.startswith(start):  # "Object missing required field `step`"
            name = reason[len(start):].strip(" `")[:MAX_STR]
            return ProtocolError(what, f"{path}.{name}" if path else _WIRE_NAME.get(name, name))
    reason = reason.replace("`bytes`", "msgpack bin")
    if is_key:
        return ProtocolError(reason, f"{path}.key" if path else "payload")
    return ProtocolError(reason, path or "payload")


def _f8(field: str, raw: bytes, *shape: int) -> np.ndarray:
    """The decoded ``<f8`` array of ``shape`` in ``raw`` (a read-only view), finite within MAX_ABS."""
    return _bounded(field, _bin(field, raw, _F8, *shape))


class _Message:
    """Equality and hash by encoded bytes (bit-exact for arrays).

    A subclass validates in `_check` (all its fields in, the validated fields out), which the
    dataclass constructor runs; decoders (and other hot paths) build with
    ``X._from_checked(X._check(...))``, which skips the dataclass ``__init__``."""

    @staticmethod
    def _check(**fields: Any) -> dict[str, Any]:
        return fields

    def __post_init__(self) -> None:
        d = self.__dict__
        d.update(self._check(**d))

    @classmethod
    def _from_checked(cls, fields: dict[str, Any]) -> Self:
        """A message from the output of `_check` (private: nothing is validated here)."""
        obj = object.__new__(cls)
        obj.__dict__.update(fields)
        return obj

    def encode(self) -> bytes:  # pragma: no cover - overridden
        raise NotImplementedError

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.encode() == other.encode()  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash(self.encode())


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


# --------------------------------------------------------------------------- Reference


@dataclass(frozen=True, eq=False)
class Reference(_Message):
    """Cloud -> edge control reference for one step (key ``uav/<id>/ref``).

    ``u`` is the control input u_i of eq. 7-10 (3 floats). ``seq`` counts references sent to this
    UAV from 0. ``twin`` optionally carries the virtual twin's state ``[p, v]`` (6 floats).
    ``mac`` is reserved for an HMAC over `unsigned_bytes` (encoded only when set).
    """

    uav: int
    step: int
    seq: int
    u: np.ndarray
    sender: str = "cloud"
    twin: np.ndarray | None = None
    mac: bytes | None = None

    @staticmethod
    def _check(uav: Any, step: Any, seq: Any, u: Any, sender: Any, twin: Any, mac: Any) -> dict[str, Any]:
        fields = {
            "uav": _int("uav", uav, 1, MAX_UAV),
            "step": _int("step", step, 0),
            "seq": _int("seq", seq, 0),
            "u": _floats("u", u, (3,)),
            "sender": _str("sender", sender),
            "twin": None if twin is None else _floats("twin", twin, (6,)),
            "mac": mac,
        }
        if mac is not None and (not isinstance(mac, bytes) or not 1 <= len(mac) <= MAX_MAC):
            raise ProtocolError(f"must be 1..{MAX_MAC} bytes", "mac")
        return fields

    @property
    def twin_p(self) -> np.ndarray | None:
        return None if self.twin is None else self.twin[:3]

    @property
    def twin_v(self) -> np.ndarray | None:
        return None if self.twin is None else self.twin[3:]

    def _map(self) -> dict:
        m: dict[str, Any] = {
            "v": SCHEMA_VERSION,
            "k": "ref",
            "uav": self.uav,
            "step": self.step,
            "seq": self.seq,
            "u": self.u.tobytes(),
            "sender": self.sender,
        }
        if self.twin is not None:
            m["twin"] = self.twin.tobytes()
        return m

    def unsigned_bytes(self) -> bytes:
        """The encoding without ``mac``: what a later HMAC signs."""
        return _pack(self._map())

    def encode(self) -> bytes:
        m = self._map()
        if self.mac is not None:
            m["mac"] = self.mac
        return _pack(m)


def reference_map(uav: Any, step: Any, seq: Any, u: Any, sender: Any) -> dict[str, Any] | None:
    """The wire map of ``Reference(uav=uav, step=step, seq=seq, u=u, sender=sender)`` (no twin, no
    mac) when the fields need neither conversion nor the precise checks: plain in-range ints, a small
    finite ``<f8`` ``u`` of shape (3,) (the bound of `_floats`'s fast path), a valid sender. Else
    None: then build the `Reference`, which converts, validates and raises as ever. The sender's hot
    path (the cloud builds one per UAV per send step, and the edges wait on them); the same bytes."""
    if not (type(uav) is int and 1 <= uav <= MAX_UAV and type(step) is int and step >= 0
            and type(seq) is int and seq >= 0 and type(sender) is str and 1 <= len(sender) <= MAX_STR
            and type(u) is np.ndarray and u.dtype == _F8 and u.shape == (3,)
            and sum(map(abs, u.tolist())) <= MAX_ABS / 2):  # NaN and inf fail this too
        return None
    return {"v": SCHEMA_VERSION, "k": "ref", "uav": uav, "step": step, "seq": seq, "u": u.tobytes(), "sender": sender}


def encode_reference(uav: Any, step: Any, seq: Any, u: Any, sender: Any = "cloud") -> bytes:
    """``Reference(uav=..., step=..., seq=..., u=..., sender=...).encode()``, without the object
    when `reference_map` allows."""
    m = reference_map(uav, step, seq, u, sender)
    if m is None:
        return Reference(uav=uav, step=step, seq=seq, u=u, sender=sender).encode()
    return _pack(m)


def decode_reference(payload: bytes, uav: int | None = None) -> Reference:
    """Decode a `Reference`; if ``uav`` is given, the message must be for that UAV."""
    w = _decode(_RefWire, payload)
    _expect_uav(w.uav, uav)
    return Reference._from_checked({
        "uav": w.uav, "step": w.step, "seq": w.seq, "u": _f8("u", w.u, 3), "sender": w.sender,
        "twin": None if w.twin is None else _f8("twin", w.twin, 6), "mac": w.mac,
    })


def _expect_uav(got: int, expected: int | None) -> None:
    if expected is not None and got != expected:
        raise ProtocolError(f"expected UAV {expected} (got {got})", "uav")


# --------------------------------------------------------------------------- StateBatch


@dataclass(frozen=True, eq=False)
class StateBatch(_Message):
    """Edge -> cloud/recorder telemetry for ``n`` steps (key ``uav/<id>/state``).

    ``p[k], v[k]`` (shape (n+1, 3)) are the state at step ``step0 + k``: row 0 is the state before
    the first step, row k the state after step ``step0 + k - 1``. ``u_hat[k]`` (n, 3) is the SNN
    output applied at step ``step0 + k`` and ``spikes[k]`` its spike count. ``seq`` counts
    batches from this edge; ``weight_updates`` and ``rejected`` are cumulative; ``ref_seq`` is
    the last reference seq received (-1 if none).
    """

    uav: int
    seq: int
    step0: int
    n: int
    p: np.ndarray
    v: np.ndarray
    u_hat: np.ndarray
    spikes: np.ndarray
    weight_updates: int = 0
    mode: str = "track"
    ref_seq: int = -1
    rejected: int = 0

    @staticmethod
    def _check(uav: Any, seq: Any, step0: Any, n: Any, p: Any, v: Any, u_hat: Any, spikes: Any, weight_updates: Any,
               mode: Any, ref_seq: Any, rejected: Any) -> dict[str, Any]:
        uav = _int("uav", uav, 1, MAX_UAV)
        seq = _int("seq", seq, 0)
        step0 = _int("step0", step0, 0)
        n = _int("n", n, 1, MAX_BATCH)
        return {
            "uav": uav,
            "seq": seq,
            "step0": step0,
            "n": n,
            "p": _floats("p", p, (n + 1, 3)),
            "v": _floats("v", v, (n + 1, 3)),
            "u_hat": _floats("u_hat", u_hat, (n, 3)),
            "spikes": _ints("spikes", spikes, n),
            "weight_updates": _int("weight_updates", weight_updates, 0),
            "mode": _str("mode", mode, MODES),
            "ref_seq": _int("ref_seq", ref_seq, -1),
            "rejected": _int("rejected", rejected, 0),
        }

    @property
    def last_step(self) -> int:
        """The step index of the last state row (``step0 + n``)."""
        return self.step0 + self.n

    def encode(self) -> bytes:
        return _pack(
            {
                "v": SCHEMA_VERSION,
                "k": "state",
                "uav": self.uav,
                "seq": self.seq,
                "step0": self.step0,
                "n": self.n,
                "p": self.p.tobytes(),
                "vel": self.v.tobytes(),
                "u_hat": self.u_hat.tobytes(),
                "spikes": self.spikes.tobytes(),
                "weight_updates": self.weight_updates,
                "mode": self.mode,
                "ref_seq": self.ref_seq,
                "rejected": self.rejected,
            }
        )


def decode_state(payload: bytes, uav: int | None = None) -> StateBatch:
    """Decode a `StateBatch`; if ``uav`` is given, the message must be from that UAV.

    On the wire the velocity ``v`` is spelled ``vel`` (``v`` is the schema version); errors name
    the dataclass field.
    """
    w = _decode(_StateWire, payload)
    _expect_uav(w.uav, uav)
    n = w.n
    spikes = _bin("spikes", w.spikes, _I4, n)
    if not _in_range(spikes, 0, _I4_MAX):
        raise ProtocolError("entries must be >= 0", "spikes")
    arrays = {f: _bin(f, raw, _F8, rows, 3) for f, raw, rows in (("p", w.p, n + 1), ("v", w.vel, n + 1),
                                                                  ("u_hat", w.u_hat, n))}
    if not _within(np.frombuffer(w.p + w.vel + w.u_hat, _F8)):  # one check for all three; then name the bad one
        for f, a in arrays.items():
            _bounded(f, a)
    return StateBatch._from_checked({
        "uav": w.uav, "seq": w.seq, "step0": w.step0, "n": n, **arrays, "spikes": spikes,
        "weight_updates": w.weight_updates, "mode": w.mode, "ref_seq": w.ref_seq, "rejected": w.rejected,
    })


# --------------------------------------------------------------------------- Tick / Ack


def _need(field: str, x: Any) -> Mapping[int, int]:
    if type(x) is not dict and not isinstance(x, Mapping):  # (an ABC check is slow: a dict first)
        raise ProtocolError(f"must be a map uav -> seq (got {type(x).__name__})", field)
    out: dict[int, int] = {}
    ordered, last = True, 0  # keys usually come in ascending order: then no sort is needed
    for k, s in x.items():
        if not (type(k) is int and type(s) is int and 1 <= k <= MAX_UAV and -1 <= s <= MAX_INT):
            s = _int(f"{field}[{k}]", s, -1)  # the precise checks (value first, as ever)
            k = _int(f"{field}.key", k, 1, MAX_UAV)
        out[k] = s
        if k <= last:
            ordered = False
        last = k
    return MappingProxyType(out if ordered else dict(sorted(out.items())))


def _uav_ids(field: str, x: Any) -> tuple[int, ...]:
    """Sorted distinct UAV ids."""
    if not isinstance(x, list | tuple):
        raise ProtocolError(f"must be a list of UAV ids (got {type(x).__name__})", field)
    last = 0
    for u in x:  # fast path: plain ints, ascending; the general form below gives the precise error
        if not (type(u) is int and last < u <= MAX_UAV):
            return tuple(sorted({_int(field, u, 1, MAX_UAV) for u in x}))
        last = u
    return x if type(x) is tuple else tuple(x)


@dataclass(frozen=True, eq=False)
class Tick(_Message):
    """Lockstep clock tick (key ``sim/tick``): run steps ``step0 .. step0+n-1``.

    ``need_refs[uav]`` is the reference seq edge ``uav`` must hold before stepping ``step0``;
    ``need_states[uav]`` the state seq the cloud must hold first (-1: nothing needed). Making
    every dependency explicit keeps a run deterministic whatever the arrival order.

    Membership, as the clock saw it from liveliness when it issued the tick (so every service
    changes it at the same step): ``active`` lists the UAVs in the fleet (empty: all), and
    ``cloud_up`` says whether the cloud serves this tick (when False no edge waits for it).
    ``cloud_epoch`` counts the cloud's appearances the clock had seen (1: the first cloud, 2 after
    a restart; 0: not counted): an edge that has seen fewer waits for the cloud the clock saw
    instead of flying on because it still thinks the cloud is gone.
    """

    seq: int
    step0: int
    n: int = 1
    need_refs: Mapping[int, int] = dc_field(default_factory=dict)
    need_states: Mapping[int, int] = dc_field(default_factory=dict)
    stop: bool = False
    active: tuple[int, ...] = ()
    cloud_up: bool = True
    cloud_epoch: int = 0

    @staticmethod
    def _check(seq: Any, step0: Any, n: Any, need_refs: Any, need_states: Any, stop: Any, active: Any,
               cloud_up: Any, cloud_epoch: Any = 0) -> dict[str, Any]:
        fields = {
            "seq": _int("seq", seq, 0),
            "step0": _int("step0", step0, 0),
            "n": _int("n", n, 0, MAX_BATCH),
            "need_refs": _need("need_refs", need_refs),
            "need_states": _need("need_states", need_states),
            "stop": _bool("stop", stop),
            "cloud_up": _bool("cloud_up", cloud_up),
            "cloud_epoch": _int("cloud_epoch", cloud_epoch, 0),
        }
        fields["active"] = _uav_ids("active", active)
        return fields

    def _map(self) -> dict:
        return {
            "v": SCHEMA_VERSION,
            "k": "tick",
            "seq": self.seq,
            "step0": self.step0,
            "n": self.n,
            "need_refs": dict(self.need_refs),
            "need_states": dict(self.need_states),
            "stop": self.stop,
            "active": list(self.active),
            "cloud_up": self.cloud_up,
            "cloud_epoch": self.cloud_epoch,
        }

    def encode(self) -> bytes:
        return _pack(self._map())


def _tick_of(w: _TickWire) -> Tick:
    ids = w.active
    return Tick._from_checked({
        "seq": w.seq, "step0": w.step0, "n": w.n, "need_refs": _decoded_need("need_refs", w.need_refs),
        "need_states": _decoded_need("need_states", w.need_states), "stop": w.stop,
        "active": tuple(ids) if ids == sorted(set(ids)) else tuple(sorted(set(ids))), "cloud_up": w.cloud_up,
        "cloud_epoch": w.cloud_epoch,
    })


def _decoded_need(field: str, d: dict[int, int]) -> Mapping[int, int]:
    """`_need` of a decoded map, whose keys and values the schema made plain ints: bounds and order
    checked by builtins; a bad entry goes to `_need`, which names it."""
    if d and not (min(d) >= 1 and max(d) <= MAX_UAV and min(d.values()) >= -1 and max(d.values()) <= MAX_INT):
        return _need(field, d)  # raises
    keys = list(d)
    return MappingProxyType(d if keys == sorted(keys) else dict(sorted(d.items())))


def decode_tick(payload: bytes) -> Tick:
    """Decode a `Tick`."""
    return _tick_of(_decode(_TickWire, payload))



@dataclass(frozen=True, eq=False)
class TickBundle(_Message):
    """Consecutive lockstep ticks in one message (key ``sim/tick``, kind ``"ticks"``).

    The clock issues ticks ahead of the fleet; sending a few at once costs every service one
    delivery instead of one per tick (a delivery through the router is most of a batch's cost on a
    small machine). ``ticks`` hold consecutive seqs; a stop tick, if any, is the last."""

    ticks: tuple[Tick, ...]

    @staticmethod
    def _check(ticks: Any) -> dict[str, Any]:
        ticks = tuple(ticks)
        if _is_bundle(ticks):  # fast path; the checks below give the precise error
            return {"ticks": ticks}
        if not 1 <= len(ticks) <= MAX_TICKS_PER_BUNDLE or not all(isinstance(t, Tick) for t in ticks):
            raise ProtocolError(f"must hold 1..{MAX_TICKS_PER_BUNDLE} ticks", "ticks")
        if any(b.seq != a.seq + 1 for a, b in zip(ticks, ticks[1:], strict=False)):
            raise ProtocolError("tick seqs must be consecutive", "ticks")
        if any(t.stop for t in ticks[:-1]):
            raise ProtocolError("only the last tick may be the stop tick", "ticks")
        return {"ticks": ticks}

    def encode(self) -> bytes:
        return _pack({"v": SCHEMA_VERSION, "k": "ticks", "ticks": [t._map() for t in self.ticks]})


def _is_bundle(ticks: tuple[Any, ...]) -> bool:
    """Fast test: 1..MAX_TICKS_PER_BUNDLE ticks with consecutive seqs, none but the last a stop tick."""
    if not 1 <= len(ticks) <= MAX_TICKS_PER_BUNDLE:
        return False
    prev = None
    for t in ticks:
        if type(t) is not Tick or (prev is not None and (prev.stop or t.seq != prev.seq + 1)):
            return False
        prev = t
    return True


def decode_ticks(payload: bytes) -> tuple[Tick, ...]:
    """Decode what the clock puts on ``sim/tick``: one `Tick` or a `TickBundle`, as a tuple of ticks.

    Memoised on the payload (ticks are immutable): a service and its chaos link both read every
    tick delivery, and decode it once."""
    if not isinstance(payload, bytes):
        raise ProtocolError(f"must be bytes (got {type(payload).__name__})")
    return _decode_ticks_memo(payload)


@lru_cache(maxsize=8)
def _decode_ticks_memo(payload: bytes) -> tuple[Tick, ...]:
    try:
        return decode_tick_bundle(payload).ticks
    except ProtocolError as e:
        if e.field != "k":
            raise
    return (decode_tick(payload),)  # not a bundle: then a single tick


def decode_tick_bundle(payload: bytes) -> TickBundle:
    """Decode a `TickBundle`."""
    ticks = [_tick_of(t) for t in _decode(_TicksWire, payload).ticks]
    return TickBundle._from_checked(TickBundle._check(ticks=ticks))


@dataclass(frozen=True, eq=False)
class Ack(_Message):
    """A service finished tick ``tick_seq`` (key ``sim/ack/<name>``)."""

    name: str
    tick_seq: int

    @staticmethod
    def _check(name: Any, tick_seq: Any) -> dict[str, Any]:
        return {"name": _str("name", name), "tick_seq": _int("tick_seq", tick_seq, 0)}

    def encode(self) -> bytes:
        return _pack({"v": SCHEMA_VERSION, "k": "ack", "name": self.name, "tick_seq": self.tick_seq})


def decode_ack(payload: bytes) -> Ack:
    """Decode an `Ack`."""
    w = _decode(_AckWire, payload)
    return Ack._from_checked({"name": w.name, "tick_seq": w.tick_seq})


Message = Reference | StateBatch | Tick | TickBundle | Ack
_DECODERS: dict[str, Callable[[bytes], Any]] = {
    "ref": decode_reference,
    "state": decode_state,
    "tick": decode_tick,
    "ticks": decode_tick_bundle,
    "ack": decode_ack,
}


def peek_kind(payload: bytes) -> str | None:
    """The ``k`` field of a payload if it is a v1 msgpack map with a known kind, else None."""
    try:
        head = _decode(_Head, payload)
    except ProtocolError:
        return None
    ok = type(head.v) is int and head.v == SCHEMA_VERSION and isinstance(head.k, str) and head.k in _DECODERS
    return head.k if ok else None


def decode_any(payload: bytes) -> Message:
    """Decode any message by its ``k`` field."""
    head = _decode(_Head, payload)
    if type(head.v) is not int or head.v != SCHEMA_VERSION:
        raise ProtocolError(f"unsupported schema version {head.v!r:.{MAX_STR}} (expected {SCHEMA_VERSION})", "v")
    if not isinstance(head.k, str) or head.k not in _DECODERS:
        raise ProtocolError(f"unknown message kind {head.k!r:.{MAX_STR}}", "k")
    return _DECODERS[head.k](payload)


# --------------------------------------------------------------------------- counting



class DecodeStats:
    """Counts accepted payloads and rejections by field, for services that must not raise.

    ``stats.decode(decode_reference, payload, uav=3)`` returns the message or None.
    Thread-safe (Zenoh callbacks run on Zenoh's threads).
    """

    def __init__(self) -> None:
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.last_error: ProtocolError | None = None
        self._lock = threading.Lock()

    def decode(self, decoder: Callable[..., T], payload: bytes, **kwargs: Any) -> T | None:
        try:
            msg = decoder(payload, **kwargs)
        except ProtocolError as e:
            self.reject(e)
            return None
        with self._lock:
            self.accepted += 1
        return msg

    def reject(self, err: ProtocolError) -> None:
        with self._lock:
            self.rejected[err.field] += 1
            self.last_error = err

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, Any]:
        with self._lock:
            return {
                "accepted": self.accepted,
                "rejected": self.rejected_total,
                "rejected_by_field": dict(self.rejected),
            }
