"""Fault models: one small, composable type per fault (in the manner of toxiproxy's toxics). Pure.

A model decides the `Fate` of one control-link message from a `Draw` (the message's
seeded random numbers) and the message's time ``t`` (its step in lockstep, seconds in realtime)
and payload size::

    fate = Loss(rate=0.2).decide(Draw(seed, "f0", "uav/3/ref", seq), t, size)

`Draw` hashes ``(seed, fault id, link, seq, salt)`` into uniforms in [0, 1): a decision depends
only on those, never on arrival order or wall time, so an experiment replays exactly. Two models
are stateful by nature and say so: `GilbertElliott` (a Markov chain over the link's seqs, still a
pure function of ``(seed, link, seq)``: the chain is recomputed from seq 0 and cached) and
`Bandwidth` (a token bucket over the sizes of the messages that went through it, deterministic when
the message stream is, as in lockstep).

Times are in the plan's units (steps or seconds, see `chaos.plan`); `rescale` converts a model's
time-valued parameters when a plan changes units.
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

__all__ = [
    "KINDS", "PASS", "Bandwidth", "ChaosError", "Corrupt", "Delay", "Draw", "Duplicate", "Fate", "FaultModel",
    "GilbertElliott", "Loss", "Partition", "Reorder", "burst_lengths", "corrupt_bytes",
]


class ChaosError(ValueError):
    """Invalid chaos input (fault, plan, experiment, command). ``field`` names the offending field."""

    def __init__(self, reason: str, field: str = "") -> None:
        super().__init__(f"{field}: {reason}" if field else reason)
        self.field = field
        self.reason = reason


# --------------------------------------------------------------------------- randomness


@dataclass(frozen=True)
class Draw:
    """The seeded random numbers of one message: ``u(salt)`` is uniform in [0, 1) and depends only on
    ``(seed, fault, link, seq, salt)`` (BLAKE2b, 53 bits)."""

    seed: int
    fault: str
    link: str
    seq: int

    def u(self, salt: int = 0) -> float:
        return _uniform(self.seed, self.fault, self.link, self.seq, salt)

    def at(self, seq: int) -> Draw:
        """The draw of another message on the same link."""
        return replace(self, seq=seq)


def _uniform(seed: int, fault: str, link: str, seq: int, salt: int) -> float:
    h = hashlib.blake2b(f"{fault}\x00{link}".encode(), digest_size=8,
                        salt=struct.pack("<q", seed & 0x7FFF_FFFF_FFFF_FFFF),
                        person=struct.pack("<qq", seq, salt))
    return (int.from_bytes(h.digest(), "little") >> 11) * (1.0 / (1 << 53))


# --------------------------------------------------------------------------- fate


@dataclass(frozen=True)
class Fate:
    """What happens to one message: dropped, held back ``delay`` time units, sent ``copies`` times,
    corrupted. ``reordered`` marks a delay meant to let later messages overtake this one."""

    drop: bool = False
    delay: float = 0.0
    copies: int = 1
    corrupt: bool = False
    reordered: bool = False

    def then(self, other: Fate) -> Fate:
        """Both fates applied: drop or corrupt if either does, delays add, duplicates add."""
        return Fate(drop=self.drop or other.drop, delay=self.delay + other.delay,
                    copies=self.copies + other.copies - 1, corrupt=self.corrupt or other.corrupt,
                    reordered=self.reordered or other.reordered)

    @property
    def intact(self) -> bool:
        return self == PASS


PASS = Fate()


# --------------------------------------------------------------------------- validation helpers


def _prob(name: str, x: Any) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not 0.0 <= float(x) <= 1.0:
        raise ChaosError(f"must be a probability in [0, 1] (got {x!r})", name)
    return float(x)


def _nonneg(name: str, x: Any, *, positive: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(float(x)):
        raise ChaosError(f"must be a finite number (got {x!r})", name)
    if float(x) < 0 or (positive and float(x) == 0):
        raise ChaosError(f"must be {'> 0' if positive else '>= 0'} (got {x!r})", name)
    return float(x)


def _count(name: str, x: Any, lo: int, hi: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
        raise ChaosError(f"must be a whole number in [{lo}, {hi}] (got {x!r})", name)
    return int(x)


class FaultModel:
    """Base of the fault models. ``kind`` is the TOML name; ``PARAMS`` the accepted fields."""

    kind: ClassVar[str] = ""
    PARAMS: ClassVar[tuple[str, ...]] = ()
    TIME_PARAMS: ClassVar[tuple[str, ...]] = ()  # scale with the time unit
    RATE_PARAMS: ClassVar[tuple[str, ...]] = ()  # scale with 1 / time unit
    PROB_PARAMS: ClassVar[tuple[str, ...]] = ()  # probabilities in [0, 1]

    def decide(self, draw: Draw, t: float, size: int) -> Fate:  # pragma: no cover - overridden
        raise NotImplementedError

    def rescale(self, factor: float) -> FaultModel:
        """The same fault with time-valued parameters multiplied by ``factor`` (new units per old unit)."""
        changes = {p: getattr(self, p) * factor for p in self.TIME_PARAMS if getattr(self, p) is not None}
        changes |= {p: getattr(self, p) / factor for p in self.RATE_PARAMS}
        return replace(self, **changes) if changes else self

    def params(self) -> dict[str, Any]:
        """The model's parameters as a TOML/JSON-able dict (``kind`` included)."""
        out: dict[str, Any] = {"kind": self.kind}
        for p in self.PARAMS:
            v = getattr(self, p)
            if v is not None:
                out[p] = v
        return out


