"""Automatic camera rig on the ceiling and the four perimeter walls (SPEC §3).

Layout (deterministic per ``rng``; metres, world frame at a volume corner, cube side L):

* Surfaces are assigned round-robin by camera id: ``j % 5`` → ceiling, wall x=0, wall x=L, wall y=0,
  wall y=L (see :data:`SURFACES`). So every surface gets ⌊N/5⌋ or ⌈N/5⌉ cameras, ids interleaved.
* Cameras sit exactly on their surface (ceiling z = L; walls at x or y = 0 or L), which is what
  :func:`camera_surfaces` relies on. On its surface, the k-th camera of that surface takes the k-th
  point of the R2 low-discrepancy sequence (a 2-D golden-ratio sequence, well spread for any count)
  started at a random offset per surface, plus a small random jitter. Ceiling points span
  [0.05 L, 0.95 L]²; wall points span [0.05 L, 0.95 L] along the wall and [0.45 L, 0.95 L] in height
  (mocap cameras hang high and look down).
* Each camera aims (``look_at``, x axis horizontal) at a uniform random point of the central region
  [0.25 L, 0.75 L]³; the segment to it lies inside the volume, so with near = 1, far = 5 in a
  5 m cube a large part of the view pyramid is inside the volume.
* Every camera must see at least one voxel centroid (SPEC §3). A cheap certificate checks voxel
  centroids snapped from points on the optical axis; a camera that fails it gets the exact full
  test, and a camera whose voxel set is really empty redraws its target and position jitter
  (bounded retries, then :class:`~camsel.errors.InputError`).

Random draws, in this fixed order: per-surface offsets (5, 2), per-camera jitter (N, 2),
targets (N, 3), then, only if needed, the retries of failing cameras in ascending id order.
"""

from __future__ import annotations

import numpy as np

from camnode.partition import space_partition
from camsel.config import WorldConfig
from camsel.errors import InputError
from camsel.geometry import (
    Rig,
    grid_shape,
    in_view,
    look_at,
    square_intrinsics,
    voxel_centroids,
    world_to_camera,
    world_to_cameras,
)
from camsel.rigio import check_grid
from camsel.wire import MAX_CAMERAS

SURFACES = ("ceiling", "wall_x0", "wall_x1", "wall_y0", "wall_y1")
_G = 1.32471795724474602596  # plastic number: R2 sequence step (1/g, 1/g²)
_R2 = np.array([1.0 / _G, 1.0 / _G ** 2])
_MARGIN = 0.05       # fraction of L kept free at the surface edges
_WALL_LOW = 0.45     # lowest wall camera, fraction of L
_CENTRAL = (0.25, 0.75)  # aim region per axis, fractions of L
_RETRIES = 64
DEFAULT_WORLD = WorldConfig()  # frozen: safe as a shared default


def _validate(n_cameras: int, config: WorldConfig) -> None:
    if isinstance(n_cameras, bool) or not isinstance(n_cameras, int | np.integer):
        raise InputError(f"number of cameras must be an integer, got {n_cameras!r}")
    if not 1 <= n_cameras <= MAX_CAMERAS:
        raise InputError(f"number of cameras must be in 1..{MAX_CAMERAS}, got {n_cameras}")
    c = config
    if not (np.isfinite(c.volume) and c.volume > 0):
        raise InputError(f"volume must be > 0 m, got {c.volume}")
    if not (np.isfinite(c.voxel) and 0 < c.voxel <= c.volume):
        raise InputError(f"voxel must be in (0, volume], got {c.voxel}")
    check_grid(np.full(3, float(c.volume)), float(c.voxel), int(n_cameras), "rig")
    if not (0 <= c.near < c.far and np.isfinite(c.far)):
        raise InputError(f"need 0 <= near < far, got near={c.near}, far={c.far}")
    if not (0 < c.half_angle < np.pi / 2):
        raise InputError(f"half_angle must be in (0, pi/2), got {c.half_angle}")
    if int(c.width) < 1 or int(c.height) < 1:
        raise InputError(f"image size must be positive, got {c.width}x{c.height}")


