"""Typed errors of the bench drivers: every failure a caller can handle has its own class."""

from __future__ import annotations


class HardwareError(RuntimeError):
    """Base class of every bench-driver error."""


class PortNotFoundError(HardwareError):
    """The serial port (or TCP endpoint) does not exist or cannot be opened."""


class ReplyTimeoutError(HardwareError):
    """No (valid) reply arrived within the allowed time; the motors have been stopped."""


class ChecksumError(HardwareError):
    """A received frame failed its checksum or could not be parsed."""


class AuthenticationError(HardwareError):
    """A console line or handshake failed authentication (KVDC2): wrong key, forged, replayed,
    reordered or malformed. Nothing it carried was executed.

    Attributes:
        reason: ``"handshake"``, ``"forged"``, ``"replayed"``, ``"out-of-order"`` or
            ``"malformed"``.
    """

    def __init__(self, message: str, reason: str = "handshake") -> None:
        super().__init__(message)
        self.reason = reason


class KeyFileError(HardwareError, ValueError):
    """The console key file is missing, malformed, or readable by group / others."""


class RobotFaultError(HardwareError):
    """The robot or console reported a fault; the motors have been stopped.

    Attributes:
        code: Fault code reported by the device (see docs/bench_protocol.md).
    """

    def __init__(self, message: str, code: int = 0) -> None:
        super().__init__(message)
        self.code = code


class ReplyMismatchError(HardwareError):
    """A device reported an executed amount its command cannot have made: the other sign, or
    more than commanded (beyond the rounding of its 3 decimals and a small tolerance). Such a
    reply answers another command (a firmware's stale retry cache, a forged or misrouted
    reply): it is not booked, the motors have been stopped and the host reads the device's
    odometry instead."""


class LinkLostError(HardwareError):
    """The link dropped and a reconnect did not bring the reply either; motors stopped."""


class SafetyLimitError(HardwareError, ValueError):
    """A command was refused before anything moved.

    Also a ``ValueError``, like the sim platform's per-step limit error, so callers that
    catch ``ValueError`` handle both platforms alike.

    Attributes:
        kind: ``"step"`` (per-step limit S or R exceeded) or ``"range"`` (the accumulated
            translation would leave [-d_b, d_f]).
    """

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind


class FrameTimeoutError(HardwareError):
    """The camera delivered no frame within the frame timeout."""


class EndOfReplayError(HardwareError):
    """A replay frame source ran out of frames (and does not loop)."""
