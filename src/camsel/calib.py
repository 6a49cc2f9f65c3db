"""Read real camera calibrations and turn them into a :class:`camsel.geometry.Rig` (SPEC §2, §3).

Every reader returns a list of :class:`Calib`: a camera's name, K, pose as camsel stores it (R_wc =
camera axes in world as columns, T_wc = camera centre in world, in the file's own length unit),
image size and the distortion coefficients (read, reported, not used: SPEC §2 is pinhole). A
world → camera calibration x_c = R X + t becomes R_wc = Rᵀ, T_wc = −Rᵀ t. camsel's camera frame is
OpenCV's (x right, y down, optical axis +z, pixel = (K x_c)[:2] / (K x_c)[2]), so no axis flip is
needed. K is kept as calibrated: fx ≠ fy and a skew are honoured by the view test (a K scaled so
that K[2, 2] ≠ 1 is normalised; any other lower-triangle entry is refused).

Formats (``FORMATS``; default length unit in ``DEFAULT_UNITS``):

- ``anipose``: aniposelib TOML, one table per camera with ``name``, ``size`` = [W, H], ``matrix``
  (K), ``distortions``, ``rotation`` (Rodrigues vector of R) and ``translation`` (t); millimetres.
- ``opencv``: JSON or YAML (by extension ``.yaml``/``.yml``, PyYAML) from a calibration script,
  world → camera x_c = R X + t, metres. Accepted shapes: ``{"cameras": [cam, ...]}``,
  ``{"cameras": {name: cam}}`` or ``{name: cam, ...}``; a cam has ``K`` (or ``camera_matrix``),
  ``R`` (3×3) or ``rvec`` (Rodrigues), ``t`` (or ``T``/``tvec``; 3 or 3×1), ``size`` = [W, H] or
  ``width`` + ``height``, optional ``dist`` (or ``D``/``distCoeffs``) and ``name`` (default
  ``cam<i>``). Matrices may be nested lists, flat lists of 9, or OpenCV FileStorage
  ``!!opencv-matrix`` nodes (``%YAML:1.0`` files are read).
- ``panoptic``: CMU Panoptic Studio ``{"cameras": [{"name", "type", "resolution": [W, H], "K",
  "distCoef", "R", "t"}]}``, world → camera, centimetres, world y pointing down (import it with
  ``up="-y"`` for a z-up world).
- ``camsel``: the project's own rig JSON (SPEC §3); cameras are named by their id.

:func:`build_rig` then keeps the cameras whose name matches ``select``, scales lengths to metres,
turns the world so the source's up axis becomes +z, re-orthonormalises rotations that are within
``ROT_FIX_TOL`` of SO(3) (one warning line) and refuses worse ones, and fits the volume, voxel and
depth range (rules in :func:`auto_volume` and :func:`derived_ranges`).
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from camsel.geometry import Rig, world_to_cameras
from camsel.rigio import RigError, check_grid, rig_from_dict, rig_to_dict, validate_camera_pose

FORMATS = ("anipose", "opencv", "panoptic", "camsel")
DEFAULT_UNITS = {"anipose": "mm", "opencv": "m", "panoptic": "cm", "camsel": "m"}
UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
UP_AXES = ("z", "-z", "y", "-y", "x", "-x")
ROT_FIX_TOL = 1e-3   # max |RᵀR − I| that is projected onto SO(3); worse is refused
ROT_EXACT_TOL = 1e-9  # below this a rotation is kept bit for bit
VOXELS_PER_SIDE = 20  # default voxel = smallest side of the volume / this
NEAR_FRACTION = 0.5   # default near = this × the camera's distance to the volume
PLAUSIBLE_SIDE = (0.02, 100.0)  # m: a capture volume outside this suggests the wrong --units
SAMPLES = 32          # grid points per axis of each sampling pass of auto_volume

# Proper signed-permutation rotations Q (det +1) with Q @ axis = +z: exact in floating point.
_UP = {
    "z": np.eye(3),
    "-z": np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]),
    "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
    "x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
    "-x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
}


@dataclass
class Calib:
    """One camera of a calibration, pose in camsel's convention, lengths in the file's unit."""

    name: str
    K: np.ndarray       # (3, 3)
    R_wc: np.ndarray    # (3, 3) columns = camera axes in world
    T_wc: np.ndarray    # (3,) centre in world
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class Imported:
    """The result of :func:`build_rig`: the rig, the kept camera names and the warning lines."""

    rig: Rig
    names: list[str]
    dist: list[np.ndarray]
    warnings: list[str]


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a Rodrigues vector (axis × angle), as OpenCV's cv::Rodrigues."""
    r = np.asarray(rvec, float)
    theta = float(np.linalg.norm(r))
    if theta < 1e-300:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)


