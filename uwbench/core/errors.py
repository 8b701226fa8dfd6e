"""The base classes of the errors uwbench expects: bad input or a run that cannot go on.

Each message names the file or field and the fix. The command line prints an expected error as one
line (exit 2 for a usage error, 1 otherwise); any other exception is a bug in uwbench and is shown
as one (its type, its message and "rerun with -v for the traceback").

The subclasses stay ValueErrors (or RuntimeErrors) as well, so code that caught those still does.
"""

from __future__ import annotations


class UwbenchError(Exception):
    """An expected error: the input is wrong or the data cannot support what was asked."""


class UsageError(UwbenchError):
    """A bad flag, option or value given on the command line (or its Python equivalent)."""


class DataError(UwbenchError, ValueError):
    """A file or value that is malformed or out of range."""


class RunError(UwbenchError, RuntimeError):
    """A run that cannot go on: the data cannot support the method, a render or a command failed."""
