"""Write a finished run as a Rerun recording, to open in the Rerun viewer (``rerun take.rrd``).

The recording holds the cameras as pinholes with their poses, the true markers (and the rebuilt
ones, where the run has them), each camera's 2D blobs, the tree's merges as 3D lines, and the kept
frames, latency and per-level rates as time series, on the take's frame timeline (the entities are
listed in camsel_cli.record). Needs the ``rerun-sdk`` package (``pip install 'camsel[record]'``).

Examples:
  camsel simulate --cameras 20 --markers 300 --frames 100 --out results/sim
  camsel record results/sim                 # results/sim/take.rrd
  camsel record results/demo --out /tmp/demo.rrd
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from camsel.errors import InputError
from camsel_cli.progress import enabled

HELP = "write a finished run as a Rerun recording (.rrd) with its cameras, markers, blobs and tree"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="DIR", help="folder written by camsel launch or simulate --out")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="recording to write (default DIR/take.rrd)")


def record(run_dir: str | Path, out: str | Path | None, show_progress: bool) -> dict:
    """Write ``run_dir``'s recording to ``out`` (default DIR/take.rrd); what it holds."""
    from camsel_cli.record import write_recording

    path = Path(out) if out is not None else Path(run_dir) / "take.rrd"
    if path.suffix != ".rrd":
        raise InputError(f"--out must name a .rrd file, got {str(path)!r}")
    return write_recording(run_dir, path, show_progress)


def run(args: argparse.Namespace) -> int:
    held = record(args.run_dir, args.out, enabled(args))
    if args.json:
        print(json.dumps(held))
    else:
        print(f"recording of {held['frames']} frames and {held['cameras']} cameras -> {held['path']} "
              f"(open it with: rerun {held['path']})")
    return 0