# --- field parsing ------------------------------------------------------------------------------

def _matrix(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    if isinstance(value, dict) and {"rows", "cols", "data"} <= value.keys():  # OpenCV FileStorage
        value = value["data"]
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise RigError(f"{where}: not a numeric array of shape {shape}") from None
    if arr.size == math.prod(shape) and arr.shape != shape:
        arr = arr.reshape(shape)  # flat lists, 3×1 columns
    if arr.shape != shape:
        raise RigError(f"{where}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise RigError(f"{where}: contains a non-finite number")
    return arr


def _get(cam: dict, names: tuple[str, ...], where: str, required: bool = True) -> Any:
    for n in names:
        if n in cam:
            return cam[n]
    if required:
        raise RigError(f"{where}: missing field '{names[0]}'")
    return None


def _size(value: Any, where: str) -> tuple[int, int]:
    if (not isinstance(value, list | tuple) or len(value) != 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                       and v == int(v) and v > 0 for v in value)):
        raise RigError(f"{where}: expected [width, height] of positive integers, got {value!r}")
    return int(value[0]), int(value[1])


def _intrinsics(value: Any, where: str) -> np.ndarray:
    K = _matrix(value, (3, 3), where)
    if K[2, 2] > 0 and K[2, 2] != 1 and K[2, 0] == 0 and K[2, 1] == 0:
        K = K / K[2, 2]  # a homogeneous scale of K is the same camera
    validate_camera_pose(K, np.eye(3), where)  # the K part of the rig file's own check
    return K


def _from_world_to_camera(name: str, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                          size: tuple[int, int], dist: Any, where: str) -> Calib:
    if isinstance(dist, dict) and "data" in dist:  # OpenCV FileStorage
        dist = dist["data"]
    try:
        d = np.zeros(0) if dist is None else np.ravel(np.array(dist, dtype=float))
    except (TypeError, ValueError):
        raise RigError(f"{where}: distortion: not a list of numbers") from None
    return Calib(name=name, K=K, R_wc=R.T.copy(), T_wc=-(R.T @ t), width=size[0], height=size[1],
                 dist=d)


# --- readers --------------------------------------------------------------------------------------

def read_anipose(path: Path) -> list[Calib]:
    """Cameras of an aniposelib calibration TOML (tables with a ``matrix``), in file order."""
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{path}: not valid TOML ({exc})") from None
    out = []
    for key, cam in data.items():
        if key == "metadata" or not isinstance(cam, dict):
            continue
        name = str(cam.get("name", key))
        where = f"{path}: camera {name}"
        K = _intrinsics(_get(cam, ("matrix",), where), f"{where}: matrix")
        R = rodrigues(_matrix(_get(cam, ("rotation",), where), (3,), f"{where}: rotation"))
        t = _matrix(_get(cam, ("translation",), where), (3,), f"{where}: translation")
        size = _size(_get(cam, ("size",), where), f"{where}: size")
        out.append(_from_world_to_camera(name, K, R, t, size, cam.get("distortions"), where))
    return out


def _load_structured(path: Path) -> Any:
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        class _Loader(yaml.SafeLoader):
            pass

        _Loader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                                lambda loader, node: loader.construct_mapping(node, deep=True))
        text = re.sub(r"^%YAML:1\.0", "%YAML 1.1", text)  # OpenCV FileStorage's header
        try:
            return yaml.load(text, Loader=_Loader)
        except yaml.YAMLError as exc:
            raise RigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise RigError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None


