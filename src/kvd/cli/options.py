"""Options shared by several commands (``--device``)."""

from __future__ import annotations

import argparse
import sys

DEVICE_HELP = (
    "where the networks run: cpu (default), cuda, cuda:N, or auto (the first GPU torch sees, "
    "else the CPU)"
)


def add_device_option(parser: argparse.ArgumentParser, default: str | None = "cpu") -> None:
    """Add ``--device auto|cpu|cuda[:N]``."""
    parser.add_argument("--device", default=default, metavar="auto|cpu|cuda[:N]", help=DEVICE_HELP)


def device_or_exit(args: argparse.Namespace, command: str) -> str | None:
    """The resolved ``--device`` of ``args``, or None after printing the one-line reason
    (``kvd COMMAND: --device 'cuda': ...``) when it is malformed or absent here."""
    from kvd.device import DeviceError, resolve_device

    try:
        return resolve_device(args.device)
    except DeviceError as exc:
        print(f"kvd {command}: --{exc}", file=sys.stderr)
        return None
