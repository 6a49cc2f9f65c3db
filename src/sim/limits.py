"""What a run may ask for: the range of every run parameter (SPEC §5–§9), and the memory a run
needs, estimated up front so that a run that cannot fit is refused with the estimate.

The memory model (bytes; measured on this project's code, see each constant) is deliberately
simple: what grows with the run's sizes, plus a fixed cost per process. It is an estimate — good
to a factor of about two — meant to refuse runs that cannot fit, not to budget tight ones. The
option names in the messages are those of the CLIs, which share them.
"""

from __future__ import annotations

import dataclasses
import math

from camsel.config import ASSIGNS
from camsel.errors import InputError
from camsel.geometry import grid_shape
from camsel.rigio import GIB, available_memory, grid_bytes
from camsel.wire import MAX_CAMERAS, MAX_MARKERS
from sim.simulate import RunParams, make_rig

MIB = 1 << 20
PROCESS_BYTES = 48 * MIB   # one node process at rest: Python, numpy, zenoh (measured Pss 36–42 MiB)
RENDER_BYTES = 64          # per camera × marker: the sim's projections and visibility masks
MERGE_BYTES = 0.35         # per camera × marker²: candidate blob pairs of the sim's merge step
                           # (measured 0.31–0.33 at the default cameras; it is what M = 10⁵ hits)
BLOB_BYTES = 64            # per blob (visible or spurious) rendered, sent and matched
MARKER_BYTES = 256         # per marker in each camnode process: predictions on the wire, decoded
STAMP_BYTES = 8 * 3        # per stamp of a --history ring: the ring, its report, the sim's copy
CAM_STAMPS, COORD_STAMPS, SIM_STAMPS = 9, 10, 5  # columns of the per-frame rings
# Per frame × marker of the C3D files a run writes at its end (sim.c3d.RunC3D): the float32
# frames it keeps (measured 30 B), and the peak of writing one file whole with ezc3d (measured
# 372 B at F = 20,000, M = 300: float64 copies and ezc3d's own objects per point).
C3D_BYTES = 32 + 400


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise InputError(f"--{name} must be a finite number, got {value}")
    return value


def check_params(p: RunParams) -> RunParams:
    """``p`` if every run parameter is in range (the option names are those of the CLIs, which
    share them); a bad value: one-line InputError."""
    if p.rig is None and not 1 <= p.cameras <= MAX_CAMERAS:
        raise InputError(f"--cameras must be in 1..{MAX_CAMERAS}, got {p.cameras}")
    if p.rig is not None and not p.rig:
        raise InputError("--rig must name a rig file, got ''")
    if not 1 <= p.markers <= MAX_MARKERS:  # above it, the inputs exceed the wire's size limit
        raise InputError(f"--markers must be in 1..{MAX_MARKERS}, got {p.markers}")
    if p.frames < 1:
        raise InputError(f"--frames must be >= 1, got {p.frames}")
    if p.seed < 0:
        raise InputError(f"--seed must be >= 0, got {p.seed}")
    if not _finite("sigma", p.sigma) > 0:
        raise InputError(f"--sigma must be > 0, got {p.sigma}")
    if p.cap is not None and p.cap < 1:
        raise InputError(f"--cap must be >= 1, got {p.cap}")
    if not 0.0 <= _finite("dropout", p.dropout) <= 1.0:
        raise InputError(f"--dropout must be a probability in [0, 1], got {p.dropout}")
    if not _finite("spurious", p.spurious) >= 0:
        raise InputError(f"--spurious must be >= 0, got {p.spurious}")
    if p.occluders < 0:
        raise InputError(f"--occluders must be >= 0, got {p.occluders}")
    if not _finite("pixel-noise", p.pixel_noise) >= 0:
        raise InputError(f"--pixel-noise must be >= 0, got {p.pixel_noise}")
    if not _finite("marker-radius", p.marker_radius) > 0:
        raise InputError(f"--marker-radius must be > 0, got {p.marker_radius}")
    if p.rebuild_every < 1:
        raise InputError(f"--rebuild-every must be >= 1, got {p.rebuild_every}")
    if p.assign not in ASSIGNS:
        raise InputError(f"--assign must be one of {', '.join(ASSIGNS)}, got {p.assign!r}")
    if p.cost == "static" and (p.memory or p.rebuild_every > 1):
        raise InputError("--memory and --rebuild-every need a per-frame cost (quantity or "
                         "quality): the static tree is built once")
    return p


def _render_bytes(p: RunParams, n: int) -> float:
    """The sim's (or simulate's) rendering of one frame: every camera × marker, blob pairs."""
    m = p.markers
    return RENDER_BYTES * n * m + MERGE_BYTES * n * m * m + BLOB_BYTES * n * p.spurious


