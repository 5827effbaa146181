"""SerialRobot against the firmware emulator on a pty: the real pyserial code path."""

from __future__ import annotations

import _thread
import threading
import time

import pytest

from kvd.hardware import protocol as proto
from kvd.hardware.emulators import RobotEmulator
from kvd.hardware.errors import (
    ChecksumError,
    PortNotFoundError,
    ReplyTimeoutError,
    RobotFaultError,
    SafetyLimitError,
)
from kvd.hardware.robot import RobotConfig, SerialRobot, wheel_correction_from_measurement
from kvd.robot import ActionLimits, MotorConfig, rotation_time_ms, translation_time_ms

# Short timeouts keep the failure paths fast.
FAST = dict(reply_timeout_ms=80.0, done_margin_ms=300.0, poll_interval_ms=20.0, watchdog_ms=120.0)


def test_move_sends_the_motor_times_of_kvd_robot(robot, robot_emulator):
    report = robot.move(12.0, -30.0)
    motor = robot.config.motor
    rot = robot_emulator.commands("ROT")[-1]
    push = robot_emulator.commands("MOVE")[-1]
    assert rot.float_field(0) == pytest.approx(-30.0)
    assert rot.float_field(1) == pytest.approx(rotation_time_ms(-30.0, motor), abs=1e-3)
    assert push.float_field(0) == pytest.approx(12.0)
    assert push.float_field(1) == pytest.approx(translation_time_ms(12.0, motor), abs=1e-3)
    # Rotation is sent before translation.
    kinds = [f.command for f in robot_emulator.received if f.command in ("ROT", "MOVE")]
    assert kinds[-2:] == ["ROT", "MOVE"]
    assert report.translation_mm == pytest.approx(12.0, abs=1e-3)
    assert report.rotation_deg == pytest.approx(-30.0, abs=1e-3)
    assert report.push_time_ms == pytest.approx(translation_time_ms(12.0, motor))
    assert not report.refused and not report.stalled
    assert robot_emulator.wire.inserted_mm == pytest.approx(12.0, abs=1e-3)
    assert robot.accumulated_translation_mm == pytest.approx(12.0, abs=1e-3)


def test_status_reports_odometry(robot):
    robot.move(-5.0, 10.0)
    status = robot.status()
    assert status.state == "idle" and status.fault_code == 0
    assert status.position_mm == pytest.approx(-5.0, abs=1e-3)
    assert status.rotation_deg == pytest.approx(10.0, abs=1e-3)


def test_set_speed_is_sent_on_connect(robot, robot_emulator):
    speed = robot_emulator.commands("SPEED")[-1]
    assert speed.float_field(0) == robot.config.motor.push_rpm


def test_range_refusal_moves_nothing(robot, robot_emulator):
    n_before = len(robot_emulator.received)
    with pytest.raises(SafetyLimitError) as info:
        robot.move(-20.0, 0.0)  # exactly -d_b is allowed
        robot.move(-1.0, 0.0)
    assert info.value.kind == "range"
    assert robot.accumulated_translation_mm == pytest.approx(-20.0, abs=1e-3)
    assert len(robot_emulator.commands("MOVE")) == 1
    assert len(robot_emulator.received) > n_before


@pytest.mark.parametrize("t_mm, r_deg", [(20.5, 0.0), (0.0, -91.0), (float("nan"), 0.0)])
def test_per_step_limits_raise_before_sending(robot, robot_emulator, t_mm, r_deg):
    n_before = len(robot_emulator.received)
    with pytest.raises(SafetyLimitError) as info:
        robot.move(t_mm, r_deg)
    assert info.value.kind == "step"
    assert len(robot_emulator.received) == n_before


def test_no_reply_raises_timeout_and_stops_motors(robot, robot_emulator):
    robot_emulator.mute = True
    with pytest.raises(ReplyTimeoutError, match="motors stopped"):
        robot.move(10.0, 0.0)
    time.sleep(0.05)
    assert not robot_emulator.motors_running
    assert robot_emulator.commands("STOP"), "the host must send STOP"
    # the command was tried twice (one retry), with the same seq
    moves = robot_emulator.commands("MOVE")
    assert len(moves) == 2 and moves[0].seq == moves[1].seq


def test_one_garbled_reply_is_retried_without_moving_twice(robot, robot_emulator):
    robot_emulator.garble_next = 1
    report = robot.move(8.0, 0.0)
    assert report.translation_mm == pytest.approx(8.0, abs=1e-3)
    assert robot_emulator.wire.inserted_mm == pytest.approx(8.0, abs=1e-3)


