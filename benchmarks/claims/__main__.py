"""`python benchmarks/claims`: measure, check, publish or render the claims (see the package's docstring)."""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import json
import os
import sys
import tempfile

if __package__ in (None, ""):  # run as `python benchmarks/claims`: the package is benchmarks/claims
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    __package__ = "claims"

import _common  # noqa: E402

import claims  # noqa: E402
from claims import tuning  # noqa: E402
from claims._core import PUBLISHED  # noqa: E402


def measured(selected, jobs: int = 1):
    """`(claim, values or the exception it raised)` for each claim as it finishes, up to `jobs`
    at once (a claim's work is mostly `fatjax tune` processes, a core each). A claim starts
    once the claims it reads (`after`) among `selected` have finished; if one of those failed,
    it fails too, as it would read their outputs of before."""
    names = {claim.name for claim in selected}

    def measure(claim):
        try:
            return claim, claim.measure()
        except Exception as error:  # reported by the caller: a claim that cannot be measured
            return claim, error

    pending, running, finished, failed = list(selected), set(), set(), set()
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        while pending or running:
            ready = [c for c in pending if all(n in finished or n not in names for n in c.after)]
            if not ready and not running:
                raise ValueError(f"claims that read each other: {', '.join(c.name for c in pending)}")
            for claim in ready:
                pending.remove(claim)
                if broken := [n for n in claim.after if n in failed]:
                    failed.add(claim.name)
                    finished.add(claim.name)
                    yield claim, RuntimeError(f"it reads {', '.join(broken)}, which could not be measured")
                else:
                    running.add(pool.submit(measure, claim))
            if not running:
                continue
            done, running = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in done:
                claim, values = future.result()
                finished.add(claim.name)
                if isinstance(values, Exception):
                    failed.add(claim.name)
                yield claim, values


def _unmeasured(error: Exception) -> str:
    return f"could not be measured: {type(error).__name__}: {error}"


def check(selected, published: dict, jobs: int = 1) -> dict[str, list[str]]:
    """`{name: problems}` for the claims of `selected` that no longer hold (one never
    published, or one that fails to run, fails), in their order."""
    failures = {claim.name: ["not published: run --update"] for claim in selected if claim.name not in published}
    for claim, values in measured([c for c in selected if c.name in published], jobs):
        if isinstance(values, Exception):
            failures[claim.name] = [_unmeasured(values)]
        elif problems := claim.check(published[claim.name]["values"], values):
            failures[claim.name] = problems
    return {claim.name: failures[claim.name] for claim in selected if claim.name in failures}


def _publish(claim, values, stamp: dict) -> dict:
    """`claims.json` with this claim's values, written as soon as measured (a long update cut
    short keeps what it finished), into what is published now (another run may have written)."""
    published = claims.load_published() | {claim.name: {"command": claim.command, **stamp, "values": values}}
    with open(f"{PUBLISHED}.tmp", "w") as file:
        json.dump(published, file, indent=1)
        file.write("\n")
    os.replace(f"{PUBLISHED}.tmp", PUBLISHED)
    claims.write(published)
    return published


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python benchmarks/claims", description=claims.__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="measure again and compare with what is published")
    mode.add_argument("--update", action="store_true", help="measure, publish, rewrite the tables")
    mode.add_argument("--render", action="store_true", help="rewrite the tables from what is published")
    mode.add_argument("--list", action="store_true", help="list the claims and their commands")
    parser.add_argument("--quick", action="store_true", help="only the quick claims (what CI checks)")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="only these claims")
    parser.add_argument("--jobs", type=int, default=1, metavar="N", help="claims measured at once (default 1)")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be a positive integer, got {args.jobs}")
    selected = [c for c in claims.CLAIMS if (not args.quick or c.quick) and (not args.only or c.name in args.only)]
    if args.only and len(selected) != len(set(args.only)):
        parser.error(f"--only names claims of {', '.join(c.name for c in claims.CLAIMS)}")
    if args.list:
        for claim in selected:
            print(f"{claim.name}{' (quick)' if claim.quick else ''}: {claim.command}")
        return 0
    published = claims.load_published()
    if args.render:
        claims.write(published)
        return 0
    if not args.update:
        tuning.params_folder = tempfile.mkdtemp(prefix="fatjax-claims-")
    if args.check:
        failures = check(selected, published, args.jobs)
        stale = claims.stale_documents(published)
        for name, problems in failures.items():
            print(f"FAILS {name}:", *problems, sep="\n  ")
        for problem in stale:
            print(f"STALE {problem}")
        for claim in selected:
            if claim.name not in failures:
                print(f"holds {claim.name}")
        return 1 if failures or stale else 0
    stamp = {"date": datetime.date.today().isoformat(), "commit": _common.commit()}
    unmeasured = []
    for claim, values in measured(selected, args.jobs):
        if isinstance(values, Exception):
            print(f"FAILS {claim.name}: {_unmeasured(values)}", flush=True)
            unmeasured.append(claim.name)
            continue
        print(f"{claim.name}: {claim.command}", flush=True)
        print(json.dumps(values, indent=1) if claim.render is None else claim.render(values), flush=True)
        if args.update:
            published = _publish(claim, values, stamp)
    return 1 if unmeasured else 0


if __name__ == "__main__":
    sys.exit(main())
