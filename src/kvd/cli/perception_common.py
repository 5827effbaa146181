"""What the ``kvd perception`` training and evaluation commands (``train-seg`` / ``eval-seg``,
``train-tip`` / ``eval-tip``) share: the options of a run on labelled frames, reading those
frames' labels, the fine-tuning flow (settings, held-out split, run, report), and printing and
writing figures. One home, so the two detectors' commands agree on options and messages.

Import-light: no torch or ultralytics (the commands import their models when they run).
"""

from __future__ import annotations

import argparse
import functools
import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from kvd.cli.perception_labels import load_checked

#: Label kind -> (option holding the labels, its format option, what they are).
LABEL_OPTIONS = {
    "mask": ("masks", "mask_format", "the vessel labels"),
    "tip": ("labels", "label_format", "the tip labels"),
}


def with_device(
    command: str,
) -> Callable[[Callable[..., int]], Callable[[argparse.Namespace], int]]:
    """Decorate ``func(args, device)``: the command's ``--device``, resolved, is passed on; a
    malformed or absent device ends the command with exit status 2 and one line on stderr
    (``kvd perception COMMAND: --device ...``), before anything is written."""

    def decorate(func: Callable[..., int]) -> Callable[[argparse.Namespace], int]:
        @functools.wraps(func)
        def run(args: argparse.Namespace) -> int:
            from kvd.cli.options import device_or_exit

            device = device_or_exit(args, f"perception {command}")
            if device is None:
                return 2
            return func(args, device)

        return run

    return decorate


def add_train_parser(
    subparsers: argparse._SubParsersAction, name: str, out: Path, help: str, description: str
) -> argparse.ArgumentParser:
    """The parser of a training command, with its ``--out`` folder (default ``out``)."""
    p = subparsers.add_parser(name, help=help, description=description)
    p.add_argument("--out", type=Path, default=out, help="output folder")
    return p


def add_labelled_run_args(p: argparse.ArgumentParser, mix_help: str) -> None:
    """``--from``, ``--val-fraction`` and ``--mix-sim`` (``mix_help``: what the share is of)."""
    p.add_argument(
        "--from",
        dest="init",
        default="shipped",
        help="labelled frames: start from 'shipped' weights, 'scratch', or a weights file",
    )
    p.add_argument("--val-fraction", type=float, default=0.2, help="labelled frames held out")
    p.add_argument("--mix-sim", type=float, default=0.0, help=f"labelled: {mix_help}")


def add_skip_invalid(p: argparse.ArgumentParser) -> None:
    """``--skip-invalid``."""
    p.add_argument("--skip-invalid", action="store_true", help="use only the valid label files")


def labelled_fields(args: argparse.Namespace, epochs: int) -> dict[str, Any]:
    """The fine-tuning config fields both detectors take from the command line (``epochs``:
    the default when ``--epochs`` is not given)."""
    return {
        "init": args.init,
        "epochs": args.epochs or epochs,
        "val_fraction": args.val_fraction,
        "mix_sim": args.mix_sim,
        "seed": args.seed,
    }


def load_labels(kind: str, args: argparse.Namespace, images: Path) -> Any:
    """The checked labels (``kind`` "mask" or "tip") of the frames in ``images``, from the
    command's label options; stops (``SystemExit``) when they are not given or have errors."""
    option, fmt, what = LABEL_OPTIONS[kind]
    source = getattr(args, option)
    if source is None:
        raise SystemExit(f"kvd perception: --images DIR needs --{option} ({what})")
    return load_checked(kind, images, source, getattr(args, fmt), args.skip_invalid)


def or_exit(
    command: str,
    make: Callable[[], Any],
    errors: tuple[type[BaseException], ...] = (ValueError,),
) -> Any:
    """``make()``, or a one-line ``kvd perception COMMAND: ...`` exit on one of ``errors``."""
    try:
        return make()
    except errors as exc:
        raise SystemExit(f"kvd perception {command}: {exc}") from exc


def run_labelled(
    command: str,
    config: Any,
    items: Sequence[Any],
    finetune: Callable[[list, list], dict],
    errors: tuple[type[BaseException], ...] = (ValueError,),
) -> dict:
    """Split ``items`` into training and held-out frames (``config.val_fraction``,
    ``config.seed``), say how many, and run ``finetune(train, val)``; returns its summary."""
    from kvd.perception.labels import split_indices

    train_idx, val_idx = split_indices(len(items), config.val_fraction, config.seed)
    print(f"{len(train_idx)} frames for training, {len(val_idx)} held out")
    train, val = [items[i] for i in train_idx], [items[i] for i in val_idx]
    return or_exit(command, lambda: finetune(train, val), errors)


def print_figures(
    figures: Mapping[str, Any], keys: Iterable[str] | None = None, fmt: str = ".4f"
) -> None:
    """Print ``key: value`` for ``keys`` present in ``figures`` (all of them when None)."""
    for key in figures if keys is None else keys:
        if key in figures:
            print(f"{key}: {figures[key]:{fmt}}")


def write_figures(path: Path | None, figures: Mapping[str, Any]) -> None:
    """Write ``figures`` as JSON to ``path`` (atomically) and say so; nothing when None."""
    if path is None:
        return
    from kvd.atomic import write_text

    write_text(path, json.dumps(dict(figures), indent=2) + "\n")
    print(f"wrote {path}")


def print_written(summary: Mapping[str, Any], second: Path | str, out: Path) -> None:
    """The last line of a training run: its weights, ``second`` (the model card or the
    checkpoint) and ``out/eval.json``."""
    print(f"wrote {summary['weights']}, {second} and {out / 'eval.json'}")
