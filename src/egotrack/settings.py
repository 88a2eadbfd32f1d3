"""Validated, immutable parameter sets: one style for every configuration in egotrack.

A settings class is a frozen dataclass deriving from :class:`Settings` whose fields are made
with :func:`setting`, each with a check. Every value is checked when an object is built — and
therefore also on every ``dataclasses.replace`` and :meth:`Settings.replace` — and a bad one
raises :class:`~egotrack.errors.ConfigError` naming the field (a dotted path inside nested
sections), the value and what is allowed. :meth:`Settings.from_dict` reads a mapping (as read
from TOML) and refuses unknown fields, so that a typo never falls back to a default;
:meth:`Settings.to_toml` prints the settings with each field's documentation.

The checks (:func:`positive`, :func:`pair`, :func:`choice`, :func:`names`, :func:`integer`,
:func:`boolean`, :func:`optional`, :func:`either`) return the normalised value (floats, tuples)
or raise ``ValueError`` with what was expected; :class:`Settings` adds the field's name.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar, TypeVar

from .errors import ConfigError

Check = Callable[[Any], Any]
S = TypeVar("S", bound="Settings")


def setting(default: Any, doc: str, check: Check | None = None) -> Any:
    """A settings field: its default, one line of documentation and the check of its values.

    A default that is itself a :class:`Settings` class makes a nested section (built from its own
    defaults)."""
    meta = {"doc": doc, "check": check}
    if isinstance(default, type) and issubclass(default, Settings):
        return dataclasses.field(default_factory=default, metadata=meta | {"section": default})
    return dataclasses.field(default=default, metadata=meta)


class Settings:
    """Base of every settings dataclass (declare subclasses ``@dataclass(frozen=True)``).

    Subclasses may override :meth:`validate` for checks across fields; it runs after the
    field checks, on every construction."""

    #: One line shown above the section in :meth:`to_toml`.
    title: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            section = f.metadata.get("section")
            if section is not None:
                if isinstance(value, Mapping):
                    value = section.from_dict(value, prefix=f.name)
                elif not isinstance(value, section):
                    raise ConfigError(f"{f.name}: expected a [{f.name}] table, got {value!r}")
            else:
                check = f.metadata.get("check")
                if check is not None:
                    try:
                        value = check(value)
                    except ConfigError:
                        raise
                    except (TypeError, ValueError) as exc:
                        msg = str(exc)  # "[i]: ..." for an entry of a list
                        raise ConfigError(f"{f.name}{msg}" if msg.startswith("[") else f"{f.name}: {msg}") from None
            object.__setattr__(self, f.name, value)
        try:
            self.validate()
        except ConfigError:
            raise
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    def validate(self) -> None:
        """Checks across fields; raise ``ValueError`` (or ConfigError) with the field's name."""

    def replace(self: S, **changes: Any) -> S:
        """A copy with *changes*, validated like a new object."""
        return dataclasses.replace(self, **changes)

    # -- mappings and TOML ------------------------------------------------------------------

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls: type[S], data: Mapping[str, Any], prefix: str = "") -> S:
        """Build from a mapping (a TOML document or table); unknown fields are errors."""
        where = f"[{prefix}]" if prefix else "top level"
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where}: expected a table, got {data!r}")
        known = cls.field_names()
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        try:
            return cls(**dict(data))
        except ConfigError as exc:
            raise ConfigError(f"{prefix}.{exc}" if prefix and not str(exc).startswith("[") else str(exc)) from None
        except TypeError as exc:  # a section given as something other than a table
            raise ConfigError(f"{where}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain Python values (tuples as tuples), nested sections as dicts."""
        return dataclasses.asdict(self)

    def to_toml(self, header: Sequence[str] = ()) -> str:
        """TOML text of these settings, each field with its documentation as a comment;
        :meth:`from_dict` of its parse gives back an equal object."""
        lines = [f"# {h}" if h else "#" for h in header]
        sections = []
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Settings):
                sections.append((f.name, value))
            else:
                lines.append(_toml_line(f.name, value, f.metadata.get("doc", "")))
        for name, sec in sections:
            lines += ["", f"[{name}]"] + ([f"# {sec.title}"] if sec.title else [])
            for f in dataclasses.fields(sec):
                lines.append(_toml_line(f.name, getattr(sec, f.name), f.metadata.get("doc", "")))
        return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def _toml_line(name: str, value: Any, doc: str) -> str:
    if value is None:
        return f"# {name} =                    # {doc} (unset)"
    text = f"{name} = {_toml_value(value)}"
    return f"{text:<34} # {doc}" if doc else text


