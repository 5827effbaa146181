"""The versioned ASCII frame protocol of the serial feeding robot (spec: docs/bench_protocol.md).

Two versions, told apart by the frame's tag: **KVD2** (the default) carries a CRC-16/CCITT-FALSE,
**KVD1** (older firmware) a CRC-8/SMBUS. CRC-8 catches every single-byte error but lets 89 of
the 23,220 two-bit errors of a 27-byte MOVE payload through; CRC-16/CCITT keeps Hamming
distance 4 (every 1-, 2- and 3-bit error caught) far beyond the 160-byte frame limit. A host or
firmware speaks one version, chosen in its configuration (``RobotConfig.protocol``).
"""

from __future__ import annotations

import binascii
import re
from dataclasses import dataclass

from kvd.hardware.errors import ChecksumError

VERSIONS = ("KVD2", "KVD1")
DEFAULT_VERSION = "KVD2"
PROTOCOL_VERSION = 2  # the number in DEFAULT_VERSION (PONG reports it)
PREFIX = DEFAULT_VERSION
MAX_FRAME_BYTES = 160
MAX_SEQ = 65535

# Host -> robot commands and robot -> host replies (docs/bench_protocol.md, section 3).
HOST_COMMANDS = frozenset({"PING", "STAT", "MOVE", "ROT", "STOP", "SPEED", "ZERO", "CLR"})
REPLIES = frozenset({"ACK", "NAK", "DONE", "STAT", "PONG", "ERR"})

# Fault / error codes carried by ERR and STAT (docs/bench_protocol.md, section 4).
CODE_OK = 0
CODE_BAD_FRAME = 1
CODE_UNKNOWN_COMMAND = 2
CODE_BUSY = 3
CODE_BAD_ARGUMENT = 4
CODE_FAULT_STATE = 5
CODE_LIMIT = 6
CODE_MOTOR_FAULT = 10
CODE_WATCHDOG = 11
CODE_STOPPED = 12
CODE_UNAUTHENTICATED = 20  # console (KVDC2): no or a wrong MAC, or a malformed line
CODE_REPLAYED = 21  # console (KVDC2): a replayed or out-of-order line


def _make_crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


