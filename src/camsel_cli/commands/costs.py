"""Compute the static cost matrix of a rig (SPEC §4, §7) and write it as a JSON N×N array.

c(j, k) = |sin θ_jk| · |V_j ∩ V_k|, from the space partition of the rig's volume; the matrix is
symmetric with a zero diagonal and feeds `camsel tree --costs`. Only `static` needs no frames;
the dynamic costs (quantity, quality) come from `camsel simulate`.
Example: camsel costs --rig rig.json --cost static --out C.json
         camsel tree --costs C.json --cost static
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from camsel.errors import InputError
from camsel.rigio import load_rig
from camsel_cli.commands._params import add_strict_argument, check_rig

HELP = "compute the static cost matrix of a rig file (JSON N×N array for `camsel tree`)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", required=True, metavar="FILE", help="rig JSON file (SPEC §3)")
    parser.add_argument("--cost", choices=("static",), default="static",
                        help="cost function; only 'static' is defined without frames")
    parser.add_argument("--out", metavar="FILE", help="file to write (default: stdout)")
    parser.add_argument("--cap", type=int, metavar="K",
                        help="keep only each camera's K strongest overlaps (overlap graph cap)")
    add_strict_argument(parser)


def run(args: argparse.Namespace) -> int:
    from camnode.cost import static_matrix
    from camnode.partition import overlap_counts, overlap_graph, space_partition

    if args.cap is not None and args.cap < 0:
        raise InputError(f"--cap must be >= 0, got {args.cap}")
    rig = load_rig(args.rig)  # RigError is an InputError: one line, exit 2
    check_rig(rig, args.rig, args.strict)
    part = space_partition(rig)
    adj = overlap_graph(overlap_counts(part), cap=args.cap) if args.cap is not None else None
    C = static_matrix(part, rig.optical_axes, adj)
    text = json.dumps(C.tolist())
    if args.out is None:
        sys.stdout.write(text + "\n")
        return 0
    try:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    except OSError as exc:
        raise InputError(f"cannot write {args.out} ({exc.strerror})") from None
    sizes = part.sum(axis=1)
    summary = {"n_cameras": rig.n_cameras, "cost": "static", "out": str(args.out),
               "cap": args.cap, "edges": int(np.count_nonzero(np.triu(C > 0, 1))),
               "voxel_set": {"min": int(sizes.min()), "max": int(sizes.max())}}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {args.out}: {rig.n_cameras}×{rig.n_cameras} static costs, "
              f"{summary['edges']} camera pairs with a positive cost")
    return 0
