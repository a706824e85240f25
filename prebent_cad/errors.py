"""The one error type users see: a problem with an input, named by file and field."""

from __future__ import annotations

from pathlib import Path


class StudyError(Exception):
    """Bad input: which file, which field, and what is wrong with it.

    The command line prints ``str(error)`` as one line and exits with status 2.
    Internal bugs raise ordinary exceptions instead.
    """

    def __init__(self, file: str | Path | None, field: str | None, reason: str):
        self.file = str(file) if file is not None else None
        self.field = field
        self.reason = reason
        super().__init__(str(self))

    def __str__(self) -> str:
        parts = [p for p in (self.file, self.field) if p]
        return ": ".join(parts + [self.reason])
