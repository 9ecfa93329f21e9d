"""viscut: vision-based cutting control of deformable objects.

Reproduces and extends Yang, Wang, Chen, Wang, "Vision-Based Cutting Control of Deformable
Objects", IEEE RCAR 2016. See docs/design.md for the blocks and the data flow.

Reproducibility: a scenario and seed give the same metrics on any machine only if the linear
algebra's reductions run in the same order. A multi-threaded OpenBLAS changes the last bits
with the thread count, and the closed loop (the RLS estimate above all) amplifies them, so
viscut asks for one BLAS/OpenMP thread unless the environment already says otherwise. This
takes effect when viscut is imported before numpy (the ``viscut`` command, sweep workers);
the matrices here are small, and one thread is not slower.
"""

import os as _os

from viscut.console import THREAD_VARS as _THREAD_VARS

for _k in _THREAD_VARS:
    _os.environ.setdefault(_k, "1")

__version__ = "0.1.0"


def __getattr__(name: str):
    """``viscut.run`` and ``viscut.make_scenario`` (:mod:`viscut.api`), imported when first used so
    that ``import viscut`` stays light."""
    if name in ("run", "make_scenario"):
        from viscut import api

        return getattr(api, name)
    raise AttributeError(f"module 'viscut' has no attribute {name!r}")
