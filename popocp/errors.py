"""The package's own error type for bad input, and the helpers of its messages."""

from __future__ import annotations

import functools
import numbers
from typing import Any


class SpecError(ValueError):
    """A problem spec (or a file it names) is invalid.

    ``str(error)`` is one line: ``FILE:LINE: key.path: what is wrong``.
    """

    def __init__(self, message: str, *, source: str = "<spec>", path: str = "", line: int | None = None):
        self.source = source
        self.path = path
        self.line = line
        self.reason = message
        where = source if line is None else f"{source}:{line}"
        super().__init__(f"{where}: {path}: {message}" if path else f"{where}: {message}")

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled with its source, key path and line (an error raised in a worker process keeps its message)."""
        return functools.partial(type(self), source=self.source, path=self.path, line=self.line), (self.reason,)


QUOTE_LENGTH = 80
"""Most characters of user text quoted in a message; longer text is cut with an ellipsis."""


def shorten(text: str, limit: int = QUOTE_LENGTH) -> str:
    """``text`` cut to ``limit`` characters, the last one ``…``, so that a message stays short.

    >>> shorten("abcdef", 4)
    'abc…'
    """
    return text if len(text) <= limit else text[: limit - 1] + "…"


def quote(value: object, limit: int = QUOTE_LENGTH) -> str:
    """``repr(value)`` (one line) cut by :func:`shorten`: how a message quotes user text.

    >>> quote("x" * 100, 10)
    "'xxxxxxxx…"
    """
    return shorten(repr(value), limit)


def whole_number(value: object) -> bool:
    """Whether ``value`` is an integer (Python's or numpy's) and not a bool: what a count, a seed or a number of
    workers given to popocp must be."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)
