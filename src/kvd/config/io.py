"""Configs to and from files (YAML, JSON) and command lines with dotted overrides.

The conversion between dataclasses and plain data is draccus's (LeRobot's config library: typed
decoding of nested dataclasses from YAML, errors that name the field's path, ``--a.b.c VALUE``
overrides parsed with each field's own type); it was chosen over tyro and jsonargparse because it
is small, plain-dataclass based and is what the LeRobot configs we model ours on use. Files of an
older schema are upgraded first (:mod:`kvd.config.migrate`).
"""

from __future__ import annotations

import dataclasses
import difflib
import io
import json
import tempfile
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

import draccus
import yaml

from kvd.atomic import write_text
from kvd.config.migrate import upgrade
from kvd.config.train import TrainConfig

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override that does not make a valid config (the message says why)."""


def to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as plain data (lists for tuples), ready for YAML or JSON."""
    return typing.cast(dict[str, Any], draccus.encode(config))


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """A config dataclass of ``cls`` from plain data (a :class:`TrainConfig` of any schema).

    Raises:
        ConfigError: A field that is unknown, of the wrong type or out of range.
    """
    if cls is TrainConfig:
        try:
            data = upgrade(data)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        except (TypeError, AttributeError) as exc:  # a section that is not a mapping
            raise ConfigError(f"a setting of the wrong kind: {exc}") from None
    try:
        return typing.cast(T, draccus.decode(cls, data))
    except Exception as exc:  # draccus wraps __post_init__ errors; show the cause
        raise ConfigError(_reason(exc)) from None


def _reason(exc: BaseException) -> str:
    cause = exc.__cause__ or exc.__context__
    while cause is not None and (cause.__cause__ or cause.__context__) is not None:
        if isinstance(cause, ValueError) and "Couldn't" not in str(cause):
            break
        cause = cause.__cause__ or cause.__context__
    text = str(cause if isinstance(cause, ValueError) else exc)
    return text.strip().splitlines()[-1] if text.strip() else repr(exc)


def read_data(path: str | Path) -> dict[str, Any]:
    """The plain data of a YAML or JSON config file.

    Raises:
        ConfigError: No such file, or not a mapping.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        text = p.read_text(encoding="utf-8")
        data = json.loads(text) if p.suffix == ".json" else yaml.safe_load(text)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        mark = getattr(exc, "problem_mark", None)
        where = "" if mark is None else f" (line {mark.line + 1}, column {mark.column + 1})"
        reason = getattr(exc, "problem", None) or " ".join(str(exc).split())  # one line
        raise ConfigError(f"{p} is not a readable config file: {reason}{where}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p} does not hold a config (a mapping of settings)")
    return data


def load(path: str | Path, cls: type[T] = TrainConfig) -> T:  # type: ignore[assignment]
    """A config from a YAML or JSON file (older schemas are upgraded)."""
    try:
        return from_dict(cls, read_data(path))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def dumps(config: Any) -> str:
    """A config as YAML text, sections in field order."""
    return yaml.safe_dump(to_dict(config), sort_keys=False, default_flow_style=False)


def save(config: Any, path: str | Path) -> Path:
    """Write a config as YAML (``.yaml``) or JSON (``.json``), atomically."""
    p = Path(path)
    text = json.dumps(to_dict(config), indent=2) if p.suffix == ".json" else dumps(config)
    return write_text(p, text)


# ----------------------------------------------------------------------------- overrides


def setting_paths(cls: type, prefix: str = "") -> list[str]:
    """Every dotted path of a (nested) config dataclass: ``env.task.target`` ..."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        path = f"{prefix}{f.name}"
        kind = hints.get(f.name)
        if isinstance(kind, type) and dataclasses.is_dataclass(kind):
            out += setting_paths(kind, f"{path}.")
        else:
            out.append(path)
    return out


def split_overrides(args: Sequence[str]) -> list[tuple[str, str]]:
    """``["--a.b", "1", "--c=x"]`` -> ``[("a.b", "1"), ("c", "x")]``.

    Raises:
        ConfigError: An argument that is not ``--PATH VALUE`` or ``--PATH=VALUE``.
    """
    out: list[tuple[str, str]] = []
    items = list(args)
    i = 0
    while i < len(items):
        arg = items[i]
        if not arg.startswith("--") or len(arg) < 3:
            raise ConfigError(f"expected a setting --PATH VALUE, got {arg!r}")
        if "=" in arg:
            key, value = arg[2:].split("=", 1)
            i += 1
        else:
            if i + 1 >= len(items):
                raise ConfigError(f"setting {arg} has no value")
            key, value = arg[2:], items[i + 1]
            i += 2
        out.append((key, value))
    return out


def check_paths(cls: type, keys: Sequence[str]) -> None:
    """Refuse dotted paths that ``cls`` does not have, suggesting the nearest ones.

    Raises:
        ConfigError: Names each unknown path (with ``did you mean``).
    """
    known = setting_paths(cls)
    prefixes = {p.rsplit(".", i)[0] for p in known for i in range(p.count(".") + 1)}
    bad = [k for k in keys if k not in prefixes]
    if bad:
        lines = []
        for k in bad:
            near = difflib.get_close_matches(k, known, n=3, cutoff=0.6)
            lines.append(
                f"--{k}" + (f" (did you mean {', '.join('--' + n for n in near)}?)" if near else "")
            )
        raise ConfigError(
            "unknown setting " + "; ".join(lines) + " (`kvd train --print-config` lists them)"
        )


def parse(
    cls: type[T],
    base: T | dict[str, Any] | None = None,
    overrides: Sequence[str] = (),
) -> T:
    """``base`` (a config, plain data of any schema, or None for the defaults) with dotted
    overrides ``--section.field VALUE`` applied by draccus (each value parsed with its field's
    type: ``--env.task.target BCA``, ``--sac.net_arch [64,64]``).

    Raises:
        ConfigError: An unknown path, a value of the wrong type, or a config that does not
            validate (the message names the setting).
    """
    pairs = split_overrides(overrides)
    check_paths(cls, [k for k, _ in pairs])
    if base is None:
        data: dict[str, Any] = to_dict(cls())
    elif isinstance(base, dict):
        data = to_dict(from_dict(cls, base))
    else:
        data = to_dict(base)
    if not pairs:
        return from_dict(cls, data)
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=True) as handle:
        yaml.safe_dump(data, handle)
        handle.flush()
        args = [f"--{k}={v}" for k, v in pairs]
        err = io.StringIO()
        try:
            import contextlib

            with contextlib.redirect_stderr(err):
                return typing.cast(T, draccus.parse(cls, config_path=handle.name, args=args))
        except SystemExit:  # argparse's message, without its 60-line usage
            lines = [ln for ln in err.getvalue().splitlines() if "error:" in ln]
            raise ConfigError(
                lines[-1].split("error:", 1)[1].strip() if lines else "bad setting"
            ) from None
        except Exception as exc:  # draccus wraps __post_init__ errors
            raise ConfigError(_reason(exc)) from None