def _camera_list(data: Any, path: Path) -> list[tuple[str, Any]]:
    """(name, camera object) pairs of the accepted OpenCV-style shapes, in file order."""
    if isinstance(data, dict) and "cameras" in data:
        data = data["cameras"]
    if isinstance(data, list):
        return [(str(c.get("name", f"cam{i}")) if isinstance(c, dict) else f"cam{i}", c)
                for i, c in enumerate(data)]
    if isinstance(data, dict):
        return [(str(k), v) for k, v in data.items() if isinstance(v, dict)]
    raise RigError(f"{path}: expected {{\"cameras\": [...]}} or an object keyed by camera name")


def read_opencv(path: Path) -> list[Calib]:
    """Cameras of an OpenCV-style JSON/YAML (shapes in the module docstring)."""
    out = []
    for name, cam in _camera_list(_load_structured(path), path):
        where = f"{path}: camera {name}"
        if not isinstance(cam, dict):
            raise RigError(f"{where}: must be an object")
        K = _intrinsics(_get(cam, ("K", "camera_matrix", "cameraMatrix"), where), f"{where}: K")
        if "R" in cam:
            R = _matrix(cam["R"], (3, 3), f"{where}: R")
        elif "rvec" in cam:
            R = rodrigues(_matrix(cam["rvec"], (3,), f"{where}: rvec"))
        else:
            raise RigError(f"{where}: missing field 'R' (or 'rvec')")
        t = _matrix(_get(cam, ("t", "T", "tvec"), where), (3,), f"{where}: t")
        if "size" in cam or "image_size" in cam:
            size = _size(_get(cam, ("size", "image_size"), where), f"{where}: size")
        else:
            w, h = _get(cam, ("width",), where), _get(cam, ("height",), where)
            size = _size([w, h], f"{where}: width/height")
        out.append(_from_world_to_camera(name, K, R, t, size,
                                         _get(cam, ("dist", "D", "distCoeffs"), where, False), where))
    return out


def read_panoptic(path: Path) -> list[Calib]:
    """Cameras of a CMU Panoptic Studio calibration JSON, in file order."""
    data = _load_structured(path)
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
        raise RigError(f"{path}: expected {{\"cameras\": [...]}}")
    out = []
    for i, cam in enumerate(data["cameras"]):
        name = str(cam.get("name", f"cam{i}")) if isinstance(cam, dict) else f"cam{i}"
        where = f"{path}: camera {name}"
        if not isinstance(cam, dict):
            raise RigError(f"{where}: must be an object")
        K = _intrinsics(_get(cam, ("K",), where), f"{where}: K")
        R = _matrix(_get(cam, ("R",), where), (3, 3), f"{where}: R")
        t = _matrix(_get(cam, ("t",), where), (3,), f"{where}: t")
        size = _size(_get(cam, ("resolution",), where), f"{where}: resolution")
        out.append(_from_world_to_camera(name, K, R, t, size, cam.get("distCoef"), where))
    return out


def read_camsel(path: Path) -> list[Calib]:
    """Cameras of a camsel rig file (validated by :func:`camsel.rigio.rig_from_dict`)."""
    rig = rig_from_dict(_load_structured(path), str(path))
    return [Calib(rig.camera_name(j), rig.K[j], rig.R_wc[j], rig.T_wc[j], int(rig.width[j]),
                  int(rig.height[j])) for j in range(rig.n_cameras)]


READERS = {"anipose": read_anipose, "opencv": read_opencv, "panoptic": read_panoptic,
           "camsel": read_camsel}


def read_calibration(path: str | Path, fmt: str) -> list[Calib]:
    """Every camera of ``path`` in format ``fmt`` (one of ``FORMATS``); RigError on bad input."""
    path = Path(path)
    if fmt not in READERS:
        raise RigError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if not path.is_file():
        raise RigError(f"{path}: no such file")
    try:
        cams = READERS[fmt](path)
    except OSError as exc:
        raise RigError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise RigError(f"{path}: not a text file") from None
    if not cams:
        raise RigError(f"{path}: no camera found (is --format {fmt} right?)")
    return cams


#: Keys under which calibration tools store a reprojection error in pixels (aniposelib's
#: ``metadata.error``; OpenCV-style files' per-camera ``rms`` / ``reprojection_error`` / ``error``).
ERROR_KEYS = ("reprojection_error", "rms", "error")


