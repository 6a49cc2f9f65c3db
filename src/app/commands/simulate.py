"""Run the whole pipeline offline (no bus) and score the association tree level by level.

Per frame: render the cameras' blobs, im_overlap on every camera, cost rows over the overlap
graph, assemble C, build the tree, and count the markers reconstructed at each level against the
ground truth (SPEC §9). Prints a per-level table, or with --json the result object.

Example:
  camsel simulate --cameras 50 --markers 300 --cost quantity --first-level greedy --rays 3
"""

from __future__ import annotations

import argparse
import json

from app.commands._params import add_run_arguments, check_rig, params_from_args
from app.progress import enabled as progress_enabled
from app.progress import progress
from sim.limits import check_simulate

HELP = "offline run: simulate frames, build trees, score reconstruction per level"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from sim.simulate import format_levels_table, make_rig, run_simulation

    params = params_from_args(args)
    check_simulate(params)
    check_rig(make_rig(params), params.rig or "the generated rig", args.strict)
    with progress(params.frames, "camsel simulate", progress_enabled(args)) as bar:
        result = run_simulation(params, on_frame=lambda _t: bar.update())
    if args.json:
        print(json.dumps(result))
    else:
        print(format_levels_table(result))
    return 0
