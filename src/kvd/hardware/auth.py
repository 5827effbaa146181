"""KVDC2 authentication: the bench's pre-shared key, the handshake and per-line MACs.

Standard library only (``secrets``, ``hmac`` with SHA-256, ``hmac.compare_digest``); nothing
here is new cryptography, only the usual way of putting HMAC to work
(docs/bench_protocol.md, section 7):

- a 256-bit key per bench, in a file only its owner can read (``kvd bench keygen``);
- on connect the console sends a fresh server nonce, the client answers with its own nonce
  and ``HMAC(key, "KVDC2 client" | server nonce | client nonce)``; the console checks it and
  proves it holds the key too (``"KVDC2 server"`` ...). Both derive the session key and session
  id from the two nonces, so nothing recorded from an earlier connection is valid in a new one;
- every later line carries ``HMAC(session key, session id | direction | seq | payload)``, and
  each side accepts sequence numbers 1, 2, 3, ... exactly once and in order.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import secrets
import stat
from dataclasses import dataclass, field
from pathlib import Path

from kvd.hardware.errors import AuthenticationError, KeyFileError

PROTOCOL = "KVDC2"
KEY_BYTES = 32  # 256 bits
NONCE_BYTES = 16
MAC_HEX_DIGITS = 64  # HMAC-SHA256
SESSION_ID_HEX_DIGITS = 16
MAX_LINE_BYTES = 512
KEYGEN_HINT = "kvd bench keygen --out bench.key"

_HEX = re.compile(r"[0-9a-f]+")


# -- the key file ------------------------------------------------------------------------------
def generate_key_file(path: str | Path, *, overwrite: bool = False) -> Path:
    """Write a new random 256-bit key (64 hex digits) to ``path``, readable by its owner only.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is False.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if overwrite:
        out.unlink(missing_ok=True)
    # O_EXCL + mode 0600 at creation: the key is never readable by others, not even briefly.
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as handle:
        handle.write(secrets.token_hex(KEY_BYTES) + "\n")
        handle.flush()
        os.fsync(handle.fileno())
    return out


def check_key_permissions(path: str | Path) -> None:
    """Refuse a key file that group or others can read or write (POSIX).

    Raises:
        KeyFileError: With the ``chmod 600`` command that fixes it.
    """
    p = Path(path)
    if os.name != "posix":
        return  # Windows has ACLs, not mode bits; keep the file in the user's profile
    mode = stat.S_IMODE(p.stat().st_mode)
    if mode & 0o077:
        raise KeyFileError(
            f"console key file {p} can be read or written by group/others (mode {mode:04o}); "
            f"run `chmod 600 {p}`"
        )


def load_key(path: str | Path) -> bytes:
    """Read a bench key written by :func:`generate_key_file`.

    Raises:
        KeyFileError: Missing, readable by group/others, or not 64 hex digits.
    """
    p = Path(path)
    if not p.is_file():
        raise KeyFileError(f"console key file {p} not found: make one with `{KEYGEN_HINT}`")
    check_key_permissions(p)
    text = p.read_text(encoding="ascii", errors="replace").strip().lower()
    if len(text) != 2 * KEY_BYTES or _HEX.fullmatch(text) is None:
        raise KeyFileError(
            f"console key file {p} is not a kvd bench key (64 hex digits); make one with "
            f"`{KEYGEN_HINT}`"
        )
    return bytes.fromhex(text)


# -- handshake ---------------------------------------------------------------------------------
def new_nonce() -> str:
    """A fresh random nonce, as hex."""
    return secrets.token_hex(NONCE_BYTES)


def _mac(key: bytes, *parts: str) -> str:
    return hmac.new(key, "|".join(parts).encode("ascii"), hashlib.sha256).hexdigest()


def client_proof(key: bytes, server_nonce: str, client_nonce: str) -> str:
    """What the client sends to prove it holds the key."""
    return _mac(key, f"{PROTOCOL} client", server_nonce, client_nonce)


def server_proof(key: bytes, server_nonce: str, client_nonce: str, session_id: str) -> str:
    """What the console sends back to prove it holds the key too."""
    return _mac(key, f"{PROTOCOL} server", server_nonce, client_nonce, session_id)


def session_secrets(key: bytes, server_nonce: str, client_nonce: str) -> tuple[bytes, str]:
    """``(session key, session id)`` of one connection, derived from the key and both nonces."""
    session_key = bytes.fromhex(_mac(key, f"{PROTOCOL} session", server_nonce, client_nonce))
    session_id = _mac(key, f"{PROTOCOL} id", server_nonce, client_nonce)[:SESSION_ID_HEX_DIGITS]
    return session_key, session_id


def proofs_match(received: str, expected: str) -> bool:
    """Constant-time comparison of two hex MACs (``hmac.compare_digest``)."""
    return hmac.compare_digest(received.encode("ascii", "replace"), expected.encode("ascii"))


