"""The operating system's side of real time: which core each process runs on, how nice it is,
and forking a child safely next to OpenCV."""

from __future__ import annotations

import os
import sys
from typing import Any

__all__ = ["control_core", "restore_cores", "realtime_allowed", "lower_priority", "fork", "RT_PRIORITY"]

#: the control thread's real-time priority (SCHED_FIFO, 1-99) where the host allows it: above
#: every ordinary process, below the kernel's own real-time threads (which run at 50 and up on
#: a PREEMPT_RT kernel, some at 99)
RT_PRIORITY = 40


def _cores() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return []


def realtime_allowed() -> bool:
    """Whether this process may run at a real-time priority (SCHED_FIFO: root, CAP_SYS_NICE, or
    an RLIMIT_RTPRIO of at least :data:`RT_PRIORITY`). Tried and undone at once."""
    if not hasattr(os, "SCHED_FIFO"):  # pragma: no cover - not Linux
        return False
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
    except (OSError, AttributeError):
        return False
    os.sched_setscheduler(0, old[0], old[1])
    return True


def control_core(realtime: bool) -> set[int] | None:
    """Keep the control thread's process on the first core it may use, the others for the
    vision (a core of its own is what a real-time host gives its control loop); with
    ``realtime``, at the real-time priority :data:`RT_PRIORITY` too (SCHED_FIFO, not passed to
    children it forks), so that it preempts every other process the moment its period comes.
    Returns the previous set of cores, or None if there is only one core."""
    cores = _cores()
    before = set(cores) if len(cores) >= 2 else None
    if before is not None:
        os.sched_setaffinity(0, {cores[0]})
    if realtime:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(RT_PRIORITY))
    return before


def restore_cores(cores: set[int] | None) -> None:
    """The ordinary priority and the set of cores :func:`control_core` returned, back."""
    if hasattr(os, "SCHED_OTHER") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if cores:
        os.sched_setaffinity(0, cores)


def _other_cores() -> None:
    cores = _cores()
    if len(cores) >= 2:
        os.sched_setaffinity(0, set(cores[1:]))


def lower_priority(by: int, every_core: bool = False) -> None:
    """Run this process ``by`` nice levels below the control thread (no privileges needed), on
    the cores other than the control thread's, or on ``every_core`` (where the control thread
    runs at a real-time priority, which preempts it there the moment its period comes)."""
    if not every_core:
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
