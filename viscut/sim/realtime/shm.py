"""Shared memory between the real-time processes: a seqlock for the newest joint reading or
command, and the ring of recent readings the vision process looks frames' encoders up in."""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from viscut.io.base import JointState

Array = NDArray[np.float64]

__all__ = ["Seqlock", "Readings"]


class Seqlock:
    """A shared array of doubles written by one process and read by others without a lock or a
    wait: two slots written in turn, each with a write counter (odd while a write is under
    way) and the write's number. A reader takes the newest complete slot (a writer preempted
    mid-write never holds a reader up: the other slot is whole)."""

    def __init__(self, ctx, n: int):
        self.n = n
        self.w = n + 2  # counter, write number, values
        self.a = ctx.RawArray("d", 2 * self.w)
        self._k = 0

    def write(self, vals: Array, stamp: int | None = None) -> None:
        """Publish ``vals``; ``stamp``: the index of a value to set to the monotonic time at
        the moment the write completes (when a reader can first see it)."""
        a = self.a
        self._k += 1
        i = (self._k % 2) * self.w
        a[i] += 1.0
        a[i + 1] = float(self._k)
        a[i + 2 : i + self.w] = vals.tolist()
        if stamp is not None:
            a[i + 2 + stamp] = time.monotonic()
        a[i] += 1.0

    def read(self) -> tuple[float, Array]:
        """(write number, values) of the newest complete write; (0, zeros) before any."""
        a, w = self.a, self.w
        while True:
            best: tuple[float, Array] | None = None
            for i in (0, w):
                c = a[i]
                if c % 2 == 0:
                    k = a[i + 1]
                    v = np.array(a[i + 2 : i + w])
                    if a[i] == c and (best is None or k > best[0]):
                        best = (k, v)
            if best is not None:
                return best
            time.sleep(0)  # both slots changed under the read: read again


class Readings:
    """The latest joint readings in shared memory (a ring), for a camera whose frames come
    without their own: the vision process takes the one nearest each capture."""

    SIZE = 256

    def __init__(self, ctx, nv: int):
        self.nv = nv
        self.a = ctx.RawArray("d", self.SIZE * (1 + 2 * nv))
        self.count = ctx.RawValue("q", 0)

    def write(self, js: JointState) -> None:
        i = self.count.value % self.SIZE
        w = 1 + 2 * self.nv
        self.a[i * w : (i + 1) * w] = [js.t, *js.q.tolist(), *js.qd.tolist()]
        self.count.value += 1

    def latest_t(self) -> float | None:
        n = self.count.value
        if n == 0:
            return None
        return float(self.a[((n - 1) % self.SIZE) * (1 + 2 * self.nv)])

    def nearest(self, t: float) -> JointState | None:
        n = min(self.count.value, self.SIZE)
        if n == 0:
            return None
        w = 1 + 2 * self.nv
        A = np.frombuffer(self.a, dtype=float).reshape(self.SIZE, w)[:n].copy()
        i = int(np.argmin(np.abs(A[:, 0] - t)))
        return JointState(float(A[i, 0]), A[i, 1 : 1 + self.nv], A[i, 1 + self.nv :])
