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

    def __reduce__(self):
        # Rebuilt from its three fields when pickled: a StudyError raised in a worker process
        # (joblib) then reaches the command line as itself. From ``args`` (the message alone)
        # it could not be rebuilt, and the parent saw "BrokenProcessPool: A result has failed
        # to un-serialize" instead.
        return (type(self), (self.file, self.field, self.reason))


class StageFailed(Exception):
    """A stage after the dissimilarity matrix failed for a reason that is not bad input.

    The results computed before it were written to OUT, and summary.json's ``failed_stage``
    records the stage and the error. The command line prints one line and exits with status 3.
    """

    def __init__(self, out: str | Path, stage: str, error: str):
        self.out = str(out)
        self.stage = stage
        self.error = error
        super().__init__(str(self))

    def __str__(self) -> str:
        text = (f"the {self.stage} stage failed ({self.error}); the results computed before it are in "
                f"{self.out} (summary.json: failed_stage)")
        if self.stage == "report":
            text += f"; once the cause is fixed, `prebent report {self.out}` rebuilds the page"
        return text

    def __reduce__(self):
        return (type(self), (self.out, self.stage, self.error))  # see StudyError.__reduce__
