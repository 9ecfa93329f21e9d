"""Exceptions shared across blocks, and Ctrl-C during a run (kept import-light for the CLI)."""

import contextlib
import signal
import threading


class RunFailed(RuntimeError):
    """The run could not be set up, or stopped: exit code 1 with this message."""


def one_line(e: BaseException, limit: int = 300) -> str:
    """An exception's message on one line (whitespace collapsed, at most ``limit`` characters),
    or its type's name when it has none: for the one-line errors of the CLI and the records."""
    msg = " ".join(str(e).split())
    return msg[:limit] if msg else type(e).__name__


def did_you_mean(name: str, known, cutoff: float = 0.6) -> str:
    """``"; did you mean 'x'?"`` for the known name nearest ``name`` (difflib), or ``""``."""
    import difflib

    near = difflib.get_close_matches(name, list(known), n=1, cutoff=cutoff)
    return f"; did you mean {near[0]!r}?" if near else ""


def not_a_file(path, kind: str = "file") -> str:
    """Why ``path`` (not an existing file) cannot be read: a folder, or nothing there. ``kind``
    names what was expected ("file", "an image" reads "a folder, not an image")."""
    from pathlib import Path

    what = kind if kind.startswith(("a ", "an ")) else f"a {kind}"
    return f"a folder, not {what}" if Path(path).is_dir() else "no such file"


class Interrupt:
    """Ctrl-C during a run, taken where the run can stop cleanly.

    While :meth:`installed`, the first SIGINT only sets :attr:`requested`; the simulation loop
    checks it at every physics step and ends the run as ``stopped: interrupted``. No exception
    is raised where the signal lands, so it cannot be lost inside library code that swallows
    exceptions or turned into another error inside a numba kernel. A second SIGINT raises
    KeyboardInterrupt at once. Outside the main thread (a sweep's worker) signals cannot be
    caught and nothing is installed. Installing again while installed is a no-op, so a command
    can install it before its slow imports and the loop inside it again."""

    def __init__(self) -> None:
        self.requested = False
        self._depth = 0

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    @contextlib.contextmanager
    def installed(self):
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        old = None
        if self._depth == 0:
            self.requested = False
            old = signal.signal(signal.SIGINT, self._handle)
        self._depth += 1
        try:
            yield self
        finally:
            self._depth -= 1
            if self._depth == 0:
                signal.signal(signal.SIGINT, old)


#: the process's run interrupt (``viscut run`` installs it first, the loop again)
interrupt = Interrupt()


class MissingExtra(ValueError):
    """An optional dependency a command needs is not installed; the message names the extra to
    install. The command line reports it as bad input (exit 2): nothing ran."""
