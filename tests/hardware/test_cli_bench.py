"""``kvd bench``: emulate in a subprocess, then check and calibrate against it."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from kvd.cli.main import main
from kvd.hardware.config import load_bench_config


@pytest.fixture
def emulated_config(tmp_path):
    path = tmp_path / "emu.yaml"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "kvd.cli.main", "bench", "emulate", "--time-scale", "0.01",
         "--write-config", str(path), "--duration-s", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 20.0
        while not path.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert path.exists(), "emulator did not write its config"
        time.sleep(0.1)  # the file is written in one go, but let the emulator loop start
        yield path
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_check_and_eps_calibration_against_the_emulators(emulated_config, capsys):
    assert main(["bench", "check", "--config", str(emulated_config)]) == 0
    out = capsys.readouterr().out
    assert "check ok" in out and "executed +1.000 mm" in out
    code = main(
        ["bench", "calibrate", "eps", "--config", str(emulated_config), "--command-mm", "10",
         "--measured-mm", "10.5", "--write"]
    )  # fmt: skip
    assert code == 0
    eps = load_bench_config(emulated_config).robot.motor.wheel_correction_mm
    assert eps == pytest.approx(8.2 * 1.05 - 8.0, abs=1e-3)


def test_check_over_the_authenticated_console(emulated_config, capsys):
    import dataclasses

    from kvd.hardware.config import save_bench_config

    config = load_bench_config(emulated_config)
    key = config.console.key_file
    assert key is not None and oct(os.stat(key).st_mode & 0o777) == "0o600"
    console = dataclasses.replace(config, driver="console")
    path = save_bench_config(console, emulated_config.with_name("console.yaml"))
    assert main(["bench", "check", "--config", str(path)]) == 0
    assert "check ok" in capsys.readouterr().out
    os.chmod(key, 0o644)
    assert main(["bench", "check", "--config", str(path)]) == 1
    assert "chmod 600" in capsys.readouterr().out


def test_keygen_writes_a_private_key_and_keeps_an_existing_one(tmp_path, capsys):
    key = tmp_path / "bench.key"
    assert main(["bench", "keygen", "--out", str(key)]) == 0
    assert oct(key.stat().st_mode & 0o777) == "0o600" and len(key.read_text().strip()) == 64
    first = key.read_text()
    assert main(["bench", "keygen", "--out", str(key)]) == 2
    assert "--force" in capsys.readouterr().err and key.read_text() == first
    assert main(["bench", "keygen", "--out", str(key), "--force"]) == 0
    assert key.read_text() != first


def test_check_reports_an_unreachable_robot(tmp_path, capsys):
    path = tmp_path / "b.yaml"
    path.write_text(f"robot:\n  port: {tmp_path / 'ttyNONE'}\ncamera:\n  kind: none\n")
    assert main(["bench", "check", "--config", str(path)]) == 1
    assert "PortNotFoundError" in capsys.readouterr().out


def test_scale_calibration_from_an_image(tmp_path, capsys):
    path = tmp_path / "b.yaml"
    path.write_text("camera:\n  kind: none\n")
    image = tmp_path / "disc.png"
    frame = np.full((120, 120), 230, np.uint8)
    cv2.circle(frame, (60, 60), 25, 10, -1)
    cv2.imwrite(str(image), frame)
    args = ["bench", "calibrate", "scale", "--config", str(path), "--image", str(image)]
    assert main([*args, "--circle-mm", "10", "--write"]) == 0
    assert load_bench_config(path).calibration.mm_per_px == pytest.approx(10 / 50, rel=0.04)
    assert main([*args, "--points", "0,0,100,0", "--known-mm", "20"]) == 0
    assert "mm_per_px: 0.200000" in capsys.readouterr().out
