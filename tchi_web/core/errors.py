"""The project's own errors: every one a `TchiError`, so a caller can tell bad input from a bug.

A `TchiError` says what was wrong with something given from outside (a value, a file, a device,
a command-line argument) and names it; the command line turns it into one line on stderr and
exit status 2. Anything else raised inside tchi-web is a bug and keeps its traceback.
`TchiError` derives from `ValueError`, so code that catches bad values keeps working.
"""

from __future__ import annotations

__all__ = ["ParameterError", "TchiError"]


class TchiError(ValueError):
    """Base of tchi-web's errors: bad input, named in the message."""


class ParameterError(TchiError):
    """A parameter outside its domain (non-finite, out of range, of the wrong shape)."""
