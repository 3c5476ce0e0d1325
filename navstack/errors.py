"""Errors the CLI turns into one line: exit code 2 for a usage error, 1 for a missing stack."""


class UsageError(Exception):
    """A user mistake: a bad argument, a missing or invalid file."""


class NoStackError(Exception):
    """Nothing answers where a running stack was expected (no router, no services)."""
