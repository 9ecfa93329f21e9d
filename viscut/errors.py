"""Exceptions shared across blocks (kept import-light for the CLI)."""


class RunFailed(RuntimeError):
    """The run could not be set up, or stopped: exit code 1 with this message."""


def one_line(e: BaseException, limit: int = 300) -> str:
    """An exception's message on one line (whitespace collapsed, at most ``limit`` characters),
    or its type's name when it has none: for the one-line errors of the CLI and the records."""
    msg = " ".join(str(e).split())
    return msg[:limit] if msg else type(e).__name__


def not_a_file(path, kind: str = "file") -> str:
    """Why ``path`` (not an existing file) cannot be read: a folder, or nothing there. ``kind``
    names what was expected ("file", "an image" reads "a folder, not an image")."""
    from pathlib import Path

    what = kind if kind.startswith(("a ", "an ")) else f"a {kind}"
    return f"a folder, not {what}" if Path(path).is_dir() else "no such file"
