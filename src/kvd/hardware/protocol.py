"""The versioned ASCII frame protocol of the serial feeding robot (spec: docs/bench_protocol.md)."""

from __future__ import annotations

from dataclasses import dataclass

from kvd.hardware.errors import ChecksumError

PROTOCOL_VERSION = 1
PREFIX = f"KVD{PROTOCOL_VERSION}"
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
CODE_MOTOR_FAULT = 10
CODE_WATCHDOG = 11
CODE_STOPPED = 12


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
    """

    command: str
    seq: int
    fields: tuple[str, ...] = ()

    def encode(self) -> bytes:
        """The wire bytes ``$KVD1,<command>,<seq>[,<field>...]*<crc8 hex>\\n``."""
        return encode_frame(self.command, self.seq, *self.fields)

    def float_field(self, index: int) -> float:
        """Field ``index`` as a float; a malformed field raises :class:`ChecksumError`."""
        try:
            return float(self.fields[index])
        except (IndexError, ValueError) as exc:
            raise ChecksumError(f"frame {self.command} seq {self.seq}: bad field {index}") from exc

    def int_field(self, index: int) -> int:
        """Field ``index`` as an int; a malformed field raises :class:`ChecksumError`."""
        try:
            return int(self.fields[index])
        except (IndexError, ValueError) as exc:
            raise ChecksumError(f"frame {self.command} seq {self.seq}: bad field {index}") from exc


def encode_frame(command: str, seq: int, *fields: object) -> bytes:
    """Encode one frame.

    Args:
        command: Command or reply name (upper-case letters).
        seq: Sequence number, 0..65535.
        *fields: Extra fields; floats are written with 3 decimals.

    Returns:
        The ASCII bytes of the frame, newline-terminated.
    """
    if not command.isalpha() or not command.isupper():
        raise ValueError(f"command must be upper-case letters, got {command!r}")
    if not 0 <= seq <= MAX_SEQ:
        raise ValueError(f"seq must be in [0, {MAX_SEQ}], got {seq}")
    body = ",".join([PREFIX, command, str(seq), *(_clean_field(f) for f in fields)])
    raw = body.encode("ascii", errors="replace")
    frame = b"$" + raw + b"*" + f"{crc8(raw):02X}".encode() + b"\n"
    if len(frame) > MAX_FRAME_BYTES:
        raise ValueError(f"frame longer than {MAX_FRAME_BYTES} bytes: {frame!r}")
    return frame


def decode_frame(line: bytes) -> Frame:
    """Decode one frame (with or without the trailing newline).

    Raises:
        ChecksumError: On a bad start byte, checksum, version, or layout.
    """
    text = line.rstrip(b"\r\n")
    if not text.startswith(b"$"):
        raise ChecksumError(f"frame does not start with '$': {line!r}")
    star = text.rfind(b"*")
    if star < 0 or len(text) - star != 3:
        raise ChecksumError(f"frame has no '*<crc8 hex>' trailer: {line!r}")
    body = text[1:star]
    try:
        received = int(text[star + 1 :], 16)
    except ValueError as exc:
        raise ChecksumError(f"frame checksum is not hex: {line!r}") from exc
    expected = crc8(body)
    if received != expected:
        raise ChecksumError(
            f"checksum mismatch (got {received:02X}, want {expected:02X}): {line!r}"
        )
    try:
        parts = body.decode("ascii").split(",")
    except UnicodeDecodeError as exc:
        raise ChecksumError(f"frame is not ASCII: {line!r}") from exc
    if len(parts) < 3:
        raise ChecksumError(f"frame needs '<version>,<command>,<seq>': {line!r}")
    if parts[0] != PREFIX:
        raise ChecksumError(
            f"unsupported protocol version {parts[0]!r} (this host speaks {PREFIX})"
        )
    try:
        seq = int(parts[2])
    except ValueError as exc:
        raise ChecksumError(f"frame seq is not an integer: {line!r}") from exc
    if not parts[1].isalpha() or not 0 <= seq <= MAX_SEQ:
        raise ChecksumError(f"bad command or seq: {line!r}")
    return Frame(command=parts[1], seq=seq, fields=tuple(parts[3:]))


class FrameReader:
    """Splits a byte stream into frames, resynchronising on the next ``$`` after garbage.

    Partial frames stay buffered until their newline arrives; bytes before a ``$`` and a frame
    cut short by a new ``$`` are reported as errors, never raised, so a noisy link cannot crash
    the caller.
    """

    def __init__(self) -> None:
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
                out.append(decode_frame(line))
            except ChecksumError as exc:
                out.append(exc)

    def clear(self) -> None:
        """Drop any buffered partial frame."""
        self._buffer.clear()
