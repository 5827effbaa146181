"""Crash-safe file writes (a temporary name in the same folder, fsync, then ``os.replace``), and
the integrity check of the zip archives torch and SB3 write.

A file under its final name is always complete: a process killed while writing (SIGKILL, power
loss, a full disk) leaves at most a hidden temporary file ``.<name>.<random>.tmp`` beside it,
which no glob for the final names matches (``sac_*_steps.zip`` does not match a name starting
with a dot) and :func:`remove_stale_temp_files` clears.

Hand-written because the standard library has no atomic write and the PyPI package
``atomicwrites`` is archived (unmaintained since 2022); what it takes is ~40 lines of
``tempfile.mkstemp`` + ``os.replace``, the recipe those libraries use.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

TEMP_SUFFIX = ".tmp"


def _umask() -> int:
    # os.umask can only be read by setting it; done once, at import.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def temp_name_prefix(path: str | Path) -> str:
    """The prefix of the temporary files :func:`atomic_write` makes for ``path``."""
    return f".{Path(path).name}."


@contextlib.contextmanager
def atomic_write(
    path: str | Path, mode: str = "wb", *, encoding: str | None = None, fsync: bool = True
) -> Iterator[Any]:
    """Open a temporary file beside ``path``; on a clean exit it replaces ``path`` atomically.

    On an exception the temporary file is removed and ``path`` is left as it was. The parent
    folder is created. The file gets the mode a plain ``open`` would give it (umask).

    Args:
        path: The final file name.
        mode: ``"wb"`` (binary, e.g. for ``torch.save`` or SB3's ``model.save``) or ``"w"``.
        encoding: Text encoding for ``"w"`` (default UTF-8).
        fsync: Flush the data (and the rename) to disk; without it a power loss can still
            leave an empty file under the final name, a kill cannot.

    Yields:
        The open temporary file.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write: mode must be 'wb' or 'w', got {mode!r}")
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=final.parent, prefix=temp_name_prefix(final), suffix=TEMP_SUFFIX)
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, _FILE_MODE)  # mkstemp makes 0600; a final file gets the umask's mode
        text = "b" not in mode
        with os.fdopen(fd, mode, encoding=(encoding or "utf-8") if text else None) as handle:
            yield handle
            handle.flush()
            if fsync:
                os.fsync(handle.fileno())
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if fsync:
        _fsync_folder(final.parent)


def _fsync_folder(folder: Path) -> None:
    # The rename is durable only once the folder entry is on disk (POSIX; a no-op elsewhere).
    if os.name != "posix":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on folders; the data itself is synced
    finally:
        os.close(fd)


def commit_temp_file(temp: str | Path, path: str | Path) -> Path:
    """Sync a finished temporary file and rename it over ``path`` (for files a library writes
    by name, such as SB3's evaluations); returns ``path``."""
    with open(temp, "rb+") as handle:
        os.fsync(handle.fileno())
    os.replace(temp, path)
    _fsync_folder(Path(path).parent)
    return Path(path)


def write_bytes(path: str | Path, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "wb", fsync=fsync) as handle:
        handle.write(data)
    return Path(path)


def write_text(path: str | Path, text: str, *, encoding: str = "utf-8", fsync: bool = True) -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "w", encoding=encoding, fsync=fsync) as handle:
        handle.write(text)
    return Path(path)


def write_json(path: str | Path, data: Any, *, indent: int | None = 1, fsync: bool = True) -> Path:
    """``json.dumps(data)`` written to ``path`` atomically; returns the path."""
    return write_text(path, json.dumps(data, indent=indent), fsync=fsync)


def torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save(obj, path)``, atomically (checkpoints, exported policies, weights)."""
    import torch

    with atomic_write(path, "wb") as handle:
        torch.save(obj, handle)
    return Path(path)


def stale_temp_files(folder: str | Path) -> list[Path]:
    """Temporary files an interrupted :func:`atomic_write` left in ``folder`` (not recursive)."""
    root = Path(folder)
    if not root.is_dir():
        return []
    return sorted(
        p
        for p in root.iterdir()
        if p.name.startswith(".")
        and (p.name.endswith(TEMP_SUFFIX) or f"{TEMP_SUFFIX}." in p.name)
        and p.is_file()
    )


def remove_stale_temp_files(folder: str | Path) -> list[Path]:
    """Delete what :func:`stale_temp_files` finds; returns the files removed.

    Only call this when no other process writes into ``folder``.
    """
    removed = []
    for p in stale_temp_files(folder):
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
    return removed


def check_zip(path: str | Path, what: str = "file") -> None:
    """Check every member of a zip archive against its CRC-32 (``ZipFile.testzip``).

    ``torch.save`` files (``.pt``) and SB3 models (``.zip``) are zip archives, but
    ``torch.load`` does not check the CRCs: measured on a shipped policy, 194 of 200 random
    one-bit flips loaded silently with changed weights. A policy that drives a robot must
    not; this check catches every one-bit error.

    Raises:
        ValueError: Not a complete zip, or a member fails its CRC (names the file).
    """
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as exc:
        raise ValueError(f"{path} is not a complete {what} (truncated or damaged): {exc}") from exc
    if bad is not None:
        raise ValueError(f"{path} is a damaged {what}: its member {bad!r} fails its CRC-32 check")
