"""The exceptions bmmplace raises, and the exit code each maps to.

The library raises these; only the CLI turns them into one ``Error: …`` line and an exit
code.  Every message names the file it is about, what is wrong, and how to fix it:
``<file>: <what is wrong> (<how to fix>)``.

Hints name config keys, never command-line flags: ``setting(key, value)`` and ``rerun(stage)``
put a marker in a hint that ``format()`` renders for library callers (``dataset.split: 0.5``,
``redo the extract stage (force=True)``) and ``format(cli=True)`` as the flag a shell user types
(``--set dataset.split=0.5``, ``rerun `bmmplace extract` with --force``).

Exit codes (documented in the README):
    0  success
    1  a problem with the data, an artifact or the run (``DataError``, ``ArtifactError``,
       ``RunError``), or a model used before it was fitted (``NotFittedError``)
    2  a usage or configuration error (``ConfigError``)
    3  the run finished, but bad input was skipped (``on_bad_input: skip``); see the summary
"""

from __future__ import annotations

import re

EXIT_OK = 0
EXIT_DATA = 1
EXIT_USAGE = 2
EXIT_SKIPPED = 3


_MARK = re.compile(r"\{(set|rerun|flag):([^{}]*)\}")


def setting(key: str, value) -> str:
    """A hint fragment suggesting ``key = value`` (rendered per audience by ``BmmError.format``)."""
    return f"{{set:{key}={value}}}"


def rerun(stage: str) -> str:
    """A hint fragment suggesting to redo ``stage`` even though its artifact exists."""
    return f"{{rerun:{stage}}}"


def flag(name: str, library: str) -> str:
    """A hint fragment naming CLI flag ``--name`` for the shell, ``library`` for API callers."""
    return f"{{flag:{name}={library}}}"


def render_hint(hint: str, *, cli: bool) -> str:
    """Replace the markers of ``setting``/``rerun``/``flag`` by their library or CLI wording."""

    def sub(m: re.Match) -> str:
        kind, body = m.groups()
        if kind == "rerun":
            return f"rerun `bmmplace {body}` with --force" if cli else f"redo the {body} stage (force=True)"
        name, _, value = body.partition("=")
        if kind == "flag":
            return f"--{name}" if cli else value
        if not cli:
            return f"{name}: {value}"
        arg = f"{name}={value}"
        return f"--set '{arg}'" if any(c in arg for c in " []{},'\"*?") else f"--set {arg}"

    return _MARK.sub(sub, hint)


class BmmError(Exception):
    """Base class: a message about one file, with an optional line/frame and a hint."""

    exit_code = EXIT_DATA

    def __init__(self, message: str, *, path=None, line: int | None = None, hint: str | None = None):
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line
        self.hint = hint
        super().__init__(self.format())

    def format(self, *, cli: bool = False) -> str:
        """``<file>: <what is wrong> (<how to fix>)``; ``cli`` words the fix as command-line flags."""
        where = ""
        if self.path is not None:
            where = self.path if self.line is None else f"{self.path}:{self.line}"
            where += ": "
        hint = f" ({render_hint(self.hint, cli=cli)})" if self.hint else ""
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
