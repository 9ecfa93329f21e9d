"""Summarise a mutmut session (``make mutation``): the score per module and the survivors.

Reads mutmut's per-file results (``mutants/**/*.py.meta``) and prints a Markdown table: per
module the mutants killed, survived, with no covering test, and timed out, and the score
killed / (killed + survived + timed out) (a timeout is a kill in mutmut's sense, but counted
apart here). With ``--survivors`` it also lists every surviving mutant by module, with the
line mutmut changed (``mutmut show NAME`` prints the whole diff).

Usage: python tools/mutation_report.py [--mutants DIR] [--survivors]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

KILLED, SURVIVED, NO_TESTS, TIMEOUT = "killed", "survived", "no tests", "timeout"


def status(code: int | None) -> str:
    """mutmut's meaning of a mutant's exit code (``mutmut.stats.status_by_exit_code``)."""
    if code in (1, 3):
        return KILLED
    if code == 0:
        return SURVIVED
    if code in (5, 33):
        return NO_TESTS
    if code in (24, -24, 36, 152, 255):
        return TIMEOUT
    return "not checked" if code is None else f"other ({code})"


def collect(mutants: Path) -> dict[str, dict[str, str]]:
    """{module file: {mutant name: status}} from the ``.meta`` files."""
    out: dict[str, dict[str, str]] = {}
    for meta in sorted(mutants.rglob("*.py.meta")):
        codes = json.loads(meta.read_text(encoding="utf-8")).get("exit_code_by_key", {})
        if codes:
            module = str(meta.relative_to(mutants))[: -len(".meta")]
            out[module] = {k: status(v) for k, v in codes.items()}
    return out


def table(results: dict[str, dict[str, str]]) -> str:
    lines = ["| module | mutants | killed | survived | no test | timeout | score |", "|---|---|---|---|---|---|---|"]
    total: Counter = Counter()
    for module, res in results.items():
        c = Counter(res.values())
        total.update(c)
        lines.append(_row(module, len(res), c))
    lines.append(_row("**all**", sum(len(r) for r in results.values()), total))
    return "\n".join(lines)


def _row(name: str, n: int, c: Counter) -> str:
    tested = c[KILLED] + c[SURVIVED] + c[TIMEOUT]
    score = f"{100.0 * (c[KILLED] + c[TIMEOUT]) / tested:.1f} %" if tested else "n/a"
    return f"| {name} | {n} | {c[KILLED]} | {c[SURVIVED]} | {c[NO_TESTS]} | {c[TIMEOUT]} | {score} |"


def changed_line(name: str) -> str:
    """The first line mutmut's diff adds for ``name`` (empty if mutmut cannot show it)."""
    r = subprocess.run([sys.executable, "-m", "mutmut", "show", name], capture_output=True, text=True)
    for ln in r.stdout.splitlines():
        if ln.startswith("+") and not ln.startswith("+++"):
            return ln[1:].strip()
    return ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutants", default="mutants", help="mutmut's folder (default: mutants)")
    ap.add_argument("--survivors", action="store_true", help="also list the surviving mutants")
    args = ap.parse_args(argv)
    results = collect(Path(args.mutants))
    if not results:
        print(f"no mutmut results under {args.mutants}/ (run `make mutation` first)", file=sys.stderr)
        return 2
    print(table(results))
    if args.survivors:
        for module, res in results.items():
            names = [k for k, v in res.items() if v == SURVIVED]
            if names:
                print(f"\n### {module}: {len(names)} survived\n")
                for k in names:
                    print(f"- `{k}`: `{changed_line(k)}`")
    return 0


if __name__ == "__main__":
    sys.exit(main())
