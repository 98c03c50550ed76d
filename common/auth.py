"""Application-level authentication of control references: HMAC-SHA256 and replay rejection. Pure.

The router's access control decides who may *put* on ``uav/<id>/ref``; this layer makes the edge
check every reference itself, so a rogue publisher cannot command a UAV even when the router is
misconfigured (or bypassed by a peer that reaches the edge another way).

- `sign` sets ``Reference.mac`` to ``HMAC-SHA256(key, DOMAIN || ref.unsigned_bytes())``
  truncated to `MAC_BYTES` (16 bytes = 128 bits, as in TLS/IPsec truncated HMACs);
  `verify` recomputes it and compares in constant time. ``unsigned_bytes`` covers every field
  (uav, step, seq, u, sender, twin), so a MAC valid for UAV 3 is not valid for UAV 4.
- `ReplayGuard` rejects a reference whose ``seq`` was already accepted or is older than a small
  reorder window, and one whose ``step`` does not advance together with ``seq``. It must only
  see references that passed `verify` (a forged high ``seq`` must not move it).
- The fleet key is 32 random bytes kept as 64 hex characters in a file of mode 0600
  (`write_key_file`, `load_key_file`).

Cost (measured on the project machine, Python 3.11): `sign` ~4.4 us, `verify` ~3.4 us per
reference, mostly the HMAC and the encoding it covers (decoding one is ~6 us). The MAC adds 22
bytes to an encoded reference (67 -> 89): the 4-byte ``"mac"`` map key and a 2 + 16 byte msgpack
bin.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import threading
from pathlib import Path
from typing import Any

from common.protocol import Reference, _pack, reference_map

KEY_BYTES = 32
MIN_KEY_BYTES = 16
MAC_BYTES = 16
DOMAIN = b"neurotwin/ref/v1\0"  # domain separation: this key signs references and nothing else
REPLAY_WINDOW = 64


class AuthError(ValueError):
    """A fleet key that cannot be used (missing file, bad format, too short)."""


# --------------------------------------------------------------------------- keys


def new_key() -> bytes:
    """A fresh random fleet key (`KEY_BYTES` bytes from the OS CSPRNG)."""
    return secrets.token_bytes(KEY_BYTES)


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) < MIN_KEY_BYTES:
        raise AuthError(f"a fleet key must be at least {MIN_KEY_BYTES} bytes")
    return bytes(key)


def write_key_file(path: str | os.PathLike[str], key: bytes | None = None) -> bytes:
    """Write ``key`` (default: a new one) as hex to ``path``, created with mode 0600; returns the key.

    The file is created exclusively (an existing file is an error: never overwrite a fleet's key
    by accident) and its mode is set before any byte is written.
    """
    key = _check_key(key if key is not None else new_key())
    fd = os.open(os.fspath(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key.hex().encode("ascii") + b"\n")
    finally:
        os.close(fd)
    return key


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """Read a fleet key written by `write_key_file` (hex, surrounding whitespace ignored).

    Raises `AuthError` naming the file if it is missing, unreadable, not hex, too short, or
    readable by group or others (a fleet key is a secret: ``chmod 600``).
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
        text = p.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise AuthError(f"fleet key file {p}: {e}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise AuthError(f"fleet key file {p} is accessible by group/others (mode {stat.S_IMODE(mode):o}); chmod 600 it")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise AuthError(f"fleet key file {p}: not a hex string") from None
    try:
        return _check_key(key)
    except AuthError as e:
        raise AuthError(f"fleet key file {p}: {e}") from None


# --------------------------------------------------------------------------- MAC


def mac_of(ref: Reference, key: bytes) -> bytes:
    """``HMAC-SHA256(key, DOMAIN || ref.unsigned_bytes())[:MAC_BYTES]`` (``ref.mac`` is ignored)."""
    return hmac.new(key, DOMAIN + ref.unsigned_bytes(), hashlib.sha256).digest()[:MAC_BYTES]


def sign(ref: Reference, key: bytes) -> Reference:
    """``ref`` with its ``mac`` set (a new frozen `Reference`; fields already validated)."""
    # shares the validated read-only arrays; no re-validation (a MAC_BYTES bytes mac is valid)
    return type(ref)._from_checked({**ref.__dict__, "mac": mac_of(ref, key)})


def signed_reference(uav: Any, step: Any, seq: Any, u: Any, sender: Any, key: bytes) -> bytes:
    """``sign(Reference(uav=..., step=..., seq=..., u=..., sender=...), key).encode()``: the same
    bytes, without the message objects when `protocol.reference_map` allows (the cloud's hot path)."""
    m = reference_map(uav, step, seq, u, sender)
    if m is None:
        return sign(Reference(uav=uav, step=step, seq=seq, u=u, sender=sender), key).encode()
    m["mac"] = hmac.new(key, DOMAIN + _pack(m), hashlib.sha256).digest()[:MAC_BYTES]
    return _pack(m)


def verify(ref: Reference, key: bytes) -> bool:
    """Whether ``ref.mac`` is the MAC of ``ref`` under ``key`` (constant-time compare)."""
    mac = ref.mac
    if mac is None or len(mac) != MAC_BYTES:
        return False
    return hmac.compare_digest(mac, mac_of(ref, key))


# --------------------------------------------------------------------------- replay


class ReplayGuard:
    """Accepts each reference ``seq`` at most once, in a sliding window, with ``step`` advancing.

    The rule (one guard per UAV, fed only with references whose MAC checked): a reference is
    accepted if its ``seq`` was not accepted before, is above ``highest - window`` (older ones are
    replays), and its ``step`` fits strictly between the steps of the accepted neighbouring seqs
    (seq and step advance together). So the in-order stream of a cloud is accepted, a late
    (reordered) one is accepted once, and a duplicate or an old message replayed is not. Invariant:
    the accepted references ordered by seq have strictly increasing steps. `check` returns None
    when accepted, else the reason. Thread-safe; O(window) for a late message, O(1) in order.
    """

    def __init__(self, window: int = REPLAY_WINDOW) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = window
        self.high_seq = -1
        self._steps: dict[int, int] = {}  # accepted seq -> its step, for seqs inside the window
        self._floor_step = -1  # the highest step of an accepted seq that left the window
        self._lock = threading.Lock()

    def check(self, seq: int, step: int) -> str | None:
        """Accept (None) or reject (the reason) a reference with ``seq`` and ``step``."""
        with self._lock:
            steps = self._steps
            if seq in steps:
                return f"seq {seq} already accepted (replay)"
            if seq <= self.high_seq - self.window:
                return f"seq {seq} is older than the replay window (highest {self.high_seq})"
            if seq > self.high_seq:
                lo, hi = steps.get(self.high_seq, self._floor_step), None
            else:
                below = [s for s in steps if s < seq]
                lo = steps[max(below)] if below else self._floor_step
                hi = steps[min(s for s in steps if s > seq)]
            if step <= lo or (hi is not None and step >= hi):
                return f"step {step} of seq {seq} does not fit between accepted steps ({lo}, {hi})"
            steps[seq] = step
            if seq > self.high_seq:
                self.high_seq = seq
                for old in [s for s in steps if s <= seq - self.window]:
                    self._floor_step = max(self._floor_step, steps.pop(old))
            return None


__all__ = [
    "DOMAIN",
    "KEY_BYTES",
    "MAC_BYTES",
    "AuthError",
    "ReplayGuard",
    "load_key_file",
    "mac_of",
    "new_key",
    "sign",
    "verify",
    "write_key_file",
]
