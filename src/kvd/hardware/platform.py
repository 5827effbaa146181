"""``BenchPlatform``: the real bench (camera + serial robot or console) behind :class:`kvd.platform.Platform`."""

from __future__ import annotations

import math

import numpy as np

from kvd.hardware.base import CommandLog, MotionDriver, logger
from kvd.hardware.camera import FrameRecorder, FrameSource, open_frame_source
from kvd.hardware.config import BenchConfig
from kvd.hardware.console import ConsoleClient
from kvd.hardware.errors import HardwareError, SafetyLimitError
from kvd.hardware.robot import SerialRobot
from kvd.platform import Calibration, MotionReport, Platform


def make_driver(config: BenchConfig, log: CommandLog | None = None) -> MotionDriver:
    """The motion driver a config names (not yet connected)."""
    if config.driver == "console":
        return ConsoleClient(config.console, config.limits, log)
    return SerialRobot(config.robot, config.limits, log)


def _wrap_deg(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


class BenchPlatform(Platform):
    """The physical bench as a :class:`Platform`.

    Devices connect on first use (or on ``with``); ``close()`` stops the motors and releases the
    devices, also when the ``with`` block ends in an exception or Ctrl-C. A move that would
    leave [-d_b, d_f] is refused and reported (``MotionReport.refused``), as Algorithm 1 expects;
    a move above the per-step limits S / R raises :class:`SafetyLimitError` (the env scales its
    actions to them, so that is a bug, not an episode event).

    Args:
        config: The bench configuration.
        driver: Use this motion driver instead of the one the config names (emulators, tests).
        frame_source: Use this camera instead of the one the config names.
    """

    def __init__(
        self,
        config: BenchConfig,
        *,
        driver: MotionDriver | None = None,
        frame_source: FrameSource | None = None,
    ) -> None:
        self.config = config
        self.log = CommandLog(config.log_path)
        self.driver = driver if driver is not None else make_driver(config, self.log)
        self.frame_source = (
            frame_source if frame_source is not None else open_frame_source(config.camera)
        )
        self._recorder = (
            FrameRecorder(config.camera.record_dir) if config.camera.record_dir else None
        )
        self._calibration = config.calibration.to_calibration()
        self.rotation_deg = 0.0  # the wire's rotation relative to the start of the session

    # -- devices -----------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect the motion driver and the camera (no-op for those already connected)."""
        if not self.driver.is_connected:
            self.driver.connect()
            self.rotation_deg = 0.0
        if self.frame_source is not None and not self.frame_source.is_connected:
            self.frame_source.connect()

    def close(self) -> None:
        """Stop the motors and release every device; never raises."""
        try:
            self.driver.disconnect()
        except Exception as exc:  # closing must release the camera too
            logger.error("driver disconnect failed: %s", exc)
        if self.frame_source is not None:
            try:
                self.frame_source.disconnect()
            except Exception as exc:
                logger.error("camera disconnect failed: %s", exc)
        self.log.close()

    def __enter__(self) -> BenchPlatform:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- Platform ----------------------------------------------------------------------------
    @property
    def calibration(self) -> Calibration:
        return self._calibration

    @property
    def accumulated_translation_mm(self) -> float:
        return self.driver.accumulated_translation_mm

    @property
    def sheath_px(self) -> np.ndarray | None:
        """The config's ``sheath_px`` (where the wire leaves the sheath), or None."""
        s = self.config.sheath_px
        return None if s is None else np.asarray(s, dtype=np.float64)

    def reset(self, seed: int | None = None, *, rotation_deg: float = 0.0) -> None:
        """Retract by the accumulated translation (steps of at most S), turn to ``rotation_deg``
        (steps of at most R), and make this the start of the movement range. ``seed`` is unused:
        the bench has no randomness of its own."""
        self.connect()
        limits = self.config.limits
        self.log.record(
            "platform", "event", "reset", accumulated_mm=self.accumulated_translation_mm
        )
        while abs(self.driver.accumulated_translation_mm) > 1e-6:
            remaining = self.driver.accumulated_translation_mm
            step = -math.copysign(min(limits.max_translation_mm, abs(remaining)), remaining)
            report = self._guarded_move(step, 0.0)
            if report.refused or abs(report.translation_mm) < 1e-9:
                raise HardwareError(
                    f"reset: retraction did not move ({report.message}); motors stopped"
                )
        turn = _wrap_deg(rotation_deg - self.rotation_deg)
        while abs(turn) > 1e-6:
            step = math.copysign(min(limits.max_rotation_deg, abs(turn)), turn)
            self._guarded_move(0.0, step)
            turn -= step
        self.driver.zero()

    def odometry_mm(self) -> float:
        """The push-pull position the device itself reports (``STAT`` / ``STATUS``), mm."""
        self.connect()
        return float(self.driver.status().position_mm)

    def resync_translation(self, start_odometry_mm: float) -> float:
        """Book a translation the host never saw complete (a motion cut short by an error or
        Ctrl-C), so that a retraction afterwards brings the wire back to the start.

        The driver books a move when its DONE / reply arrives; a motion stopped half-way has
        moved the wire without being booked. The device's odometry knows how far: the
        accumulated translation is set to ``odometry_mm() - start_odometry_mm``.

        Args:
            start_odometry_mm: :meth:`odometry_mm` read at the start of the range (after reset).

        Returns:
            The correction applied, mm (0 when host and device agree to the device's 3
            reported decimals).
        """
        actual = self.odometry_mm() - start_odometry_mm
        correction = actual - self.driver.guard.accumulated_translation_mm
        if abs(correction) <= 5e-3:  # the device reports mm with 3 decimals
            return 0.0
        self.driver.guard.accumulated_translation_mm = actual
        self.log.record(
            "platform", "event", "resync", correction_mm=correction, accumulated_mm=actual
        )
        return correction

    def capture(self) -> np.ndarray:
        """One mono uint8 frame from the configured camera (recorded if ``record_dir`` is set)."""
        if self.frame_source is None:
            raise HardwareError("no camera configured (camera.kind is 'none')")
        self.connect()
        frame = self.frame_source.read()
        expected = (self._calibration.height_px, self._calibration.width_px)
        if frame.shape != expected:
            raise HardwareError(
                f"camera frame is {frame.shape[1]}x{frame.shape[0]} px but the calibration is for "
                f"{expected[1]}x{expected[0]} px: fix camera width/height or recalibrate"
            )
        if self._recorder is not None:
            self._recorder.write(frame)
        return frame

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        """Rotate, then translate; refused (nothing moves) when it would leave the range."""
        self.connect()
        return self._guarded_move(translation_mm, rotation_deg)

    def _guarded_move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        try:
            report = self.driver.move(translation_mm, rotation_deg)
        except SafetyLimitError as exc:
            if exc.kind != "range":
                raise
            report = MotionReport(
                commanded_translation_mm=translation_mm,
                commanded_rotation_deg=rotation_deg,
                translation_mm=0.0,
                rotation_deg=0.0,
                push_time_ms=0.0,
                rotate_time_ms=0.0,
                refused=True,
                message=str(exc),
            )
        self.rotation_deg += report.rotation_deg
        self.log.record(
            "platform",
            "event",
            "move",
            commanded_mm=translation_mm,
            commanded_deg=rotation_deg,
            executed_mm=report.translation_mm,
            executed_deg=report.rotation_deg,
            push_time_ms=report.push_time_ms,
            rotate_time_ms=report.rotate_time_ms,
            refused=report.refused,
            message=report.message,
            accumulated_mm=self.accumulated_translation_mm,
        )
        return report