def _take_bytes(p: RunParams) -> float:
    """A played take (``p.markers_from``): its samples, truth, predictions and errors; 0 without."""
    if p.markers_from is None:
        return 0.0
    from sim.motion import motion_bytes
    return motion_bytes(p.markers_from, p.markers_rate, p.markers)


def c3d_bytes(p: RunParams) -> float:
    """Peak bytes of a run's C3D files (truth.c3d, markers.c3d): kept frame by frame, written
    whole at the end, one after the other (:data:`C3D_BYTES`)."""
    return C3D_BYTES * p.frames * p.markers


def launch_needs(p: RunParams, n: int, n_voxels: int, groups: list[int],
                 history: int, c3d: bool = False) -> dict[str, float]:
    """Estimated peak bytes of a launch, by part: ``groups`` are the cameras hosted by each
    camnode process, ``history`` the per-frame rings' length; ``c3d``: the sim writes the C3D
    files (--reconstruct)."""
    h = min(history, p.frames)
    cam = [PROCESS_BYTES + grid_bytes(n, n_voxels) + k * n_voxels + MARKER_BYTES * p.markers
           + BLOB_BYTES * k * (p.spurious + p.markers) + STAMP_BYTES * h * (CAM_STAMPS + k)
           for k in groups]
    reports = STAMP_BYTES * h * (CAM_STAMPS * len(groups) + n + COORD_STAMPS)
    return {"camnode processes": sum(cam),
            "coordinator": PROCESS_BYTES + 128 * n * n + STAMP_BYTES * h * COORD_STAMPS,
            "sim": PROCESS_BYTES + _render_bytes(p, n) + _take_bytes(p) + STAMP_BYTES * h * SIM_STAMPS
            + reports,
            "launch": PROCESS_BYTES,
            **({"C3D files": c3d_bytes(p)} if c3d else {})}


def simulate_needs(p: RunParams, n: int, n_voxels: int, c3d: bool = False) -> dict[str, float]:
    """Estimated peak bytes of `camsel simulate` (one process), by part; ``c3d``: it writes the
    C3D files (--out)."""
    return {"space partition": grid_bytes(n, n_voxels),
            "rendering": _render_bytes(p, n) + MARKER_BYTES * p.markers + _take_bytes(p),
            "process": PROCESS_BYTES + 1024 * p.frames,
            **({"C3D files": c3d_bytes(p)} if c3d else {})}


HINTS = {"camnode processes": "a larger rig voxel or a larger --per-process K (fewer processes, "
                              "each holding the partition once)",
         "space partition": "a larger rig voxel",
         "sim": "fewer --markers or --spurious", "rendering": "fewer --markers or --spurious",
         "coordinator": "fewer cameras", "launch": "fewer processes", "process": "fewer --frames",
         "C3D files": "fewer --frames or --markers (the C3D files are written whole at the end: "
                      "a long take in several shorter ones)"}


def check_memory(needs: dict[str, float], what: str, hint: str | None = None,
                 avail: int | None = None) -> float:
    """Total of ``needs``; InputError naming the estimate, its largest parts and the memory
    available (``avail``, default now) if it does not fit; ``hint`` says what to change
    (default: by the largest part, :data:`HINTS`)."""
    total = sum(needs.values())
    avail = available_memory() if avail is None else avail
    if avail is not None and total > avail:
        top = sorted(needs.items(), key=lambda kv: -kv[1])[:2]
        parts = ", ".join(f"{k} ~{v / GIB:.3g} GiB" for k, v in top)
        raise InputError(f"{what} needs ~{total / GIB:.3g} GiB of memory ({parts}), "
                         f"{avail / GIB:.1f} GiB available: use "
                         f"{hint or HINTS.get(top[0][0], 'less')}")
    return total


def check_simulate(p: RunParams, c3d: bool = False) -> float:
    """Refuse (InputError) an offline run that cannot fit in memory (``c3d``: with the C3D
    files of --out); its estimated bytes."""
    rig = make_rig(p)
    n_vox = math.prod(grid_shape(rig.volume, rig.voxel))
    return check_memory(simulate_needs(p, rig.n_cameras, n_vox, c3d), "this run")


def check_sim_params(p: RunParams) -> None:
    """The sim node's own check of its run parameters and of its memory (its camera count comes
    from its rig file, so the generated-rig bound on --cameras does not apply)."""
    check_params(dataclasses.replace(p, cameras=1, rig=None))
    check_memory({"sim": PROCESS_BYTES + _render_bytes(p, p.cameras) + _take_bytes(p)}, "the sim")
