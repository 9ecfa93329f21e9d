"""Exceptions shared across blocks (kept import-light for the CLI)."""


class RunFailed(RuntimeError):
    """The run could not be set up, or stopped: exit code 1 with this message."""
