"""The `kvd` command line: thin commands that wire the parts together.

Each command group lives in its own module under ``kvd.cli`` and exposes
``register(subparsers)``; heavy imports happen inside the command functions so that
``kvd --help`` stays fast and optional dependencies are only needed by the commands that use them.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
from collections.abc import Sequence

# (module, group name or None for top-level commands). A module that fails to import
# (missing optional dependency) is reported only when its command is used.
_COMMAND_MODULES: list[tuple[str, str | None, str]] = [
    ("kvd.cli.sim", "sim", "simulated bench: demo, phantoms"),
    ("kvd.cli.phantoms", "phantoms", "phantom pools: build, info"),
    ("kvd.cli.perception_seg", "perception", "vessel segmentation and tip detection"),
    ("kvd.cli.perception_tip", "perception", "vessel segmentation and tip detection"),
    ("kvd.cli.perception_labels", "perception", "vessel segmentation and tip detection"),
    ("kvd.cli.knowledge", None, ""),
    ("kvd.cli.bench", "bench", "real bench: robot, camera, console, emulators"),
    ("kvd.cli.train", None, ""),
    ("kvd.cli.run", None, ""),
    ("kvd.cli.evaluate", None, ""),
    ("kvd.cli.demo", None, ""),
    ("kvd.cli.console", None, ""),
]


def _set_threads() -> None:
    # Two OpenMP threads with the default (active) wait policy can be 20x slower than one
    # when the other core is busy (measured here); be passive unless the user chose.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with every command group that imports."""
    parser = argparse.ArgumentParser(
        prog="kvd",
        description="kvd: knowledge-driven visual guidance for robotic guidewire navigation.",
    )
    from kvd import __version__

    parser.add_argument("--version", action="version", version=f"kvd {__version__}")
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="load pickled weight files (YOLOv8 .pt) from anywhere: unpickling runs whatever "
        "code a file holds, so kvd otherwise loads only the shipped weights and those this "
        "machine's kvd trained",
    )
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for module_name, group, help_text in _COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("kvd.cli"):
                continue  # command module not written yet
            raise
        if group is None:
            module.register(top)
            continue
        if group not in groups:
            group_parser = top.add_parser(group, help=help_text)
            groups[group] = group_parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
            group_parser.set_defaults(_group_parser=group_parser)
        module.register(groups[group])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``kvd`` console script."""
    _set_threads()
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        if not getattr(args, "accepts_settings", False):
            parser.parse_args(argv)  # argparse's own error for the unknown arguments
        args.settings = extra  # `kvd train --section.field VALUE`
    if getattr(args, "trust_pickle", False):
        os.environ["KVD_TRUST_PICKLE"] = "1"  # kvd.perception.trust; subprocesses inherit it
    func = getattr(args, "func", None)
    if func is None:
        group_parser = getattr(args, "_group_parser", None)
        (group_parser or parser).print_help()
        return 2
    # `kill` (a scheduler's SIGTERM) stops a command the way Ctrl-C does: its checkpoints are
    # written and its worker processes are stopped with it, not left running.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        result = func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return int(result or 0)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    raise SystemExit(main())
