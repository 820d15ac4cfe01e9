"""Pages of the documentation site built from the code, so that they cannot drift: the API
reference (every name of `fatjax.__all__`, grouped by the module that defines it) and the
command-line reference (every subcommand and option, read off the parsers), and copies of
the figures and notebooks kept elsewhere in the repository. Run by mkdocs-gen-files at
every build; `tests/test_docs.py` checks what it writes."""

from __future__ import annotations

import argparse
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent

# Reference pages: title -> the defining modules they cover (fatjax/__init__.py's table).
API_PAGES = {
    "Simulation": ("_simulate", "_options", "_results", "solvers", "_adjoint"),
    "Plants": ("systems", "_plants"),
    "Controllers": ("controller", "baselines", "gains", "robust", "basis"),
    "Disturbances and samplers": ("disturbances", "noise", "samplers"),
    "Studies": ("_montecarlo", "_settings", "_compare", "_worst_case", "_rare_event"),
    "Analysis": ("analysis",),
    "Devices": ("devices",),
}
MODULES = {
    "fatjax.paper": "The paper's setups",
    "fatjax.zoo": "More plants and setups",
    "fatjax.loss": "Costs and objectives",
    "fatjax.tune": "Tuning",
    "fatjax.statistics": "Statistics",
    "fatjax.export": "Export",
    "fatjax.plot": "Figures",
}
# Public modules shown on another's page: what constrains a tunable parameter, beside tuning.
ALSO_ON = {"fatjax.constraints": "fatjax.tune"}


def api_pages() -> dict[str, str]:
    """`{path: markdown}`: one page per group of `API_PAGES` (each public name of
    `fatjax.__all__` defined there) and one per public module of `MODULES` (with the
    modules `ALSO_ON` shows there)."""
    import fatjax

    where = fatjax._WHERE
    pages, seen = {}, set()
    for title, modules in API_PAGES.items():
        names = sorted(name for name in fatjax.__all__ if where.get(name) in modules)
        seen.update(names)
        body = "\n\n".join(f"::: fatjax.{name}" for name in names)
        pages[f"api/{_slug(title)}.md"] = f"# {title}\n\n{body}\n"
    for module, title in MODULES.items():
        shown = [module, *(other for other, page in ALSO_ON.items() if page == module)]
        body = "\n\n".join(f"::: {name}" for name in shown)
        pages[f"api/{module.split('.')[-1]}.md"] = f"# {title}: `{module}`\n\n{body}\n"
    # Names of a public module (fatjax.Cost is fatjax.loss.Cost) are on that module's page.
    covered = seen | {name for name in fatjax.__all__ if f"fatjax.{where.get(name, name)}" in MODULES | ALSO_ON}
    missing = sorted(name for name in fatjax.__all__ if name not in covered)
    if missing:
        raise RuntimeError(f"public names with no reference page: {missing}; add their module to API_PAGES")
    return pages


def _slug(title: str) -> str:
    return title.lower().replace(" ", "-")


def cli_page() -> str:
    """The command line, from the parsers themselves: each subcommand's usage and options."""
    from fatjax import cli

    lines = [
        "# Command line",
        "",
        "Generated from the parsers (`fatjax COMMAND --help` prints the same). Bad input is one",
        "line on stderr and exit code 2, before any work; a failure of the machine (a full disk,",
        "no coordinator) one line and exit code 1 (a study with `--out` resumes when run again);",
        "a bug in fatjax its traceback, a line asking for a report, and exit code 1.",
        "",
    ]
    for name in cli.COMMANDS:
        parser, _ = cli._parser(name)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
        lines += [f"## `fatjax {name}`", "", sub.description or cli.COMMANDS[name], "", "```text"]
        lines += [sub.format_usage().strip(), "```", "", "| option | meaning |", "| --- | --- |"]
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            flags = ", ".join(f"`{flag}`" for flag in action.option_strings) or f"`{action.dest}`"
            text = (action.help or "").replace("%(default)s", str(action.default)).replace("%%", "%")
            if action.choices and not action.option_strings:
                text = f"one of {', '.join(f'`{choice}`' for choice in action.choices)}" + (f": {text}" if text else "")
            lines.append(f"| {flags} | {text.replace('|', '/')} |")
        lines.append("")
    return "\n".join(lines)


def copies() -> dict[str, pathlib.Path]:
    """Files kept elsewhere that the site shows: the figures (the notebooks' and the
    benchmarks') and the notebooks."""
    figures = [*(ROOT / "notebooks" / "figures").glob("*.png"), *(ROOT / "benchmarks" / "results").glob("*.png")]
    files = {f"figures/{path.name}": path for path in sorted(figures)}
    files |= {f"notebooks/{path.name}": path for path in sorted((ROOT / "notebooks").glob("*.ipynb"))}
    return files


def extending_page() -> str:
    """CONTRIBUTING.md's "How to add" and "Where each idea lives", as the extending guide."""
    text = (ROOT / "CONTRIBUTING.md").read_text()
    where = text[text.index("## Where each idea lives") : text.index("## How to add")]
    how = text[text.index("## How to add") : text.index("## Habits")]
    return "# Your own plant, basis, controller, study\n\n" + how.split("\n", 1)[1] + "\n" + where


def main() -> None:
    import mkdocs_gen_files

    for path, text in api_pages().items():
        with mkdocs_gen_files.open(path, "w") as file:
            file.write(text)
    with mkdocs_gen_files.open("cli.md", "w") as file:
        file.write(cli_page())
    with mkdocs_gen_files.open("guides/extending.md", "w") as file:
        file.write(extending_page())
    for path, source in copies().items():
        with mkdocs_gen_files.open(path, "wb") as file:
            file.write(source.read_bytes())


if __name__ in ("__main__", "<run_path>"):  # run by mkdocs-gen-files; imported by the tests
    main()
