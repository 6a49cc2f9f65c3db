"""Rig file I/O and validation (SPEC §3).

The rig file is JSON in metres::

    {"volume": [5.0, 5.0, 5.0], "voxel": 0.2, "origin": [0.0, 0.0, 0.0],
     "cameras": [{"id": 0, "K": [[f, 0, cx], [0, f, cy], [0, 0, 1]], "R_wc": [[...], [...], [...]],
                  "T_wc": [x, y, z], "width": 1024, "height": 1024, "near": 1.0, "far": 5.0}, ...]}

``origin`` (optional, default 0) is the volume's min corner in world: the volume is the box [origin,
origin + volume]. Camera ids are 0..N−1 in list order. A camera may carry a ``name`` (its name or
serial in the calibration it came from: a non-empty string of at most 64 characters, unique in the
rig); cameras without one are called ``cam<id>``. Either every camera has a name or none has.
Every problem is reported as one :class:`RigError` line that names the file, the camera and the
field. A voxel larger than the volume (an empty grid) and a grid whose space partition would not
fit in this machine's memory are refused; a camera whose centre is farther from the volume than its
far plane (it can see no voxel) only gets a warning on stderr.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from camsel.errors import InputError
from camsel.geometry import Rig, grid_shape

ORTHO_TOL = 1e-6
GIB = float(1 << 30)
# Peak bytes per voxel of one camnode process at set-up: computing a voxel set (centroids, camera
# coordinates and the view test's temporaries, measured 96–105 B), plus per camera of the rig its
# row of the gathered partition (1 B) and of the float32 copy behind the overlap counts (4 B).
VOXEL_SET_BYTES = 104
PARTITION_BYTES_PER_CAMERA = 5
_CAMERA_FIELDS = ("id", "K", "R_wc", "T_wc", "width", "height", "near", "far")


class RigError(InputError):
    """A rig that cannot be used; the message is one line."""


def _array(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise RigError(f"{where}: not a numeric array of shape {shape}") from None
    if arr.shape != shape:
        raise RigError(f"{where}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise RigError(f"{where}: contains a non-finite number")
    return arr


def _number(value: Any, where: str, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RigError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise RigError(f"{where}: must be > 0, got {value!r}")
    return float(value)


def _integer(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise RigError(f"{where}: expected a positive integer, got {value!r}")
    return int(value)


def validate_camera_pose(K: np.ndarray, R: np.ndarray, where: str) -> None:
    """Reject a bad K (not upper-triangular pinhole with f > 0) or a non-orthonormal, improper R."""
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise RigError(f"{where}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RigError(f"{where}: K focal lengths must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ORTHO_TOL:
        raise RigError(f"{where}: R_wc is not orthonormal (max |RᵀR − I| = {err:.3g})")
    if np.linalg.det(R) < 0:
        raise RigError(f"{where}: R_wc is a reflection (det = −1), not a rotation")


def available_memory() -> int | None:
    """Bytes of memory available to new processes (MemAvailable of /proc/meminfo); None where
    the kernel does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def grid_bytes(n_cameras: int, n_voxels: int) -> int:
    """Peak bytes one camnode process needs for the space partition of ``n_cameras`` cameras
    over ``n_voxels`` voxels (SPEC §4): its voxel-set computation and the gathered partition."""
    return int(n_voxels) * (VOXEL_SET_BYTES + PARTITION_BYTES_PER_CAMERA * int(n_cameras))


def check_grid(volume: np.ndarray, voxel: float, n_cameras: int, where: str) -> int:
    """Number of voxels V of the grid; RigError if it is empty (the voxel is larger than a side
    of the volume) or if its partition cannot fit in the memory available now."""
    shape = grid_shape(volume, voxel)
    if min(shape) < 1:
        raise RigError(f"{where}: voxel {voxel:g} m is larger than the volume's smallest side "
                       f"{float(np.min(volume)):g} m: the grid has no voxel")
    n_vox = math.prod(shape)
    need, avail = grid_bytes(n_cameras, n_vox), available_memory()
    if avail is not None and need > avail:
        raise RigError(f"{where}: voxel {voxel:g} m makes a grid of {n_vox:.3g} voxels; its space "
                       f"partition for {n_cameras} cameras needs ~{need / GIB:.3g} GiB per camnode "
                       f"process, {avail / GIB:.1f} GiB available (use a larger voxel)")
    return n_vox


def camera_warnings(rig: Rig, source: str = "rig") -> list[str]:
    """One-line warnings about ``rig`` that do not make it unusable: cameras whose centre is
    farther from the volume than their far plane, so that they can see no voxel."""
    lo, hi = rig.bounds
    out = np.linalg.norm(np.maximum(0.0, np.maximum(lo - rig.T_wc, rig.T_wc - hi)), axis=1)
    far = np.flatnonzero(out > rig.far)
    if far.size == 0:
        return []
    return [f"warning: {source}: {far.size} camera centre(s) farther from the volume than their "
            f"far plane, up to {float(out[far].max()):.3g} m outside (camera {rig.camera_labels(far)}): "
            "they see no voxel"]


