"""``kvd run`` with a tiny trained policy on the sim and on the emulated bench (real serial path)."""

from __future__ import annotations

import json

import cv2
import pytest

from kvd.cli.main import main
from kvd.hardware import emulators
from kvd.hardware.config import bench_config_from_dict, load_bench_config, save_bench_config
from kvd.robot import MotorConfig, rotation_time_ms, translation_time_ms
from tests.helpers import train_tiny_policy

pytest.importorskip("serial")

# 1224x1024: half the 5 MP camera, the smallest frame the shipped YOLO weights find the tip in.
SMALL = ["--width-px", "1224", "--height-px", "1024", "--video-width-px", "306"]


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return train_tiny_policy(tmp_path_factory.mktemp("policy"), max_episode_steps=20)


@pytest.fixture
def robot_emulators(monkeypatch):
    """Every RobotEmulator `kvd run --emulate` starts, for inspection after the run."""
    started = []

    class Recording(emulators.RobotEmulator):
        def start(self):
            started.append(self)
            return super().start()

    monkeypatch.setattr(emulators, "RobotEmulator", Recording)
    return started


def _video_frames(path):
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    return n, ok, frame


def _check_outputs(out, steps):
    traj = json.loads((out / "trajectory.json").read_text())
    assert len(traj["steps"]) == steps and traj["summary"]["steps"] == steps
    for key in ("tip_px", "distance_to_target_px", "motor_time_ms", "action", "reward"):
        assert key in traj["steps"][0]
    s = traj["summary"]
    assert s["procedure_time_s"] == pytest.approx((s["motor_time_ms"] + s["compute_ms"]) / 1000)
    retraction = traj["meta"]["retraction"]
    assert abs(retraction["remaining_mm"]) < 1e-6 and retraction["message"] == ""
    assert retraction["translation_mm"] == pytest.approx(-s["net_translation_mm"], abs=1e-6)
    pngs = sorted((out / "frames").glob("step_*.png"))
    assert len(pngs) == steps + 1  # the start and one per step
    n, ok, frame = _video_frames(out / "run.mp4")
    assert ok and n == steps + 1 and frame.shape[1] == 306
    return traj


def test_run_on_the_sim_with_the_real_detector(policy_dir, tmp_path, capsys):
    out = tmp_path / "sim"
    args = ["run", "--platform", "sim", "--policy", str(policy_dir), "--target", "LSA"]
    rc = main([*args, "--out", str(out), "--max-steps", "2", *SMALL])
    text = capsys.readouterr().out
    assert rc in (0, 1), text  # 1: target not reached, as expected of a 40-step policy
    assert "step 1/2: action" in text and "step 2/2: action" in text
    assert "procedure time:" in text and "back at the start" in text
    traj = _check_outputs(out, 2)
    assert traj["meta"]["platform"] == "sim" and traj["steps"][0]["tip_detected"]


def test_run_on_the_emulated_bench(policy_dir, tmp_path, capsys, robot_emulators):
    out = tmp_path / "bench"
    args = ["run", "--platform", "bench", "--emulate", "--time-scale", "0.01"]
    args += ["--policy", str(policy_dir), "--target", "LCA", "--out", str(out), "--max-steps", "3"]
    rc = main([*args, *SMALL])
    text = capsys.readouterr().out
    assert rc in (0, 1), text
    traj = _check_outputs(out, 3)
    (emu,) = robot_emulators
    moves, rots = emu.commands("MOVE"), emu.commands("ROT")
    motor = MotorConfig()
    assert moves and rots
    # Frames carry 3 decimals: T_P of the rounded mm is within 0.05 ms of the frame's ms.
    for f in moves:
        assert f.float_field(1) == pytest.approx(
            translation_time_ms(f.float_field(0), motor), abs=0.05
        )
    for f in rots:
        assert f.float_field(1) == pytest.approx(
            rotation_time_ms(f.float_field(0), motor), abs=0.05
        )
    steps = [s for s in traj["steps"] if s["translation_mm"] != 0.0]
    retract_moves = traj["meta"]["retraction"]["moves"]
    assert len(moves) == len(steps) + retract_moves
    for f, s in zip(
        moves, steps, strict=False
    ):  # exactly the policy's commands, with T_P of kvd.robot
        assert f.float_field(0) == pytest.approx(s["commanded_translation_mm"], abs=1e-3)
        assert f.float_field(1) == pytest.approx(
            translation_time_ms(s["commanded_translation_mm"], motor), abs=1e-3
        )
        assert s["push_time_ms"] == pytest.approx(f.float_field(1), abs=1e-3)
    assert abs(emu.wire.inserted_mm) < 0.05  # the simulated wire is back at the start
    assert abs(emu.position_mm) < 0.01  # and so is the firmware's odometry
    log = [json.loads(line) for line in open(out / "bench_log.jsonl")]
    assert sum(e["dir"] == "tx" and ",MOVE," in e["payload"] for e in log) == len(moves)
    assert any(e["dir"] == "rx" and ",DONE," in e["payload"] for e in log)
    config = load_bench_config(out / "emulated_bench.yaml")
    assert set(config.targets_px) == {"LSA", "LCA", "BCA"} and config.start_tip_px is not None
    assert traj["steps"][0]["target_px"] == pytest.approx(list(config.target_px("LCA")))