def calibration_quality(path: str | Path, fmt: str) -> dict[str, Any]:
    """What the calibration file says of its own quality, where it says anything:
    ``{"reprojection_error_px": float}`` for the whole calibration and ``{"per_camera_px": {name:
    float}}`` for cameras that carry their own; ``{}`` when it says nothing (the file has been read
    by :func:`read_calibration` already, so it parses)."""
    path = Path(path)
    out: dict[str, Any] = {}

    def error_of(obj: Any) -> float | None:
        for key in ERROR_KEYS if isinstance(obj, dict) else ():
            value = obj.get(key)
            if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
                return float(value)
        return None

    if fmt == "anipose":
        data = tomllib.loads(path.read_text())
        whole = error_of(data.get("metadata"))
        cams = [(str(c.get("name", k)), c) for k, c in data.items()
                if k != "metadata" and isinstance(c, dict)]
    elif fmt in ("opencv", "panoptic"):
        data = _load_structured(path)
        whole = error_of(data) if isinstance(data, dict) else None
        cams = _camera_list(data, path)
    else:
        return out
    if whole is not None:
        out["reprojection_error_px"] = whole
    per = {name: e for name, c in cams if (e := error_of(c)) is not None}
    if per:
        out["per_camera_px"] = per
    return out


# --- conversion -----------------------------------------------------------------------------------

def fix_rotations(cams: list[Calib], source: str) -> list[str]:
    """Project rotations within ``ROT_FIX_TOL`` of SO(3) onto it (SVD, nearest in Frobenius norm);
    refuse worse ones and reflections. Returns at most one warning line."""
    fixed, worst = [], 0.0
    for c in cams:
        R = c.R_wc
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > ROT_FIX_TOL:
            raise RigError(f"{source}: camera {c.name}: rotation is not orthonormal "
                           f"(max |RᵀR − I| = {err:.3g} > {ROT_FIX_TOL:g})")
        if np.linalg.det(R) < 0:
            raise RigError(f"{source}: camera {c.name}: rotation is a reflection (det = −1)")
        if err > ROT_EXACT_TOL:
            u, _, vt = np.linalg.svd(R)
            c.R_wc = u @ vt
            fixed.append(c.name)
            worst = max(worst, err)
    if not fixed:
        return []
    names = ", ".join(fixed[:8]) + (", ..." if len(fixed) > 8 else "")
    return [f"warning: {source}: {len(fixed)} rotation(s) re-orthonormalised onto SO(3) (max "
            f"|RᵀR − I| = {worst:.3g}; camera {names})"]


def _coverage(points: np.ndarray, rig_like: tuple, depth: np.ndarray) -> np.ndarray:
    """(M,) number of cameras whose image contains each point within distance ``depth``."""
    K, R, T, W, H = rig_like
    count = np.zeros(len(points), dtype=np.int64)
    step = max(1, (1 << 20) // max(1, len(points)))  # bounded temporaries: ~8 MB per array
    for a in range(0, len(K), step):
        s = slice(a, a + step)
        P = world_to_cameras(points, R[s], T[s])   # (n, M, 3)
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[s, 0, 0, None] * (x / z) + K[s, 0, 1, None] * (y / z) + K[s, 0, 2, None]
            v = K[s, 1, 1, None] * (y / z) + K[s, 1, 2, None]
            ok = ((z > 0) & (u >= 0) & (u < W[s, None]) & (v >= 0) & (v < H[s, None])
                  & (np.sqrt(x * x + y * y + z * z) <= depth[s, None]))
        count += ok.sum(axis=0)
    return count


def _grid(lo: np.ndarray, hi: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    step = (hi - lo) / n
    axes = [lo[i] + (np.arange(n) + 0.5) * step[i] for i in range(3)]
    a, b, c = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel(), b.ravel(), c.ravel()], axis=1), step


