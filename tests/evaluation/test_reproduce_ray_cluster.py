"""Two Ray nodes on this one machine (``ray start --head`` and ``ray start --address``, each with
one CPU and its own temp dir): a two-run reproduce spreads over both. Both nodes are stopped at
the end by ending the ``ray start --block`` processes this test started (never ``ray stop``,
which would end every Ray instance on the machine)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from kvd.envs.testing import FakePlatform
from tests.conftest import two_seed_config

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ray_cli() -> str:
    return str(Path(sys.executable).with_name("ray"))


@pytest.fixture
def two_nodes():
    """``(address, [head, node])``: a head and a second node, one CPU each."""
    ray = pytest.importorskip("ray")
    root = Path(tempfile.mkdtemp(prefix="kvdray", dir="/tmp"))  # short: Unix socket paths
    port = _free_port()
    address = f"127.0.0.1:{port}"
    common = ["--num-cpus", "1", "--disable-usage-stats", "--block"]
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                [_ray_cli(), "start", "--head", "--port", str(port), "--include-dashboard=false"]
                + common
                + ["--temp-dir", str(root / "head")],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        time.sleep(8)
        procs.append(
            subprocess.Popen(
                [_ray_cli(), "start", "--address", address, *common]
                + ["--temp-dir", str(root / "node2")],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        ray.init(address=address, log_to_driver=False)
        t_end = time.monotonic() + 60
        while sum(n["Alive"] for n in ray.nodes()) < 2 and time.monotonic() < t_end:
            time.sleep(0.5)
        nodes = [n["NodeID"] for n in ray.nodes() if n["Alive"]]
        ray.shutdown()
        assert len(nodes) == 2, "the second node did not join"
        yield address, nodes
    finally:
        if ray.is_initialized():
            ray.shutdown()
        for p in reversed(procs):  # `ray start --block` ends the node it started on SIGTERM
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        shutil.rmtree(root, ignore_errors=True)


def test_two_runs_spread_over_two_nodes(two_nodes, tmp_path, capsys):
    from kvd.evaluation.reproduce import reproduce

    address, nodes = two_nodes
    cfg = two_seed_config(backend="ray", ray_address=address, cpus_per_run=1.0)
    res = reproduce(cfg, tmp_path, platform_factory=FakePlatform)
    assert not res.failed and len(res.trained) == 2
    ran_on = {key: o.node["node"] for key, o in res.outcomes.items()}
    print(json.dumps({" ".join(map(str, k)): v for k, v in ran_on.items()}, indent=1))
    assert set(ran_on.values()) == set(nodes)  # one run on each node
    table = (tmp_path / "table.md").read_text()
    for key, node in ran_on.items():
        assert f"- LSA kvd seed {key[2]}: {socket.gethostname()} (node {node[:8]})" in table
    assert os.environ.get("RAY_ADDRESS") is None
