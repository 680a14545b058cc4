"""The package's own error type for bad input."""

from __future__ import annotations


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
