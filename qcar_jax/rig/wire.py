"""The UDP wire format of the rig: a session handshake with nonces, then one datagram per
sample each way, optionally authenticated with a shared key (HMAC-SHA256 on every datagram).

Handshake (host → target → host)::

    hello    b"QCH2" | uint32 flags (1: keyed) | host nonce (16 bytes)                [| mac]
    welcome  b"QCW2" | uint32 flags            | host nonce | session nonce (16 bytes) [| mac]
    refuse   b"QCR2" | uint32 reason           | host nonce          (never authenticated)

The host sends ``hello`` with a fresh random nonce until a ``welcome`` echoing it arrives; the
target draws a fresh random session nonce for the session. From then on every datagram carries
the session nonce::

    sample   b"QCS2" | session nonce | uint64 seq | f64 sprung G | f64 unsprung G
             | int64 seq of the command applied (−1 none) | uint32 status          [| mac]
    command  b"QCC2" | session nonce | uint64 seq (of the sample answered) | f64 displacement m
             | uint32 flags (2: bye)                                              [| mac]

Several channels (the full car: 8 accelerometers, 4 actuators; :mod:`qcar_jax.rig.runner_multi`)
use the same handshake and two more datagrams, one per sample each way, carrying every channel
of that sample (one datagram, so a sample's channels arrive together or not at all)::

    multi sample   b"QCM2" | session nonce | uint64 seq | uint16 n | n × f64 accelerations G
                   (the settings' measurement channels, in order) | int64 seq of the command
                   applied (−1 none) | uint32 status                                   [| mac]
    multi command  b"QCN2" | session nonce | uint64 seq (of the sample answered) | uint16 n
                   | n × f64 displacements m (the command channels, in order) | uint32 flags  [| mac]

``n`` must be the number of channels the receiver expects (a datagram with another count is
dropped, as a foreign one), at most :data:`MAX_CHANNELS`.

``mac`` = HMAC-SHA256(key, every byte before it), 32 bytes, checked with
``hmac.compare_digest``; it is present exactly when a key is configured (``--key-file``), on
both sides. Without a key the session nonce only binds datagrams to the session (an off-path
sender on the network cannot guess it; anyone who can read the traffic can); with a key no one
without it can make a datagram either side accepts. Replays inside a session are stopped by the
sequence numbers (each side takes only seq greater than the newest it has), replays from another
session by the session nonce. Integers little-endian.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import struct

from qcar_jax.common.io import read_bytes_bounded

__all__ = [
    "Session",
    "NONCE_BYTES",
    "MAC_BYTES",
    "MAX_DATAGRAM",
    "CMD_BYE",
    "STATUS_OVERRUN",
    "STATUS_HOLDING",
    "STATUS_LIMITED",
    "REFUSE_BUSY",
    "REFUSE_KEY_REQUIRED",
    "REFUSE_KEY_UNEXPECTED",
    "REFUSE_BAD_MAC",
    "REFUSE_REASONS",
    "new_nonce",
    "pack_hello",
    "unpack_hello",
    "pack_welcome",
    "unpack_welcome",
    "pack_refuse",
    "unpack_refuse",
    "load_key",
    "MAX_CHANNELS",
    "MAX_MULTI_DATAGRAM",
    "pack_multi_sample",
    "unpack_multi_sample",
    "pack_multi_command",
    "unpack_multi_command",
]

NONCE_BYTES = 16
MAC_BYTES = 32
MAX_DATAGRAM = 256  # every datagram of the protocol is shorter
MIN_KEY_BYTES = 16
MAX_KEY_BYTES = 4096

HELLO_FMT = struct.Struct(f"<4sI{NONCE_BYTES}s")
WELCOME_FMT = struct.Struct(f"<4sI{NONCE_BYTES}s{NONCE_BYTES}s")
REFUSE_FMT = struct.Struct(f"<4sI{NONCE_BYTES}s")
SAMPLE_FMT = struct.Struct(f"<4s{NONCE_BYTES}sQddqI")
COMMAND_FMT = struct.Struct(f"<4s{NONCE_BYTES}sQdI")

MAX_CHANNELS = 64
_MULTI_HEAD = struct.Struct(f"<4s{NONCE_BYTES}sQH")  # tag, nonce, seq, n
MAX_MULTI_DATAGRAM = _MULTI_HEAD.size + 8 * MAX_CHANNELS + 12 + MAC_BYTES

FLAG_KEYED = 1  # hello / welcome: the sender authenticates its datagrams
CMD_BYE = 2  # command flags: the host is done; the target ramps to zero and stops
STATUS_OVERRUN = 1  # sample status: the target missed its own tick
STATUS_HOLDING = 2  # sample status: the target is ramping down on host silence / bye
STATUS_LIMITED = 4  # sample status: the target limited the command (its own stroke / velocity limits)

REFUSE_BUSY, REFUSE_KEY_REQUIRED, REFUSE_KEY_UNEXPECTED, REFUSE_BAD_MAC = 1, 2, 3, 4
REFUSE_REASONS = {
    REFUSE_BUSY: "the target is in a session with another host",
    REFUSE_KEY_REQUIRED: "the target requires a shared key (--key-file)",
    REFUSE_KEY_UNEXPECTED: "the target has no shared key but this host sent an authenticated hello",
    REFUSE_BAD_MAC: "authentication failed: the host's and the target's keys differ",
}


def new_nonce() -> bytes:
    return os.urandom(NONCE_BYTES)


def _mac(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()


def _seal(body: bytes, key: bytes | None) -> bytes:
    return body if key is None else body + _mac(key, body)


def _open(data: bytes, size: int, key: bytes | None) -> bytes | None:
    """The body of an authenticated datagram of ``size`` bytes (before the mac), or None."""
    if key is None:
        return data if len(data) == size else None
    if len(data) != size + MAC_BYTES:
        return None
    body, mac = data[:size], data[size:]
    return body if hmac.compare_digest(mac, _mac(key, body)) else None


# --------------------------------------------------------------------------- handshake


def pack_hello(host_nonce: bytes, key: bytes | None) -> bytes:
    return _seal(HELLO_FMT.pack(b"QCH2", FLAG_KEYED if key is not None else 0, host_nonce), key)


def unpack_hello(data: bytes, key: bytes | None):
    """``(host_nonce, None)`` for a valid hello; ``(host_nonce, reason)`` for a hello to refuse
    (key mismatch); None for anything else (not a hello: ignored)."""
    if len(data) < HELLO_FMT.size or data[:4] != b"QCH2":
        return None
    _, flags, nonce = HELLO_FMT.unpack_from(data)
    keyed = bool(flags & FLAG_KEYED)
    if keyed and key is None:
        return nonce, REFUSE_KEY_UNEXPECTED
    if not keyed and key is not None:
        return nonce, REFUSE_KEY_REQUIRED
    if _open(data, HELLO_FMT.size, key) is None:
        return nonce, REFUSE_BAD_MAC
    return nonce, None


def pack_welcome(host_nonce: bytes, session_nonce: bytes, key: bytes | None) -> bytes:
    return _seal(WELCOME_FMT.pack(b"QCW2", FLAG_KEYED if key is not None else 0, host_nonce, session_nonce), key)


def unpack_welcome(data: bytes, host_nonce: bytes, key: bytes | None) -> bytes | None:
    """The session nonce of a valid welcome answering ``host_nonce``, else None."""
    if data[:4] != b"QCW2":
        return None
    body = _open(data, WELCOME_FMT.size, key)
    if body is None:
        return None
    _, _, echoed, session = WELCOME_FMT.unpack(body)
    return session if hmac.compare_digest(echoed, host_nonce) else None


def pack_refuse(host_nonce: bytes, reason: int) -> bytes:
    return REFUSE_FMT.pack(b"QCR2", reason, host_nonce)


def unpack_refuse(data: bytes, host_nonce: bytes) -> int | None:
    """The reason of a refusal answering ``host_nonce``, else None."""
    if len(data) != REFUSE_FMT.size or data[:4] != b"QCR2":
        return None
    _, reason, echoed = REFUSE_FMT.unpack(data)
    return reason if hmac.compare_digest(echoed, host_nonce) else None


# --------------------------------------------------------------------------- the session


class Session:
    """The datagrams of one session: the session nonce and the optional key."""

    def __init__(self, nonce: bytes, key: bytes | None = None):
        if len(nonce) != NONCE_BYTES:
            raise ValueError(f"session nonce must be {NONCE_BYTES} bytes")
        self.nonce = nonce
        self.key = key

    def pack_sample(self, seq: int, sprung_g: float, unsprung_g: float, applied: int = -1, status: int = 0) -> bytes:
        return _seal(SAMPLE_FMT.pack(b"QCS2", self.nonce, seq, sprung_g, unsprung_g, applied, status), self.key)

    def unpack_sample(self, data: bytes):
        """``(seq, sprung_g, unsprung_g, applied_cmd_seq, status)``, or None for a datagram that
        is not a sample of this session (foreign, forged, damaged)."""
        if data[:4] != b"QCS2":
            return None
        body = _open(data, SAMPLE_FMT.size, self.key)
        if body is None:
            return None
        _, nonce, seq, s, u, applied, status = SAMPLE_FMT.unpack(body)
        if not hmac.compare_digest(nonce, self.nonce):
            return None
        return seq, s, u, applied, status

    def pack_command(self, seq: int, displacement_m: float, flags: int = 0) -> bytes:
        return _seal(COMMAND_FMT.pack(b"QCC2", self.nonce, seq, displacement_m, flags), self.key)

    def unpack_command(self, data: bytes):
        """``(seq, displacement_m, flags)``, or None for a datagram that is not a command of
        this session."""
        if data[:4] != b"QCC2":
            return None
        body = _open(data, COMMAND_FMT.size, self.key)
        if body is None:
            return None
        _, nonce, seq, x, flags = COMMAND_FMT.unpack(body)
        if not hmac.compare_digest(nonce, self.nonce):
            return None
        return seq, x, flags


def _multi_struct(n: int, tail: str) -> struct.Struct:
    return struct.Struct(f"<4s{NONCE_BYTES}sQH{n}d{tail}")


def _check_channels(n: int) -> int:
    n = int(n)
    if not 1 <= n <= MAX_CHANNELS:
        raise ValueError(f"a multi-channel datagram carries 1 to {MAX_CHANNELS} channels, got {n}")
    return n


def pack_multi_sample(session: Session, seq: int, values, applied: int = -1, status: int = 0) -> bytes:
    """A multi sample datagram: the accelerations ``values (n,)`` [G] of sample ``seq``."""
    vals = [float(v) for v in values]
    fmt = _multi_struct(_check_channels(len(vals)), "qI")
    return _seal(fmt.pack(b"QCM2", session.nonce, seq, len(vals), *vals, applied, status), session.key)


def unpack_multi_sample(session: Session, data: bytes, n: int):
    """``(seq, values (n,) tuple, applied_cmd_seq, status)`` of a multi sample of this session with
    ``n`` channels, or None (foreign, forged, damaged, another channel count)."""
    if data[:4] != b"QCM2":
        return None
    fmt = _multi_struct(n, "qI")
    body = _open(data, fmt.size, session.key)
    if body is None:
        return None
    f = fmt.unpack(body)
    if f[3] != n or not hmac.compare_digest(f[1], session.nonce):
        return None
    return f[2], f[4 : 4 + n], f[4 + n], f[5 + n]


def pack_multi_command(session: Session, seq: int, displacements_m, flags: int = 0) -> bytes:
    """A multi command datagram: the displacements ``(n,)`` [m] answering sample ``seq``."""
    vals = [float(v) for v in displacements_m]
    fmt = _multi_struct(_check_channels(len(vals)), "I")
    return _seal(fmt.pack(b"QCN2", session.nonce, seq, len(vals), *vals, flags), session.key)


def unpack_multi_command(session: Session, data: bytes, n: int):
    """``(seq, displacements (n,) tuple, flags)`` of a multi command of this session, or None."""
    if data[:4] != b"QCN2":
        return None
    fmt = _multi_struct(n, "I")
    body = _open(data, fmt.size, session.key)
    if body is None:
        return None
    f = fmt.unpack(body)
    if f[3] != n or not hmac.compare_digest(f[1], session.nonce):
        return None
    return f[2], f[4 : 4 + n], f[4 + n]


def load_key(path, flag: str = "--key-file") -> bytes:
    """The shared key in ``path``: its bytes, surrounding whitespace removed (so a hex string
    from ``openssl rand -hex 32`` works as is); at least 16 bytes. The file must be a regular
    file that other users cannot read."""
    path = os.fspath(path)
    label = f"{flag} {path}"
    data = read_bytes_bounded(path, MAX_KEY_BYTES, label).strip()
    mode = os.stat(path).st_mode
    if mode & (stat.S_IROTH | stat.S_IWOTH):
        raise ValueError(f"{label}: other users can read or write it (mode {stat.S_IMODE(mode):04o}); chmod 600 it")
    if len(data) < MIN_KEY_BYTES:
        raise ValueError(f"{label}: a key needs at least {MIN_KEY_BYTES} bytes, the file has {len(data)} (e.g. openssl rand -hex 32 > {path})")
    return data