def test_bench_refuses_to_move_when_the_start_tip_is_elsewhere(
    policy_dir, tmp_path, capsys, robot_emulators
):
    config = tmp_path / "bench.yaml"
    save_bench_config(
        bench_config_from_dict(
            {"calibration": {"width_px": 1224, "height_px": 1024},
             "start_tip_px": [5.0, 5.0], "start_tip_tolerance_px": 30.0}
        ),
        config,
    )  # fmt: skip
    args = ["run", "--platform", "bench", "--emulate", "--config", str(config), "--time-scale"]
    args += ["0.01", "--policy", str(policy_dir), "--out", str(tmp_path / "o"), "--no-frames"]
    assert main(args) == 3
    err = capsys.readouterr().err
    assert "from the configured start tip" in err and "not moving" in err
    (emu,) = robot_emulators
    assert not emu.commands("MOVE") and not emu.commands("ROT")
    assert emu.commands("STOP")  # closing the bench stopped the motors


def test_setup_errors_exit_2_before_anything_moves(policy_dir, tmp_path, capsys):
    base = ["run", "--policy", str(policy_dir), "--out", str(tmp_path)]
    assert main([*base, "--platform", "bench"]) == 2
    assert "needs --config" in capsys.readouterr().err
    assert main([*base, "--platform", "bench", "--emulate", "--tip", "oracle"]) == 2
    assert "need the simulator" in capsys.readouterr().err
    assert main([*base, "--emulate"]) == 2
    assert main(["run", "--policy", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert "policy not found" in capsys.readouterr().err


def test_bench_config_targets_and_start_tip_are_validated():
    cal = {"calibration": {"width_px": 100, "height_px": 80}}
    c = bench_config_from_dict({**cal, "targets_px": {"LSA": [10, 20]}, "start_tip_px": [50, 70]})
    assert c.target_px("LSA") == (10.0, 20.0) and c.start_tip_px == (50.0, 70.0)
    with pytest.raises(ValueError, match="no target for 'BCA'"):
        c.target_px("BCA")
    for bad, match in (
        ({"targets_px": {"RCA": [1, 2]}}, "targets_px keys"),
        ({"targets_px": {"LSA": [10, 90]}}, "targets_px.LSA"),
        ({"start_tip_px": [-1, 5]}, "start_tip_px"),
        ({"targets_px": [1, 2]}, "must be a mapping"),
        ({"start_tip_tolerance_px": 0}, "start_tip_tolerance_px"),
    ):
        with pytest.raises(ValueError, match=match):
            bench_config_from_dict({**cal, **bad})


def test_a_motion_cut_short_by_ctrl_c_is_booked_then_retracted(tmp_path, default_sigint):
    """After Ctrl-C on the bench the cut move is booked from the odometry; retraction goes home."""
    import _thread
    import threading

    from kvd.evaluation import retract
    from kvd.hardware.camera import BenchCameraConfig
    from kvd.hardware.config import BenchConfig
    from kvd.hardware.platform import BenchPlatform
    from kvd.hardware.robot import RobotConfig

    with emulators.RobotEmulator(time_scale=1.0) as emu:
        config = BenchConfig(
            robot=RobotConfig(port=emu.port), camera=BenchCameraConfig(kind="none")
        )
        with BenchPlatform(config) as bench:
            bench.reset()
            start = bench.odometry_mm()
            bench.move(5.0, 0.0)
            threading.Timer(0.2, _thread.interrupt_main).start()  # T_P of 10 mm: ~580 ms
            with pytest.raises(KeyboardInterrupt):
                bench.move(10.0, 0.0)
            # The driver books the part of the cut move that happened, from the odometry.
            assert 6.0 < bench.accumulated_translation_mm < 14.0 and emu.commands("STOP")
            assert bench.accumulated_translation_mm == pytest.approx(emu.position_mm, abs=1e-3)
            assert bench.resync_translation(start) == 0.0  # host and robot agree
            res = retract(bench, 20.0)
            assert res.complete and abs(emu.position_mm) < 1e-2
            assert abs(emu.wire.inserted_mm) < 1e-2


@pytest.mark.parametrize("binned", [False, True])
def test_sim_bench_takes_the_policys_camera_noise(binned):
    import argparse

    from kvd.cli.run import _sim_platform
    from kvd.config import EnvConfig

    args = argparse.Namespace(phantom="arch-I", width_px=612, height_px=512)
    env_cfg = EnvConfig(camera={"binned_noise": binned})
    platform = _sim_platform(args, env_cfg)
    assert platform.camera.config.binning == (4.0 if binned else 1.0)
    assert platform.limits == env_cfg.task.limits
