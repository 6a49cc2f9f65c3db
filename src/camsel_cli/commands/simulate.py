"""Run the whole pipeline offline (no bus) and score the association tree level by level.

Per frame: render the cameras' blobs, im_overlap on every camera, cost rows over the overlap
graph, assemble C, build the tree, and count the markers reconstructed at each level against the
ground truth (SPEC §9). Then match the blobs' rays along the tree and triangulate them, beside all
camera pairs and the oracle, scored against the truth (SPEC §9b; --match off skips it). Prints a
per-level table and a reconstruction table, or with --json the result object. With
--out DIR it also writes DIR/results.json, DIR/rig.json, DIR/report.html (`camsel report`),
DIR/truth.c3d (the true markers) and DIR/markers.c3d (the tree's points, unless --match off):
C3D files at --rate in millimetres, labelled as :mod:`sim.c3d` says, and ends with a line naming
every file written. With --record FILE.rrd it
also writes the run as a Rerun recording (`camsel record`), with or without --out (without, from
a temporary folder removed afterwards).

Example:
  camsel simulate --cameras 50 --markers 300 --cost quantity --first-level greedy --rays 3
  camsel simulate --cameras 20 --markers 300 --frames 50 --save-trees --out results/sim
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from camsel.errors import InputError
from camsel.geometry import Rig
from camsel.rigio import save_rig
from camsel_cli.commands._checks import PREVIOUS, check_out, prepare_out
from camsel_cli.commands._params import add_run_arguments, check_rig, params_from_args, resolve_rate
from camsel_cli.commands.record import check_path, record_take
from camsel_cli.progress import enabled as progress_enabled
from camsel_cli.progress import progress
from coordinator.reconstruct import MODES
from sim.limits import check_simulate

if TYPE_CHECKING:
    from sim.c3d import RunC3D
    from sim.simulate import RunParams

HELP = "offline run: simulate frames, build trees, score reconstruction per level"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="also write results.json, rig.json, report.html, truth.c3d and "
                             "markers.c3d (the reconstructed points, in mm at --rate) to DIR "
                             "(an earlier run's outputs there move to DIR/previous/)")
    parser.add_argument("--save-trees", action="store_true",
                        help="keep every frame's tree in the results (for the report's tree)")
    parser.add_argument("--match", "--reconstruct", choices=(*MODES, "off"), default="geometry",
                        help="(--reconstruct: launch's name for it) "
                             "real reconstruction: match rays by geometry only, or let "
                             "im_overlap's labels propose pairs that geometry confirms "
                             "(identity), or skip it (off) (default geometry)")


def run(args: argparse.Namespace) -> int:
    from sim.simulate import format_levels_table, make_rig

    params = params_from_args(args)
    rate = resolve_rate(args)
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(f"--rate must be a finite number of Hz > 0, got {rate}")
    check_simulate(params, c3d=args.out is not None)
    rig = make_rig(params)
    check_rig(rig, params.rig or "the generated rig", args.strict)
    if args.out is not None:
        if not args.out.strip():
            raise InputError("--out must name a directory, got an empty string")
        check_out(Path(args.out))
    if args.record is not None:
        check_path(args.record, "--record")
    with _run_folder(args.out, args.record) as out:
        result, written = _simulate(args, params, rig, rate, out)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_levels_table(result))
        if "reconstruction" in result:
            from sim.reconstruct import format_reconstruction
            print()
            print(format_reconstruction(result["reconstruction"], params.rays))
        if args.out is not None:
            print(f"\n{written}")
    return 0


@contextmanager
def _run_folder(out: str | None, record: str | None) -> Iterator[Path | None]:
    """The folder the run is written to: --out, or for --record alone a temporary one (the
    recording is made from a run's folder) removed afterwards; None for neither."""
    if out is not None or record is None:
        yield None if out is None else Path(out)
        return
    with tempfile.TemporaryDirectory(prefix="camsel-simulate-") as tmp:
        yield Path(tmp)


def _simulate(args: argparse.Namespace, params: RunParams, rig: Rig, rate: float,
              out: Path | None) -> tuple[dict, str | None]:
    """The run, written to ``out`` (and recorded with --record) where there is one; the
    result and the line naming the files written (None without ``out``)."""
    from sim.simulate import run_simulation

    c3d = None
    if out is not None:
        from sim.c3d import RunC3D, marker_labels
        labels = None
        if params.markers_from is not None:
            from sim.motion import read_take
            labels = read_take(params.markers_from).labels
        c3d = RunC3D(params.frames, params.markers, marker_labels(params.markers, labels))
    with progress(params.frames, "camsel simulate", progress_enabled(args)) as bar:
        result = run_simulation(params, on_frame=lambda _t: bar.update(),
                                save_trees=args.save_trees or out is not None,
                                reconstruct=None if args.match == "off" else args.match,
                                on_points=None if c3d is None else
                                lambda p: c3d.add(p["truth"], p if "points" in p else None))
    written = None
    if out is not None:
        result["c3d"] = {"rate_hz": rate, "units": "mm"}
        written = _write_run(out, result, rig, c3d, rate, report=args.out is not None)
        if not args.save_trees:
            result.pop("trees", None)
        record_take(args, out, "simulate")
        if args.out is None:  # the temporary folder's files are gone: not the run's outputs
            result.pop("c3d")
    return result, written


def _write_run(out: Path, result: dict, rig: Rig, c3d: RunC3D, rate: float,
               report: bool = True) -> str:
    """results.json (with the trees, for the report), rig.json, the C3D files and (``report``)
    report.html in ``out``; the line that names them (and where an earlier run's went)."""
    from camsel_cli.commands.report import write_report
    from sim.c3d import C3D_FILES

    prev = prepare_out(out)
    # An earlier run's C3D files go with its other outputs (a --match off run writes no
    # markers.c3d, and must not leave an older one looking like its own).
    old = [out / name for name in C3D_FILES if (out / name).exists()]
    if old:
        if prev is None:
            prev = out / PREVIOUS
            shutil.rmtree(prev, ignore_errors=True)
            prev.mkdir()
        for path in old:
            path.replace(prev / path.name)
    save_rig(rig, out / "rig.json")
    written = c3d.write(out, rate)
    result["c3d"]["files"] = [p.name for p in written]
    (out / "results.json").write_text(json.dumps(result) + "\n")
    files = [out / "results.json", out / "rig.json", *written]
    if report:
        try:
            files.append(write_report(out))
        except Exception as exc:  # noqa: BLE001 — the run's results are written; the page is extra
            print(f"camsel simulate: warning: no report.html ({exc})", file=sys.stderr)
    moved = "" if prev is None else f"; an earlier run's outputs moved to {prev}"
    return f"written: {', '.join(str(f) for f in files)}{moved}"
