"""Write a self-contained HTML report of a run, experiment or profile folder (one file; opens with
no network).

The kind of folder is told by what it holds: results.json (a run of `camsel launch` or `simulate
--out`), runs.csv (`camsel experiment`) or profile.json (`camsel profile`).

A run directory holds results.json, rig.json, and trees.jsonl with --save-trees. Its page holds
the run's parameters, a 3D view of the volume, the cameras (optical axes, view pyramids on a
toggle, coloured by the tree's level-0 groups) and the markers of one frame (re-generated offline
from the params: same seed, same world) coloured by status, the association tree of that frame,
the per-level reconstruction rate and unmatched markers, the latency per stage and the end-to-end
CDF, and the drops, skips and faults. A run that reconstructed (markers.c3d and truth.c3d beside
results.json) also shows its reconstruction scores (tree, all pairs, oracle) and the frame with the
most reconstructed points over its true markers, ghosts and missed markers marked.

An experiment's page holds the grid, a per-variant table (cumulative share after levels 0/1/2,
area, zero-rate levels; a selector per variant column of runs.csv) and figures 8 and 9 (any level
metric per level, cameras or markers varied). A profile's page holds the stages per percentile,
the end-to-end CDF (real against the bus floor) and the CPU per role.

Examples:
  camsel report results/launch-r1234
  camsel report results/demo --frame 5 --out /tmp/demo.html
  camsel report results/paper          # an experiment folder
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from camsel.errors import InputError

HELP = "write a self-contained HTML report of a run, experiment or profile folder"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="DIR",
                   help="folder written by camsel launch, simulate --out, experiment or profile")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="HTML file to write (default DIR/report.html)")
    p.add_argument("--frame", type=int, default=0, metavar="T",
                   help="a run's frame whose markers and tree are shown, >= 0 (default 0)")


def folder_kind(folder: str | Path) -> str:
    """"run", "experiment" or "profile", from the file that makes the folder one; InputError
    when it is none of them."""
    d = Path(folder)
    if not d.is_dir():
        raise InputError(f"{d} is not a directory")
    for name, kind in (("results.json", "run"), ("runs.csv", "experiment"),
                       ("profile.json", "profile")):
        if (d / name).is_file():
            return kind
    raise InputError(f"{d} is not a run, experiment or profile folder "
                     "(no results.json, runs.csv or profile.json)")


def write_any_report(folder: str | Path, out: str | Path | None = None, frame: int = 0) -> Path:
    """The report of ``folder``, whichever kind it is (see :func:`folder_kind`)."""
    from camsel_cli.report import write_experiment_report, write_profile_report

    kind = folder_kind(folder)
    if kind == "experiment":
        return write_experiment_report(folder, out)
    if kind == "profile":
        return write_profile_report(folder, out)
    return write_report(folder, out, frame)


def write_report(run_dir: str | Path, out: str | Path | None = None, frame: int = 0) -> Path:
    """Build the report of ``run_dir`` and write it to ``out`` (default RUN_DIR/report.html)."""
    from camsel_cli.report import build_html, frame_view, load_run, points_frame

    results, rig = load_run(run_dir)
    try:
        frames = int((results.get("params") or {}).get("frames", 1))
    except (TypeError, ValueError):
        raise InputError(f"{run_dir}: results.json's params.frames is not a count") from None
    if not 0 <= frame < max(frames, 1):
        raise InputError(f"--frame must be in 0..{max(frames, 1) - 1}, got {frame}")
    note = None
    try:
        view = frame_view(results, Path(run_dir) / "rig.json", frame)
    except (InputError, KeyError, TypeError, ValueError, IndexError) as exc:
        view, note = None, f"markers not shown: {exc}"
    try:
        points = points_frame(run_dir, results, rig)
    except InputError as exc:  # a C3D file not readable: the rest of the report still is
        points = None
        note = "; ".join(filter(None, [note, f"reconstructed points not shown: {exc}"]))
    try:
        page = build_html(results, rig, view, note, points=points)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise InputError(f"{run_dir}: results.json or rig.json is not a camsel run's ({exc!r})") from None
    path = Path(out) if out is not None else Path(run_dir) / "report.html"
    try:
        path.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    return path


def run(args: argparse.Namespace) -> int:
    kind = folder_kind(args.run_dir)
    path = write_any_report(args.run_dir, args.out, args.frame)
    if args.json:
        print(json.dumps({"report": str(path), "kind": kind}))
    else:
        print(f"report: {path}")
    return 0
