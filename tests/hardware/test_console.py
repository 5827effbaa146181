"""ConsoleClient against the console emulator on 127.0.0.1."""

from __future__ import annotations

import socket

import pytest

from kvd.hardware.console import (
    ConsoleClient,
    ConsoleConfig,
    backoff_delays_s,
    encode_console_line,
    parse_console_line,
)
from kvd.hardware.errors import (
    ChecksumError,
    PortNotFoundError,
    ReplyTimeoutError,
    RobotFaultError,
    SafetyLimitError,
)
from kvd.robot import rotation_time_ms, translation_time_ms


def test_line_round_trip_and_rejection():
    command, seq, fields = parse_console_line(encode_console_line("MOVE", 9, 1.5, -45.0))
    assert (command, seq, fields) == ("MOVE", 9, ("1.500", "-45.000"))
    with pytest.raises(ChecksumError):
        parse_console_line(b"KVDC2 MOVE 1 0 0\n")
    with pytest.raises(ChecksumError):
        parse_console_line(b"KVDC1 MOVE x\n")


def test_move_and_status(console, console_emulator):
    report = console.move(10.0, 30.0)
    assert report.translation_mm == pytest.approx(10.0)
    assert report.rotation_deg == pytest.approx(30.0)
    motor = console_emulator.motor
    assert report.push_time_ms == pytest.approx(translation_time_ms(10.0, motor), abs=1e-3)
    assert report.rotate_time_ms == pytest.approx(rotation_time_ms(30.0, motor), abs=1e-3)
    assert console_emulator.wire.inserted_mm == pytest.approx(10.0)
    status = console.status()
    assert status.state == "idle" and status.position_mm == pytest.approx(10.0)


def test_same_safety_limits_as_the_robot(console, console_emulator):
    n = len(console_emulator.received)
    with pytest.raises(SafetyLimitError) as step:
        console.move(25.0, 0.0)
    assert step.value.kind == "step"
    console.move(-15.0, 0.0)
    n = len(console_emulator.received)
    with pytest.raises(SafetyLimitError) as rng:
        console.move(-6.0, 0.0)
    assert rng.value.kind == "range"
    assert len(console_emulator.received) == n


def test_reconnects_after_a_drop_and_does_not_move_twice(console, console_emulator):
    console_emulator.drop_after_execute_next = 1
    report = console.move(5.0, 0.0)
    assert report.translation_mm == pytest.approx(5.0)
    assert console.reconnects == 1
    assert console_emulator.executions == 1
    assert console_emulator.wire.inserted_mm == pytest.approx(5.0)


def test_reconnects_when_dropped_before_executing(console, console_emulator):
    console_emulator.drop_connection_next = 1
    console.move(2.0, 0.0)
    assert console_emulator.executions == 1 and console.reconnects == 1


def test_timeout_sends_stop(console, console_emulator):
    console_emulator.mute = True
    with pytest.raises(ReplyTimeoutError):
        console.move(1.0, 0.0)
    assert any(" STOP " in line for line in console_emulator.received)


def test_fault_is_typed(console, console_emulator):
    console_emulator.inject_fault(10)
    with pytest.raises(RobotFaultError):
        console.move(1.0, 0.0)
    console.clear_fault()
    assert console.move(1.0, 0.0).translation_mm == pytest.approx(1.0)


def test_unreachable_console_gives_up_after_backoff(console_key):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = ConsoleConfig(
        port=port,
        key_file=str(console_key),
        reconnect_attempts=3,
        backoff_initial_s=0.01,
        backoff_max_s=0.02,
    )
    assert backoff_delays_s(config) == [0.01, 0.02]
    with pytest.raises(PortNotFoundError, match="3 attempts"):
        ConsoleClient(config).connect()


def test_backoff_doubles_and_caps():
    config = ConsoleConfig(reconnect_attempts=6, backoff_initial_s=0.1, backoff_max_s=0.5)
    assert backoff_delays_s(config) == pytest.approx([0.1, 0.2, 0.4, 0.5, 0.5])
    with pytest.raises(ValueError, match="ConsoleConfig.port"):
        ConsoleConfig(port=0)
