"""Generate a camera rig on the ceiling and the four walls of a cube volume and save it (SPEC §3).

The rig comes from `sim.rig.generate_rig(N, sim.frames.rig_rng(seed))`: child 0 of
SeedSequence(seed), so the same --seed and options give the same file, bit for bit.
Example: camsel rig --cameras 50 --out rig.json --seed 3
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from camsel.config import WorldConfig
from camsel.errors import InputError
from camsel.geometry import grid_shape
from camsel.rigio import save_rig

HELP = "generate a ceiling+walls camera rig and save it as a rig JSON file"
_D = WorldConfig()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cameras", type=int, required=True, metavar="N",
                        help="number of cameras, 1..500")
    parser.add_argument("--out", required=True, metavar="FILE", help="rig JSON file to write")
    parser.add_argument("--volume", type=float, default=_D.volume, metavar="M",
                        help=f"cube side in metres (default {_D.volume})")
    parser.add_argument("--voxel", type=float, default=_D.voxel, metavar="M",
                        help=f"voxel edge in metres (default {_D.voxel})")
    parser.add_argument("--near", type=float, default=_D.near, metavar="M",
                        help=f"nearest visible distance in metres (default {_D.near})")
    parser.add_argument("--far", type=float, default=_D.far, metavar="M",
                        help=f"farthest visible distance in metres (default {_D.far})")
    parser.add_argument("--width", type=int, default=_D.width, metavar="PX",
                        help=f"image width = height in pixels (default {_D.width})")


def run(args: argparse.Namespace) -> int:
    # Imported here so `camsel --help` does not pay for the world modules.
    from sim.frames import rig_rng
    from sim.rig import SURFACES, camera_surfaces, generate_rig, voxel_set_sizes

    if args.width < 1:
        raise InputError(f"--width must be a positive integer, got {args.width}")
    config = WorldConfig(volume=args.volume, voxel=args.voxel, near=args.near, far=args.far,
                         width=args.width, height=args.width)
    rig = generate_rig(args.cameras, rig_rng(args.seed), config)
    try:
        save_rig(rig, args.out)
    except OSError as exc:
        raise InputError(f"cannot write {args.out} ({exc.strerror})") from None
    names = camera_surfaces(rig)
    per_surface = {s: names.count(s) for s in SURFACES}
    sizes = voxel_set_sizes(rig)
    summary = {"n_cameras": rig.n_cameras, "out": str(args.out), "seed": args.seed,
               "surfaces": per_surface,
               "voxel_set": {"min": int(sizes.min()), "mean": float(np.mean(sizes)),
                             "max": int(sizes.max())},
               "n_voxels": int(np.prod(grid_shape(rig.volume, rig.voxel)))}
    if args.json:
        print(json.dumps(summary))
    else:
        counts = ", ".join(f"{s} {c}" for s, c in per_surface.items())
        print(f"rig: {rig.n_cameras} cameras ({counts}) -> {args.out}; voxel sets "
              f"min {summary['voxel_set']['min']} / mean {summary['voxel_set']['mean']:.0f} / "
              f"max {summary['voxel_set']['max']} of {summary['n_voxels']} voxels")
    return 0
