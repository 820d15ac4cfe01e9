"""The documentation site's generated pages: every public name has a reference entry, the
command-line page lists every subcommand and option the parsers have, and the examples in
the guides and in the public docstrings run. (CI builds the site itself: `mkdocs build
--strict`.)"""

import argparse
import importlib.util
import inspect
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax import cli

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def pages():
    spec = importlib.util.spec_from_file_location("gen_pages", ROOT / "docs" / "gen_pages.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_public_name_has_a_reference_entry(pages):
    text = "\n".join(pages.api_pages().values())
    entries = set(re.findall(r"^::: (fatjax[\w.]*)$", text, flags=re.M))
    for name in fatjax.__all__:
        module = f"fatjax.{fatjax._WHERE.get(name, name)}"
        assert f"fatjax.{name}" in entries or module in entries, name


def test_the_command_line_page_lists_every_subcommand_and_option(pages):
    text = pages.cli_page()
    for name in cli.COMMANDS:
        assert f"## `fatjax {name}`" in text
        parser, _ = cli._parser(name)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
        for action in sub._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}`" in text, (name, flag)


def test_the_copies_exist(pages):
    copies = pages.copies()
    assert {f"notebooks/{path.name}" for path in (ROOT / "notebooks").glob("*.ipynb")} <= set(copies)
    assert all(path.exists() for path in copies.values())
    assert "## How to add" not in pages.extending_page() and "### a plant" in pages.extending_page()


def _python_blocks(path: pathlib.Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


DOCS = ROOT / "docs"
# Every page with Python examples: the README, the guides, getting started, the home page, the FAQ.
EXAMPLE_PAGES = [
    "../README.md",
    *sorted(path.relative_to(DOCS).as_posix() for path in DOCS.rglob("*.md") if _python_blocks(path)),
]
# How each page's examples are made small enough to run here in seconds: `(text, smaller)`
# pairs replaced in its Python blocks before they run (a study's members, a tuning's steps,
# a search's budget). Each text must be on its page, so that an edit of the page cannot
# leave it running at full size unnoticed; a page not listed runs as written.
AT_TEST_SIZE = {
    "../README.md": (("4096", "16"), ("1_000", "16")),
    "getting-started.md": (("10_000", "16"),),
    "guides/own-plant.md": (("1_000", "16"),),
    "guides/montecarlo.md": (("100_000", "16"), ("10_000", "16"), ("shape=(41, 41)", "shape=(4, 4)")),
    "guides/noise.md": (("4_000", "16"),),
    "guides/plants-and-baselines.md": (("key(0), 32)", "key(0), 4)"), ('"plain", "polar", "samson"', '"polar"')),
    "guides/tuning.md": (
        ("t1=5.0)", "t1=1.0, n_points=5)"),
        ("key(1), 32)", "key(1), 4)"),
        ("steps=100)", "steps=2, progress=False)"),
        ("10_000", "16"),
    ),
    "guides/worst-case.md": (("budget=512", "budget=28, starts=2"),),
    "guides/rare-events.md": (("n=3000)", "n=20, max_levels=1, t1=1.0)"),),
}
# What a page's examples write, where they say so.
WRITES = {
    "../README.md": ("unicycle.png",),
    "getting-started.md": ("unicycle.png", "unicycle-study.png"),
    "guides/python.md": ("unicycle.png",),
    "guides/montecarlo.md": ("unicycle-study.png", "roa.png", "study-unicycle/config.json"),
}


def test_the_example_pages_are_found():
    assert {"../README.md", "getting-started.md", "guides/own-plant.md", *AT_TEST_SIZE, *WRITES} <= set(EXAMPLE_PAGES)


@pytest.mark.parametrize("page", EXAMPLE_PAGES)
def test_the_examples_run(page, tmp_path, monkeypatch):
    """Each page's Python examples, run in order in one namespace, in a fresh folder, at the
    sizes of `AT_TEST_SIZE`."""
    monkeypatch.chdir(tmp_path)
    blocks = _python_blocks(DOCS / page)
    for text, _ in AT_TEST_SIZE.get(page, ()):
        assert any(text in block for block in blocks), f"{page}: {text!r} is in none of its examples"
    namespace: dict = {}
    for block in blocks:
        for text, smaller in AT_TEST_SIZE.get(page, ()):
            block = block.replace(text, smaller)
        exec(compile(block, page, "exec"), namespace)  # noqa: S102
    for name in WRITES.get(page, ()):
        assert (tmp_path / name).exists(), name


def test_your_own_plant_is_twenty_lines():
    """The page's promise: a new plant defined, simulated and studied in at most 20 lines."""
    (block,) = _python_blocks(DOCS / "guides" / "own-plant.md")
    lines = [line for line in block.splitlines() if line.strip()]
    assert len(lines) <= 20, len(lines)
    assert "ControlAffine(" in block and "fatjax.simulate(" in block and "fatjax.montecarlo(" in block


def _docstring_examples() -> dict[str, str]:
    """Every ```python block in the docstrings of the public API (`fatjax.__all__`, each
    public module's names, and the methods of public classes), by where it is."""
    seen, blocks = set(), {}

    def visit(where, obj):
        # Only fatjax's own objects: not what a class inherits from diffrax or equinox.
        home = obj.__name__ if inspect.ismodule(obj) else getattr(obj, "__module__", None) or ""
        if id(obj) in seen or not home.startswith("fatjax"):
            return
        seen.add(id(obj))
        for i, block in enumerate(re.findall(r"```python\n(.*?)```", inspect.getdoc(obj) or "", flags=re.S)):
            blocks[f"{where}[{i}]"] = inspect.cleandoc(block)
        if inspect.ismodule(obj):
            for name in getattr(obj, "__all__", ()):
                visit(f"{where}.{name}", getattr(obj, name))
        elif inspect.isclass(obj):
            for name, member in vars(obj).items():
                if not name.startswith("_") and callable(member):
                    visit(f"{where}.{name}", member)

    for name in fatjax.__all__:
        visit(f"fatjax.{name}", getattr(fatjax, name))
    visit("fatjax.tune", importlib.import_module("fatjax.tune"))
    return blocks


def test_there_are_docstring_examples():
    examples = _docstring_examples()
    for where in ("fatjax.simulate", "fatjax.montecarlo", "fatjax.compare", "fatjax.worst_case", "fatjax.tune.tune"):
        assert f"{where}[0]" in examples, where


@pytest.mark.parametrize("where", sorted(_docstring_examples()))
def test_docstring_example_runs(where, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace = {"fatjax": fatjax, "jax": jax, "jnp": jnp, "np": np}
    exec(compile(_docstring_examples()[where], where, "exec"), namespace)  # noqa: S102
