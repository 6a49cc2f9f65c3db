"""Run the report's experiment grid and write runs.csv, summary.md and the figures 8 and 9.

Grid `paper`: markers {200, 300, 500} × cameras {20, 50, 100} × rays {2, 3} ×
cost {quantity, quality, static} × first level {greedy, max}, repeated over R seeds
(repeat r uses seed --seed + r). Grid `small` is a tiny version for tests. Each world
(markers, cameras, repeat) is simulated once and scored for all 12 variants; worlds run in a
pool of --jobs processes and the outputs do not depend on --jobs.

Example:
  camsel experiment --grid paper --repeats 5 --out results/paper
"""

from __future__ import annotations

import argparse
import json
import os

from camsel.errors import InputError
from sim.motion import add_motion_arguments

HELP = "run the report's experiment grid: CSV, summary and figures"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--grid", choices=("paper", "small"), default="paper",
                        help="which grid (default paper)")
    parser.add_argument("--repeats", type=int, default=5,
                        help="seeds per cell, >= 1 (default 5)")
    parser.add_argument("--out", default="experiment-out", metavar="DIR",
                        help="output directory (default ./experiment-out)")
    parser.add_argument("--frames", type=int, default=1,
                        help="frames per world, levels averaged over them (default 1)")
    parser.add_argument("--jobs", type=int, default=None,
                        help=f"worker processes (default the core count, {os.cpu_count()})")
    add_motion_arguments(parser)  # a take replaces the grid's marker counts by its M
    parser.add_argument("--rate", type=float, default=None,
                        help="with --markers-from: Hz the take is resampled to (default its own)")


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        raise InputError(f"--repeats must be >= 1, got {args.repeats}")
    if args.frames < 1:
        raise InputError(f"--frames must be >= 1, got {args.frames}")
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    from app.commands._params import motion_params
    from sim.experiment import run_experiment

    motion = motion_params(args) if args.markers_from is not None else None
    if motion is None and (args.markers_transform or args.markers_loop or args.rate is not None):
        raise InputError("--markers-transform, --markers-loop and --rate need --markers-from")
    from app.progress import enabled, progress
    from sim.experiment import grid_tasks

    worlds = len(grid_tasks(args.grid, args.repeats, args.frames, args.seed, motion=motion))
    try:
        with progress(worlds, f"camsel experiment {args.grid}", enabled(args), "world") as bar:
            summary = run_experiment(args.grid, args.repeats, args.out, frames=args.frames,
                                     jobs=args.jobs, base_seed=args.seed, motion=motion,
                                     on_task=bar.update)
    except OSError as exc:
        raise InputError(f"cannot write to {args.out}: {exc.strerror}") from None
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {', '.join(summary['outputs'])}")
        print(f"{summary['worlds']} worlds, {summary['runs']} runs, "
              f"{summary['wall_seconds']:.1f} s")
    return 0
