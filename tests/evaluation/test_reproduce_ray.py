"""The Ray backend on a local Ray instance: same layout and table as the local backend, a worker
killed mid-run retried from its checkpoint, the write check, and the install line without Ray."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from kvd.cli.main import main
from kvd.envs.testing import FakePlatform
from tests.conftest import two_seed_config


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance (2 CPUs) for the module."""
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _layout(out: Path) -> set[str]:
    """Relative paths under a reproduce folder, TensorBoard event files and the Ray worker log
    left out (their names carry host and time)."""
    names = set()
    for p in out.rglob("*"):
        rel = p.relative_to(out)
        if p.is_file() and "tb" not in rel.parts and p.name != "worker.log":
            names.add(str(rel))
    return names


def _kill_after_checkpoint(run_dir: Path, seen: dict, timeout_s: float = 120.0) -> None:
    """SIGKILL the worker training ``run_dir`` once its 80-step checkpoint is written and
    training went on past it, as a lost node would; record what was on disk then."""
    ckpt = run_dir / "checkpoints"
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            prog = json.loads((run_dir / "progress.json").read_text())
        except (OSError, ValueError):
            prog = {}
        if prog.get("phase") == "training" and prog.get("steps", 0) >= 90:
            seen["checkpoints"] = {
                p.name: p.stat().st_mtime_ns for p in ckpt.glob("sac_*_steps.zip")
            }
            seen["pid"] = prog["pid"]
            os.kill(prog["pid"], signal.SIGKILL)
            return
        time.sleep(0.02)


def test_ray_backend_matches_local_and_resumes_a_killed_run(ray_local, two_seed_local, tmp_path):
    local_out, _ = two_seed_local
    out = tmp_path / "ray"
    victim = out / "LSA" / "kvd" / "seed_1"
    seen: dict = {}
    killer = threading.Thread(target=_kill_after_checkpoint, args=(victim, seen), daemon=True)
    killer.start()
    from kvd.evaluation.reproduce import reproduce

    # Progress written every 0.1 s: the killer sees the run between its checkpoint and its end
    # even on a fast machine.
    cfg = two_seed_config(backend="ray", cpus_per_run=1.0, max_retries=2, poll_s=0.2)
    res = reproduce(cfg, out, platform_factory=FakePlatform)
    killer.join(timeout=1)
    assert seen.get("pid"), "the run finished before it could be killed"
    assert not res.failed and sorted(res.trained) == [("LSA", "kvd", 0), ("LSA", "kvd", 1)]

    # Retried by Ray, the killed run continued from its newest checkpoint: the checkpoints
    # before the kill are the same files, and its step count goes on to the end.
    o = res.outcomes[("LSA", "kvd", 1)]
    last = max(int(n.split("_")[1]) for n in seen["checkpoints"])
    assert o.attempt == 2 and o.resumed_from == last >= 80
    after = {p.name: p.stat().st_mtime_ns for p in (victim / "checkpoints").glob("sac_*.zip")}
    assert all(after[n] == t for n, t in seen["checkpoints"].items())
    assert "sac_240_steps.zip" in after
    starts = [json.loads(x) for x in (victim / "attempts.jsonl").read_text().splitlines()]
    assert [s["state"] for s in starts] == ["fresh", "resume"] and starts[1]["steps"] == last
    assert starts[0]["pid"] == seen["pid"] != starts[1]["pid"] and starts[1]["node"]
    assert res.outcomes[("LSA", "kvd", 0)].attempt == 1

    # The same layout as the local backend, and the same table for the run left alone.
    assert _layout(out) == _layout(local_out)
    table, local_table = (out / "table.md").read_text(), (local_out / "table.md").read_text()

    def section(text: str, name: str) -> list[str]:
        """A seed's table rows without the last column (procedure time counts wall time)."""
        part = text.split(name, 1)[1].split("###", 1)[0].split("## Runs", 1)[0]
        return [ln.rsplit("|", 2)[0] for ln in part.splitlines() if ln.startswith("|")]

    assert section(table, "### Seed 0") == section(local_table, "### Seed 0")
    assert table.split("\n\n")[:2] == local_table.split("\n\n")[:2]  # title, seeds line
    assert f"resumed from step {last}" in table and "2 starts" in table


def test_ray_write_check_names_a_folder_the_workers_do_not_see(ray_local, tmp_path, monkeypatch):
    from kvd.evaluation.reproduce import backends

    be = backends.RayBackend(cpus_per_run=1.0)
    be.start(tmp_path)  # the shared case passes (and leaves nothing behind)
    assert be.slots == 2 and list(tmp_path.iterdir()) == []
    # The driver writes its file where the workers do not look: as on two machines whose
    # --out are different folders.
    monkeypatch.setattr(backends, "WRITE_CHECK_DIR", ".kvd_write_check_elsewhere")
    with pytest.raises(backends.BackendError, match="does not see the files this machine writes"):
        be.check_writable(tmp_path, be.usable_nodes())
    with pytest.raises(backends.BackendError, match="no node of the Ray cluster has 3 CPU"):
        backends.RayBackend(cpus_per_run=3.0).start(tmp_path)


def test_backend_ray_without_ray_prints_the_install_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    code = main(["reproduce", "--backend", "ray", "--out", str(tmp_path), "--estimate-only"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err
    assert err == (
        'kvd reproduce: --backend ray needs Ray, which is not installed: pip install -e ".[ray]"'
        '  (or: pip install "ray>=2.9")'
    )
