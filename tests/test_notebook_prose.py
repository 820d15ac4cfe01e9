"""The notebooks' text cannot drift from their outputs.

The site renders the notebooks from their stored outputs, without executing them. A number
that a computation gives is therefore written by the cell that computes it: a cell tagged
`prose` renders its sentences with `IPython.display.Markdown` from the values computed above
it, so that executing the notebook again rewrites the text with the numbers. A markdown cell
keeps the setup's facts only, in code spans (`N = 2`, `t1 = 10 s`, `1e-2`) or in `ALLOWED`
below; the heuristic of `stated_numbers` finds any other number it states. The stored
outputs must come from one run, top to bottom, so that the text and the tables beside it are
from the same computation.
"""

import pathlib
import re

import nbformat
import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))

# What a markdown cell may state in its prose, per notebook: facts of the setup or of the
# method, never a measurement.
ALLOWED = {
    "02_montecarlo": {
        "95 %": "the level of every interval fatjax gives",
        "0 %": "where intervals matter (near 0 % and 100 %), not a result",
        "100 %": "where intervals matter (near 0 % and 100 %), not a result",
    },
    "06_why_fat_stalls": {
        "100 %": "the converged fraction the argument rules out, not a result",
    },
}

# Numbers a sentence could have copied from an output: percentages, decimals, scientific
# notation, thousands-separated integers and factors ("3x"). Small integers (N = 2, Fig. 4,
# notebook 3) are not caught: they name things more often than they measure them.
NUMBER = re.compile(
    r"\d+(?:\.\d+)?\s?%"  # 12.8 %, 95%
    r"|\d{1,3}(?:,\d{3})+(?!\d)"  # 1,070
    r"|\d+(?:\.\d+)?x\b"  # 3x, 1.5x
    r"|\d*\.\d+(?:e[-+]?\d+)?"  # 0.5, 5.23, 1.7e-2
    r"|\d+e[-+]?\d+"  # 7e-2
)
# What is not prose: fenced and indented code blocks, code spans, HTML comments, link targets.
NOT_PROSE = re.compile(
    r"```.*?```|~~~.*?~~~|`[^`]*`|<!--.*?-->|\]\([^)]*\)|(?:\A|\n\n)(?:(?: {4}|\t)[^\n]*(?:\n|\Z))+",
    re.S,
)


def stated_numbers(markdown: str) -> list[str]:
    """The numbers `markdown` states outside code, as written."""
    return NUMBER.findall(NOT_PROSE.sub(" ", markdown))


def _markdown_cells(path):
    return [cell for cell in nbformat.read(path, as_version=4).cells if cell.cell_type == "markdown"]


def test_stated_numbers_finds_measurements_and_skips_code():
    text = (
        "Converged: 12.8 % of 2,048 (about 1,070 needed), the error 0.5 m, cut by 3x and 1.5x, "
        "y near 7e-2, 95% sure.\n\n"
        "Facts in code: `N = 2`, `t1 = 10 s`, `tol = 1e-2`, `0.05`; plain integers: Fig. 4, notebook 3.\n"
        "```\nx = 0.25 * 4.5\n```\n"
        "<!-- 9.9 % -->[the page](https://example.org/v1.2/page)\n\n"
        "    y' = 0.3 cos(theta)\n"
    )
    assert stated_numbers(text) == ["12.8 %", "2,048", "1,070", "0.5", "3x", "1.5x", "7e-2", "95%"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[path.stem for path in NOTEBOOKS])
def test_markdown_states_no_measured_number(path):
    allowed = ALLOWED.get(path.stem, {})
    stated = {
        cell.get("id"): [n for n in stated_numbers(cell.source) if n not in allowed] for cell in _markdown_cells(path)
    }
    stated = {cell: numbers for cell, numbers in stated.items() if numbers}
    assert not stated, (
        f"{path.name}: markdown cells state numbers that nothing computes {stated}: print them from the cell "
        "that computes them (a code cell tagged 'prose' rendering IPython.display.Markdown), or put a fact "
        "of the setup in a code span or in ALLOWED"
    )


@pytest.mark.parametrize("stem", sorted(ALLOWED))
def test_allowed_numbers_are_still_stated(stem):
    (path,) = [path for path in NOTEBOOKS if path.stem == stem]
    stated = {n for cell in _markdown_cells(path) for n in stated_numbers(cell.source)}
    assert set(ALLOWED[stem]) <= stated, f"{path.name} no longer states {set(ALLOWED[stem]) - stated}: drop them"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[path.stem for path in NOTEBOOKS])
def test_stored_outputs_are_one_run(path):
    code = [cell for cell in nbformat.read(path, as_version=4).cells if cell.cell_type == "code"]
    counts = [cell.execution_count for cell in code]
    assert counts == list(range(1, len(code) + 1)), f"{path.name}: not executed top to bottom in one kernel: {counts}"
    errors = [cell.get("id") for cell in code for output in cell.outputs if output.output_type == "error"]
    assert not errors, f"{path.name}: stored errors in cells {errors}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[path.stem for path in NOTEBOOKS])
def test_prose_cells_store_their_text(path):
    cells = nbformat.read(path, as_version=4).cells
    prose = [cell for cell in cells if "prose" in cell.metadata.get("tags", [])]
    for cell in prose:
        assert cell.cell_type == "code" and "display(Markdown(" in cell.source, cell.get("id")
        rendered = [output for output in cell.outputs if "text/markdown" in output.get("data", {})]
        assert len(rendered) == 1, f"{path.name}, cell {cell.get('id')}: {len(rendered)} rendered texts stored"
        assert re.search(r"\d", rendered[0].data["text/markdown"]), f"{path.name}, cell {cell.get('id')}: no number"
