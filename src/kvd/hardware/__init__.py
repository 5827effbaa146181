"""Real bench drivers behind :class:`kvd.platform.Platform`: serial robot, console, camera, emulators."""

from kvd.hardware.base import CommandLog, DriverStatus, MotionDriver, SafetyGuard
from kvd.hardware.camera import (
    BenchCameraConfig,
    FrameRecorder,
    FrameSource,
    OpenCVFrameSource,
    ReplayFrameSource,
    mm_per_px_from_checkerboard,
    mm_per_px_from_circle,
    mm_per_px_from_points,
)
from kvd.hardware.config import BenchConfig, CalibrationConfig, load_bench_config, save_bench_config
from kvd.hardware.console import ConsoleClient, ConsoleConfig
from kvd.hardware.errors import (
    AuthenticationError,
    ChecksumError,
    EndOfReplayError,
    FrameTimeoutError,
    HardwareError,
    KeyFileError,
    PortNotFoundError,
    ReplyTimeoutError,
    RobotFaultError,
    SafetyLimitError,
)
from kvd.hardware.platform import BenchPlatform
from kvd.hardware.robot import RobotConfig, SerialRobot, wheel_correction_from_measurement

__all__ = [
    "AuthenticationError",
    "BenchCameraConfig",
    "BenchConfig",
    "BenchPlatform",
    "CalibrationConfig",
    "ChecksumError",
    "CommandLog",
    "ConsoleClient",
    "ConsoleConfig",
    "DriverStatus",
    "EndOfReplayError",
    "FrameRecorder",
    "FrameSource",
    "FrameTimeoutError",
    "HardwareError",
    "KeyFileError",
    "MotionDriver",
    "OpenCVFrameSource",
    "PortNotFoundError",
    "ReplayFrameSource",
    "ReplyTimeoutError",
    "RobotConfig",
    "RobotFaultError",
    "SafetyGuard",
    "SafetyLimitError",
    "SerialRobot",
    "load_bench_config",
    "mm_per_px_from_checkerboard",
    "mm_per_px_from_circle",
    "mm_per_px_from_points",
    "save_bench_config",
    "wheel_correction_from_measurement",
]