# --------------------------------------------------------------------------- models


@dataclass(frozen=True)
class Loss(FaultModel):
    """Independent (Bernoulli) loss: drop when ``u < rate``."""

    rate: float

    kind: ClassVar[str] = "loss"
    PARAMS: ClassVar[tuple[str, ...]] = ("rate",)
    PROB_PARAMS: ClassVar[tuple[str, ...]] = ("rate",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate", _prob("rate", self.rate))

    def decide(self, draw: Draw, t: float, size: int) -> Fate:
        return Fate(drop=True) if draw.u() < self.rate else PASS


@dataclass(frozen=True)
class GilbertElliott(FaultModel):
    """Bursty loss: a two-state Markov chain over the link's seqs (Gilbert-Elliott).

    From Good the chain enters Bad with probability ``p_enter`` per message, from Bad it leaves
    with ``p_exit``; a message is lost with probability ``loss_good`` / ``loss_bad`` in each state.
    Seq 0 starts in Good. Stationary P(Bad) = p_enter / (p_enter + p_exit); with loss_bad = 1 and
    loss_good = 0 the mean loss burst is 1 / p_exit messages.
    """

    p_enter: float
    p_exit: float
    loss_bad: float = 1.0
    loss_good: float = 0.0
    _chains: dict[tuple, bytearray] = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    kind: ClassVar[str] = "gilbert_elliott"
    PARAMS: ClassVar[tuple[str, ...]] = ("p_enter", "p_exit", "loss_bad", "loss_good")
    PROB_PARAMS: ClassVar[tuple[str, ...]] = ("p_enter", "p_exit", "loss_bad", "loss_good")

    def __post_init__(self) -> None:
        for p in self.PARAMS:
            object.__setattr__(self, p, _prob(p, getattr(self, p)))
        if self.p_exit == 0 and self.p_enter > 0:
            raise ChaosError("must be > 0 (a Bad state that never ends is a partition)", "p_exit")

    def bad(self, draw: Draw) -> bool:
        """Whether the chain is in Bad at ``draw.seq`` (seq 0 is Good)."""
        chain = self._chains.setdefault((draw.seed, draw.fault, draw.link), bytearray(b"\x00"))
        for s in range(len(chain), draw.seq + 1):
            u = draw.at(s).u(1)
            chain.append(int(u >= self.p_exit) if chain[s - 1] else int(u < self.p_enter))
        return bool(chain[draw.seq])

    def decide(self, draw: Draw, t: float, size: int) -> Fate:
        p = self.loss_bad if self.bad(draw) else self.loss_good
        return Fate(drop=True) if draw.u(2) < p else PASS


@dataclass(frozen=True)
class Delay(FaultModel):
    """Delay with jitter: ``delay + jitter * (2u - 1)`` (``uniform``) or ``delay + jitter * N(0, 1)``
    (``normal``, Box-Muller on two draws), clipped at 0. Units: steps (lockstep) or seconds."""

    delay: float
    jitter: float = 0.0
    distribution: str = "uniform"

    kind: ClassVar[str] = "delay"
    PARAMS: ClassVar[tuple[str, ...]] = ("delay", "jitter", "distribution")
    TIME_PARAMS: ClassVar[tuple[str, ...]] = ("delay", "jitter")

    def __post_init__(self) -> None:
        object.__setattr__(self, "delay", _nonneg("delay", self.delay))
        object.__setattr__(self, "jitter", _nonneg("jitter", self.jitter))
        if self.distribution not in ("uniform", "normal"):
            raise ChaosError(f"must be 'uniform' or 'normal' (got {self.distribution!r})", "distribution")

    def decide(self, draw: Draw, t: float, size: int) -> Fate:
        if self.distribution == "uniform":
            d = self.delay + self.jitter * (2.0 * draw.u() - 1.0)
        else:
            u1, u2 = draw.u(), draw.u(1)
            d = self.delay + self.jitter * math.sqrt(-2.0 * math.log1p(-u1)) * math.cos(2.0 * math.pi * u2)
        return Fate(delay=max(0.0, d))


@dataclass(frozen=True)
class Duplicate(FaultModel):
    """Duplication: with probability ``rate`` the message is sent ``1 + copies`` times."""

    rate: float
    copies: int = 1

    kind: ClassVar[str] = "duplicate"
    PARAMS: ClassVar[tuple[str, ...]] = ("rate", "copies")
    PROB_PARAMS: ClassVar[tuple[str, ...]] = ("rate",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate", _prob("rate", self.rate))
        object.__setattr__(self, "copies", _count("copies", self.copies, 1, 100))

    def decide(self, draw: Draw, t: float, size: int) -> Fate:
        return Fate(copies=1 + self.copies) if draw.u() < self.rate else PASS


@dataclass(frozen=True)
class Reorder(FaultModel):
    """Reordering: with probability ``rate`` the message is held back ``gap`` time units, so the
    messages sent during the gap overtake it."""

    rate: float
    gap: float = 1.0

    kind: ClassVar[str] = "reorder"
    PARAMS: ClassVar[tuple[str, ...]] = ("rate", "gap")
    PROB_PARAMS: ClassVar[tuple[str, ...]] = ("rate",)
    TIME_PARAMS: ClassVar[tuple[str, ...]] = ("gap",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate", _prob("rate", self.rate))
        object.__setattr__(self, "gap", _nonneg("gap", self.gap, positive=True))

    def decide(self, draw: Draw, t: float, size: int) -> Fate:
        return Fate(delay=self.gap, reordered=True) if draw.u() < self.rate else PASS


@dataclass(frozen=True)
class Corrupt(FaultModel):
    """Payload corruption: with probability ``rate`` ``nbytes`` bytes are flipped (see `corrupt_bytes`).
    With ``frame`` (default) the first byte is one of them, so the msgpack framing breaks and the
    receiver's validation always rejects the message; without it the flips land anywhere and a
    corrupted message may still decode (silent corruption)."""

    rate: float
    nbytes: int = 1
    frame: bool = True

    kind: ClassVar[str] = "corrupt"
    PARAMS: ClassVar[tuple[str, ...]] = ("rate", "nbytes", "frame")
    PROB_PARAMS: ClassVar[tuple[str, ...]] = ("rate",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate", _prob("rate", self.rate))
        object.__setattr__(self, "nbytes", _count("nbytes", self.nbytes, 1, 1 << 20))
        if not isinstance(self.frame, bool):
            raise ChaosError(f"must be true or false (got {self.frame!r})", "frame")

    def decide(self, draw: Draw, t: float, size: int) -> Fate:
        return Fate(corrupt=True) if draw.u() < self.rate else PASS


def corrupt_bytes(payload: bytes, draw: Draw, nbytes: int = 1, frame: bool = True) -> bytes:
    """``payload`` with ``nbytes`` deterministic positions XOR-ed with a nonzero mask (byte 0 with
    0xFF when ``frame``: a msgpack map header becomes a positive int, which no decoder accepts)."""
    if not payload:
        return payload
    out = bytearray(payload)
    n = min(nbytes, len(out))
    positions: list[int] = [0] if frame else []
    salt = 10
    while len(positions) < n:
        pos = int(draw.u(salt) * len(out))
        salt += 1
        if pos not in positions:
            positions.append(pos)
    for i, pos in enumerate(positions):
        mask = 0xFF if (frame and i == 0) else 1 + int(draw.u(1000 + i) * 255)
        out[pos] ^= mask
    return bytes(out)


@dataclass(frozen=True)
class Bandwidth(FaultModel):
    """Bandwidth cap (token bucket of ``rate`` bytes per time unit, per link): a message waits until
    the link has sent the bytes queued before it, plus its own transmission time; if that wait
    exceeds ``max_delay`` (when set) the message is dropped (tail drop). Stateful: the decision
    depends on the link's earlier message sizes (deterministic when the stream is)."""

    rate: float
    max_delay: float | None = None
    _next_free: dict[tuple, float] = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    kind: ClassVar[str] = "bandwidth"
    PARAMS: ClassVar[tuple[str, ...]] = ("rate", "max_delay")
    TIME_PARAMS: ClassVar[tuple[str, ...]] = ("max_delay",)
    RATE_PARAMS: ClassVar[tuple[str, ...]] = ("rate",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate", _nonneg("rate", self.rate, positive=True))
        if self.max_delay is not None:
            object.__setattr__(self, "max_delay", _nonneg("max_delay", self.max_delay))

    def decide(self, draw: Draw, t: float, size: int) -> Fate:
        link = (draw.fault, draw.link)
        start = max(t, self._next_free.get(link, t))
        finish = start + size / self.rate
        delay = finish - t
        if self.max_delay is not None and delay > self.max_delay:
            return Fate(drop=True)
        self._next_free[link] = finish
        return Fate(delay=delay)


@dataclass(frozen=True)
class Partition(FaultModel):
    """Partition: every message on the targeted links is dropped while the window is open."""

    kind: ClassVar[str] = "partition"

    def decide(self, draw: Draw, t: float, size: int) -> Fate:
        return Fate(drop=True)


KINDS: dict[str, type[FaultModel]] = {
    m.kind: m for m in (Loss, GilbertElliott, Delay, Duplicate, Reorder, Corrupt, Bandwidth, Partition)
}


def burst_lengths(lost: list[bool] | tuple[bool, ...]) -> list[int]:
    """Lengths of the runs of consecutive True values (loss bursts)."""
    out, run = [], 0
    for x in lost:
        if x:
            run += 1
        elif run:
            out.append(run)
            run = 0
    if run:
        out.append(run)
    return out
