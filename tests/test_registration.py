"""`import kvd` registers the gymnasium ids, without importing torch or the env code."""

from __future__ import annotations

import os
import subprocess
import sys


def _run(code: str) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_import_kvd_registers_the_ids_cheaply():
    out = _run(
        "import sys, gymnasium as gym, kvd\n"
        "from kvd.registration import ENV_IDS\n"
        "print(all(i in gym.registry for i in ENV_IDS))\n"
        "print(sorted(m for m in ('torch', 'kvd.envs.nav_env', 'numba') if m in sys.modules))\n"
    )
    assert out.split("\n")[:2] == ["True", "[]"]


def test_gym_make_after_import_kvd():
    out = _run(
        "import gymnasium as gym, kvd\n"
        "env = gym.make('kvd/GuidewireNavState-v1', camera={'render_width_px': 306,"
        " 'render_height_px': 256})\n"
        "obs, info = env.reset(seed=0)\n"
        "print(sorted(obs), info['target'])\n"
    )
    assert out.strip() == "['image', 'state'] LSA"


def test_the_v0_ids_are_gone_and_each_v1_id_is_a_variant():
    out = _run(
        "import gymnasium as gym, kvd\n"
        "from kvd.registration import ENV_IDS\n"
        "print(any(i.endswith('-v0') for i in gym.registry if i.startswith('kvd/')))\n"
        "env = gym.make('kvd/GuidewireNavStateOnly-v1', camera={'render_width_px': 306,"
        " 'render_height_px': 256})\n"
        "print(env.observation_space.shape, env.unwrapped.variant.name)\n"
    )
    assert out.split("\n")[:2] == ["False", "(15,) state"]
