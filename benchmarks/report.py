"""How the benchmarks print their result: with ``--json`` one JSON object of the public keys
(those not starting with ``_``) on stdout and the table beside it on stderr; otherwise the table."""

from __future__ import annotations

import json
import sys
from typing import Any


def public(result: dict[str, Any]) -> dict[str, Any]:
    """The keys the issue names (the ``_``-prefixed ones are for the table only)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def emit(result: dict[str, Any], table: str, as_json: bool) -> None:
    """Print ``result`` as JSON (and ``table`` on stderr) or ``table`` alone."""
    if as_json:
        print(json.dumps(public(result)))
        print(table, file=sys.stderr)
    else:
        print(table)
