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
from camsel.runspec import RunParams
from sim.motion import add_motion_arguments

HELP = "run the report's experiment grid: CSV, summary and figures"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--grid", choices=("paper", "small", "variants"), default="paper",
                        help="which grid (default paper; variants: every variant beyond the "
                             "report against it, offline and distributed)")
    parser.add_argument("--repeats", type=int, default=5,
                        help="seeds per cell, >= 1 (default 5)")
    parser.add_argument("--out", default="experiment-out", metavar="DIR",
                        help="output directory (default ./experiment-out)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames per world, levels averaged over them (default 1; 20 with "
                             "--grid variants)")
    parser.add_argument("--jobs", type=int, default=None,
                        help=f"worker processes (default the core count, {os.cpu_count()})")
    add_motion_arguments(parser)  # a take replaces the grid's marker counts by its M
    parser.add_argument("--marker-radius", type=float, default=RunParams.marker_radius, metavar="M",
                        help="radius of a marker in metres, > 0 (default "
                             f"{RunParams.marker_radius}; as for camsel simulate)")
    parser.add_argument("--rate", type=float, default=None,
                        help="with --markers-from: Hz the take is resampled to (default its own)")
    parser.add_argument("--match", "--reconstruct", choices=("off", "geometry", "identity"),
                        default="off",
                        help="grids paper and small: also rebuild every frame's markers in 3D "
                             "along each variant's tree, as `camsel simulate --match` does, beside "
                             "all camera pairs and the oracle on the same rays: recall, ghosts, RMS "
                             "mm and ray tests per variant in runs.csv and summary.md (its ms in "
                             "summary.md only: runs.csv stays the same on any machine; default "
                             "off; all pairs grows as cameras³ × markers: ~0.15 s a frame at N = 20, "
                             "M = 300, not run where over 30 s a frame)")
    v = parser.add_argument_group("--grid variants")
    v.add_argument("--variants", default=None, metavar="LIST",
                   help="comma-separated variants (default all: "
                        f"{', '.join(_variant_names())})")
    v.add_argument("--rig", default=None, metavar="FILE",
                   help="one real rig instead of the report's grid (with --markers-from: a real "
                        "take on it)")
    v.add_argument("--latency-frames", type=int, default=300, metavar="F",
                   help="frames of each variant's distributed run (20 cameras, 300 markers, "
                        "lock-step) for the latency; 0 skips it (default 300)")
    v.add_argument("--small", action="store_true", help="a tiny grid (tests)")


def _variant_names() -> list[str]:
    from sim.variants import VARIANTS
    return list(VARIANTS)


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        raise InputError(f"--repeats must be >= 1, got {args.repeats}")
    if args.frames is not None and args.frames < 1:
        raise InputError(f"--frames must be >= 1, got {args.frames}")
    if args.latency_frames < 0:
        raise InputError(f"--latency-frames must be >= 0, got {args.latency_frames}")
    if not args.marker_radius > 0:  # (NaN too)
        raise InputError(f"--marker-radius must be > 0, got {args.marker_radius}")
    if args.grid == "variants":
        if args.match != "off":
            raise InputError("--match is an option of the grids paper and small")
        return _run_variants(args)
    if args.rig is not None or args.variants is not None:
        raise InputError("--rig and --variants are options of --grid variants")
    args.frames = args.frames or 1
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    from camsel_cli.commands._params import motion_params
    from sim.experiment import run_experiment

    motion = motion_params(args) if args.markers_from is not None else None
    if motion is None and (args.markers_transform or args.markers_loop or args.rate is not None):
        raise InputError("--markers-transform, --markers-loop and --rate need --markers-from")
    from camsel_cli.progress import enabled, progress
    from sim.experiment import grid_tasks

    worlds = len(grid_tasks(args.grid, args.repeats, args.frames, args.seed, motion=motion,
                            marker_radius=args.marker_radius))
    try:
        with progress(worlds, f"camsel experiment {args.grid}", enabled(args), "world") as bar:
            summary = run_experiment(args.grid, args.repeats, args.out, frames=args.frames,
                                     jobs=args.jobs, base_seed=args.seed, motion=motion,
                                     on_task=bar.update, marker_radius=args.marker_radius,
                                     match=args.match)
    except OSError as exc:
        raise InputError(f"cannot write to {args.out}: {exc.strerror}") from None
    return _finish(args, summary)


def _finish(args: argparse.Namespace, summary: dict, table: str | None = None, wall: str = "",
            runs_are: str = "each world under every cost, first level and rays") -> int:
    """Write the report page, then print the summary (JSON, or ``table`` and the outputs);
    ``runs_are``: what one run of the grid is, beside their count."""
    _write_report(args.out, summary)
    if args.json:
        print(json.dumps(summary))
        return 0
    if table is not None:
        print(table)
    print(f"wrote {', '.join(summary['outputs'])}")
    print(f"{summary['worlds']} worlds (a rig and its markers each), {summary['runs']} runs "
          f"({runs_are}) in {summary['wall_seconds']:.1f} s{wall}")
    return 0


def _write_report(out: str, summary: dict) -> None:
    """DIR/report.html of runs.csv, added to the outputs; a view: its failure is a warning."""
    import sys

    from camsel_cli.report import write_experiment_report
    try:
        summary["outputs"].append(str(write_experiment_report(out)))
    except Exception as exc:  # noqa: BLE001 - the grid's results are written whatever the page does
        print(f"camsel experiment: warning: no report.html ({exc})", file=sys.stderr)


def _run_variants(args: argparse.Namespace) -> int:
    import sys

    from camsel_cli import variants
    from camsel_cli.commands._params import check_rig, motion_params
    from camsel_cli.progress import enabled, progress
    from sim.limits import check_params
    from sim.simulate import make_rig
    from sim.variants import VARIANTS, format_table, variant_worlds

    args.frames = args.frames or 20
    base = None
    if args.rig is not None or args.markers_from is not None:
        fields = motion_params(args) if args.markers_from is not None else {}
        base = check_params(RunParams(rig=args.rig, frames=args.frames, seed=args.seed,
                                      marker_radius=args.marker_radius, **fields))
        if args.rig is not None:
            check_rig(make_rig(base), args.rig, False)
    names = args.variants.split(",") if args.variants else list(VARIANTS)
    try:
        worlds = variant_worlds(args.repeats, args.frames, args.seed, args.small, base, names)
    except ValueError as exc:
        raise InputError(f"--variants: {exc} (known: {', '.join(VARIANTS)})") from None

    def echo(line: str) -> None:
        if not args.json:
            print(line, file=sys.stderr)

    try:
        with progress(len(worlds), "camsel experiment variants", enabled(args), "world") as bar:
            summary = variants.run(args, base, worlds, names, bar.update, echo)
    except OSError as exc:
        raise InputError(f"cannot write to {args.out}: {exc.strerror}") from None
    return _finish(args, summary, format_table(summary["table"]), " offline",
                   "each world under every variant, with 2 and 3 rays")
