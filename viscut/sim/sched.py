"""The operating system's side of real time: which core each process runs on, how nice it is,
and forking a child safely next to OpenCV."""

from __future__ import annotations

import os
import sys
from typing import Any

__all__ = ["control_core", "lower_priority", "fork"]


def _cores() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return []


def control_core() -> set[int] | None:
    """Keep the control thread's process on the first core it may use, the others for the
    plant and the vision (a core of its own is what a real-time host gives its control loop);
    returns the previous set, or None if there is only one core."""
    cores = _cores()
    if len(cores) < 2:
        return None
    before = set(cores)
    os.sched_setaffinity(0, {cores[0]})
    return before


def restore_cores(cores: set[int] | None) -> None:
    """The set :func:`control_core` returned, back."""
    if cores:
        os.sched_setaffinity(0, cores)


def _other_cores() -> None:
    cores = _cores()
    if len(cores) >= 2:
        os.sched_setaffinity(0, set(cores[1:]))


def lower_priority(by: int) -> None:
    """Run this process on the cores other than the control thread's, ``by`` nice levels below
    it (no privileges needed), so that the control thread preempts it when both cores are
    busy."""
    _other_cores()
    if by <= 0:
        return
    try:
        os.nice(by)
    except OSError:  # pragma: no cover - a platform without nice
        pass


def fork(ctx: Any, target: Any, args: tuple, name: str) -> Any:
    """Start ``target(*args)`` in a forked daemon process named ``name``; returns it.

    OpenCV's thread pool does not survive a fork (the child hangs on the pool's locks the first
    time it resizes or uses it): the pool is shut down for the fork, so the child runs OpenCV on
    one thread, and restored here. Buffered output is flushed first, so that it is not written
    twice."""
    import cv2

    sys.stdout.flush()
    sys.stderr.flush()
    proc = ctx.Process(target=target, daemon=True, name=name, args=args)
    n_cv = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        proc.start()
    finally:
        cv2.setNumThreads(n_cv)
    return proc
