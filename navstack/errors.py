"""Errors the CLI turns into one line and exit code 2."""


class UsageError(Exception):
    """A user mistake: a bad argument, a missing or invalid file."""
