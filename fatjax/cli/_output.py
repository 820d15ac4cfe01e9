"""What a command prints: its result as one JSON object on stdout."""

from __future__ import annotations

import json
import sys


def print_json(value) -> None:
    from ..export import jsonable  # here, not at the top: --help loads no numpy

    json.dump(jsonable(value), sys.stdout, indent=2)
    sys.stdout.write("\n")
