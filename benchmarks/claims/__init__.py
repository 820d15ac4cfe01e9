"""Every result the README and the site state, computed: one claim a result, with the command
that gives it and how it is checked. Results, not timings (those are the benchmarks').

    python benchmarks/claims [--check | --update | --render | --list] [--quick] [--only NAME ...] [--jobs N]

- no flag: measure the claims and print what they give;
- `--check`: measure them again, compare with what is published, and exit 1 naming each claim
  that no longer holds within its tolerance or interval. What is published is
  `benchmarks/results/claims.json` (the numbers, each with its command, date and commit); the
  tables between `<!-- claim: NAME -->` and `<!-- /claim -->` in the README and the site are
  rendered from it, and a table that differs from its rendering fails the check too;
- `--update`: measure, write `claims.json`, rewrite the tables; `--render` only rewrites them;
- `--quick`: the claims marked quick (what CI checks); `--only` names claims; `--jobs N`
  measures N claims at once (a tuning run takes one core; a claim that reads another's
  output starts after it); `--list` lists them with their commands.

A claim is measured as a user gets it: through the CLI where the README gives a command (a
fresh process), in process where it names a function. The checks are tolerances on numbers
the code computes deterministically (rounding-level changes pass, a different answer does
not) and, for a fraction, its published 95 % interval.

One module a family: `paper`, `studies`, `worst_case`, `tuning`, `stall`, `rare`.
"""

from __future__ import annotations

import json
import os
import sys

from . import paper, rare, stall, studies, tuning, worst_case
from ._core import HERE, PUBLISHED, Claim, close, within

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import _common  # noqa: E402

CLAIMS: tuple[Claim, ...] = (
    *paper.CLAIMS,
    *studies.CLAIMS,
    *worst_case.CLAIMS,
    *tuning.CLAIMS,
    *stall.CLAIMS,
    *rare.CLAIMS,
)
RENDERINGS = tuning.RENDERINGS
__all__ = ["CLAIMS", "RENDERINGS", "close", "within", "load_published", "renderings", "stale_documents", "write"]


def load_published(path: str = PUBLISHED) -> dict:
    if not os.path.exists(path):
        return {}
    with open(path) as file:
        return json.load(file)


def renderings(published: dict) -> dict[str, str]:
    """Every table, by its block name, from the published numbers."""
    tables = {c.name: c.render(published[c.name]["values"]) for c in CLAIMS if c.render and c.name in published}
    for name, (sources, render) in RENDERINGS.items():
        if all(source in published for source in sources):
            tables[name] = render({source: published[source]["values"] for source in sources})
    return tables


def stale_documents(published: dict, documents=_common.DOCUMENTS) -> list[str]:
    """Claim blocks that differ from their rendering, or name no claim."""
    return _common.stale("claim", renderings(published), documents)


def write(published: dict) -> None:
    """Rewrite every claim table of the documents, and draw the figures of the claims that have one."""
    _common.write_documents("claim", renderings(published))
    for claim in CLAIMS:
        if claim.draw and claim.name in published:
            claim.draw(published[claim.name]["values"], os.path.join(HERE, "results", f"{claim.name}.png"))
