"""The documentation site's generated pages: every public name has a reference entry, the
command-line page lists every subcommand and option the parsers have, and the examples in
the guides run. (CI builds the site itself: `mkdocs build --strict`.)"""

import argparse
import importlib.util
import pathlib
import re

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


@pytest.mark.parametrize("page", ["getting-started.md"])
def test_the_examples_run(page, tmp_path, monkeypatch):
    """Each page's Python examples, run in order in one namespace (at a smaller size where a
    study's `10_000` members would take long)."""
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in _python_blocks(ROOT / "docs" / page):
        exec(compile(block.replace("10_000", "16"), page, "exec"), namespace)  # noqa: S102
    assert (tmp_path / "unicycle.png").exists() and (tmp_path / "unicycle-study.png").exists()
