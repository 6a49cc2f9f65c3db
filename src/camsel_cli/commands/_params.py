"""Run-parameter arguments shared by `camsel simulate` and `camsel launch` (SPEC §5–§9); their
ranges and the memory model are the world's own (:mod:`sim.limits`)."""

from __future__ import annotations

import argparse
import math
import sys

from camsel.config import ASSIGNS, COSTS, DEFAULT_RATE_HZ, FIRST_LEVELS, RAYS
from camsel.errors import InputError
from camsel.geometry import Rig
from camsel.rigio import camera_warnings
from sim.limits import MAX_CAMERAS, check_params
from sim.motion import add_motion_arguments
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
    g.add_argument("--markers", type=_count, default=None,
                   help=f"number of markers M >= 1 (default {_D.markers}; the memory a run "
                        "needs grows as M², it is estimated and checked first; with "
                        "--markers-from the take decides M)")
    g.add_argument("--cost", choices=COSTS, default=_D.cost,
                   help=f"camera-pair cost of SPEC §7 (default {_D.cost})")
    g.add_argument("--first-level", choices=FIRST_LEVELS, default=_D.first_level,
                   help=f"first-level pairing of SPEC §8 (default {_D.first_level})")
    g.add_argument("--rays", type=int, choices=RAYS, default=_D.rays,
                   help=f"cameras needed to reconstruct a marker (default {_D.rays})")
    g.add_argument("--frames", type=_count, default=_D.frames,
                   help=f"frames to simulate, >= 1 (default {_D.frames})")
    g.add_argument("--sigma", type=float, default=None,
                   help=f"prediction error sigma in metres, > 0 (default {_D.sigma}; with "
                        "--markers-from: p99 of the take's prediction error / 3)")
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
    g.add_argument("--marker-radius", type=float, default=_D.marker_radius, metavar="M",
                   help="radius of a marker in metres, > 0: markers whose image discs overlap merge "
                        f"into one blob (default {_D.marker_radius}; a take scaled by "
                        "--markers-transform S wants its markers scaled too)")
    add_motion_arguments(g)
    g.add_argument("--rate", type=float, default=None,
                   help=f"frame rate in Hz, > 0 (default: the take's own with --markers-from, "
                        f"else {DEFAULT_RATE_HZ:g}); launch plays frames at it, and a take is "
                        "resampled to it (simulate has no clock: only the take's timing uses it)")
    v = parser.add_argument_group("variants beyond the report (its behaviour is each default)")
    v.add_argument("--memory", action="store_true",
                   help="higher levels score a group pair only by the markers not yet "
                        "reconstructed below (needs a per-frame cost)")
    v.add_argument("--rebuild-every", type=_count, default=_D.rebuild_every, metavar="K",
                   help="build the tree every K frames and reuse it in between "
                        f"(default {_D.rebuild_every}: every frame; needs a per-frame cost)")
    v.add_argument("--assign", choices=ASSIGNS, default=_D.assign,
                   help="im_overlap: greedy, the report's row-by-row reading, or global, a "
                        f"minimum-cost assignment of blobs to markers (default {_D.assign})")


def resolve_rate(args: argparse.Namespace) -> float:
    """``args.rate`` with its default resolved (the take's own rate with --markers-from, else
    the default), written back to ``args``."""
    if getattr(args, "rate", None) is None:
        rate = None
        if getattr(args, "markers_from", None) is not None:
            from sim.motion import read_take
            rate = read_take(args.markers_from).rate
        args.rate = DEFAULT_RATE_HZ if rate is None else rate
    return args.rate


def motion_params(args: argparse.Namespace) -> dict:
    """The RunParams fields a take decides (markers, sigma and the markers_* ones) from parsed
    options; without --markers-from the plain defaults. InputError on a conflict."""
    path = getattr(args, "markers_from", None)
    markers, sigma = getattr(args, "markers", None), getattr(args, "sigma", None)
    if path is None:
        for opt in ("markers_transform", "markers_loop"):
            if getattr(args, opt, None):
                raise InputError(f"--{opt.replace('_', '-')} needs --markers-from")
        return {"markers": _D.markers if markers is None else markers,
                "sigma": _D.sigma if sigma is None else sigma}
    from sim.motion import parse_transform, played_length, read_take, take_sigma

    if not path:
        raise InputError("--markers-from must name a file, got ''")
    take = read_take(path)
    if markers is not None and markers != take.n_markers:
        raise InputError(f"--markers {markers} conflicts with --markers-from {path} "
                         f"({take.n_markers} markers): leave --markers out")
    rate = resolve_rate(args)
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(f"--rate must be a finite number of Hz > 0, got {rate}")
    transform, loop = getattr(args, "markers_transform", None), bool(getattr(args, "markers_loop", False))
    if transform is not None:
        parse_transform(transform)
    n = played_length(take, rate)
    if not loop and args.frames > n:
        raise InputError(f"--frames {args.frames} is longer than the take ({n} frames at "
                         f"{rate:g} Hz, {path}): use --frames {n} or fewer, or --markers-loop")
    if sigma is None:
        sigma = take_sigma(path, rate, transform)
        sigma = _D.sigma if sigma is None else sigma
    return {"markers": take.n_markers, "sigma": sigma, "markers_from": path,
            "markers_transform": transform, "markers_loop": loop, "markers_rate": rate}


def params_from_args(args: argparse.Namespace) -> RunParams:
    """Validated :class:`RunParams` from parsed options; a bad value: one-line InputError."""
    return check_params(RunParams(
        cameras=args.cameras, cost=args.cost, first_level=args.first_level,
        rays=args.rays, frames=args.frames, seed=args.seed, rig=args.rig,
        cap=args.cap, dropout=args.dropout, spurious=args.spurious, occluders=args.occluders,
        pixel_noise=args.pixel_noise, marker_radius=args.marker_radius, memory=args.memory,
        rebuild_every=args.rebuild_every,
        assign=args.assign, **motion_params(args)))
