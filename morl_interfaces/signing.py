"""HMAC-signed objective weights on ``morl/weights``, with no ROS import.

A signed message carries, beside ``w_infeed`` and ``w_thickness``, the fields of
:data:`morl_interfaces.topics.SIGNATURE_FIELDS`: ``sequence`` (grows with every message of a sender),
``stamp_ms`` (send time, ms since the epoch) and ``mac_0`` .. ``mac_7``, the HMAC-SHA256 over the two
weights as IEEE-754 big-endian doubles followed by ``sequence`` and ``stamp_ms`` as big-endian unsigned
64-bit integers, split into eight big-endian 32-bit unsigned integers. Both sides read the same key
file (:func:`load_key`); the receiver checks each message with a :class:`WeightsVerifier`.
"""
from __future__ import annotations

import hashlib
import hmac
import math
import os
import stat
import struct
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from morl_interfaces.facts import WEIGHT_FIELDS
from morl_interfaces.topics import SIGNATURE_FIELDS

MAC_FIELDS = SIGNATURE_FIELDS[2:]
MIN_KEY_BYTES = 16
MAX_COUNTER = 2**64 - 1


class KeyFileError(ValueError):
    """A key file that cannot be used (missing, unreadable, empty, too short, readable by others)."""


class SignatureError(ValueError):
    """A weights message that is unsigned, mis-signed, replayed, too old or from the future."""


def load_key(path: str | os.PathLike) -> bytes:
    """The HMAC key in ``path`` (its bytes without surrounding whitespace).

    Raises :class:`KeyFileError` with one line when the file cannot be read, is readable or writable
    by other users (``chmod 600`` it), or holds fewer than :data:`MIN_KEY_BYTES` bytes.
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
        key = path.read_bytes().strip()
    except OSError as exc:
        raise KeyFileError(f"key file {path}: cannot read it ({exc.strerror or exc})") from None
    if mode & (stat.S_IROTH | stat.S_IWOTH):
        raise KeyFileError(f"key file {path} is accessible to every user (mode {stat.S_IMODE(mode):o}); "
                           f"chmod 600 {path}")
    if not key:
        raise KeyFileError(f"key file {path} is empty; create one with: openssl rand -hex 32 > {path}")
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"key file {path} holds {len(key)} bytes, fewer than {MIN_KEY_BYTES}; "
                           f"create one with: openssl rand -hex 32 > {path}")
    return key


def _mac(key: bytes, w_infeed: float, w_thickness: float, sequence: int, stamp_ms: int) -> tuple[int, ...]:
    payload = struct.pack(">ddQQ", float(w_infeed), float(w_thickness), int(sequence), int(stamp_ms))
    return struct.unpack(">8I", hmac.new(key, payload, hashlib.sha256).digest())


def _check_counter(name: str, value: float) -> int:
    if isinstance(value, bool) or int(value) != value or not 0 <= value <= MAX_COUNTER:
        raise SignatureError(f"{name} must be an integer in [0, 2**64), got {value!r}")
    return int(value)


def sign_weights(key: bytes, w_infeed: float, w_thickness: float, sequence: int, stamp_ms: int) -> dict[str, float]:
    """Every field of a signed ``morl/weights`` message (weights and signature)."""
    sequence, stamp_ms = _check_counter("sequence", sequence), _check_counter("stamp_ms", stamp_ms)
    values: dict[str, float] = {WEIGHT_FIELDS[0]: float(w_infeed), WEIGHT_FIELDS[1]: float(w_thickness),
                                "sequence": sequence, "stamp_ms": stamp_ms}
    values.update(zip(MAC_FIELDS, _mac(key, w_infeed, w_thickness, sequence, stamp_ms), strict=True))
    return values


class WeightsVerifier:
    """Accepts a signed weights message at most once, while it is fresh.

    ``verify`` raises :class:`SignatureError` naming the reason: unsigned, bad MAC, replayed (its
    sequence is not above the last accepted one), too old or from the future (more than ``max_age_s``
    from ``clock()``, seconds since the epoch).
    """

    def __init__(self, key: bytes, max_age_s: float = 30.0, clock: Callable[[], float] = time.time):
        if not key:
            raise KeyFileError("empty HMAC key")
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s must be a positive finite number of seconds, got {max_age_s!r}")
        self._key = bytes(key)
        self.max_age_s = float(max_age_s)
        self._clock = clock
        self.last_sequence: int | None = None

    def verify(self, values: Mapping[str, float]) -> tuple[float, float]:
        """``(w_infeed, w_thickness)`` of an authentic, fresh, new message."""
        missing = [name for name in SIGNATURE_FIELDS if name not in values]
        if missing:
            what = "unsigned" if len(missing) == len(SIGNATURE_FIELDS) else f"incomplete signature (no {missing})"
            raise SignatureError(f"{what} weights message: a key file is configured, sign with "
                                 f"reconfigure --key-file")
        try:
            w_infeed, w_thickness = (float(values[name]) for name in WEIGHT_FIELDS)
            sequence = _check_counter("sequence", values["sequence"])
            stamp_ms = _check_counter("stamp_ms", values["stamp_ms"])
            received = tuple(int(values[name]) for name in MAC_FIELDS)
        except (KeyError, TypeError, ValueError) as exc:
            raise SignatureError(f"malformed signed weights message: {exc}") from None
        expected = _mac(self._key, w_infeed, w_thickness, sequence, stamp_ms)
        if not (all(0 <= v < 2**32 for v in received)
                and hmac.compare_digest(struct.pack(">8I", *received), struct.pack(">8I", *expected))):
            raise SignatureError("bad MAC: the weights message was not signed with this key (or was altered)")
        age_s = self._clock() - stamp_ms / 1000.0
        if age_s > self.max_age_s:
            raise SignatureError(f"too old: signed {age_s:.1f} s ago, more than {self.max_age_s:g} s")
        if age_s < -self.max_age_s:
            raise SignatureError(f"from the future: signed {-age_s:.1f} s ahead of this clock "
                                 f"(more than {self.max_age_s:g} s; check the clocks)")
        if self.last_sequence is not None and sequence <= self.last_sequence:
            raise SignatureError(f"replayed: sequence {sequence} is not above the last accepted {self.last_sequence}")
        self.last_sequence = sequence
        return w_infeed, w_thickness