def rig_from_dict(data: Any, source: str = "rig") -> Rig:
    """Build and validate a :class:`Rig` from the parsed JSON of SPEC §3."""
    if not isinstance(data, dict):
        raise RigError(f"{source}: top level must be an object with volume, voxel, cameras")
    for key in ("volume", "voxel", "cameras"):
        if key not in data:
            raise RigError(f"{source}: missing field '{key}'")
    volume = _array(data["volume"], (3,), f"{source}: volume")
    if np.any(volume <= 0):
        raise RigError(f"{source}: volume sides must be > 0")
    voxel = _number(data["voxel"], f"{source}: voxel")
    origin = _array(data.get("origin", [0.0, 0.0, 0.0]), (3,), f"{source}: origin")
    cams = data["cameras"]
    if not isinstance(cams, list) or not cams:
        raise RigError(f"{source}: cameras must be a non-empty list")
    check_grid(volume, voxel, len(cams), source)
    K, R, T, W, H, near, far = [], [], [], [], [], [], []
    names = _camera_names(cams, source)
    for j, cam in enumerate(cams):
        where = f"{source}: camera {j}"
        if not isinstance(cam, dict):
            raise RigError(f"{where}: must be an object")
        missing = [f for f in _CAMERA_FIELDS if f not in cam]
        if missing:
            raise RigError(f"{where}: missing field '{missing[0]}'")
        if cam["id"] != j or isinstance(cam["id"], bool):
            raise RigError(f"{where}: id is {cam['id']!r}; ids must be 0..N-1 in list order")
        k = _array(cam["K"], (3, 3), f"{where}: K")
        r = _array(cam["R_wc"], (3, 3), f"{where}: R_wc")
        validate_camera_pose(k, r, where)
        n, f = _number(cam["near"], f"{where}: near", positive=False), _number(cam["far"], f"{where}: far")
        if not 0 <= n < f:
            raise RigError(f"{where}: need 0 <= near < far, got near={n}, far={f}")
        K.append(k)
        R.append(r)
        T.append(_array(cam["T_wc"], (3,), f"{where}: T_wc"))
        W.append(_integer(cam["width"], f"{where}: width"))
        H.append(_integer(cam["height"], f"{where}: height"))
        near.append(n)
        far.append(f)
    return Rig(volume=volume, voxel=voxel, K=np.array(K), R_wc=np.array(R), T_wc=np.array(T),
               width=np.array(W, dtype=np.int64), height=np.array(H, dtype=np.int64),
               near=np.array(near), far=np.array(far), origin=origin, names=names)


NAME_MAX = 64


def _camera_names(cams: list, source: str) -> tuple[str, ...]:
    """The cameras' optional names: () when none has one; RigError when only some have."""
    given = [isinstance(c, dict) and "name" in c for c in cams]
    if not any(given):
        return ()
    if not all(given):
        j = given.index(False)
        raise RigError(f"{source}: camera {j}: no name, while other cameras have one "
                       "(name every camera or none)")
    names = []
    for j, cam in enumerate(cams):
        name = cam["name"]
        if not isinstance(name, str) or not name.strip() or len(name) > NAME_MAX:
            raise RigError(f"{source}: camera {j}: name must be a non-empty string of at most "
                           f"{NAME_MAX} characters, got {name!r}")
        if name in names:
            raise RigError(f"{source}: camera {j}: name {name!r} is camera {names.index(name)}'s too")
        names.append(name)
    return tuple(names)


def rig_to_dict(rig: Rig) -> dict:
    """The SPEC §3 JSON object of ``rig`` (floats round-trip exactly through JSON)."""
    out: dict = {
        "volume": rig.volume.tolist(),
        "voxel": float(rig.voxel),
        "cameras": [
            {"id": j, **({"name": rig.names[j]} if rig.names else {}),
             "K": rig.K[j].tolist(), "R_wc": rig.R_wc[j].tolist(), "T_wc": rig.T_wc[j].tolist(),
             "width": int(rig.width[j]), "height": int(rig.height[j]),
             "near": float(rig.near[j]), "far": float(rig.far[j])}
            for j in range(rig.n_cameras)
        ],
    }
    if np.any(rig.origin != 0):  # files of volumes at the world origin stay as they were
        out["origin"] = rig.origin.tolist()
    return out


_warned: set[str] = set()  # rig files whose warnings this process already printed


def load_rig(path: str | Path) -> Rig:
    """Read and validate a rig file; raises :class:`RigError` with a one-line message. Its
    :func:`camera_warnings` go to stderr, once per file and process."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise RigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RigError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    rig = rig_from_dict(data, str(path))
    if str(path) not in _warned:
        _warned.add(str(path))
        for line in camera_warnings(rig, str(path)):
            print(line, file=sys.stderr)
    return rig


def save_rig(rig: Rig, path: str | Path) -> None:
    """Write ``rig`` as the SPEC §3 JSON file."""
    Path(path).write_text(json.dumps(rig_to_dict(rig), indent=1) + "\n")