def _surface_points(surface: np.ndarray, unit: np.ndarray, L: float) -> np.ndarray:
    """(N, 3) camera centres from surface index (N,) and unit-square coordinates (N, 2)."""
    a = (_MARGIN + (1 - 2 * _MARGIN) * unit[:, 0]) * L          # along the surface
    b_ceil = (_MARGIN + (1 - 2 * _MARGIN) * unit[:, 1]) * L
    h = (_WALL_LOW + (1 - _MARGIN - _WALL_LOW) * unit[:, 1]) * L  # wall height
    zero, full = np.zeros_like(a), np.full_like(a, L)
    pos = np.empty((surface.size, 3))
    choices = [
        np.stack([a, b_ceil, full], axis=1),  # ceiling
        np.stack([zero, a, h], axis=1),       # wall x = 0
        np.stack([full, a, h], axis=1),       # wall x = L
        np.stack([a, zero, h], axis=1),       # wall y = 0
        np.stack([a, full, h], axis=1),       # wall y = L
    ]
    for s, pts in enumerate(choices):
        sel = surface == s
        pos[sel] = pts[sel]
    return pos


def _unit_coords(k: np.ndarray, offset: np.ndarray, jitter: np.ndarray,
                 n_on: np.ndarray) -> np.ndarray:
    """R2-sequence point k of its surface + jitter scaled to the surface's spacing, in [0, 1)²."""
    base = np.mod(offset + (k[:, None] + 1) * _R2[None, :], 1.0)
    spacing = 1.0 / np.sqrt(np.maximum(n_on, 1))[:, None]
    # Jitter of ±0.25 of the typical spacing keeps the spread; clip (not wrap) stays on the surface.
    return np.clip(base + 0.25 * spacing * jitter, 0.0, 1.0)


def _sees_a_voxel_quick(centre: np.ndarray, R: np.ndarray, K: np.ndarray, config: WorldConfig,
                        volume: np.ndarray) -> np.ndarray:
    """(N,) True where a voxel centroid snapped from a point of the optical axis is in view.

    Sufficient (exact ``in_view`` on real centroids), not necessary: failures get the full test.
    """
    n_grid = np.array(grid_shape(volume, config.voxel))
    d = np.linspace(config.near, config.far, 17)
    pts = centre[:, None, :] + d[None, :, None] * R[:, None, :, 2]          # (N, S, 3)
    idx = np.clip(np.floor(pts / config.voxel), 0, n_grid - 1)
    cen = (idx + 0.5) * config.voxel                                        # (N, S, 3)
    ok = np.zeros(centre.shape[0], dtype=bool)
    for j in range(centre.shape[0]):  # cameras; rig generation is not a per-frame path
        P = world_to_camera(cen[j], R[j], centre[j])
        ok[j] = bool(np.any(in_view(P, K, config.width, config.height, config.near, config.far)))
    return ok


def _sees_a_voxel_full(centre: np.ndarray, R: np.ndarray, K: np.ndarray, config: WorldConfig,
                       centroids: np.ndarray) -> bool:
    P = world_to_camera(centroids, R, centre)
    return bool(np.any(in_view(P, K, config.width, config.height, config.near, config.far)))