def auto_volume(cams: list[Calib], far: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the box the cameras' views cover, in the cameras' (metre) frame.

    Rule: S = the largest distance between two camera centres. Points are sampled on a
    ``SAMPLES``³ grid over the camera centres' bounding box grown by S/4 on every side; a point
    counts for a camera when it projects inside its image within distance ``far`` (default S). The
    box is the bounding box of the samples seen by at least k* = max(2, ⌈m/2⌉) cameras, m the best
    coverage of any sample: the region that most of the rig looks at, which is the shared central
    volume of a mouse rig and the room of a ceiling-and-walls rig, not the far wall behind it. A
    second pass samples that box (grown by one step) on a finer grid with the same k*.
    """
    T = np.array([c.T_wc for c in cams])
    if len(cams) < 2:
        raise RigError("the volume is placed where at least 2 cameras look: this rig has one camera")
    S = float(np.max(np.linalg.norm(T[:, None, :] - T[None, :, :], axis=-1)))
    if S <= 0:
        raise RigError("cannot place the volume: every camera centre is the same point")
    rig_like = (np.array([c.K for c in cams]), np.array([c.R_wc for c in cams]), T,
                np.array([c.width for c in cams], float), np.array([c.height for c in cams], float))
    depth = np.full(len(cams), S if far is None else far)
    lo, hi = T.min(axis=0) - S / 4, T.max(axis=0) + S / 4
    pts, step = _grid(lo, hi, SAMPLES)
    count = _coverage(pts, rig_like, depth)
    k_star = max(2, math.ceil(int(count.max()) / 2))
    for final in (False, True):
        seen = pts[count >= k_star]
        if seen.size == 0:
            raise RigError("cannot place the volume: no point is seen by two cameras (are the "
                           "rotations world → camera? the units right? --far too short?)")
        lo, hi = seen.min(axis=0) - step / 2, seen.max(axis=0) + step / 2
        if final:
            return lo, hi
        pts, step = _grid(lo - step, hi + step, SAMPLES)
        count = _coverage(pts, rig_like, depth)


def derived_ranges(T_wc: np.ndarray, lo: np.ndarray, hi: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """Default (near (N,), far (N,), voxel) for cameras at ``T_wc`` and the volume [lo, hi].

    near_j = ``NEAR_FRACTION`` × camera j's distance to the box (0 inside it), rounded down to the
    millimetre; far_j = its distance to the box's farthest corner, rounded up to the millimetre;
    voxel = the smallest side / ``VOXELS_PER_SIDE``, to 2 significant digits.
    """
    gap = np.linalg.norm(np.maximum(0.0, np.maximum(lo - T_wc, T_wc - hi)), axis=1)
    corner = np.linalg.norm(np.maximum(np.abs(T_wc - lo), np.abs(T_wc - hi)), axis=1)
    near = np.floor(NEAR_FRACTION * gap * 1000.0) / 1000.0
    far = np.ceil(corner * 1000.0) / 1000.0
    v = float(np.min(hi - lo)) / VOXELS_PER_SIDE
    voxel = float(f"{v:.2g}")
    return near, far, voxel


TYPICAL_SIDE = 5.0  # m: the side of a usual capture volume, to guess a file's units by


def likely_units(side: float, units: str) -> list[str]:
    """The other units under which a volume of longest side ``side`` metres (read as ``units``)
    falls in ``PLAUSIBLE_SIDE``, the one most like a usual capture volume first."""
    sides = {u: side * UNITS[u] / UNITS[units] for u in UNITS if u != units}
    fits = [u for u, x in sides.items() if PLAUSIBLE_SIDE[0] <= x <= PLAUSIBLE_SIDE[1]]
    return sorted(fits, key=lambda u: abs(math.log(sides[u] / TYPICAL_SIDE)))


def check_volume_side(side: float, units: str, source: str, force: bool, warnings: list[str]) -> None:
    """Refuse (or with ``force`` warn of) a volume side no capture volume has: wrong units."""
    if PLAUSIBLE_SIDE[0] <= side <= PLAUSIBLE_SIDE[1]:
        return
    guess = likely_units(side, units)
    hint = ("; the file is likely in " + " or ".join(
        f"{u} (--units {u}: {side * UNITS[u] / UNITS[units]:.3g} m)" for u in guess)) if guess else ""
    text = (f"{source}: the volume's longest side is {side:.3g} m read as --units {units}, outside "
            f"{PLAUSIBLE_SIDE[0]:g}–{PLAUSIBLE_SIDE[1]:g} m{hint}")
    if not force:
        raise RigError(text + "; --force to import it anyway")
    warnings.append(f"warning: {text}")


def build_rig(cams: list[Calib], source: str, units: str = "m", select: str | None = None,
              up: str = "z", volume: str | tuple[float, float, float] = "auto",
              near: float | None = None, far: float | None = None,
              voxel: float | None = None, force: bool = False) -> Imported:
    """The validated camsel rig of ``cams`` (see the module docstring); RigError on bad input.

    ``volume`` is "auto" (:func:`auto_volume`) or (X, Y, Z) metres centred where auto would centre
    it; the rig's origin is the box's min corner. near / far / voxel default to
    :func:`derived_ranges`. A volume whose longest side is outside ``PLAUSIBLE_SIDE`` is refused
    (almost certainly the wrong ``units``) unless ``force``, which makes it a warning.
    """
    if units not in UNITS:
        raise RigError(f"unknown units {units!r}; expected mm, cm or m")
    if up not in _UP:
        raise RigError(f"unknown up axis {up!r}; expected one of {', '.join(UP_AXES)}")
    warnings: list[str] = []
    cams = [replace(c) for c in cams]  # the caller's list stays as read
    if select is not None:
        try:
            pattern = re.compile(select)
        except re.error as exc:
            raise RigError(f"--select {select!r} is not a regular expression ({exc})") from None
        cams = [c for c in cams if pattern.search(c.name)]
        if not cams:
            raise RigError(f"{source}: no camera name matches --select {select!r}")
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise RigError(f"{source}: camera {dup}: name appears twice")
    warnings += fix_rotations(cams, source)
    Q, scale = _UP[up], UNITS[units]
    for c in cams:
        if up != "z":
            c.R_wc, c.T_wc = Q @ c.R_wc, Q @ c.T_wc  # signed permutation: exact
        if scale != 1.0:
            c.T_wc = c.T_wc * scale
    lo, hi = auto_volume(cams, far)
    if volume != "auto":
        size = np.asarray(volume, float)
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise RigError(f"--volume must be 'auto' or three positive sides X,Y,Z, got {volume!r}")
        centre = (lo + hi) / 2
        lo, hi = centre - size / 2, centre + size / 2
    check_volume_side(float(np.max(hi - lo)), units, source, force, warnings)
    T = np.array([c.T_wc for c in cams])
    d_near, d_far, d_voxel = derived_ranges(T, lo, hi)
    n_arr = d_near if near is None else np.full(len(cams), float(near))
    f_arr = d_far if far is None else np.full(len(cams), float(far))
    vox = d_voxel if voxel is None else float(voxel)
    if not (math.isfinite(vox) and vox > 0):
        raise RigError(f"--voxel must be > 0, got {vox}")
    if np.any(n_arr < 0) or np.any(n_arr >= f_arr):
        raise RigError(f"need 0 <= near < far, got near={float(n_arr.max()):g}, "
                       f"far={float(f_arr.min()):g}")
    check_grid(hi - lo, vox, len(cams), source)
    rig = Rig(volume=hi - lo, voxel=vox, K=np.array([c.K for c in cams]),
              R_wc=np.array([c.R_wc for c in cams]), T_wc=T,
              width=np.array([c.width for c in cams], dtype=np.int64),
              height=np.array([c.height for c in cams], dtype=np.int64),
              near=np.asarray(n_arr, float), far=np.asarray(f_arr, float), origin=lo,
              names=tuple(names))
    rig_from_dict(rig_to_dict(rig), source)  # the saved file must pass load_rig's validation
    dist = [c.dist for c in cams]
    nz = [c.name for c in cams if c.dist.size and np.any(c.dist != 0)]
    if nz:
        worst = max(float(np.max(np.abs(c.dist))) for c in cams if c.dist.size)
        warnings.append(f"warning: {source}: distortion coefficients of {len(nz)} camera(s) read "
                        f"and ignored (pinhole model, SPEC §2; max |coefficient| {worst:.3g})")
    return Imported(rig=rig, names=names, dist=dist, warnings=warnings)


def fov_degrees(K: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """(horizontal, vertical) full field of view in degrees of a pinhole K and image size."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    h = math.atan(cx / fx) + math.atan((width - cx) / fx)
    v = math.atan(cy / fy) + math.atan((height - cy) / fy)
    return math.degrees(h), math.degrees(v)
