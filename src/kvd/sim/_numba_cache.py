"""Drop stale numba caches of the rod kernels when a module they call has changed.

Numba's on-disk cache (``cache=True``) is keyed by each function's own source file, and "cache
invalidation fails to recognize changes in symbols defined in a different file" (numba's
"Notes on Caching", known limitations). The rod kernels call functions of two other files
(``_rod_energy`` from ``_rod_kernels``, the SDF lookups of ``kvd.phantom.sdf`` from both), so
after an edit or a ``git pull`` that touches only a callee, an editable install would keep
running the old callee inlined into cached callers. This guard hashes the three source files
and, when the hash differs from the one recorded beside the caches, deletes those modules'
cache files before any of their functions is called. Hand-written because numba offers no
hook for it (extending its invalidation to dependencies is an open pull request, numba#8396).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

_STAMP = "kvd_rod_sources.sha256"


def _sources() -> list[Path]:
    here = Path(__file__).resolve().parent
    return [
        here.parent / "phantom" / "sdf.py",
        here / "_rod_energy.py",
        here / "_rod_kernels.py",
    ]


def _cache_dirs(source: Path) -> list[Path]:
    """Where numba may keep the caches of ``source``: its ``__pycache__`` and, when set, the
    mirrored folder under ``NUMBA_CACHE_DIR``."""
    dirs = [source.parent / "__pycache__"]
    root = os.environ.get("NUMBA_CACHE_DIR")
    if root:
        dirs.append(Path(root) / source.parent.relative_to(source.parent.anchor))
    return dirs


def check() -> bool:
    """Delete the rod kernels' numba caches if any of their source files changed.

    Returns True when caches were deleted. Errors (a read-only install) are ignored: numba
    then simply compiles without a usable cache.
    """
    sources = _sources()
    digest = hashlib.sha256()
    for src in sources:
        try:
            digest.update(src.read_bytes())
        except OSError:
            return False
    value = digest.hexdigest()
    stamp = sources[-1].parent / "__pycache__" / _STAMP
    try:
        if stamp.read_text().strip() == value:
            return False
    except OSError:
        pass
    dropped = False
    for src in sources:
        for folder in _cache_dirs(src):
            for path in folder.glob(f"{src.stem}.*.nb[ic]"):
                try:
                    path.unlink()
                    dropped = True
                except OSError:
                    pass
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(value + "\n")
    except OSError:
        pass
    return dropped