# -- checks ------------------------------------------------------------------------------------

def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"expected a number, got {v!r}")
    return float(v)


def positive(*, allow_zero: bool = False, below: float | None = None) -> Check:
    """A finite number > 0 (>= 0 with ``allow_zero``), optionally < ``below``."""
    def check(v: Any) -> float:
        x = _number(v) if not isinstance(v, bool) and isinstance(v, int | float) else None
        bound = ">= 0" if allow_zero else "> 0"
        if below is not None:
            bound += f" and < {below:g}"
        if x is None or not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero) \
                or (below is not None and x >= below):
            raise ValueError(f"expected a finite number {bound}, got {v!r}")
        return x
    return check


def pair(*, ordered: bool = False, allow_zero: bool = False, below: float | None = None) -> Check:
    """Two numbers (a list or tuple), each as :func:`positive`; ``ordered``: low <= high."""
    each = positive(allow_zero=allow_zero, below=below)

    def check(v: Any) -> tuple[float, float]:
        if not isinstance(v, list | tuple) or len(v) != 2:
            raise ValueError(f"expected a list of two numbers, got {v!r}")
        out = []
        for i, x in enumerate(v):
            try:
                out.append(each(x))
            except ValueError as exc:
                raise ValueError(f"[{i}]: {exc}") from None
        if ordered and out[0] > out[1]:
            raise ValueError(f"expected [low, high] with low <= high, got {v!r}")
        return out[0], out[1]
    return check


def choice(options: Sequence[str]) -> Check:
    """One of *options*."""
    def check(v: Any) -> str:
        if not isinstance(v, str) or v not in options:
            raise ValueError(f"expected one of {', '.join(options)}, got {v!r}")
        return v
    return check


def names(options: Sequence[str]) -> Check:
    """A non-empty list of distinct entries of *options*."""
    def check(v: Any) -> tuple[str, ...]:
        if isinstance(v, str) or not isinstance(v, list | tuple) or not v:
            raise ValueError(f"expected a non-empty list from {', '.join(options)}, got {v!r}")
        for i, x in enumerate(v):
            if not isinstance(x, str) or x not in options:
                raise ValueError(f"[{i}]: expected one of {', '.join(options)}, got {x!r}")
        if len(set(v)) != len(v):
            raise ValueError(f"repeated entries in {list(v)!r}")
        return tuple(v)
    return check


def integer(low: int, high: int | None = None) -> Check:
    """An integer in [low, high]."""
    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < low or (high is not None and v > high):
            bound = f">= {low}" + (f" and <= {high}" if high is not None else "")
            raise ValueError(f"expected an integer {bound}, got {v!r}")
        return int(v)
    return check


def boolean() -> Check:
    """true or false."""
    def check(v: Any) -> bool:
        if not isinstance(v, bool):
            raise ValueError(f"expected true or false, got {v!r}")
        return v
    return check


def optional(inner: Check) -> Check:
    """None, or a value that passes *inner*."""
    def check(v: Any) -> Any:
        return None if v is None else inner(v)
    return check


def either(word: str, inner: Check) -> Check:
    """The string *word*, or a value that passes *inner*."""
    def check(v: Any) -> Any:
        if v == word:
            return v
        try:
            return inner(v)
        except ValueError as exc:
            raise ValueError(f"expected {word!r} or a value that is: {exc}") from None
    return check


__all__ = ["Settings", "boolean", "choice", "either", "integer", "names", "optional", "pair", "positive", "setting"]
