"""Compare two run folders' metrics.json key by key, timing aside.

    python tools/compare_metrics.py RUN_A RUN_B [--ignore PREFIX ...]

The two files are flattened to dotted keys; keys under a timing prefix (wall and CPU times,
real-time factors) are left out. Prints every key whose value differs or that only one side
has, and exits 1 if there is any, 0 if the two agree bit for bit.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

#: key parts that measure the machine, not the run (``timing`` holds the wall and CPU times)
TIMING = ("timing", "wall_time_s", "realtime_factor")


def flatten(x: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}, "c": [2, 3]}`` -> ``{"a.b": 1, "c.0": 2, "c.1": 3}``."""
    out: dict[str, Any] = {}
    if isinstance(x, dict):
        for k, v in x.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            out.update(flatten(v, f"{prefix}{i}."))
    else:
        out[prefix[:-1]] = x
    return out


def timing_key(key: str, extra: tuple[str, ...]) -> bool:
    parts = key.split(".")
    return any(p in TIMING + extra for p in parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--ignore", nargs="*", default=[], help="more key parts to leave out")
    args = ap.parse_args(argv)
    for d in (args.a, args.b):
        if not (d / "metrics.json").is_file():
            print(f"{d}: no metrics.json", file=sys.stderr)
            return 2
    fa, fb = (flatten(json.loads((d / "metrics.json").read_text())) for d in (args.a, args.b))
    extra = tuple(args.ignore)
    keys = sorted(k for k in set(fa) | set(fb) if not timing_key(k, extra))
    diff = [k for k in keys if fa.get(k, "<missing>") != fb.get(k, "<missing>")]
    for k in diff:
        print(f"{k}: {fa.get(k, '<missing>')!r} != {fb.get(k, '<missing>')!r}")
    print(f"{len(keys)} keys compared, {len(diff)} differ")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
