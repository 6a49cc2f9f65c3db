"""Generate a camera rig, or import a real calibration, and save it as a rig file (SPEC §3).

Generate: the rig comes from `sim.rig.generate_rig(N, sim.frames.rig_rng(seed))`: child 0 of
SeedSequence(seed), so the same --seed and options give the same file, bit for bit.
  camsel rig --cameras 50 --out rig.json --seed 3

Import (--import FILE --format anipose|opencv|panoptic|camsel; module camsel.calib):
  camsel rig --import calibration.toml --format anipose --out rig.json
  camsel rig --import calibration_panoptic.json --format panoptic --up -y --select '^00_'
- world → camera calibrations x_c = R X + t become R_wc = Rᵀ, T_wc = −Rᵀ t; camsel's camera frame is
  OpenCV's (x right, y down, z forward), so poses are not flipped;
- --units scales lengths to metres; defaults: anipose mm, panoptic cm, opencv m, camsel m;
- --select REGEX keeps cameras whose name matches (re.search), renumbered 0..N−1 in file order
  (camsel rigs are named by id);
- --up AXIS (default z) is the source's up axis: the world is turned (a proper rotation) so that it
  becomes +z (Panoptic: -y);
- --volume auto (default): S = the largest distance between two camera centres; points sampled over
  the centres' bounding box grown by S/4 count for a camera when they project inside its image
  within S (or --far); the volume is the bounding box of the samples seen by at least
  max(2, ⌈m/2⌉) cameras, m the best coverage (refined by a second, finer pass). The rig's origin is
  its min corner. --volume X,Y,Z keeps that centre with the given sides;
- defaults from the volume: near = ½ × each camera's distance to the box (0 inside it),
  far = each camera's distance to the box's farthest corner, voxel = smallest side / 20
  (2 significant digits);
- rotations within 1e-3 of orthonormal are projected onto SO(3) with one warning; worse ones, and
  any missing or malformed field, are refused (one line naming the camera and the field, exit 2).
  Distortion coefficients are read and reported as ignored (SPEC §2 is pinhole); fx ≠ fy and skew
  are kept (the view test uses K as given).
Without --out the calibration is only checked and summarised.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from camsel.config import WorldConfig
from camsel.errors import InputError
from camsel.geometry import grid_shape
from camsel.rigio import save_rig

HELP = "generate a ceiling+walls camera rig, or import a real calibration, and save it as a rig file"
_D = WorldConfig()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from camsel.calib import DEFAULT_UNITS, FORMATS, UNITS, UP_AXES

    parser.add_argument("--cameras", type=int, metavar="N",
                        help="generate N cameras, 1..500 (required unless --import)")
    parser.add_argument("--out", metavar="FILE",
                        help="rig JSON file to write (required when generating)")
    parser.add_argument("--volume", metavar="M|auto|X,Y,Z",
                        help=f"generate: cube side in metres (default {_D.volume}); import: 'auto' "
                             "(default, the box most cameras see) or sides X,Y,Z in metres")
    parser.add_argument("--voxel", type=float, metavar="M",
                        help=f"voxel edge in metres (default {_D.voxel}; import: smallest side / 20)")
    parser.add_argument("--near", type=float, metavar="M",
                        help=f"nearest visible distance in metres (default {_D.near}; import: half "
                             "each camera's distance to the volume)")
    parser.add_argument("--far", type=float, metavar="M",
                        help=f"farthest visible distance in metres (default {_D.far}; import: each "
                             "camera's distance to the volume's farthest corner)")
    parser.add_argument("--width", type=int, default=_D.width, metavar="PX",
                        help=f"generate: image width = height in pixels (default {_D.width})")
    units = ", ".join(f"{f} {u}" for f, u in DEFAULT_UNITS.items())
    parser.add_argument("--import", dest="import_file", metavar="FILE",
                        help="import this calibration file instead of generating a rig")
    parser.add_argument("--format", choices=FORMATS, help="format of the --import file")
    parser.add_argument("--units", choices=tuple(UNITS),
                        help=f"length unit of the --import file (default by format: {units})")
    parser.add_argument("--select", metavar="REGEX",
                        help="import only cameras whose name matches REGEX (re.search)")
    parser.add_argument("--up", choices=UP_AXES, default="z",
                        help="the --import file's up axis, turned to +z (default z; Panoptic: -y)")
    parser.add_argument("--force", action="store_true",
                        help="import a calibration that is almost certainly wrong (a volume side "
                             "over 100 m or under 2 cm: wrong --units; no voxel seen by two "
                             "cameras) with a warning instead of refusing it")


def run(args: argparse.Namespace) -> int:
    if args.import_file is not None:
        return _run_import(args)
    for opt in ("format", "units", "select"):
        if getattr(args, opt) is not None:
            raise InputError(f"--{opt} needs --import FILE")
    if args.cameras is None or args.out is None:
        raise InputError("give --cameras N and --out FILE to generate a rig, or --import FILE")
    return _run_generate(args)


def _run_generate(args: argparse.Namespace) -> int:
    # Imported here so `camsel --help` does not pay for the world modules.
    from sim.frames import rig_rng
    from sim.rig import SURFACES, camera_surfaces, generate_rig, voxel_set_sizes

    if args.width < 1:
        raise InputError(f"--width must be a positive integer, got {args.width}")
    try:
        volume = _D.volume if args.volume is None else float(args.volume)
    except ValueError:
        raise InputError(f"--volume must be a cube side in metres, got {args.volume!r}") from None
    config = WorldConfig(volume=volume,
                         voxel=_D.voxel if args.voxel is None else args.voxel,
                         near=_D.near if args.near is None else args.near,
                         far=_D.far if args.far is None else args.far,
                         width=args.width, height=args.width)
    rig = generate_rig(args.cameras, rig_rng(args.seed), config)
    _save(rig, args.out)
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


def _save(rig, out: str) -> None:
    try:
        save_rig(rig, out)
    except OSError as exc:
        raise InputError(f"cannot write {out} ({exc.strerror})") from None


def _parse_volume(text: str | None) -> str | tuple[float, float, float]:
    if text is None or text == "auto":
        return "auto"
    try:
        parts = tuple(float(p) for p in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3 or not all(np.isfinite(parts)) or min(parts) <= 0:
        raise InputError(f"--volume must be 'auto' or three positive sides X,Y,Z in metres, "
                         f"got {text!r}")
    return parts  # type: ignore[return-value]


def _stats(values: np.ndarray) -> dict:
    return {"mean": float(np.mean(values)), "min": int(np.min(values)), "max": int(np.max(values))}


def _run_import(args: argparse.Namespace) -> int:
    from camnode.partition import overlap_counts, overlap_graph, space_partition
    from camsel.calib import DEFAULT_UNITS, build_rig, calibration_quality, fov_degrees, read_calibration

    if args.format is None:
        raise InputError("--import needs --format anipose|opencv|panoptic|camsel")
    if args.cameras is not None:
        raise InputError("--cameras generates a rig; it cannot be combined with --import")
    units = args.units or DEFAULT_UNITS[args.format]
    cams = read_calibration(args.import_file, args.format)
    imp = build_rig(cams, str(args.import_file), units=units, select=args.select, up=args.up,
                    volume=_parse_volume(args.volume), near=args.near, far=args.far,
                    voxel=args.voxel, force=args.force)
    rig = imp.rig
    part = space_partition(rig)
    per_voxel = part.sum(axis=0)
    warnings = list(imp.warnings)
    if rig.n_cameras >= 2 and not (per_voxel >= 2).any():
        text = (f"{args.import_file}: no voxel of the volume is seen by two cameras, so no marker "
                "can be reconstructed (units, rotations, --up or --volume wrong?)")
        if not args.force:
            raise InputError(text + "; --force to import it anyway")
        warnings.append(f"warning: {text}")
    if args.out is not None:
        _save(rig, args.out)
    quality = calibration_quality(args.import_file, args.format)
    degree = overlap_graph(overlap_counts(part)).sum(axis=1)
    cameras = []
    for j, name in enumerate(imp.names):
        h, v = fov_degrees(rig.K[j], int(rig.width[j]), int(rig.height[j]))
        cameras.append({"id": j, "name": name, "width": int(rig.width[j]),
                        "height": int(rig.height[j]), "fov_deg": [round(h, 2), round(v, 2)],
                        "distance_to_centre": float(np.linalg.norm(
                            rig.T_wc[j] - (rig.origin + rig.volume / 2))),
                        "voxels_seen": int(part[j].sum()), "dist_ignored": imp.dist[j].tolist(),
                        "near": float(rig.near[j]), "far": float(rig.far[j])})
    empty = np.flatnonzero(part.sum(axis=1) == 0)
    if empty.size:
        warnings.append(f"warning: {empty.size} camera(s) see no voxel: {rig.camera_labels(empty)}")
    summary = {"source": str(args.import_file), "format": args.format, "units": units, "up": args.up,
               "n_cameras": rig.n_cameras, "names": imp.names, "out": args.out,
               "origin": rig.origin.tolist(), "volume": rig.volume.tolist(), "voxel": rig.voxel,
               "n_voxels": int(part.shape[1]),
               "near": {"min": float(rig.near.min()), "max": float(rig.near.max())},
               "far": {"min": float(rig.far.min()), "max": float(rig.far.max())},
               "cameras_per_voxel": _stats(per_voxel),
               "voxels_seen_by_2": float(np.mean(per_voxel >= 2)),
               "overlap_degree": _stats(degree), "cameras": cameras, "quality": quality,
               "warnings": warnings}
    if args.json:
        print(json.dumps(summary))
        return 0
    for line in warnings:
        print(line, file=sys.stderr)
    print(f"imported {rig.n_cameras} cameras from {args.import_file} ({args.format}, {units}, "
          f"up {args.up}): {', '.join(imp.names)}")
    for c in cameras:
        print(f"  {c['id']:>3} {c['name']:<12} {c['width']}x{c['height']}  FOV "
              f"{c['fov_deg'][0]:.1f}° x {c['fov_deg'][1]:.1f}°  {c['distance_to_centre']:.3f} m from "
              f"the centre  sees {c['voxels_seen']} voxels  near {c['near']:g} far {c['far']:g}")
    per_cam = quality.get("per_camera_px", {})
    if "reprojection_error_px" in quality or per_cam:
        whole = quality.get("reprojection_error_px")
        worst = max(per_cam.items(), key=lambda kv: kv[1]) if per_cam else None
        print("calibration quality (as the file states it): " + "; ".join(filter(None, [
            f"reprojection error {whole:.3g} px" if whole is not None else "",
            f"per camera {min(per_cam.values()):.3g}–{worst[1]:.3g} px (worst {worst[0]})"
            if worst else ""])))
    else:
        print("calibration quality: the file states none (no reprojection error)")
    lo, size = rig.origin, rig.volume
    cpv, deg = summary["cameras_per_voxel"], summary["overlap_degree"]
    print(f"volume: origin ({lo[0]:.3f}, {lo[1]:.3f}, {lo[2]:.3f}) m, size {size[0]:.3f} x "
          f"{size[1]:.3f} x {size[2]:.3f} m; voxel {rig.voxel:g} m, {part.shape[1]} voxels")
    print(f"cameras per voxel: mean {cpv['mean']:.2f} / min {cpv['min']} / max {cpv['max']}; "
          f"{summary['voxels_seen_by_2']:.0%} of voxels seen by >= 2 cameras; overlap-graph degree "
          f"mean {deg['mean']:.1f} / min {deg['min']} / max {deg['max']}")
    print(f"-> {args.out}" if args.out else "(not saved: give --out FILE)")
    return 0
