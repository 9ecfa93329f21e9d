"""Compile viscut's numba kernels into numba's cache, once, before the tests.

    python tools/warm_numba.py

The kernels are compiled on their first call and cached beside their source (``cache=True``).
On a fresh checkout every process that calls one before the cache is written compiles it
itself, about 90 s on two cores for a run's kernels; the tests start many such processes at
once. This calls them in one process first: the deform benchmark's smallest size (the spring
and FEM solvers and their contact), a short cut with torques and one with velocities (the
controller, the vision, the plant, the cut's measurement).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from viscut.bench import bench_deform
from viscut.io._checks import warm_checks
from viscut.scenario import apply_overrides, default_scenario, parse_set
from viscut.sim import simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import SHORT as TESTS_SHORT  # noqa: E402  (the tests' short scenario)

SHORT = [*TESTS_SHORT, 'calibration.mode="given"']


def main() -> None:
    t0 = time.perf_counter()
    bench_deform(smoke=True)
    warm_checks()  # the real-time runner's per-period checks
    base = default_scenario("exact")
    simulate(apply_overrides(base, parse_set(SHORT)), frame_path="inline")
    simulate(apply_overrides(base, parse_set(SHORT + ['robot.command="velocity"'])), duration=1.0, frame_path="inline")
    print(f"numba's cache warm ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
