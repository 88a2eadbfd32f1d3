"""Exceptions raised by egotrack, and the warnings it gives.

Every error names the offending argument, what it got and what was expected, so that a
caller can fix the call without reading the source.
"""

from __future__ import annotations


class EgotrackError(Exception):
    """Base class of every error egotrack raises on purpose."""


class InputError(EgotrackError, ValueError):
    """An argument has the wrong shape, a non-finite entry, or an invalid value."""


class UnknownNameError(EgotrackError, KeyError):
    """A model, frame or variant name is not known; the message lists the valid ones."""

    def __str__(self) -> str:  # KeyError would print the repr of the message
        return str(self.args[0]) if self.args else ""


class ModelError(EgotrackError, ValueError):
    """A model combination cannot be built (incompatible target and frame, missing solution)."""


def unknown(kind: str, name: object, valid: list[str] | tuple[str, ...]) -> UnknownNameError:
    """Build the error for an unknown *kind* called *name*, listing the *valid* names."""
    return UnknownNameError(f"unknown {kind} {name!r}; valid {kind}s: {', '.join(sorted(valid))}")


class ConfigError(EgotrackError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range; the message
    names the field (a dotted path in nested sections)."""


class CacheWarning(UserWarning):
    """A cache entry was not used (it did not verify, or could not be stored): it is rebuilt."""


class KernelCacheWarning(CacheWarning):
    """numba's cached machine code of a kernel or of a compiled function could not be loaded, or
    did not match the hashes recorded when it was written: removed and compiled again."""
