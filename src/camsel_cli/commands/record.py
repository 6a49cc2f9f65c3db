"""Write a finished run as a Rerun recording, to open in the Rerun viewer (``rerun take.rrd``).

The recording holds the cameras as pinholes with their poses, the true markers (and the rebuilt
ones, where the run has them), each camera's 2D blobs, the tree's merges as 3D lines, and the kept
frames, latency and per-level rates as time series, on the take's frame timeline (the entities are
listed in camsel_cli.record). Needs the ``rerun-sdk`` package (``pip install 'camsel[record]'``).

`camsel launch` and `camsel simulate` (with or without --out) write the same recording at the end
of the take with ``--record FILE.rrd``; a launch take cut short (a signal, a stop) or failed
records the frames it played, and one that played none says so.

Examples:
  camsel simulate --cameras 20 --markers 300 --frames 100 --out results/sim
  camsel record results/sim                 # results/sim/take.rrd
  camsel simulate --cameras 20 --markers 300 --frames 100 --record sim.rrd
  camsel record results/demo --out /tmp/demo.rrd
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from camsel.errors import InputError
from camsel_cli.progress import enabled

HELP = "write a finished run as a Rerun recording (.rrd) with its cameras, markers, blobs and tree"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="DIR", help="folder written by camsel launch or simulate --out")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="recording to write (default DIR/take.rrd)")


def add_record_argument(p: argparse.ArgumentParser) -> None:
    """``--record FILE.rrd`` of `camsel launch` and `camsel simulate`."""
    p.add_argument("--record", default=None, metavar="FILE.rrd",
                   help="at the end of the take, write it as a Rerun recording to FILE.rrd (that of "
                        "camsel record: cameras, markers, blobs, the tree, kept frames and latency "
                        "on the frame timeline; needs the rerun-sdk package; a take cut short or "
                        "failed: the frames it played)")


def check_path(path: str | Path, flag: str = "--out") -> Path:
    """``path`` if it can name a recording (a .rrd file, not a directory, rerun-sdk installed);
    InputError otherwise, so that a take with a --record that cannot be written never starts."""
    from camsel_cli.record import require_rerun

    path = Path(path)
    if path.suffix != ".rrd":
        raise InputError(f"{flag} must name a .rrd file, got {str(path)!r}")
    if path.is_dir():
        raise InputError(f"{flag} {path} is a directory: name the .rrd file")
    require_rerun()
    return path


def record(run_dir: str | Path, out: str | Path | None, show_progress: bool,
           flag: str = "--out") -> dict:
    """Write ``run_dir``'s recording to ``out`` (default DIR/take.rrd); what it holds."""
    from camsel_cli.record import write_recording

    path = check_path(out if out is not None else Path(run_dir) / "take.rrd", flag)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_recording(run_dir, path, show_progress)


def record_take(args: argparse.Namespace, run_dir: str | Path, command: str,
                complete: bool = True) -> dict | None:
    """``--record``: the take just written to ``run_dir`` as a recording, one line on stderr
    (stdout is the take's summary or its JSON); None without --record or with no recording.

    ``complete`` False (a take cut short or failed): the recording holds the frames it played,
    and a recording that cannot be made is said in one line instead of raised (the take's own
    exit code and error stand)."""
    from camsel_cli.record import NothingPlayed

    if getattr(args, "record", None) is None:
        return None
    try:
        if not complete and not (Path(run_dir) / "results.json").is_file():
            raise NothingPlayed("the take ended before it played a frame")
        held = record(run_dir, args.record, enabled(args), "--record")
    except InputError as exc:
        if complete and not isinstance(exc, NothingPlayed):
            raise
        print(f"camsel {command}: no recording written: {exc}", file=sys.stderr)
        return None
    print(f"camsel {command}: {_held(held)}", file=sys.stderr)
    return held


def _held(held: dict) -> str:
    ended = {"cut_short": "it was cut short", "failed": "it failed"}
    take = "" if "status" not in held else (
        f" of the {held['take_frames']} the take was to play "
        f"({ended.get(held['status'], held['status'])})")
    return (f"recording of {held['frames']} frames{take} and {held['cameras']} cameras -> "
            f"{held['path']} (open it with: rerun {held['path']})")


def run(args: argparse.Namespace) -> int:
    held = record(args.run_dir, args.out, enabled(args))
    if args.json:
        print(json.dumps(held))
    else:
        print(_held(held))
    return 0
