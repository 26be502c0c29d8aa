"""Errors a user can cause. The command line prints them as one line and exits with status 2."""


class UsageError(Exception):
    """Bad input: a scene, key, value, option or file the user gave. One line, no traceback."""


class SolverError(Exception):
    """A numerical stage failed (diverging solver, back-trace leaving the ghost block)."""
