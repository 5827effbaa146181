"""Issue 33 items 1 and 7: a second host session against the same firmware, and ZERO.

Item 1: the firmware's retry cache was keyed by seq alone and outlived a host session, and
every host started at seq 0, so a second session's moves were answered from the first's
cache (reported, never made). Item 7: ZERO was accepted while a motor ran, and every
connect zeroed the odometry, shifting the firmware's range after a crashed run.
"""

from __future__ import annotations

import threading
import time

import pytest

from kvd.hardware import protocol as proto
from kvd.hardware.base import check_executed
from kvd.hardware.emulators import RobotEmulator
from kvd.hardware.errors import ReplyMismatchError
from kvd.hardware.robot import RobotConfig, SerialRobot
from kvd.robot import ActionLimits, MotorConfig, translation_time_ms

FAST = dict(reply_timeout_ms=80.0, done_margin_ms=300.0, poll_interval_ms=20.0, watchdog_ms=120.0)


def _ms(mm: float) -> float:
    return translation_time_ms(mm, MotorConfig())


def _session(emu: RobotEmulator, limits: ActionLimits | None = None) -> SerialRobot:
    robot = SerialRobot(RobotConfig(port=emu.port, **FAST), limits)
    robot.connect()
    return robot


def test_a_second_host_session_is_never_answered_from_the_first_sessions_cache():
    with RobotEmulator(time_scale=0.01) as emu:
        first = _session(emu)
        for _ in range(10):
            first.move(1.0, 10.0)
        first.disconnect()
        assert emu.position_mm == pytest.approx(10.0, abs=1e-3)
        second = _session(emu)  # the odometry is 10 mm: kept, not zeroed (item 7)
        assert second.accumulated_translation_mm == pytest.approx(10.0, abs=1e-3)
        reports = [second.move(-0.5, -5.0) for _ in range(10)]
        assert emu.executed == 40  # every ROT and MOVE of both sessions made
        assert all(r.translation_mm == pytest.approx(-0.5, abs=1e-3) for r in reports)
        assert all(r.rotation_deg == pytest.approx(-5.0, abs=1e-3) for r in reports)
        assert emu.position_mm == pytest.approx(5.0, abs=1e-3)
        assert second.accumulated_translation_mm == pytest.approx(emu.position_mm, abs=1e-3)
        second.disconnect()


def test_the_firmware_cache_answers_only_a_byte_identical_resend():
    """Same seq, other fields: a new command, executed; the same frame again: from the cache."""
    with RobotEmulator(time_scale=0.01) as emu:
        robot = _session(emu)
        seq = robot._next_seq()
        for amount in (1.0, -1.0, -1.0):  # the third is a resend of the second
            robot._write(robot._frame("MOVE", seq, amount, _ms(amount)))
            time.sleep(0.05)
        assert emu.executed == 2
        assert emu.position_mm == pytest.approx(0.0, abs=1e-3)
        robot.disconnect()


def test_ping_clears_the_firmware_retry_cache():
    with RobotEmulator(time_scale=0.01) as emu:
        robot = _session(emu)
        seq = robot._next_seq()
        frame = robot._frame("MOVE", seq, 1.0, _ms(1.0))
        robot._write(frame)
        time.sleep(0.05)
        robot._request("PING", (), {"PONG"})
        robot._write(frame)  # the same frame in a new session is a new command
        time.sleep(0.05)
        assert emu.executed == 2
        robot.disconnect()


class _StaleCacheFirmware(RobotEmulator):
    """The firmware of before issue 33: replies cached by seq alone, kept across sessions."""

    def _handle(self, frame: proto.Frame) -> None:
        if frame.command in ("MOVE", "ROT") and frame.seq in self.old_cache:
            self._reply(self.old_cache[frame.seq])
            return
        super()._handle(frame)
        self._cache.clear()  # nothing from the fixed cache

    def _reply(self, frame: bytes, cache_key: tuple[object, ...] | None = None) -> None:
        if cache_key is not None:
            self.old_cache[cache_key[1]] = frame
        super()._reply(frame, cache_key)


