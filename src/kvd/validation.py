"""One validator for settings dataclasses: each field states its allowed values where it is defined.

A field declared with :func:`spec` carries its check in ``dataclasses.field`` metadata;
:func:`validate` (called from ``__post_init__``) applies every check of an instance, turns JSON
lists into tuples, and raises one ``ValueError`` naming the class, the field, the allowed values
and the value given. So a config class lists its rules once, beside its defaults, instead of a
hand-written loop per class.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection
from dataclasses import MISSING, dataclass
from typing import Any

__all__ = ["Check", "spec", "validate"]


@dataclass(frozen=True)
class Check:
    """What one field may hold.

    Attributes:
        ge: Lower bound (inclusive), for numbers (and each entry of a tuple).
        gt: Lower bound (exclusive).
        le: Upper bound (inclusive).
        lt: Upper bound (exclusive).
        choices: The allowed values.
        integer: Must be an int (a bool is not).
        optional: None is allowed too.
        length: For tuples: the number of entries (None: any).
        ordered: For pairs: low <= high.
        finite: Numbers must be finite (default; ``False`` allows +-inf, never NaN).
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: Collection[Any] | None = None
    integer: bool = False
    optional: bool = False
    length: int | None = None
    ordered: bool = False
    finite: bool = True

    def describe(self) -> str:
        """The rule in words: ``an int in [1, 100]``, ``one of ('a', 'b')``."""
        if self.choices is not None:
            text = f"one of {tuple(self.choices)}"
        else:
            kind = "an int" if self.integer else "a number"
            if self.length is not None:
                kind = f"{self.length} numbers" + (" (low, high)" if self.ordered else "")
            lo = "" if self.ge is None and self.gt is None else _bound(self.ge, self.gt, "[", "(")
            hi = "" if self.le is None and self.lt is None else _bound(self.le, self.lt, "]", ")")
            if lo and hi:
                text = f"{kind} in {lo[0]}{lo[1:]}, {hi[1:]}{hi[0]}"
            elif lo:
                text = f"{kind} {'>=' if self.ge is not None else '>'} {lo[1:]}"
            elif hi:
                text = f"{kind} {'<=' if self.le is not None else '<'} {hi[1:]}"
            else:
                text = kind
        return f"None or {text}" if self.optional else text

    def apply(self, owner: str, name: str, value: Any) -> Any:
        """The value, checked (a list becomes a tuple).

        Raises:
            ValueError: ``owner.name must be <rule>, got <value>``.
        """
        if value is None and self.optional:
            return None
        if self.choices is not None:
            if value not in self.choices:
                raise ValueError(f"{owner}.{name} must be {self.describe()}, got {value!r}")
            return value
        if self.length is not None or isinstance(value, list | tuple):
            if not isinstance(value, list | tuple) or (
                self.length is not None and len(value) != self.length
            ):
                raise ValueError(f"{owner}.{name} must be {self.describe()}, got {value!r}")
            items = tuple(self._number(owner, name, v, value) for v in value)
            if self.ordered and any(a > b for a, b in zip(items, items[1:], strict=False)):
                raise ValueError(f"{owner}.{name} must be {self.describe()}, got {value!r}")
            return items
        return self._number(owner, name, value, value)

    def _number(self, owner: str, name: str, v: Any, shown: Any) -> Any:
        ok = isinstance(v, int | float) and not isinstance(v, bool)
        if ok and self.integer:
            ok = isinstance(v, int)
        if ok:
            f = float(v)
            ok = not math.isnan(f) and (math.isfinite(f) or not self.finite)
            ok = ok and (self.ge is None or f >= self.ge) and (self.gt is None or f > self.gt)
            ok = ok and (self.le is None or f <= self.le) and (self.lt is None or f < self.lt)
        if not ok:
            raise ValueError(f"{owner}.{name} must be {self.describe()}, got {shown!r}")
        return v if self.integer else float(v)  # YAML's 20 for a float field is 20.0


def _bound(closed: float | None, open_: float | None, c: str, o: str) -> str:
    return f"{c}{closed:g}" if closed is not None else f"{o}{open_:g}"


def spec(
    default: Any = MISSING,
    *,
    default_factory: Any = MISSING,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: Collection[Any] | None = None,
    integer: bool = False,
    optional: bool = False,
    length: int | None = None,
    ordered: bool = False,
    finite: bool = True,
) -> Any:
    """A dataclass field with its check (see :class:`Check`); :func:`validate` applies it."""
    check = Check(ge, gt, le, lt, choices, integer, optional, length, ordered, finite)
    if default_factory is not MISSING:
        return dataclasses.field(default_factory=default_factory, metadata={"check": check})
    return dataclasses.field(default=default, metadata={"check": check})


def validate(obj: Any) -> None:
    """Apply the :func:`spec` checks of every field of the dataclass ``obj`` (frozen or not).

    Raises:
        ValueError: The first field that breaks its rule, named with its class.
    """
    owner = type(obj).__name__
    for f in dataclasses.fields(obj):
        check = f.metadata.get("check")
        if check is None:
            continue
        value = getattr(obj, f.name)
        checked = check.apply(owner, f.name, value)
        if checked is not value and (type(checked) is not type(value) or checked != value):
            object.__setattr__(obj, f.name, checked)
