"""Model cards for weights trained by kvd: what, from what, on which data, how, and how well."""

from __future__ import annotations

import datetime as _dt
import hashlib
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

from kvd.atomic import write_text


def file_sha256(path: str | Path, length: int = 12) -> str:
    """The first ``length`` hex digits of a file's SHA-256 (to name the exact weights)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:length]


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def command_line() -> str:
    """The command that is running, as typed (``kvd ...`` for the console script)."""
    argv = list(sys.argv)
    if argv and Path(argv[0]).name in ("kvd", "__main__.py", "main.py"):
        argv[0] = "kvd"
    return " ".join(argv)


def write_model_card(
    path: str | Path,
    title: str,
    weights: str | Path,
    sections: Mapping[str, str],
    metrics: Mapping[str, float] | None = None,
) -> Path:
    """Write a markdown model card next to the weights.

    Args:
        path: The ``.md`` to write.
        title: First line (what the weights are).
        weights: The weights file (its SHA-256 prefix goes into the card).
        sections: Heading -> text (e.g. ``Started from``, ``Data``, ``Training``, ``Command``).
        metrics: Held-out figures, written as a table.
    """
    import kvd

    lines = [f"# {Path(weights).name}: {title}", ""]
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    commit = _git_commit()
    lines.append(
        f"Written by kvd {kvd.__version__}{f' (commit {commit})' if commit else ''} on {stamp}; "
        f"weights SHA-256 `{file_sha256(weights)}`."
    )
    lines.append("")
    for head, text in sections.items():
        lines += [f"**{head}.** {text.strip()}", ""]
    if metrics:
        lines += ["| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v:.4g} |" for k, v in metrics.items()]
        lines.append("")
    return write_text(path, "\n".join(lines))
