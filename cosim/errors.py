"""The one exception type for bad user input.

`InputError` means: the user gave something unusable (a file, a flag, a spec).  Its message is one line
that names the file and line, the flag or the field, and the command-line front ends print exactly that
line and exit with status 2, before any episode runs and without writing a record.  Anything else that
escapes is a bug (exit 1 with a traceback) or an episode failure (recorded in its result).
"""

from __future__ import annotations

import sys
import warnings

EXIT_OK = 0
"""Every episode ran."""
EXIT_EPISODE_FAILED = 1
"""At least one episode failed (its record carries the error)."""
EXIT_BAD_INPUT = 2
"""Bad input: one line on stderr, nothing ran, nothing was written."""
EXIT_INTERRUPTED = 130
"""Interrupted (SIGINT, Ctrl-C; 128 + the signal, as a shell reports it): one line on stderr, the records
written so far kept (a rerun resumes)."""


class InputError(ValueError):
    """Bad user input; the message is the one line the user sees (names the file/line, flag or field)."""


def one_line_warnings() -> None:
    """Print every warning of this process as the one line ``warning: <message>`` on stderr.

    For the command-line front ends (call it first thing in ``main``): a data warning is then one line
    like the ``error:`` line that may follow it, instead of Python's default of two lines (the warning
    with the Python file and line that issued it, then that source line).  Library users, who did not
    call this, keep the `warnings` defaults.  Filters are untouched (repeats are still shown once).
    """

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = " ".join(str(message).split())  # one line, whatever the message holds
        stream = sys.stderr if file is None else file
        try:
            stream.write(f"warning: {text}\n")
        except OSError:  # stderr gone (a closed pipe): nothing useful left to do with a warning
            pass

    warnings.showwarning = show
