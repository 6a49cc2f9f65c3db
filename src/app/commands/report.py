"""Write a self-contained HTML report of a run directory (one file; opens with no network).

The run directory is one written by `camsel launch` (results.json, rig.json, and trees.jsonl with
--save-trees). The page holds the run's parameters, a 3D view of the volume, the cameras (optical
axes, view pyramids on a toggle, coloured by the tree's level-0 groups) and the markers of one
frame (re-generated offline from the params: same seed, same world) coloured by status, the
association tree of that frame, the per-level reconstruction rate and unmatched markers, the
latency per stage and the end-to-end CDF, and the drops, skips and faults.

Examples:
  camsel report results/launch-r1234
  camsel report results/demo --frame 5 --out /tmp/demo.html
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from camsel.errors import InputError

HELP = "write a self-contained HTML report (3D scene, tree, levels, latency) of a run directory"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="directory written by camsel launch")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="HTML file to write (default RUN_DIR/report.html)")
    p.add_argument("--frame", type=int, default=0, metavar="T",
                   help="frame whose markers and tree are shown, >= 0 (default 0)")


def write_report(run_dir: str | Path, out: str | Path | None = None, frame: int = 0) -> Path:
    """Build the report of ``run_dir`` and write it to ``out`` (default RUN_DIR/report.html)."""
    from app.report import build_html, frame_view, load_run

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
        page = build_html(results, rig, view, note)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise InputError(f"{run_dir}: results.json or rig.json is not a camsel run's ({exc!r})") from None
    path = Path(out) if out is not None else Path(run_dir) / "report.html"
    try:
        path.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    return path


def run(args: argparse.Namespace) -> int:
    path = write_report(args.run_dir, args.out, args.frame)
    if args.json:
        print(json.dumps({"report": str(path)}))
    else:
        print(f"report: {path}")
    return 0
