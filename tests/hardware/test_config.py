"""bench.yaml: loading, validation messages, round trip."""

from __future__ import annotations

from pathlib import Path

import pytest

from kvd.hardware.config import (
    BenchConfig,
    bench_config_from_dict,
    load_bench_config,
    save_bench_config,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "bench.yaml"


def test_example_config_loads():
    config = load_bench_config(EXAMPLE)
    assert config.driver == "robot"
    assert config.robot.motor.wheel_correction_mm == pytest.approx(0.2)
    assert config.calibration.to_calibration().width_px == 2448
    assert config.limits.max_translation_mm == 20.0


def test_round_trip(tmp_path):
    key = str(tmp_path / "bench.key")
    config = bench_config_from_dict(
        {
            "driver": "console",
            "console": {"port": 6000, "key_file": key},
            "camera": {"kind": "replay", "path": "x"},
            "robot": {"protocol": "KVD1"},
        }
    )
    again = load_bench_config(save_bench_config(config, tmp_path / "b.yaml"))
    assert again == config


def test_console_driver_needs_a_key_file_or_the_explicit_kvdc1_option(tmp_path):
    with pytest.raises(ValueError, match="console.key_file is required.*kvd bench keygen"):
        bench_config_from_dict({"driver": "console"})
    insecure = bench_config_from_dict({"driver": "console", "console": {"insecure_kvdc1": True}})
    assert insecure.console.protocol == "KVDC1"
    # A relative key file is found next to the bench.yaml, wherever kvd runs.
    (tmp_path / "cfg").mkdir()
    path = tmp_path / "cfg" / "b.yaml"
    path.write_text("driver: console\nconsole:\n  key_file: bench.key\n")
    assert load_bench_config(path).console.key_file == str(tmp_path / "cfg" / "bench.key")


@pytest.mark.parametrize(
    "data, match",
    [
        ({"robot": {"baudrate": 9600}}, "unknown key.*baudrate"),
        ({"robot": {"motor": {"push_rpm": -1}}}, "MotorConfig.push_rpm"),
        ({"limits": {"max_translation_mm": "20"}}, "limits.max_translation_mm must be a number"),
        ({"driver": "usb"}, "BenchConfig.driver"),
        ({"calibration": {"mm_per_px": 0}}, "CalibrationConfig.mm_per_px"),
        ({"camera": {"kind": "replay"}}, "BenchCameraConfig.path"),
        ({"robot": {"protocol": "KVD3"}}, "RobotConfig.protocol"),
    ],
)
def test_invalid_values_name_the_key(data, match):
    with pytest.raises(ValueError, match=match):
        bench_config_from_dict(data)


def test_file_errors_name_the_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("console:\n  port: 99999\n")
    with pytest.raises(ValueError, match=r"bad.yaml.*ConsoleConfig.port"):
        load_bench_config(path)
    assert isinstance(bench_config_from_dict({}), BenchConfig)
