"""BenchPlatform end to end against the emulators: reset retracts, refusal, capture, logging."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kvd.hardware.camera import BenchCameraConfig
from kvd.hardware.config import BenchConfig, CalibrationConfig
from kvd.hardware.console import ConsoleConfig
from kvd.hardware.emulators import ConsoleEmulator, RobotEmulator, SimFrameSource
from kvd.hardware.errors import HardwareError, SafetyLimitError
from kvd.hardware.platform import BenchPlatform
from kvd.hardware.robot import RobotConfig
from kvd.platform import Platform

FAST = dict(reply_timeout_ms=80.0, done_margin_ms=300.0, poll_interval_ms=20.0, watchdog_ms=120.0)


def _config(tmp_path, **kwargs):
    cal = CalibrationConfig(mm_per_px=0.5, origin_mm=(0.0, 128.0), width_px=256, height_px=256)
    return BenchConfig(
        camera=BenchCameraConfig(kind="none"),
        calibration=cal,
        log_path=str(tmp_path / "log.jsonl"),
        **kwargs,
    )


@pytest.fixture
def emulator():
    with RobotEmulator(time_scale=0.01) as emu:
        yield emu


def test_robot_bench_reset_retracts_and_frames_follow(tmp_path, emulator):
    config = _config(tmp_path, robot=RobotConfig(port=emulator.port, **FAST))
    with BenchPlatform(config, frame_source=SimFrameSource(emulator.wire)) as bench:
        assert isinstance(bench, Platform)
        bench.reset()
        first = bench.capture()
        for _ in range(4):
            report = bench.move(18.0, 30.0)
            assert not report.refused
        assert bench.accumulated_translation_mm == pytest.approx(72.0, abs=1e-2)
        moved = bench.capture()
        assert moved.shape == (256, 256) and moved.dtype == np.uint8
        assert np.count_nonzero(moved < 100) > np.count_nonzero(first < 100)  # wire got longer
        bench.reset(rotation_deg=0.0)
        assert bench.accumulated_translation_mm == 0.0
        assert emulator.wire.inserted_mm == pytest.approx(0.0, abs=1e-2)
        assert emulator.wire.rotation_deg == pytest.approx(0.0, abs=1e-2)  # 120 deg undone
        # retraction steps stayed within S, rotations within R
        assert all(abs(f.float_field(0)) <= 20.0 for f in emulator.commands("MOVE"))
        assert all(abs(f.float_field(0)) <= 90.0 for f in emulator.commands("ROT"))
    entries = [json.loads(line) for line in open(tmp_path / "log.jsonl")]
    assert any(e["dir"] == "tx" and "MOVE" in e["payload"] for e in entries)
    assert any(e["dir"] == "rx" and "DONE" in e["payload"] for e in entries)
    assert any(e["payload"] == "reset" for e in entries)


def test_out_of_range_is_refused_not_clipped(tmp_path, emulator):
    config = _config(tmp_path, robot=RobotConfig(port=emulator.port, **FAST))
    with BenchPlatform(config) as bench:
        bench.move(-15.0, 0.0)
        n = len(emulator.commands("MOVE"))
        report = bench.move(-10.0, 45.0)
        assert report.refused and "outside" in report.message
        assert report.translation_mm == 0.0 and report.rotation_deg == 0.0
        assert len(emulator.commands("MOVE")) == n and not emulator.commands("ROT")
        with pytest.raises(SafetyLimitError):
            bench.move(25.0, 0.0)


def test_exception_inside_with_stops_the_motors(tmp_path, emulator):
    config = _config(tmp_path, robot=RobotConfig(port=emulator.port, **FAST))
    with pytest.raises(RuntimeError, match="boom"):
        with BenchPlatform(config) as bench:
            bench.move(5.0, 0.0)
            raise RuntimeError("boom")
    assert emulator.commands("STOP")
    assert not emulator.motors_running


def test_capture_checks_the_calibration_size(tmp_path, emulator):
    config = _config(tmp_path, robot=RobotConfig(port=emulator.port, **FAST))
    config = BenchConfig(
        robot=config.robot,
        camera=config.camera,
        calibration=CalibrationConfig(mm_per_px=0.5, width_px=100, height_px=100),
    )
    with BenchPlatform(config, frame_source=SimFrameSource(emulator.wire)) as bench:
        with pytest.raises(HardwareError, match="calibration"):
            bench.capture()
    with BenchPlatform(config) as bench, pytest.raises(HardwareError, match="no camera"):
        bench.capture()


def test_console_bench(tmp_path, console_key):
    with ConsoleEmulator(key_file=console_key, time_scale=0.01) as emu:
        console = ConsoleConfig(port=emu.port, reply_timeout_s=0.5, key_file=str(console_key))
        config = _config(tmp_path, driver="console", console=console)
        with BenchPlatform(config) as bench:
            bench.move(10.0, -20.0)
            bench.move(10.0, 0.0)
            bench.reset()
            assert emu.wire.inserted_mm == pytest.approx(0.0)
            assert bench.calibration.mm_per_px == 0.5


@pytest.mark.slow  # SimPlatform: ~62 s on a cold numba cache, ~1 s warm
def test_bench_on_the_simulator_moves_the_simulated_wire():
    sim = pytest.importorskip("kvd.sim")
    from kvd.hardware.emulators import SimWire

    wire = SimWire.default(camera=sim.CameraConfig(width_px=256, height_px=256))
    cal = wire.calibration
    with RobotEmulator(wire, time_scale=0.01) as emu:
        config = BenchConfig(
            robot=RobotConfig(port=emu.port, **FAST),
            camera=BenchCameraConfig(kind="none"),
            calibration=CalibrationConfig(
                cal.mm_per_px, cal.origin_mm, cal.width_px, cal.height_px
            ),
        )
        with BenchPlatform(config, frame_source=SimFrameSource(wire)) as bench:
            before = bench.capture()
            report = bench.move(15.0, 20.0)
            after = bench.capture()
            assert report.translation_mm == pytest.approx(15.0, abs=1e-2)
            assert wire.platform.accumulated_translation_mm == pytest.approx(15.0, abs=0.05)
            assert before.shape == after.shape == (256, 256)
            assert not np.array_equal(before, after)
            bench.reset()
            assert abs(wire.platform.accumulated_translation_mm) < 0.05
