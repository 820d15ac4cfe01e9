"""Comments and docstrings say why, never how much: no measurement (a speed ratio, a
duration measured, a percentage of speed or time) and no date in fatjax's comments and
docstrings. A measurement goes stale with the next machine or commit and the benchmarks
page has it with its date and machine; a date is history, which `git log` keeps.

Comments are read with `tokenize` and docstrings with `ast`, so string literals that are
data (an error message, a plot title) are not read. Physical quantities of the models and
defaults (`t1 = 10 s`, `dt = 1e-3 s`, `1 m/s`) are not measurements: seconds are flagged
only where something took, spent or cost them."""

from __future__ import annotations

import ast
import io
import pathlib
import re
import tokenize

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "fatjax"

_DIGITS = r"\d+(?:[.,]\d+)*"
_NUMBER = r"(?<![\w.])" + _DIGITS  # not the tail of a word or of another number
_PATTERNS = {
    # `3x`, `2-3x`, `0.97x`, `1.2x to 1.3x`, `15-19x`; not `3x3`, `3 x 3` or `0x1f`, nor a factor
    # applied to a setting ("100x tighter tolerances", "10x the step budget").
    "ratio": re.compile(_NUMBER + r"(?:\s*(?:-|to)\s*\d+(?:\.\d+)?)?[x×](?![\w])(?!\s+(?:tighter|looser|the\s+step))"),
    # Sub-second units are never a model's parameter here: always a timing.
    "time": re.compile(_NUMBER + r"\s*(?:ms|us|µs|μs|ns)(?![\w/])"),
    # A compiled program's kernels counted: "54 kernels against 86", "118 kernels".
    "kernel count": re.compile(_NUMBER + r"\s+(?:more\s+|fewer\s+)?kernels\b"),
    # Seconds, minutes, hours only where they were spent: "took 3 s", "in 3 s", "3 s a step".
    "duration": re.compile(
        r"\b(?:took|takes|take|taking|spent|spends|spend|costs?|costing|in|wait(?:s|ed)?)\s+"
        r"(?:about\s+|under\s+|over\s+|some\s+)?" + _DIGITS + r"\s*"
        r"(?:s|sec|secs|seconds?|min|minutes?|h|hours?)(?![\w/])"
        r"|" + _NUMBER + r"\s*(?:s|seconds?)\s+(?:a|per|each)\s+(?:step|member|run|call|rollout|chunk)\b"
    ),
    # "30 % faster", "13 % less CPU time", "about 11 % fewer steps", "faster by 20 %".
    "percentage of speed or time": re.compile(
        _NUMBER + r"\s*%\s+(?:\w+\s+){0,2}?(?:faster|slower|quicker|cheaper|less|more|fewer|of\s+(?:the\s+)?"
        r"(?:time|run|cost|wall|step))\b"
        r"|\b(?:faster|slower|quicker|cheaper)\s+(?:\w+\s+)?by\s+(?:about\s+)?" + _DIGITS + r"\s*%"
    ),
    # `2026-12-24`, `12-22` (a two-digit month and day), "since 12-18", "on 3-14".
    "date": re.compile(
        r"(?<![\w.-])\d{4}-\d{2}-\d{2}(?![\w.])"
        r"|(?<![\w.+-])(?:0[1-9]|1[0-2])-(?:0[1-9]|[12]\d|3[01])(?![\w.]|-\d)"
        r"|\b(?:since|until|till|on|as\s+of|dated)\s+\d{1,2}-\d{1,2}(?![\w.]|-\d)"
    ),
}


def _flat(text: str) -> tuple[str, list[tuple[int, int]]]:
    """`text` with its lines joined and its whitespace single spaces (so that a number
    and its unit on two lines are found), and `(offset, line)` where each word starts."""
    words, starts, offset = [], [], 0
    for line, content in enumerate(text.split("\n")):
        for word in content.split():
            starts.append((offset, line))
            words.append(word)
            offset += len(word) + 1
    return " ".join(words), starts


def measurements(text: str) -> list[tuple[int, str, str]]:
    """`(line, kind, matched text)` for each measurement or date in `text`, `line`
    counted from 0 where the match starts."""
    flat, starts = _flat(text)
    found = []
    for kind, pattern in _PATTERNS.items():
        for match in pattern.finditer(flat):
            line = max((line for offset, line in starts if offset <= match.start()), default=0)
            found.append((line, kind, match.group(0)))
    return sorted(found)