def test_split_replies_are_reassembled(robot, robot_emulator):
    robot_emulator.split_replies = True
    assert robot.move(3.0, 5.0).translation_mm == pytest.approx(3.0, abs=1e-3)


def test_persistently_garbled_replies_stop_and_raise(robot, robot_emulator):
    robot_emulator.garble_next = 2
    with pytest.raises(ChecksumError, match="motors stopped"):
        robot.move(8.0, 0.0)
    time.sleep(0.05)
    assert not robot_emulator.motors_running
    assert robot_emulator.commands("STOP")


def test_lost_done_is_recovered_from_the_firmware_cache(robot, robot_emulator):
    # ACK passes, DONE is dropped: STAT shows idle, the host repeats the seq and gets DONE.
    original = robot_emulator._done

    def drop_first_done(motion, code):
        robot_emulator._done = original
        robot_emulator.drop_next = 1
        original(motion, code)

    robot_emulator._done = drop_first_done
    report = robot.move(6.0, 0.0)
    assert report.translation_mm == pytest.approx(6.0, abs=1e-3)
    assert robot_emulator.wire.inserted_mm == pytest.approx(6.0, abs=1e-3)


def test_host_watchdog_stops_a_running_motor_when_replies_stop():
    with RobotEmulator(time_scale=1.0) as emu:  # a 20 mm push takes ~1.2 s
        robot = SerialRobot(RobotConfig(port=emu.port, **FAST))
        robot.connect()
        emu.mute_during_motion = True
        t0 = time.monotonic()
        with pytest.raises(ReplyTimeoutError, match="watchdog"):
            robot.move(20.0, 0.0)
        assert time.monotonic() - t0 < 0.8
        emu.mute_during_motion = False
        time.sleep(0.05)
        assert not emu.motors_running
        assert emu.commands("STOP")
        assert 0.0 < emu.wire.inserted_mm < 10.0
        robot.disconnect()


def test_firmware_watchdog_stops_when_the_host_goes_silent():
    import serial

    with RobotEmulator(time_scale=1.0, watchdog_ms=100.0) as emu:
        port = serial.Serial(emu.port, 115200, timeout=0.05)
        port.write(proto.encode_frame("MOVE", 5, 20.0, 1200.0))
        reader, frames = proto.FrameReader(), []
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not any(f.command == "DONE" for f in frames):
            frames += [f for f in reader.feed(port.read(64)) if isinstance(f, proto.Frame)]
        port.close()
        done = [f for f in frames if f.command == "DONE"]
        assert done and done[0].int_field(2) == proto.CODE_WATCHDOG
        assert done[0].float_field(0) < 600.0  # stopped well before the 1200 ms run ended
        assert not emu.motors_running


def test_ctrl_c_during_a_move_stops_the_motors(default_sigint):
    with RobotEmulator(time_scale=1.0) as emu:
        robot = SerialRobot(RobotConfig(port=emu.port, **FAST))
        robot.connect()
        timer = threading.Timer(0.15, _thread.interrupt_main)
        timer.start()
        try:
            with pytest.raises(KeyboardInterrupt):
                robot.move(20.0, 0.0)
        finally:
            timer.cancel()
        time.sleep(0.05)
        assert not emu.motors_running
        assert emu.commands("STOP")
        assert emu.wire.inserted_mm < 15.0
        # The part of the move that happened is booked, so a retraction brings the wire home.
        moved_mm = robot.status().position_mm
        assert moved_mm > 0.0
        assert robot.accumulated_translation_mm == pytest.approx(moved_mm, abs=1e-3)
        robot.disconnect()


def test_fault_during_motion_raises_and_latches(robot, robot_emulator):
    def fault_once_running():
        end = time.monotonic() + 2.0
        while not robot_emulator.motors_running and time.monotonic() < end:
            time.sleep(0.001)
        robot_emulator.inject_fault(proto.CODE_MOTOR_FAULT)

    timer = threading.Thread(target=fault_once_running)
    robot_emulator.time_scale = 0.5  # a 20 mm push runs ~0.6 s
    timer.start()
    with pytest.raises(RobotFaultError) as info:
        robot.move(20.0, 0.0)
    timer.join()
    assert info.value.code == proto.CODE_MOTOR_FAULT
    assert not robot_emulator.motors_running
    with pytest.raises(RobotFaultError) as again:
        robot.move(1.0, 0.0)
    assert again.value.code == proto.CODE_FAULT_STATE
    robot.clear_fault()
    assert robot.move(1.0, 0.0).translation_mm == pytest.approx(1.0, abs=1e-3)


def test_missing_port_is_a_typed_error(tmp_path):
    robot = SerialRobot(RobotConfig(port=str(tmp_path / "ttyNOPE")))
    with pytest.raises(PortNotFoundError, match="ttyNOPE"):
        robot.connect()


