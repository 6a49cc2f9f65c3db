"""Build the association tree (SPEC §8) of a cost matrix and print it as JSON.

The cost file (JSON, '-' for stdin) is either a bare N×N array of c(j, k) or an object
{"costs": [[...], ...], ...}. The matrix must be square, finite, non-negative and symmetric
(|c(j,k) − c(k,j)| ≤ 1e-12 · max(1, |c(j,k)|, |c(k,j)|)); its diagonal is ignored.

The tree always goes to stdout as the SPEC §8 JSON object: one group per line by default, one
compact line with --json (same content). --cost is only the label recorded in the tree;
without it the file's own "cost" label is kept if it has a valid one, else "quantity".

Example:
  camsel tree --costs C.json --first-level greedy --cost static
"""

from __future__ import annotations

import argparse
import json
import sys

from camsel.config import COSTS, FIRST_LEVELS
from camsel.errors import InputError

HELP = "build the association tree of a cost matrix (SPEC §8) and print it as JSON"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--costs", required=True, metavar="FILE",
                        help="cost matrix, JSON: an N×N array or {\"costs\": [[...]]}; '-' = stdin")
    parser.add_argument("--first-level", required=True, choices=FIRST_LEVELS,
                        help="level-0 pairing: greedy (the report's association) or max (highest)")
    parser.add_argument("--cost", choices=COSTS, default=None,
                        help="label of the cost function recorded in the tree (default: the file's "
                             "\"cost\" if any, else quantity)")


def _read_costs(path: str) -> tuple[object, str | None]:
    """The raw matrix and the file's cost label (None if absent) from a JSON file or stdin."""
    try:
        if path == "-":
            text = sys.stdin.read()
        else:
            with open(path, encoding="utf-8") as fh:
                text = fh.read()
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
        raise InputError(f"cannot read cost file {path!r}: {reason}") from None
    try:
        data = json.loads(text)  # accepts NaN/Infinity; the matrix check rejects them
    except ValueError as exc:
        reason = str(exc).splitlines()[0]
        raise InputError(f"cost file {path!r} is not valid JSON: {reason}") from None
    if isinstance(data, dict):
        if "costs" not in data:
            raise InputError(f"cost file {path!r} is an object without a \"costs\" key")
        label = data.get("cost")
        return data["costs"], label if label in COSTS else None
    if isinstance(data, list):
        return data, None
    raise InputError(f"cost file {path!r} must hold an N×N array or {{\"costs\": [[...]]}}")


def _readable(tree: dict) -> str:
    """The tree as JSON with one line per group (json.dumps(indent=...) gives one per number)."""
    head = ", ".join(f"{json.dumps(k)}: {json.dumps(tree[k])}" for k in tree if k != "levels")
    levels = ",\n".join(
        "  [" + ",\n   ".join(json.dumps(g, allow_nan=False) for g in level) + "]"
        for level in tree["levels"])
    return f"{{{head},\n \"levels\": [\n{levels}\n ]}}"


def run(args: argparse.Namespace) -> int:
    from coordinator.tree import association_tree, tree_to_json

    matrix, label = _read_costs(args.costs)
    cost = args.cost or label or "quantity"
    tree = association_tree(matrix, first_level=args.first_level, cost=cost)
    print(tree_to_json(tree) if args.json else _readable(tree))
    return 0
