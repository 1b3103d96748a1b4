"""The one base class of bad input: every error that means "this file or these data cannot be
used" derives from it, so the command line answers all of them alike (one line naming the
file, exit 1) and anything else is a usage error (exit 2) or a bug."""

from __future__ import annotations


class DataError(ValueError):
    """Bad, missing or inconsistent input data; the message names the file and the fault."""