def test_silent_device_fails_connect_with_timeout():
    with RobotEmulator() as emu:
        emu.mute = True
        robot = SerialRobot(RobotConfig(port=emu.port, **FAST))
        with pytest.raises(ReplyTimeoutError):
            robot.connect()
        robot.disconnect()


def test_eps_formula_inverts_the_push_time():
    motor = MotorConfig(wheel_radius_mm=8.0, wheel_correction_mm=0.2)
    # Wire moved 5% further than commanded: effective radius 5% larger.
    eps = wheel_correction_from_measurement(20.0, 21.0, motor)
    assert eps == pytest.approx(8.2 * 1.05 - 8.0)
    with pytest.raises(ValueError, match="measured_mm"):
        wheel_correction_from_measurement(20.0, 0.0, motor)


def test_calibration_recovers_the_true_eps():
    true = MotorConfig(wheel_correction_mm=0.55)
    with RobotEmulator(motor=true, time_scale=0.01) as emu:
        robot = SerialRobot(RobotConfig(port=emu.port, motor=MotorConfig(), **FAST))
        robot.connect()
        start = emu.wire.inserted_mm
        eps = robot.calibrate_wheel_correction(
            15.0, lambda report: emu.wire.inserted_mm - start, return_back=True
        )
        assert eps == pytest.approx(0.55, abs=2e-3)
        assert robot.accumulated_translation_mm == pytest.approx(0.0, abs=1e-3)
        robot.disconnect()


def test_home_retracts_in_steps_within_s(robot, robot_emulator):
    for _ in range(3):
        robot.move(15.0, 0.0)
    robot.home()
    assert robot.accumulated_translation_mm == 0.0
    assert robot_emulator.wire.inserted_mm == pytest.approx(0.0, abs=1e-2)
    back = [f.float_field(0) for f in robot_emulator.commands("MOVE")[3:]]
    assert all(-ActionLimits().max_translation_mm <= b < 0 for b in back)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="RobotConfig.baud"):
        RobotConfig(baud=12)
    with pytest.raises(ValueError, match="watchdog_ms"):
        RobotConfig(watchdog_ms=10.0, poll_interval_ms=50.0)


def test_firmware_refuses_an_80_mm_move_when_the_host_guard_is_bypassed(robot, robot_emulator):
    robot.guard.check = lambda *args: None  # a host bug: no step or range check at all
    executed = robot_emulator.executed
    with pytest.raises(RobotFaultError) as info:
        robot.move(80.0, 0.0)
    assert info.value.code == proto.CODE_LIMIT
    # A MOVE within S whose motor time would run 80 mm is refused just the same.
    with pytest.raises(RobotFaultError, match="motor time"):
        robot._run_motor("MOVE", 10.0, translation_time_ms(80.0, robot.config.motor))
    with pytest.raises(RobotFaultError):
        robot.move(0.0, 200.0)  # rotation above R
    assert robot_emulator.executed == executed and robot_emulator.refused_limits == 3
    assert robot_emulator.wire.inserted_mm == pytest.approx(0.0)
    # The firmware's own movement range: d_f = 400 mm from where it was zeroed.
    robot_emulator.position_mm = 395.0
    with pytest.raises(RobotFaultError, match="range"):
        robot.move(10.0, 0.0)
    assert robot_emulator.executed == executed


def test_a_kvd1_robot_is_driven_with_protocol_kvd1():
    with RobotEmulator(time_scale=0.01, protocol="KVD1") as emu:
        robot = SerialRobot(RobotConfig(port=emu.port, protocol="KVD1", **FAST))
        robot.connect()
        assert robot.move(5.0, 10.0).translation_mm == pytest.approx(5.0, abs=1e-3)
        assert emu.received[-1].version == "KVD1"
        robot.disconnect()
    with RobotEmulator(time_scale=0.01, protocol="KVD1") as emu:
        robot = SerialRobot(RobotConfig(port=emu.port, **FAST))  # KVD2 host, KVD1 firmware
        with pytest.raises(ChecksumError, match="device speaks KVD1"):
            robot.connect()
        robot.disconnect()
        assert emu.executed == 0


def test_noise_on_the_command_line_never_executes_a_corrupted_frame(robot, robot_emulator):
    for k in range(20):
        robot_emulator.garble_rx_next = 1
        try:
            robot.move(1.0 if k % 2 == 0 else -1.0, 0.0)
        except (ChecksumError, ReplyTimeoutError, RobotFaultError):
            pass  # a NAK or a lost command, retried; stopped after the last retry
    assert robot_emulator.rx_garbled == 20
    assert robot_emulator.garbled_executed == 0
