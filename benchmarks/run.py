"""The benchmark suite: every script, each in a process of its own, its record into DIR, then
the README's speed table from those records.

    python benchmarks/run.py [--quick | --smoke] [--only NAME ...] [--out DIR]
    python benchmarks/run.py --render

- default: every script at full size (about an hour and a half on 2 cores); `--quick` in
  minutes; `--smoke` at tiny sizes, to check that everything runs (its numbers mean nothing).
- `--out DIR` keeps the records (`--out benchmarks/results` publishes them, from a clean
  commit only); without it they go to a temporary folder.
- `--render` rewrites every timing table of the README and the site (`<!-- timing: NAME -->`
  blocks) from the records in benchmarks/results, each with its date, commit and machine.

Scripts whose optional packages are missing (`pip install ".[bench]"`) record that they were
skipped. A script that fails is named, the others still run, and the exit status is 1.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import _common  # noqa: E402
import _timings  # noqa: E402

SCRIPTS = ("baselines", "whole_process", "work_precision", "gradients", "groups", "noise", "mpc")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="smaller sizes, fewer rounds")
    size.add_argument("--smoke", action="store_true", help="tiny sizes: checks that everything runs")
    size.add_argument("--render", action="store_true", help="rewrite the documents' timing tables from the records")
    parser.add_argument("--only", nargs="+", choices=SCRIPTS, metavar="NAME", help=f"of {', '.join(SCRIPTS)}")
    parser.add_argument("--out", help="folder for the records (benchmarks/results publishes)")
    args = parser.parse_args(argv)
    if args.render:
        _common.write_documents("timing", _timings.renderings(_timings.load()))
        return 0
    _common.check_publishable(args.out)
    # Absolute: each script runs in benchmarks/, not where this command was given.
    out = os.path.abspath(args.out) if args.out else tempfile.mkdtemp(prefix="fatjax-benchmarks-")
    flags, failed = ["--quick"] if args.quick else ["--smoke"] if args.smoke else [], []
    for name in args.only or SCRIPTS:
        print(f"[run] {name} {' '.join(flags)}", file=sys.stderr, flush=True)
        done = subprocess.run([sys.executable, os.path.join(HERE, f"{name}.py"), *flags, "--out", out], cwd=HERE)
        if done.returncode != 0:
            failed.append(name)
    tables = _timings.renderings(_timings.load(out))
    if "speed" in tables:
        print(tables["speed"])
    print(f"records in {out}", file=sys.stderr)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
