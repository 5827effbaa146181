"""Write docs/cli.md, the `kvd` command reference, from the argument parser itself.

The page is every command's ``--help`` text as argparse prints it, so it cannot drift from the
code: rerun this script after changing a command (``--check`` fails when the page is stale, for CI).

    PYTHONPATH=src .venv/bin/python scripts/cli_reference.py [--out docs/cli.md] [--check]
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator
from pathlib import Path

# argparse wraps help to the terminal width; fix it so the page is the same on every machine.
WIDTH = 100

HEADER = """# `kvd` command reference

Every command's `--help`, generated from the parser by `scripts/cli_reference.py` (do not edit
by hand: rerun it after changing a command). The README has one line per command; this page
has all their options.
"""


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    """The (name, parser) of each subcommand of ``parser``, in the order they were added."""
    out: list[tuple[str, argparse.ArgumentParser]] = []
    for action in parser._actions:  # argparse keeps subparsers only here
        if isinstance(action, argparse._SubParsersAction):
            seen: set[int] = set()
            for name, sub in action.choices.items():
                if id(sub) not in seen:  # an alias maps to the same parser
                    seen.add(id(sub))
                    out.append((name, sub))
    return out


def walk(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every parser below ``parser`` (itself first), depth first, with its command path."""
    yield path, parser
    for name, sub in _subcommands(parser):
        yield from walk(sub, (*path, name))


def render() -> str:
    """The whole page as markdown."""
    os.environ["COLUMNS"] = str(WIDTH)
    from kvd.cli.main import build_parser

    parser = build_parser()
    parts = [HEADER]
    entries = list(walk(parser))
    parts.append("## Commands\n")
    for path, _ in entries[1:]:
        name = " ".join(("kvd", *path))
        parts.append(f"- [`{name}`](#{'-'.join(('kvd', *path)).replace('+', '')})")
    parts.append("")
    for path, sub in entries:
        name = " ".join(("kvd", *path))
        parts.append(f'<a id="{"-".join(("kvd", *path)).replace("+", "")}"></a>\n')
        parts.append(f"## `{name}`\n")
        parts.append("```text")
        parts.append(sub.format_help().rstrip())
        parts.append("```\n")
    return "\n".join(parts).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs/cli.md")
    ap.add_argument(
        "--check", action="store_true", help="fail if --out is not what would be written"
    )
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        current = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
        if current != text:
            print(f"{args.out} is stale: run scripts/cli_reference.py", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out} ({text.count(chr(10))} lines)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
