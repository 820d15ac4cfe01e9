"""The `fatjax` command. Each subcommand is a module here with `add_parser` and `run`."""

from __future__ import annotations

import importlib
import sys

from ._common import ArgumentParser, UsageError

COMMANDS = ("paper", "simulate", "check", "compare", "montecarlo", "tune")


def main(argv=None) -> int:
    parser = ArgumentParser(
        prog="fatjax", description="Simulate, study and tune the FAT controller for nonholonomic robots."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=ArgumentParser)
    modules = {name: importlib.import_module(f".{name}", __name__) for name in COMMANDS}
    for name, module in modules.items():
        module.add_parser(subparsers)
    try:
        args = parser.parse_args(argv)
        import jax

        # The CLI is an application, so it may choose float64 for the whole process.
        jax.config.update("jax_enable_x64", True)
        return modules[args.command].run(args) or 0
    except (UsageError, ValueError, TypeError) as error:
        prog = getattr(error, "prog", "fatjax")
        print(f"{prog}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fatjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
