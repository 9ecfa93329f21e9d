"""Summarise a mutmut session (``make mutation``): the score per module and the survivors.

Reads mutmut's per-file results (``mutants/**/*.py.meta``) and prints a Markdown table: per
module the mutants killed, survived, with no covering test, and timed out, and the score
killed / (killed + survived + timed out) (a timeout is a kill in mutmut's sense, but counted
apart here). With ``--survivors`` it also lists every surviving mutant by module, with the
line mutmut changed (``mutmut show NAME`` prints the whole diff), sorted into classes: those
to examine, those that only reword a message, and those equivalent by construction
(:data:`EQUIVALENT`).

Usage: python tools/mutation_report.py [--mutants DIR] [--survivors]
"""

from __future__ import annotations

import argparse
import ast
import difflib
import io
import json
import re
import sys
import tokenize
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


def mutant_sources(mutants: Path, module: str) -> dict[str, str]:
    """{function name: source} of every function in mutmut's copy of ``module`` (the original
    of each mutated function is ``<name>__mutmut_orig``, its mutants ``<name>__mutmut_N``)."""
    path = mutants / module
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    out: dict[str, str] = {}
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and "__mutmut_" in node.name:
            out[node.name] = "\n".join(lines[node.lineno - 1 : node.end_lineno])
    return out


def diff_lines(orig: str, mutant: str) -> tuple[list[str], list[str]]:
    """The lines the mutant removes and adds (bodies only; the def line is renamed)."""
    a, b = orig.splitlines()[1:], mutant.splitlines()[1:]
    minus, plus = [], []
    for tag, i1, i2, j1, j2 in difflib.SequenceMatcher(None, a, b, autojunk=False).get_opcodes():
        if tag != "equal":
            minus += [x.strip() for x in a[i1:i2]]
            plus += [x.strip() for x in b[j1:j2]]
    return minus, plus


def _tokens(line: str) -> list[tuple[int, str]]:
    try:
        return [
            (t.type, t.string)
            for t in tokenize.generate_tokens(io.StringIO(line).readline)
            if t.type
            not in (
                tokenize.NEWLINE,
                tokenize.NL,
                tokenize.ENDMARKER,
                tokenize.INDENT,
                tokenize.DEDENT,
                tokenize.COMMENT,
            )
        ]
    except (tokenize.TokenError, IndentationError, SyntaxError):
        return []


#: classes of mutants that cannot change what the code computes for the inputs it is given
EQUIVALENT = {
    "dtype": "a dtype of float dropped or set to None on input that is already float",
    "einsum": "einsum subscripts in another case (the same contraction)",
    "reshape": "reshape(-2, ...) for reshape(-1, ...): numpy takes any negative size as the one it infers",
    "slice": "a slice's end moved past the end of an axis of length 3 (2:4 for 2:3 of a 3-row matrix)",
    "boundary": "a comparison's boundary moved (< for <=, > for >=, or back) between continuous values "
    "(distances, forces, singular values, times): they differ only where both sides are equal",
}
#: classes that change only the text of a message (a test checks the message's key phrase)
MESSAGE = "the wording of a message or label"


def classify(minus: list[str], plus: list[str]) -> str:
    """A survivor's class: an :data:`EQUIVALENT` key, ``"message"``, or ``"examine"``."""
    if len(minus) != 1 or len(plus) != 1:
        return "examine"
    a, b = _tokens(minus[0]), _tokens(plus[0])
    sa = re.sub(r",?\s*dtype=(float|None)", "", minus[0]).replace(", float)", ")").replace(", )", ")")
    sb = re.sub(r",?\s*dtype=(float|None)", "", plus[0]).replace(", float)", ")").replace(", )", ")")
    if sa == sb and "dtype" in minus[0] + plus[0] or (sa == sb and "float" in minus[0]):
        return "dtype"
    if re.sub(r"reshape\((-2|-1)", "reshape(-1", minus[0]) == re.sub(r"reshape\((-2|-1)", "reshape(-1", plus[0]):
        return "reshape"
    if minus[0].replace("2:3", "2:4") == plus[0] and "2:3" in minus[0]:
        return "slice"
    if not a or len(a) != len(b):
        return "examine"
    diff = [(x, y) for x, y in zip(a, b) if x != y]
    ops = {frozenset(("<", "<=")), frozenset((">", ">="))}
    if len(diff) == 1 and frozenset((diff[0][0][1], diff[0][1][1])) in ops and "len(" not in minus[0]:
        return "boundary"
    if diff and all(x[0] == y[0] == tokenize.STRING for x, y in diff):
        if (
            all(re.fullmatch(r"[\"']?[a-zA-Z,\->]+[\"']?", x[1]) and x[1].lower() == y[1].lower() for x, y in diff)
            and "einsum" in minus[0]
        ):
            return "einsum"
        return "message"
    fmid = getattr(tokenize, "FSTRING_MIDDLE", None)  # Python 3.12+: an f-string's text is its own token
    if diff and fmid is not None and all(x[0] == y[0] and x[0] in (fmid, tokenize.STRING) for x, y in diff):
        return "message"
    return "examine"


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
            if not names:
                continue
            src = mutant_sources(Path(args.mutants), module)
            by: dict[str, list[tuple[str, str]]] = {}
            for k in names:
                fn = k.split(".")[-1]
                orig = src.get(fn.rsplit("__mutmut_", 1)[0] + "__mutmut_orig", "")
                minus, plus = diff_lines(orig, src.get(fn, ""))
                by.setdefault(classify(minus, plus), []).append((k, " / ".join(plus) or "(line removed)"))
            counts = ", ".join(f"{len(v)} {c}" for c, v in sorted(by.items()))
            print(f"\n### {module}: {len(names)} survived ({counts})\n")
            for c in sorted(by, key=lambda c: (c != "examine", c)):
                what = EQUIVALENT.get(c) or (MESSAGE if c == "message" else "to examine")
                print(f"\n{c}: {what}\n")
                for k, line in by[c]:
                    print(f"- `{k.split('.')[-1]}`: `{line[:140]}`")
    return 0


if __name__ == "__main__":
    sys.exit(main())
