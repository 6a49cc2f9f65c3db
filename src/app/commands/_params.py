"""Run-parameter arguments shared by `camsel simulate` and `camsel launch` (SPEC §5–§9)."""

from __future__ import annotations

import argparse
import math

from camsel.config import COSTS, FIRST_LEVELS, RAYS
from camsel.errors import InputError
from sim.simulate import RunParams

MAX_CAMERAS = 500
_D = RunParams()


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options that define one run: world size, cost, first level, rays, noise."""
    g = parser.add_argument_group("run")
    g.add_argument("--cameras", type=int, default=_D.cameras,
                   help=f"number of cameras N, 1..{MAX_CAMERAS} (default {_D.cameras}; "
                        "ignored with --rig)")
    g.add_argument("--markers", type=int, default=_D.markers,
                   help=f"number of markers M >= 1 (default {_D.markers})")
    g.add_argument("--cost", choices=COSTS, default=_D.cost,
                   help=f"camera-pair cost of SPEC §7 (default {_D.cost})")
    g.add_argument("--first-level", choices=FIRST_LEVELS, default=_D.first_level,
                   help=f"first-level pairing of SPEC §8 (default {_D.first_level})")
    g.add_argument("--rays", type=int, choices=RAYS, default=_D.rays,
                   help=f"cameras needed to reconstruct a marker (default {_D.rays})")
    g.add_argument("--frames", type=int, default=_D.frames,
                   help=f"frames to simulate, >= 1 (default {_D.frames})")
    g.add_argument("--sigma", type=float, default=_D.sigma,
                   help=f"prediction error sigma in metres, > 0 (default {_D.sigma})")
    g.add_argument("--rig", default=None, metavar="FILE",
                   help="rig file (SPEC §3 JSON) instead of a generated rig")
    g.add_argument("--cap", type=int, default=None, metavar="K",
                   help="keep each camera's K strongest overlaps in the neighbour graph "
                        "(default: all)")
    g.add_argument("--dropout", type=float, default=_D.dropout, metavar="P",
                   help=f"probability a visible blob is lost, in [0, 1] (default {_D.dropout})")
    g.add_argument("--spurious", type=float, default=_D.spurious, metavar="L",
                   help=f"mean spurious blobs per camera per frame, >= 0 (default {_D.spurious})")
    g.add_argument("--occluders", type=int, default=_D.occluders, metavar="K",
                   help=f"opaque occluder spheres in the volume, >= 0 (default {_D.occluders})")
    g.add_argument("--pixel-noise", type=float, default=_D.pixel_noise, metavar="PX",
                   help=f"std of blob centroid noise in pixels, >= 0 (default {_D.pixel_noise})")


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise InputError(f"--{name} must be a finite number, got {value}")
    return value


def params_from_args(args: argparse.Namespace) -> RunParams:
    """Validated :class:`RunParams` from parsed options; a bad value: one-line InputError."""
    if args.rig is None and not 1 <= args.cameras <= MAX_CAMERAS:
        raise InputError(f"--cameras must be in 1..{MAX_CAMERAS}, got {args.cameras}")
    if args.markers < 1:
        raise InputError(f"--markers must be >= 1, got {args.markers}")
    if args.frames < 1:
        raise InputError(f"--frames must be >= 1, got {args.frames}")
    if not _finite("sigma", args.sigma) > 0:
        raise InputError(f"--sigma must be > 0, got {args.sigma}")
    if args.cap is not None and args.cap < 1:
        raise InputError(f"--cap must be >= 1, got {args.cap}")
    if not 0.0 <= _finite("dropout", args.dropout) <= 1.0:
        raise InputError(f"--dropout must be a probability in [0, 1], got {args.dropout}")
    if not _finite("spurious", args.spurious) >= 0:
        raise InputError(f"--spurious must be >= 0, got {args.spurious}")
    if args.occluders < 0:
        raise InputError(f"--occluders must be >= 0, got {args.occluders}")
    if not _finite("pixel-noise", args.pixel_noise) >= 0:
        raise InputError(f"--pixel-noise must be >= 0, got {args.pixel_noise}")
    return RunParams(cameras=args.cameras, markers=args.markers, cost=args.cost,
                     first_level=args.first_level, rays=args.rays, frames=args.frames,
                     sigma=args.sigma, seed=args.seed, rig=args.rig, cap=args.cap,
                     dropout=args.dropout, spurious=args.spurious, occluders=args.occluders,
                     pixel_noise=args.pixel_noise)
