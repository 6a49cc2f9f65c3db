"""Run-parameter arguments shared by `camsel simulate` and `camsel launch` (SPEC §5–§9); their
ranges and the memory model are the world's own (:mod:`sim.limits`)."""

from __future__ import annotations

import argparse
import math
import sys

from camsel.config import COSTS, FIRST_LEVELS, RAYS
from camsel.errors import InputError
from camsel.geometry import Rig
from camsel.rigio import camera_warnings
from sim.limits import MAX_CAMERAS, check_params
from sim.rig import rig_warnings
from sim.simulate import RunParams

_D = RunParams()


def _count(text: str) -> int:
    """argparse type: an integer, also written as an integral float (``1e6``)."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not math.isfinite(value) or value != int(value):
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
    return int(value)


def add_strict_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    parser.add_argument("--strict", action="store_true",
                        help="refuse a rig that gets a warning (cameras that see no voxel or sit "
                             "far outside the volume, a volume no camera pair overlaps)")


def check_rig(rig: Rig, source: str, strict: bool) -> None:
    """Print the rig's warnings (sim.rig.rig_warnings) on stderr, one line each; with
    ``strict`` the first warning, or a camera far outside the volume, is an InputError."""
    lines = rig_warnings(rig, source)
    if strict:
        first = (camera_warnings(rig, source) + lines)[:1]
        if first:
            raise InputError(first[0].removeprefix("warning: ") + " (--strict)")
    for line in lines:
        print(line, file=sys.stderr)


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options that define one run: world size, cost, first level, rays, noise."""
    g = parser.add_argument_group("run")
    g.add_argument("--cameras", type=_count, default=_D.cameras,
                   help=f"number of cameras N, 1..{MAX_CAMERAS} (default {_D.cameras}; "
                        "ignored with --rig)")
    g.add_argument("--markers", type=_count, default=_D.markers,
                   help=f"number of markers M >= 1 (default {_D.markers}; the memory a run "
                        "needs grows as M², it is estimated and checked first)")
    g.add_argument("--cost", choices=COSTS, default=_D.cost,
                   help=f"camera-pair cost of SPEC §7 (default {_D.cost})")
    g.add_argument("--first-level", choices=FIRST_LEVELS, default=_D.first_level,
                   help=f"first-level pairing of SPEC §8 (default {_D.first_level})")
    g.add_argument("--rays", type=int, choices=RAYS, default=_D.rays,
                   help=f"cameras needed to reconstruct a marker (default {_D.rays})")
    g.add_argument("--frames", type=_count, default=_D.frames,
                   help=f"frames to simulate, >= 1 (default {_D.frames})")
    g.add_argument("--sigma", type=float, default=_D.sigma,
                   help=f"prediction error sigma in metres, > 0 (default {_D.sigma})")
    g.add_argument("--rig", default=None, metavar="FILE",
                   help="rig file (SPEC §3 JSON) instead of a generated rig")
    add_strict_argument(g)
    g.add_argument("--cap", type=_count, default=None, metavar="K",
                   help="keep each camera's K strongest overlaps in the neighbour graph "
                        "(default: all)")
    g.add_argument("--dropout", type=float, default=_D.dropout, metavar="P",
                   help=f"probability a visible blob is lost, in [0, 1] (default {_D.dropout})")
    g.add_argument("--spurious", type=float, default=_D.spurious, metavar="L",
                   help=f"mean spurious blobs per camera per frame, >= 0 (default {_D.spurious})")
    g.add_argument("--occluders", type=_count, default=_D.occluders, metavar="K",
                   help=f"opaque occluder spheres in the volume, >= 0 (default {_D.occluders})")
    g.add_argument("--pixel-noise", type=float, default=_D.pixel_noise, metavar="PX",
                   help=f"std of blob centroid noise in pixels, >= 0 (default {_D.pixel_noise})")


def params_from_args(args: argparse.Namespace) -> RunParams:
    """Validated :class:`RunParams` from parsed options; a bad value: one-line InputError."""
    return check_params(RunParams(
        cameras=args.cameras, markers=args.markers, cost=args.cost, first_level=args.first_level,
        rays=args.rays, frames=args.frames, sigma=args.sigma, seed=args.seed, rig=args.rig,
        cap=args.cap, dropout=args.dropout, spurious=args.spurious, occluders=args.occluders,
        pixel_noise=args.pixel_noise))