def generate_rig(n_cameras: int, rng: np.random.Generator,
                 config: WorldConfig = DEFAULT_WORLD) -> Rig:
    """A rig of ``n_cameras`` (1..500) square cameras on the ceiling and walls (SPEC §3).

    ``config`` gives the cube side ``volume`` (m), ``voxel`` (m), ``half_angle`` (rad), image
    ``width``/``height`` (px) and ``near``/``far`` (m). Same ``rng`` state → bit-identical rig.
    Every camera has a non-empty voxel set. Raises :class:`~camsel.errors.InputError` for a bad
    count or config, or if some camera cannot see any voxel (volume too small for near/far).
    """
    _validate(n_cameras, config)
    n = int(n_cameras)
    L = float(config.volume)
    volume = np.full(3, L)
    K = square_intrinsics(int(config.width), int(config.height), config.half_angle)

    surface = np.arange(n) % len(SURFACES)
    k_on = np.arange(n) // len(SURFACES)                      # rank of the camera on its surface
    n_on = np.bincount(surface, minlength=len(SURFACES))[surface]
    offsets = rng.random((len(SURFACES), 2))
    jitter = rng.uniform(-1.0, 1.0, (n, 2))
    lo, hi = _CENTRAL
    targets = rng.uniform(lo * L, hi * L, (n, 3))

    centre = _surface_points(surface, _unit_coords(k_on, offsets[surface], jitter, n_on), L)
    R = np.stack([look_at(centre[j], targets[j]) for j in range(n)])

    ok = _sees_a_voxel_quick(centre, R, K, config, volume)
    if not np.all(ok):
        centroids = voxel_centroids(volume, config.voxel)
        for j in np.flatnonzero(~ok):
            tries = 0
            while not _sees_a_voxel_full(centre[j], R[j], K, config, centroids):
                if tries == _RETRIES:
                    raise InputError(
                        f"camera {j} sees no voxel after {_RETRIES} placements: the volume "
                        f"({L} m) is too small for near={config.near}, far={config.far}")
                tries += 1
                jit = rng.uniform(-1.0, 1.0, (1, 2))
                tgt = rng.uniform(lo * L, hi * L, 3)
                unit = _unit_coords(k_on[j:j + 1], offsets[surface[j:j + 1]], jit, n_on[j:j + 1])
                centre[j] = _surface_points(surface[j:j + 1], unit, L)[0]
                R[j] = look_at(centre[j], tgt)

    return Rig(volume=volume, voxel=float(config.voxel), K=np.repeat(K[None], n, axis=0),
               R_wc=R, T_wc=centre,
               width=np.full(n, int(config.width), dtype=np.int64),
               height=np.full(n, int(config.height), dtype=np.int64),
               near=np.full(n, float(config.near)), far=np.full(n, float(config.far)))


def camera_surfaces(rig: Rig) -> list[str]:
    """Name of the surface (:data:`SURFACES`) each camera centre lies on, or ``"other"``.

    Exact for generated rigs (centres placed exactly on the boundary); an imported calibration
    will mostly give ``"other"``. The ceiling wins over a wall on their shared edge.
    """
    T, V = rig.T_wc, rig.volume
    names = []
    for x, y, z in T:
        if z == V[2]:
            names.append("ceiling")
        elif x == 0:
            names.append("wall_x0")
        elif x == V[0]:
            names.append("wall_x1")
        elif y == 0:
            names.append("wall_y0")
        elif y == V[1]:
            names.append("wall_y1")
        else:
            names.append("other")
    return names


def voxel_set_sizes(rig: Rig, chunk: int = 32) -> np.ndarray:
    """(N,) int64 |V_j|: voxel centroids in view of each camera (SPEC §4), computed in chunks."""
    centroids = voxel_centroids(rig.volume, rig.voxel, rig.origin)
    sizes = np.empty(rig.n_cameras, dtype=np.int64)
    for s in range(0, rig.n_cameras, chunk):
        P = world_to_cameras(centroids, rig.R_wc[s:s + chunk], rig.T_wc[s:s + chunk])
        for i in range(P.shape[0]):
            j = s + i
            sizes[j] = int(np.count_nonzero(in_view(P[i], rig.K[j], int(rig.width[j]),
                                                    int(rig.height[j]), rig.near[j], rig.far[j])))
    return sizes


def rig_warnings(rig: Rig, source: str = "rig") -> list[str]:
    """One-line warnings about a rig that runs but cannot do what a rig is for, from its space
    partition (SPEC §4): cameras whose voxel set is empty (wrong units, transposed rotations,
    near/far off), and a volume no camera pair overlaps (nothing can be reconstructed). The
    cheaper check of camera centres far outside the volume is
    :func:`camsel.rigio.camera_warnings`, which every load of a rig file prints."""
    part = space_partition(rig)
    n = rig.n_cameras
    lines = []
    empty = np.flatnonzero(~part.any(axis=1))
    if empty.size:
        lines.append(f"warning: {source}: {empty.size} of {n} camera(s) see no voxel of the volume "
                     f"(camera {rig.camera_labels(empty)}): check the units (metres), the rotations "
                     "(R_wc's columns are the camera axes in world), near/far and the volume")
    seen = np.count_nonzero(part, axis=0)
    if n >= 2 and part.size and not (seen >= 2).any():
        lines.append(f"warning: {source}: no voxel of the volume is seen by two cameras: no camera "
                     "pair overlaps, so no marker can be reconstructed")
    return lines
