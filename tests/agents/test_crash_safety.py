"""Crash-safe training: a kill never leaves a truncated file under a final name, and
``--resume`` skips a damaged checkpoint and takes the previous one."""

from __future__ import annotations

import logging
import os
import pickle
import random
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from kvd.agents.run_folder import RunFolder, checkpoint_damage, trim_partial_last_line
from kvd.agents.train import ResumeError, restore_evaluations, train
from kvd.atomic import stale_temp_files
from kvd.envs.testing import FakePlatform
from tests.helpers import tiny_config


def tiny(**changes):
    """:func:`tiny_config` of the kvd variant, checkpoints every 100 steps, no progress bar."""
    return tiny_config(**{"variant": "kvd", "progress": False, "checkpoint_every": 100, **changes})


def test_resume_skips_a_damaged_checkpoint_and_takes_the_previous_one(tmp_path, caplog):
    train(tiny(total_steps=200), tmp_path, platform_factory=FakePlatform)
    folder = RunFolder(tmp_path)
    ckpts = folder.checkpoint_dir
    good_zip = ckpts / "sac_200_steps.zip"
    # What a run killed while writing in place (before kvd wrote atomically) left behind:
    # the 300-step buffer complete, its model zip cut short under its final name.
    (ckpts / "sac_replay_buffer_300_steps.pkl").write_bytes(
        (ckpts / "sac_replay_buffer_200_steps.pkl").read_bytes()
    )
    (ckpts / "sac_300_steps.zip").write_bytes(good_zip.read_bytes()[: good_zip.stat().st_size // 2])
    assert folder.latest_checkpoint()[0] == 300  # by name alone the damaged one is newest
    found, skipped = folder.resume_checkpoint()
    assert found[0] == 200 and len(skipped) == 1 and "300 steps" in skipped[0]
    with caplog.at_level(logging.WARNING, logger="kvd.agents"):
        res = train(tiny(total_steps=300), tmp_path, resume=True, platform_factory=FakePlatform)
    assert res.resumed_from == 200 and res.num_timesteps == 300
    assert res.skipped_checkpoints and "sac_300_steps.zip: " in res.skipped_checkpoints[0]
    assert "damaged, skipped" in caplog.text


def test_damage_checks_name_what_is_wrong(tmp_path):
    zip_path, pkl = tmp_path / "sac_1_steps.zip", tmp_path / "sac_replay_buffer_1_steps.pkl"
    with zipfile.ZipFile(zip_path, "w") as z:
        z.writestr("data", "{}")
    pkl.write_bytes(pickle.dumps({"buffer": list(range(100))}))
    assert checkpoint_damage(zip_path, pkl) is None
    pkl.write_bytes(pickle.dumps(list(range(100)))[:-7])
    assert "truncated" in checkpoint_damage(zip_path, pkl)
    with zipfile.ZipFile(zip_path, "w") as z:
        z.writestr("other", "x")
    assert "not an SB3 model" in checkpoint_damage(zip_path, pkl)
    zip_path.write_bytes(b"PK\x03\x04 not really")
    assert "not a complete zip" in checkpoint_damage(zip_path, pkl)


def test_resume_refuses_when_every_checkpoint_is_damaged(tmp_path):
    folder = RunFolder(tmp_path)
    folder.checkpoint_dir.mkdir()
    folder.checkpoint_model(100).write_bytes(b"PK")
    folder.checkpoint_buffer(100).write_bytes(b"\x80\x05")
    cfg = tiny(total_steps=200)
    folder.write_config(cfg)
    with pytest.raises(ResumeError, match="no intact checkpoint.*1 damaged"):
        train(cfg, tmp_path, resume=True, platform_factory=FakePlatform)


def test_a_truncated_evaluations_file_is_moved_aside(tmp_path):
    npz = tmp_path / "evaluations.npz"
    np.savez(npz, timesteps=np.arange(3), results=np.zeros((3, 1)))
    npz.write_bytes(npz.read_bytes()[:40])

    class Evaluator:
        n_calls = 0

    with pytest.warns(UserWarning, match="unreadable"):
        assert restore_evaluations(Evaluator(), npz, 100) == 0
    assert not npz.exists() and (tmp_path / "evaluations_before_resume.npz").exists()


def test_a_half_written_monitor_row_is_cut(tmp_path):
    f = tmp_path / "train_0.monitor.csv"
    f.write_text('#{"t_start": 1}\nr,l,t,is_success\n-1.0,20,0.5,False\n-2.0,2')
    assert trim_partial_last_line(f)
    assert f.read_text().endswith("False\n")
    assert not trim_partial_last_line(f)


# --- kvd train killed with SIGKILL in a subprocess ---------------------------------------

STEPS = 400
EVERY = 100
_TRAIN = [
    "train", "--variant", "state", "--steps", str(STEPS), "--sac.learning_starts", "50",
    "--run.checkpoint_every", str(EVERY), "--run.eval_every", "0", "--sac.batch_size", "32",
    "--no-progress",
]  # fmt: skip


def _kvd(*args: str) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", NUMBA_NUM_THREADS="1")
    return subprocess.Popen(
        [sys.executable, "-m", "kvd.cli.main", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)


def _kill_while_writing(proc: subprocess.Popen, ckpts: Path, after_steps: int) -> bool:
    """SIGKILL the run as soon as a checkpoint file newer than ``after_steps`` is being
    written (its temporary file exists); True when the kill landed mid-write."""
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        for tmp in stale_temp_files(ckpts):
            m = re.search(r"_(\d+)_steps", tmp.name)
            if m and int(m.group(1)) > after_steps:
                os.kill(proc.pid, signal.SIGKILL)
                proc.communicate(timeout=30)
                return tmp.exists()  # still there: the rename never happened
        time.sleep(0.0005)
    _kill(proc)
    return False


def _complete_checkpoint(run: Path) -> int | None:
    """Check every file under a final name is complete; the resume point they give."""
    ckpts = run / "checkpoints"
    for z in ckpts.glob("sac_*_steps.zip"):
        with zipfile.ZipFile(z) as archive:  # raises on a truncated zip
            assert archive.testzip() is None, z
    for p in ckpts.glob("sac_replay_buffer_*_steps.pkl"):
        with p.open("rb") as handle:
            pickle.load(handle)  # raises on a truncated pickle
    RunFolder(run).read_config()  # raises on a truncated config.yaml
    ckpt = RunFolder(run).latest_checkpoint()
    return None if ckpt is None else ckpt[0]


def _resume(run: Path) -> tuple[int, int]:
    proc = _kvd("train", "--out", str(run), "--resume", "--no-progress")
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    m = re.search(r"trained (\d+) steps \(resumed from step (\d+)\)", out)
    assert m, out
    return int(m.group(1)), int(m.group(2))


def test_kvd_train_killed_mid_checkpoint_and_at_random_resumes_from_the_last_complete(tmp_path):
    run = tmp_path / "run"
    ckpts = run / "checkpoints"
    # 1. SIGKILL while a checkpoint after the first is being written (retry if a kill lands
    # just after the rename: then it was a kill at a random moment, still a valid check).
    for attempt in range(3):
        if attempt == 0:
            proc, done = _kvd(*_TRAIN, "--out", str(run)), EVERY
        else:
            done = _complete_checkpoint(run) or EVERY
            proc = _kvd("train", "--out", str(run), "--resume", "--no-progress")
        if _kill_while_writing(proc, ckpts, done):
            break
    else:
        pytest.fail("three kills all missed the checkpoint writes")
    assert stale_temp_files(ckpts), "the kill landed mid-write: a temporary file is left"
    expected = _complete_checkpoint(run)
    assert expected is not None and expected < STEPS

    # 2. Resume, and SIGKILL that run at a random moment once it trains.
    rng = random.Random()
    delay_s = rng.uniform(0.0, 3.0)
    proc = _kvd("train", "--out", str(run), "--resume", "--no-progress")
    monitor = run / "monitor" / "train_0.monitor.csv"
    size0 = monitor.stat().st_size
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline and monitor.stat().st_size <= size0:
        time.sleep(0.01)  # until it has finished an episode after the resume
    time.sleep(delay_s)
    _kill(proc)
    expected = _complete_checkpoint(run)
    assert expected is not None, f"random kill after {delay_s:.2f} s"

    # 3. The last resume continues from the newest complete checkpoint and ends the run.
    total, resumed_from = _resume(run)
    assert (total, resumed_from) == (STEPS, expected), f"random kill after {delay_s:.2f} s"
    assert stale_temp_files(ckpts) == []  # the resume cleared what the kills left
    assert _complete_checkpoint(run) == STEPS
    with zipfile.ZipFile(run / "final_model.zip") as archive:
        assert archive.testzip() is None
