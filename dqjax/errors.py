"""The library's validation errors: a bad argument or setting, named in one line.

Every check of dqjax's inputs (shapes, names, ranges, non-finite values, options) raises one of
these, so a caller can tell a bad input from a bug: the command line turns them into a one-line
``dqjax: error: ...`` and lets every other exception show its traceback. They subclass
``ValueError`` and ``TypeError``, so ``except ValueError`` keeps working.
"""

from __future__ import annotations

import numbers

__all__ = ["InputError", "InputTypeError", "check_int"]


class InputError(ValueError):
    """A bad value of an argument or setting; the message names it and what was expected."""


class InputTypeError(InputError, TypeError):
    """An argument of the wrong type; the message names it and the expected type."""


def check_int(value, name: str, minimum: int = 1, *, allow_none: bool = False, note: str = ""):
    """``value`` as a Python ``int`` if it is an integer ``>= minimum`` (``None`` passes through
    with ``allow_none``); else an :class:`InputError` naming ``name`` and what was expected.
    Booleans and floats are refused (``True`` or ``2.0`` for a count is a caller's mistake)."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        expected = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        extra = (" or None" if allow_none else "") + (f" ({note})" if note else "")
        raise InputError(f"{name} must be {expected}{extra}, got {value!r}")
    return int(value)
