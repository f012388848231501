"""The exceptions bmmplace raises, and the exit code each maps to.

The library raises these; only the CLI turns them into one ``Error: …`` line and an exit
code.  Every message names the file it is about, what is wrong, and how to fix it:
``<file>: <what is wrong> (<how to fix>)``.

Exit codes (documented in the README):
    0  success
    1  a problem with the data, an artifact or the run (``DataError``, ``ArtifactError``,
       ``RunError``), or a model used before it was fitted (``NotFittedError``)
    2  a usage or configuration error (``ConfigError``)
    3  the run finished, but bad input was skipped (``on_bad_input: skip``); see the summary
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_DATA = 1
EXIT_USAGE = 2
EXIT_SKIPPED = 3


class BmmError(Exception):
    """Base class: a message about one file, with an optional line/frame and a hint."""

    exit_code = EXIT_DATA

    def __init__(self, message: str, *, path=None, line: int | None = None, hint: str | None = None):
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line
        self.hint = hint
        super().__init__(self.format())

    def format(self) -> str:
        where = ""
        if self.path is not None:
            where = self.path if self.line is None else f"{self.path}:{self.line}"
            where += ": "
        hint = f" ({self.hint})" if self.hint else ""
        return f"{where}{self.message}{hint}"


class DataError(BmmError):
    """Raw input (a log, an image, a folder) is missing, unreadable or malformed."""


class ArtifactError(BmmError):
    """An HDF5 artifact is missing, of another kind, of an unknown schema, or stale."""


class RunError(BmmError):
    """The run itself failed: a locked run directory, a full disk, a read-only folder."""


class NotFittedError(BmmError):
    """An estimator was asked to predict, score or save before ``fit`` (or ``from_arrays``)."""


class ConfigError(BmmError):
    """The configuration or the command line is wrong: unknown key, wrong type, bad value."""

    exit_code = EXIT_USAGE
