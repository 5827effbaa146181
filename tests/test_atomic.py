"""kvd.atomic: a file under its final name is always complete."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest

from kvd.atomic import (
    atomic_write,
    remove_stale_temp_files,
    stale_temp_files,
    write_bytes,
    write_json,
    write_text,
)


def test_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "a.json"
    write_json(path, {"x": 1})
    write_text(path, '{"x": 2}')
    assert path.read_text() == '{"x": 2}'
    assert os.listdir(path.parent) == ["a.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600


def test_an_error_while_writing_keeps_the_old_file(tmp_path):
    path = write_bytes(tmp_path / "ckpt.zip", b"complete")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_write(path) as handle:
            handle.write(b"half of a new")
            raise RuntimeError("disk full")
    assert path.read_bytes() == b"complete"
    assert stale_temp_files(tmp_path) == []


def test_a_killed_write_leaves_only_a_hidden_temporary(tmp_path):
    path = tmp_path / "sac_100_steps.zip"
    # A process that dies in the middle of the write (os._exit runs no cleanup, like SIGKILL).
    code = (
        "import os, sys; from kvd.atomic import atomic_write\n"
        "cm = atomic_write(sys.argv[1]); h = cm.__enter__(); h.write(b'trunc'); h.flush()\n"
        "os._exit(9)"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(path)], env=os.environ.copy())
    assert proc.returncode == 9
    assert not path.exists()
    assert list(tmp_path.glob("sac_*_steps.zip")) == []  # the final-name glob misses it
    (stale,) = stale_temp_files(tmp_path)
    assert stale.name.startswith(".sac_100_steps.zip.") and stale.read_bytes() == b"trunc"
    assert remove_stale_temp_files(tmp_path) == [stale] and not stale.exists()


def test_mode_is_checked():
    with pytest.raises(ValueError, match="mode"):
        with atomic_write("x", "a"):
            pass