def test_the_host_refuses_a_done_that_answers_another_command():
    with _StaleCacheFirmware(time_scale=0.01) as emu:
        emu.old_cache = {}
        first = _session(emu)
        first._seq = 0  # as every host did before issue 33
        first.move(2.0, 0.0)
        first.disconnect()
        second = _session(emu)
        second._seq = 0  # the same seqs again: the stale cache answers with +2 mm
        with pytest.raises(ReplyMismatchError, match="other sign"):
            second.move(-1.0, 0.0)
        # Not booked from the reply: the host reads the firmware's odometry instead.
        assert second.accumulated_translation_mm == pytest.approx(emu.position_mm, abs=1e-3)
        second.disconnect()


@pytest.mark.parametrize(
    ("commanded", "executed", "why"),
    [(1.0, -1.0, "other sign"), (1.0, 1.2, "exceeds"), (0.0, 0.5, "zero command")],
)
def test_check_executed_refuses_what_the_command_cannot_have_made(commanded, executed, why):
    with pytest.raises(ReplyMismatchError, match=why):
        check_executed("MOVE", commanded, executed)


@pytest.mark.parametrize(("commanded", "executed"), [(1.0, 1.0), (1.0, 0.3), (-2.0, -2.04), (1, 0)])
def test_check_executed_accepts_a_move_cut_short_or_rounded(commanded, executed):
    check_executed("MOVE", commanded, executed)


def test_the_firmware_refuses_zero_while_a_motor_runs():
    with RobotEmulator(time_scale=1.0) as emu:
        robot = _session(emu)
        worker = threading.Thread(
            target=lambda: robot._write(robot._frame("MOVE", 900, 5.0, _ms(5.0)))
        )
        worker.start()
        worker.join()
        deadline = time.monotonic() + 1.0
        while not emu.motors_running and time.monotonic() < deadline:
            time.sleep(0.005)
        assert emu.motors_running
        robot._write(robot._frame("ZERO", 901))
        time.sleep(0.05)
        robot._write(robot._frame("STOP", 902))
        time.sleep(0.05)
        position = emu.position_mm
        assert position > 0.0  # ZERO refused: the odometry still counts the move
        errs = [f for f in robot._pending if f.command == "ERR" and f.seq == 901]
        robot._read_frames(0.05)
        errs += [f for f in robot._pending if f.command == "ERR" and f.seq == 901]
        assert errs and errs[0].int_field(0) == proto.CODE_BUSY
        robot.disconnect()


def test_connect_keeps_a_non_zero_odometry_until_the_operator_zeroes_it():
    """A run that crashed at +50 mm: the next connect does not shift the firmware's range."""
    limits = ActionLimits(forward_range_mm=60.0)
    with RobotEmulator(time_scale=0.001, limits=limits) as emu:
        crashed = _session(emu, limits)
        for _ in range(3):
            crashed.move(16.0, 0.0)
        crashed._serial.close()  # the host died without a reset
        crashed._serial = None
        robot = _session(emu, limits)
        assert emu.position_mm == pytest.approx(48.0, abs=1e-3)  # not zeroed
        assert robot.accumulated_translation_mm == pytest.approx(48.0, abs=1e-3)
        with pytest.raises(ValueError, match="outside"):
            robot.move(20.0, 0.0)  # 68 mm would leave [-d_b, d_f]: refused by the host
        robot.home()  # a reset retracts the true 48 mm
        assert emu.position_mm == pytest.approx(0.0, abs=1e-3)
        robot.move(5.0, 0.0)
        robot.zero_odometry()  # the operator's confirmation
        assert emu.position_mm == 0.0 and robot.accumulated_translation_mm == 0.0
        robot.disconnect()
