"""`kill` stops a command the way Ctrl-C does: no worker process is left running."""

import os
import signal
import subprocess
import sys
import time

import pytest

psutil = pytest.importorskip("psutil")
pytest.importorskip("stable_baselines3")


def test_sigterm_stops_a_dagger_run_and_its_label_workers(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "kvd.cli.main",
        "train",
        "--config",
        "configs/experiments/dagger-state-any.yaml",
        "--out",
        str(tmp_path / "run"),
        "--phantoms",
        "random:0-3",
        "--dagger.episodes",
        "8",
        "--dagger.workers",
        "2",
        "--no-progress",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    parent = psutil.Process(proc.pid)
    try:
        deadline = time.monotonic() + 240
        workers = []
        while time.monotonic() < deadline and proc.poll() is None:
            workers = [
                c for c in parent.children(recursive=True) if "spawn_main" in " ".join(c.cmdline())
            ]
            if len(workers) >= 2:
                break
            time.sleep(0.5)
        assert len(workers) >= 2, proc.communicate(timeout=5)
        time.sleep(2.0)  # the workers are labelling
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130 and "interrupted" in err
        gone, alive = psutil.wait_procs(workers, timeout=30)
        assert not alive, f"workers left running: {[p.pid for p in alive]}"
    finally:
        if proc.poll() is None:
            proc.kill()