def is_hex(text: str, digits: int) -> bool:
    """Whether ``text`` is exactly ``digits`` lower-case hex digits."""
    return len(text) == digits and _HEX.fullmatch(text) is not None


# -- authenticated lines -----------------------------------------------------------------------
@dataclass
class SecureChannel:
    """One side of an authenticated KVDC2 connection: seals outgoing lines, opens incoming ones.

    A line is ``KVDC2 <seq> <payload> <mac>\\n``, the MAC over session id, direction, seq and
    payload. Incoming seqs must be exactly the previous one plus 1: a seq seen before is a
    replay, a larger one means a line was dropped or reordered; both are refused (the
    counter does not move, so the real next line is still accepted).

    Args:
        session_key: From :func:`session_secrets`.
        session_id: From :func:`session_secrets`.
        sends: Direction of this side's lines, ``"C"`` (client -> console) or ``"S"``.
    """

    session_key: bytes
    session_id: str
    sends: str
    sent_seq: int = 0
    received_seq: int = 0
    receives: str = field(init=False)

    def __post_init__(self) -> None:
        if self.sends not in ("C", "S"):
            raise ValueError(f"SecureChannel.sends must be 'C' or 'S', got {self.sends!r}")
        self.receives = "S" if self.sends == "C" else "C"

    def mac(self, direction: str, seq: int, payload: str) -> str:
        """The MAC of one line."""
        return _mac(self.session_key, self.session_id, direction, str(seq), payload)

    def seal(self, payload: str) -> bytes:
        """The next outgoing line carrying ``payload`` (ASCII without newlines)."""
        if "\n" in payload or "\r" in payload or not payload.isascii():
            raise ValueError(f"KVDC2 payload must be one ASCII line, got {payload!r}")
        self.sent_seq += 1
        mac = self.mac(self.sends, self.sent_seq, payload)
        line = f"{PROTOCOL} {self.sent_seq} {payload} {mac}\n".encode("ascii")
        if len(line) > MAX_LINE_BYTES:
            raise ValueError(f"KVDC2 line longer than {MAX_LINE_BYTES} bytes: {line[:60]!r}...")
        return line

    def open(self, line: bytes) -> tuple[int, str]:
        """Check one incoming line; returns ``(seq, payload)``.

        Raises:
            AuthenticationError: ``reason`` ``"malformed"``, ``"forged"`` (MAC does not match),
                ``"replayed"`` (seq already accepted) or ``"out-of-order"`` (seq skips ahead).
        """
        seq, payload, mac = parse_sealed_line(line)
        if not proofs_match(mac, self.mac(self.receives, seq, payload)):
            raise AuthenticationError(
                f"refused: line seq {seq} does not carry this session's MAC (forged, or "
                f"another session's): {_show(line)}",
                "forged",
            )
        expected = self.received_seq + 1
        if seq < expected:
            raise AuthenticationError(
                f"refused: line seq {seq} replayed (already accepted up to {self.received_seq})",
                "replayed",
            )
        if seq > expected:
            raise AuthenticationError(
                f"refused: line seq {seq} out of order (expected {expected})", "out-of-order"
            )
        self.received_seq = seq
        return seq, payload


def parse_sealed_line(line: bytes) -> tuple[int, str, str]:
    """Split ``KVDC2 <seq> <payload> <mac>`` into ``(seq, payload, mac)``.

    Raises:
        AuthenticationError: ``reason="malformed"``.
    """
    if len(line) > MAX_LINE_BYTES:
        raise AuthenticationError(f"refused: line longer than {MAX_LINE_BYTES} bytes", "malformed")
    try:
        text = line.decode("ascii").rstrip("\r\n")
    except UnicodeDecodeError:
        raise AuthenticationError(
            f"refused: line is not ASCII: {_show(line)}", "malformed"
        ) from None
    parts = text.split(" ", 2)  # the payload is what lies between the seq and the last space
    payload, _, mac = parts[2].rpartition(" ") if len(parts) == 3 else ("", "", "")
    if len(parts) < 3 or parts[0] != PROTOCOL or not payload:
        raise AuthenticationError(
            f"refused: not a '{PROTOCOL} <seq> <payload> <mac>' line: {_show(line)}", "malformed"
        )
    if not (parts[1].isdigit() and parts[1].isascii() and len(parts[1]) <= 12):
        raise AuthenticationError(f"refused: line seq is not a number: {_show(line)}", "malformed")
    if not is_hex(mac, MAC_HEX_DIGITS):
        raise AuthenticationError(f"refused: line has no MAC: {_show(line)}", "malformed")
    return int(parts[1]), payload, mac


def _show(line: bytes) -> str:
    return repr(line[:80]) + ("..." if len(line) > 80 else "")
