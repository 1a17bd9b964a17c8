"""The one exception type for bad user input.

`InputError` means: the user gave something unusable (a file, a flag, a spec).  Its message is one line
that names the file and line, the flag or the field, and the command-line front ends print exactly that
line and exit with status 2, before any episode runs and without writing a record.  Anything else that
escapes is a bug (exit 1 with a traceback) or an episode failure (recorded in its result).
"""

from __future__ import annotations

EXIT_OK = 0
"""Every episode ran."""
EXIT_EPISODE_FAILED = 1
"""At least one episode failed (its record carries the error)."""
EXIT_BAD_INPUT = 2
"""Bad input: one line on stderr, nothing ran, nothing was written."""


class InputError(ValueError):
    """Bad user input; the message is the one line the user sees (names the file/line, flag or field)."""
