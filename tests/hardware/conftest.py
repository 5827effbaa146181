"""Fixtures: robot firmware emulator on a pty, KVDC2 console emulator on 127.0.0.1, drivers."""

from __future__ import annotations

import pytest

from kvd.hardware.auth import generate_key_file
from kvd.hardware.console import ConsoleClient, ConsoleConfig
from kvd.hardware.emulators import ConsoleEmulator, RobotEmulator
from kvd.hardware.robot import RobotConfig, SerialRobot
from kvd.robot import ActionLimits

pytest.importorskip("serial")

# Short timeouts keep failure paths fast; motions run 100x faster than motor time.
FAST = dict(reply_timeout_ms=80.0, done_margin_ms=300.0, poll_interval_ms=20.0, watchdog_ms=120.0)


@pytest.fixture
def robot_emulator():
    with RobotEmulator(time_scale=0.01) as emu:
        yield emu


@pytest.fixture
def robot(robot_emulator):
    driver = SerialRobot(RobotConfig(port=robot_emulator.port, **FAST), ActionLimits())
    driver.connect()
    yield driver
    driver.disconnect()


@pytest.fixture
def console_key(tmp_path):
    """A fresh bench key file (mode 0600)."""
    return generate_key_file(tmp_path / "bench.key")


@pytest.fixture
def console_emulator(console_key):
    with ConsoleEmulator(
        key_file=console_key, time_scale=0.01, backoff_initial_s=0.01, backoff_max_s=0.05
    ) as emu:
        yield emu


@pytest.fixture
def console(console_emulator, console_key):
    config = ConsoleConfig(
        port=console_emulator.port,
        key_file=str(console_key),
        reply_timeout_s=0.3,
        move_timeout_s=0.5,
        reconnect_attempts=4,
        backoff_initial_s=0.01,
        backoff_max_s=0.05,
    )
    client = ConsoleClient(config, ActionLimits())
    client.connect()
    yield client
    client.disconnect()
