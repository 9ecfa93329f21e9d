"""What viscut writes to the terminal while it works, and the thread settings it runs under.

Kept import-light: ``viscut/__init__.py`` imports it before numpy.
"""

from __future__ import annotations

import sys

__all__ = ["THREAD_VARS", "one_thread_env", "progress_bar"]

#: The environment variables that set the thread count of the linear algebra (OpenBLAS, MKL),
#: OpenMP and numba. A multi-threaded BLAS changes the last bits of a reduction with the thread
#: count, and the closed loop amplifies them, so a scenario and seed give the same metrics only
#: with one thread; one worker per core also keeps sweep points from fighting over threads.
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def one_thread_env() -> dict[str, str]:
    """``THREAD_VARS`` set to one thread each, for a worker's environment."""
    return dict.fromkeys(THREAD_VARS, "1")


def progress_bar(fraction: float, text: str, width: int = 30) -> None:
    """Redraw the one-line progress bar on stderr: ``[####....] text``; the caller ends the
    line with a newline when done."""
    k = int(width * min(max(fraction, 0.0), 1.0))
    sys.stderr.write(f"\r  [{'#' * k}{'.' * (width - k)}] {text}")
    sys.stderr.flush()