def _comments(source: str) -> list[tuple[int, str]]:
    """`(first line, text)` of each run of consecutive comment lines."""
    runs: list[tuple[int, list[str]]] = []
    last = None
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type != tokenize.COMMENT:
            continue
        line = token.start[0]
        if last is not None and line == last + 1:
            runs[-1][1].append(token.string.lstrip("#"))
        else:
            runs.append((line, [token.string.lstrip("#")]))
        last = line
    return [(line, "\n".join(texts)) for line, texts in runs]


def _docstrings(source: str) -> list[tuple[int, str]]:
    """`(first line, text)` of each module, class and function docstring."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    found.append((body[0].lineno, body[0].value.value))
    return found


def offenders(path: pathlib.Path, root: pathlib.Path = ROOT) -> list[str]:
    """`file:line: kind: text` for each measurement or date in `path`'s comments and
    docstrings, at the line where the offending text starts."""
    source = path.read_text()
    name = path.relative_to(root).as_posix()
    found = set()
    for first, text in _comments(source) + _docstrings(source):
        lines = text.split("\n")
        for line, kind, hit in measurements(text):
            found.add((first + line, f"{name}:{first + line}: {kind} {hit!r}: {lines[line].strip()}"))
    return [entry for _, entry in sorted(found)]


@pytest.mark.parametrize(
    ("text", "kinds"),
    [
        ("54 kernels against 86 took 0.3 us", {"kernel count", "time"}),
        ("2-3x faster under vmap", {"ratio"}),
        ("0.97x the default's time", {"ratio"}),
        ("the same statistics at 15-19x the cost", {"ratio"}),
        ("since 12-22 the step control is PI", {"date"}),
        ("measured 2026-12-24 on this machine", {"date"}),
        ("the benchmark of 12-18", {"date"}),
        ("7.1 against 3.6 ms on the unicycle", {"time"}),
        ("about 5 µs a member", {"time"}),
        ("a study took 1.2 s", {"duration"}),
        ("done in 3 s", {"duration"}),
        ("about 10 s a step", {"duration"}),
        ("about 30 % faster on one thread", {"percentage of speed or time"}),
        ("13 % less CPU time", {"percentage of speed or time"}),
        ("about 11 % fewer steps than diffrax's", {"percentage of speed or time"}),
        ("the rolling ball's step, 118 kernels against 94", {"kernel count"}),
    ],
)
def test_a_measurement_is_flagged(text, kinds):
    assert {kind for _, kind, _ in measurements(text)} == kinds, text


@pytest.mark.parametrize(
    "text",
    [
        "t1 = 10 s",
        "rtol 1e-6",
        "order 2",
        "a speed in m/s",
        "fixed steps of dt = 1e-3 s",
        "a 3x3 grid of bumps",
        "bumps on a 3 x 3 x 3 grid",
        "solved again at 100x tighter tolerances",
        "the paper's eqs. (2)-(3) and (11)-(13)",
        "its 95 % Wilson interval",
        "the radius +-10%",
        "float64, 0x7ff0 bits",
        "seeds 0-4, quantiles p50 and p99",
        "halves h otherwise, 1-based indices",
    ],
)
def test_a_physical_quantity_is_not_flagged(text):
    assert measurements(text) == [], text


def test_the_detector_reads_comments_and_docstrings_only(tmp_path):
    path = tmp_path / "module.py"
    path.write_text(
        '"""A module.\n\nIts step is 2-3x\nfaster."""\n'
        "MESSAGE = 'took 3 ms'  # a string that is data: not read\n"
        "\n"
        "def f():\n"
        "    # a number and its unit on two lines: it took 4\n"
        "    # ms\n"
        "    return 1\n"
    )
    found = offenders(path, root=tmp_path)
    assert [entry.split(": ")[0] for entry in found] == ["module.py:3", "module.py:8"], found


def test_fatjax_says_why_not_how_much():
    """Every comment and docstring of fatjax/ is free of measurements and dates: where a
    number matters to a reader, the benchmarks page has it (docs/benchmarks.md)."""
    found = [entry for path in sorted(PACKAGE.rglob("*.py")) for entry in offenders(path)]
    assert found == [], "measurements or dates in comments and docstrings:\n" + "\n".join(found)