# CRC-8/SMBUS (poly 0x07, init 0): hand-written because the standard library has none and a
# 256-entry table is what microcontroller firmware uses too, so both ends match bit for bit.
_CRC8_TABLE = _make_crc8_table(0x07)


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS (polynomial 0x07, init 0x00, no reflection, no final xor) of ``data``."""
    crc = 0
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (polynomial 0x1021, init 0xFFFF, no reflection, no final xor).

    The standard library's ``binascii.crc_hqx`` is this CRC given the init value; check value:
    ``crc16(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(data, 0xFFFF)


# version -> (CRC function, hex digits of the trailer)
_CHECKS = {"KVD1": (crc8, 2), "KVD2": (crc16, 4)}


def check_version(version: str) -> str:
    """``version`` if it is one this module speaks, else ``ValueError`` naming the choices."""
    if version not in _CHECKS:
        raise ValueError(f"protocol version must be one of {VERSIONS}, got {version!r}")
    return version


def checksum(body: bytes, version: str = DEFAULT_VERSION) -> str:
    """The trailer digits of a frame body (between ``$`` and ``*``) for ``version``."""
    func, digits = _CHECKS[check_version(version)]
    return f"{func(body):0{digits}X}"


_DECIMAL = re.compile(r"[+-]?[0-9]{1,12}(\.[0-9]{1,9})?")
_INTEGER = re.compile(r"[+-]?[0-9]{1,12}")


def _clean_field(value: object) -> str:
    text = f"{value:.3f}" if isinstance(value, float) else str(value)
    # Separators inside a field would shift every later field; replace them.
    for bad in (",", "*", "$", "\n", "\r"):
        text = text.replace(bad, " " if bad in "\n\r" else ";")
    return text


@dataclass(frozen=True)
class Frame:
    """One decoded frame.

    Attributes:
        command: Command or reply name, e.g. ``"MOVE"`` or ``"DONE"``.
        seq: Sequence number 0..65535 (0 for unsolicited NAKs).
        fields: The remaining comma-separated fields, as text.
        version: ``"KVD2"`` (CRC-16) or ``"KVD1"`` (CRC-8).
    """

    command: str
    seq: int
    fields: tuple[str, ...] = ()
    version: str = DEFAULT_VERSION

    def encode(self) -> bytes:
        """The wire bytes ``$<version>,<command>,<seq>[,<field>...]*<crc hex>\\n``."""
        return encode_frame(self.command, self.seq, *self.fields, version=self.version)

    def float_field(self, index: int) -> float:
        """Field ``index`` as a float: plain decimals only (``-12.500``; not ``nan``, ``inf``,
        ``1e3`` or ``1_0``, which Python's ``float`` would take); else :class:`ChecksumError`."""
        return float(self._numeric(index, _DECIMAL))

    def int_field(self, index: int) -> int:
        """Field ``index`` as an int (plain digits with an optional sign); else
        :class:`ChecksumError`."""
        return int(self._numeric(index, _INTEGER))

    def _numeric(self, index: int, pattern: re.Pattern[str]) -> str:
        text = self.fields[index] if 0 <= index < len(self.fields) else ""
        if pattern.fullmatch(text) is None:
            raise ChecksumError(
                f"frame {self.command} seq {self.seq}: field {index} is not a number: {text!r}"
            )
        return text


def encode_frame(command: str, seq: int, *fields: object, version: str = DEFAULT_VERSION) -> bytes:
    """Encode one frame.

    Args:
        command: Command or reply name (upper-case letters).
        seq: Sequence number, 0..65535.
        *fields: Extra fields; floats are written with 3 decimals.
        version: ``"KVD2"`` (CRC-16/CCITT-FALSE, 4 hex digits) or ``"KVD1"`` (CRC-8, 2).

    Returns:
        The ASCII bytes of the frame, newline-terminated.
    """
    check_version(version)
    if not command.isalpha() or not command.isupper():
        raise ValueError(f"command must be upper-case letters, got {command!r}")
    if not 0 <= seq <= MAX_SEQ:
        raise ValueError(f"seq must be in [0, {MAX_SEQ}], got {seq}")
    body = ",".join([version, command, str(seq), *(_clean_field(f) for f in fields)])
    raw = body.encode("ascii", errors="replace")
    frame = b"$" + raw + b"*" + checksum(raw, version).encode() + b"\n"
    if len(frame) > MAX_FRAME_BYTES:
        raise ValueError(f"frame longer than {MAX_FRAME_BYTES} bytes: {frame!r}")
    return frame


def decode_frame(line: bytes, version: str = DEFAULT_VERSION) -> Frame:
    """Decode one frame (with or without the trailing newline) of protocol ``version``.

    Raises:
        ChecksumError: On a bad start byte, checksum, layout, or another version (the
            message says so when the frame is intact but of the other version).
    """
    _, digits = _CHECKS[check_version(version)]
    text = line.rstrip(b"\r\n")
    if not text.startswith(b"$"):
        raise ChecksumError(f"frame does not start with '$': {line!r}")
    if len(text) > MAX_FRAME_BYTES:
        raise ChecksumError(f"frame longer than {MAX_FRAME_BYTES} bytes: {line[:40]!r}...")
    star = text.rfind(b"*")
    if star < 0:
        raise ChecksumError(f"frame has no '*<crc hex>' trailer: {line!r}")
    body, trailer = text[1:star], text[star + 1 :]
    if len(trailer) != digits:
        _raise_if_other_version(body, trailer, version, line)
        raise ChecksumError(f"frame trailer is not {digits} hex digits ({version}): {line!r}")
    expected = checksum(body, version)
    if trailer != expected.encode():  # upper-case hex, as the spec says: one spelling only
        if not all(c in b"0123456789ABCDEF" for c in trailer):
            raise ChecksumError(f"frame checksum is not upper-case hex: {line!r}")
        raise ChecksumError(
            f"checksum mismatch (got {trailer.decode()}, want {expected}): {line!r}"
        )
    try:
        parts = body.decode("ascii").split(",")
    except UnicodeDecodeError as exc:
        raise ChecksumError(f"frame is not ASCII: {line!r}") from exc
    if len(parts) < 3:
        raise ChecksumError(f"frame needs '<version>,<command>,<seq>': {line!r}")
    if parts[0] != version:
        raise ChecksumError(
            f"unsupported protocol version {parts[0]!r} (this link speaks {version})"
        )
    if not (parts[2].isdigit() and parts[2].isascii()):
        raise ChecksumError(f"frame seq is not an integer: {line!r}")
    seq = int(parts[2])
    if not (parts[1].isalpha() and parts[1].isascii() and parts[1].isupper()) or seq > MAX_SEQ:
        raise ChecksumError(f"bad command or seq: {line!r}")
    return Frame(command=parts[1], seq=seq, fields=tuple(parts[3:]), version=version)


def _raise_if_other_version(body: bytes, trailer: bytes, version: str, line: bytes) -> None:
    """A frame intact under the other version: say which version the device speaks."""
    for other, (_, digits) in _CHECKS.items():
        if other != version and len(trailer) == digits and body.startswith(other.encode() + b","):
            if trailer == checksum(body, other).encode():
                raise ChecksumError(
                    f"the device speaks {other}, this link is set to {version} "
                    f"(robot.protocol in the bench config): {line!r}"
                )


class FrameReader:
    """Splits a byte stream into frames, resynchronising on the next ``$`` after garbage.

    Args:
        version: The protocol version of the link (``"KVD2"`` or ``"KVD1"``).

    Partial frames stay buffered until their newline arrives; bytes before a ``$`` and a frame
    cut short by a new ``$`` are reported as errors, never raised, so a noisy link cannot crash
    the caller.
    """

    def __init__(self, version: str = DEFAULT_VERSION) -> None:
        self.version = check_version(version)
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Frame | ChecksumError]:
        """Add received bytes; return the complete frames (or errors) in arrival order."""
        self._buffer.extend(data)
        out: list[Frame | ChecksumError] = []
        while True:
            start = self._buffer.find(b"$")
            if start < 0:
                if self._buffer.strip():
                    out.append(
                        ChecksumError(f"garbage without frame start: {bytes(self._buffer)!r}")
                    )
                self._buffer.clear()
                return out
            if start > 0:
                junk = bytes(self._buffer[:start])
                if junk.strip():
                    out.append(ChecksumError(f"garbage before frame start: {junk!r}"))
                del self._buffer[:start]
            end = self._buffer.find(b"\n")
            restart = self._buffer.find(b"$", 1)
            if 0 < restart and (end < 0 or restart < end):
                out.append(ChecksumError(f"partial frame: {bytes(self._buffer[:restart])!r}"))
                del self._buffer[:restart]
                continue
            if end < 0:
                if len(self._buffer) > MAX_FRAME_BYTES:
                    out.append(ChecksumError(f"frame too long: {bytes(self._buffer[:40])!r}..."))
                    self._buffer.clear()
                return out
            line = bytes(self._buffer[: end + 1])
            del self._buffer[: end + 1]
            try:
                out.append(decode_frame(line, self.version))
            except ChecksumError as exc:
                out.append(exc)

    def clear(self) -> None:
        """Drop any buffered partial frame."""
        self._buffer.clear()
