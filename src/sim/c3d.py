"""C3D files of an offline run, for any C3D tool (Mokka, Vicon Nexus, Visual3D, ezc3d) (SPEC §9b).

``camsel simulate --out DIR`` writes, with ezc3d:

* ``DIR/truth.c3d`` — the true markers: one point per marker of the world, its true position in
  every frame; a marker absent from a frame (a take's gap) is invalid there.
* ``DIR/markers.c3d`` — the points the association tree rebuilt (:func:`sim.reconstruct.
  reconstruct_frame`, after its last level), when the run reconstructs (``--match`` not off).

Both: one C3D frame per run frame at the run's rate (``POINT:RATE``, Hz: ``--rate``, default
120 Hz, a take's own with ``--markers-from``), first frame 1; world coordinates (SPEC §2, z up:
``POINT:X_SCREEN`` +X, ``POINT:Y_SCREEN`` +Z) in millimetres (``POINT:UNITS`` "mm"); float
storage (``POINT:SCALE`` = −(the largest coordinate / 32000), as the standard asks, in the header
too; each valid point's residual in steps of that size, at most 255 steps). A point
that does not exist in a frame is the C3D standard's invalid sample: coordinates 0 and residual
−1 (ezc3d reads it back as NaN, Mokka and Nexus show a gap).

Labels. A rebuilt point has no identity: the tree matches rays, it does not track or label. So
that markers.c3d opens as a labelled trial beside truth.c3d, its point slots are:

1. one slot per true marker, with truth.c3d's label and order (the take's ``POINT:LABELS`` with
   ``--markers-from``, else ``M000``, ``M001``, …): in each frame, the point that the scoring
   matched to that marker as a true positive (one to one, within the marker radius,
   :func:`sim.reconstruct.score_points`), its residual the RMS distance of its rays to it (mm);
   a gap where the tree found none (missed, or seen by too few cameras);
2. ``GHOST_1`` … ``GHOST_G`` (G: the most ghosts of any frame): each frame's ghosts, points with
   no true marker within the radius, in the order they were built;
3. ``DUP_1`` … ``DUP_D``: each frame's duplicates, second points of a marker already taken.

The labels come from the truth, as an evaluation: slot k of markers.c3d is what the tree gave
for marker k. Ghost and duplicate slots are per frame, not trajectories: ``GHOST_1`` of two
frames are unrelated points (as Nexus's unlabelled ``*k`` points are before labelling).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np

from sim.reconstruct import DUPLICATE, GHOST

MARKERS_FILE = "markers.c3d"
TRUTH_FILE = "truth.c3d"
C3D_FILES = (MARKERS_FILE, TRUTH_FILE)
UNITS = "mm"


def marker_labels(n_markers: int, labels: tuple[str, ...] | list[str] | None = None) -> list[str]:
    """The true markers' labels: ``labels`` (a take's) if given, else M000, M001, …"""
    if labels:
        return [str(s) for s in labels]
    width = max(3, len(str(n_markers - 1)))
    return [f"M{i:0{width}d}" for i in range(n_markers)]


class RunC3D:
    """Accumulates a run's frames for :meth:`write`, in bounded memory: (F, M, 3) float32 for
    the truth and for the true positives, plus each frame's ghosts and duplicates.

    ``frames`` F: the run's frame count; ``n_markers`` M; ``labels``: M marker labels.
    """

    def __init__(self, frames: int, n_markers: int, labels: list[str]) -> None:
        if len(labels) != n_markers:
            raise ValueError(f"{len(labels)} labels for {n_markers} markers")
        self.labels = labels
        self.n = 0
        self.truth = np.full((frames, n_markers, 3), np.nan, dtype=np.float32)   # mm
        self.tp = np.full((frames, n_markers, 3), np.nan, dtype=np.float32)      # mm
        self.tp_res = np.zeros((frames, n_markers), dtype=np.float32)            # mm
        none = np.zeros((0, 4), np.float32)
        self.extra = {GHOST: [none] * frames, DUPLICATE: [none] * frames}        # (k, 4) mm
        self.reconstructed = False

    def add(self, truth: np.ndarray, frame_points: dict[str, Any] | None) -> None:
        """The next frame (after the highest one put so far): :meth:`put`."""
        self.put(self.n, truth, frame_points)

    def put(self, t: int, truth: np.ndarray, frame_points: dict[str, Any] | None) -> None:
        """Frame ``t`` (any order): ``truth`` (M, 3) m (NaN rows absent) and the tree's
        ``frame_points`` of :func:`sim.reconstruct.reconstruct_frame` (None: the truth only;
        points put before stay)."""
        self.truth[t] = 1e3 * np.asarray(truth, float)
        self.n = max(self.n, t + 1)
        if frame_points is None:
            return
        self.reconstructed = True
        xyz = 1e3 * np.asarray(frame_points["points"], float).reshape(-1, 3)
        res = np.asarray(frame_points["residual_mm"], float)
        who = np.asarray(frame_points["assigned"], np.int64)
        tp = who >= 0
        self.tp[t] = np.nan
        self.tp[t, who[tp]] = xyz[tp]
        self.tp_res[t, who[tp]] = res[tp]
        for k in self.extra:
            sel = who == k
            self.extra[k][t] = np.c_[xyz[sel], res[sel]].astype(np.float32)

    def write(self, out: Path, rate: float, frames: int | None = None) -> list[Path]:
        """truth.c3d, and markers.c3d if any frame was reconstructed, in ``out``, of the first
        ``frames`` frames (default: up to the highest put); returns the paths written."""
        F = self.n if frames is None else frames
        written = [out / TRUTH_FILE]
        write_points(written[0], self.truth[:F], np.zeros(self.truth.shape[:2])[:F], self.labels,
                     rate)
        if not self.reconstructed:
            return written
        slots, res, labels = [self.tp[:F]], [self.tp_res[:F]], list(self.labels)
        for k, name in ((GHOST, "GHOST"), (DUPLICATE, "DUP")):
            rows = self.extra[k][:F]
            width = max((r.shape[0] for r in rows), default=0)
            block = np.full((F, width, 4), np.nan, dtype=np.float32)
            for t, r in enumerate(rows):  # one copy per frame into its slots (few points)
                block[t, :r.shape[0]] = r
            slots.append(block[:, :, :3])
            res.append(np.nan_to_num(block[:, :, 3]))
            labels += [f"{name}_{i + 1}" for i in range(width)]
        written.append(out / MARKERS_FILE)
        write_points(written[1], np.concatenate(slots, axis=1), np.concatenate(res, axis=1),
                     labels, rate)
        return written


def write_points(path: Path, xyz_mm: np.ndarray, residual_mm: np.ndarray, labels: list[str],
                 rate: float) -> None:
    """A C3D file of points (module docstring): ``xyz_mm`` (F, P, 3) mm, NaN where a point does
    not exist in a frame (written invalid); ``residual_mm`` (F, P) ≥ 0 (kept in steps of
    |POINT:SCALE|, at most 255 steps); ``labels`` P names; ``rate`` Hz."""
    import ezc3d

    xyz = np.asarray(xyz_mm, dtype=float)
    F, P = xyz.shape[:2]
    gap = np.isnan(xyz).any(axis=2)                              # (F, P)
    pts = np.ones((4, P, F))
    pts[:3] = np.where(gap[..., None], 0.0, xyz).transpose(2, 1, 0)
    # The standard's scale: the largest coordinate over 32000 (the file stays valid if a tool
    # converts it to integers); it is also the residuals' step.
    step = max(float(np.abs(pts[:3]).max(initial=0.0)) / 32000.0, 1e-3)
    word = np.where(gap, -1.0, np.clip(np.rint(np.asarray(residual_mm, float) / step), 0, 255))
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["SCALE"]["value"] = [-step]
    c.add_parameter("POINT", "UNITS", UNITS)
    c.add_parameter("POINT", "X_SCREEN", "+X")
    c.add_parameter("POINT", "Y_SCREEN", "+Z")
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": np.where(gap, -1.0, 0.0).T[None]}
    c.write(str(path))
    _standard_words(path, -step, word)


def _standard_words(path: Path, scale: float, word: np.ndarray) -> None:
    """Put in the file what ezc3d (1.7) writes otherwise: the header's scale factor (words 7–8),
    which it leaves at −1 whatever POINT:SCALE says, and each point's fourth word (F, P): the
    residual in its low byte, as the C3D standard has it (ezc3d puts it in the high byte, the
    camera mask's; the mask stays 0: N cameras do not fit its 7 bits). Float, Intel format, no
    analog data: what :func:`write_points` has ezc3d write."""
    with open(path, "r+b") as f:
        head = f.read(512)
        f.seek(512 * (head[0] - 1) + 3)
        if f.read(1) != b"\x54":
            raise ValueError(f"{path}: not an Intel-format C3D file")
        n_points, n_analog = struct.unpack_from("<HH", head, 2)
        data_start = struct.unpack_from("<H", head, 16)[0]
        if n_points != word.shape[1] or n_analog != 0:
            raise ValueError(f"{path}: unexpected layout ({n_points} points, {n_analog} analog)")
        f.seek(12)
        f.write(struct.pack("<f", scale))
        f.seek(512 * (data_start - 1))
        data = np.frombuffer(f.read(16 * word.size), dtype="<f4").reshape(word.shape + (4,)).copy()
        data[:, :, 3] = word
        f.seek(512 * (data_start - 1))
        f.write(data.tobytes())


def read_points(path: Path) -> tuple[np.ndarray, list[str], float]:
    """A C3D file's points as (F, P, 3) metres (NaN: invalid samples), labels, rate (Hz).
    Raises ValueError for an unknown ``POINT:UNITS``."""
    import ezc3d

    from sim.motion import UNITS as SCALES

    c = ezc3d.c3d(str(path))
    point = c["parameters"]["POINT"]
    unit = str(point.get("UNITS", {}).get("value", ["mm"])[0]).strip().lower()
    if unit not in SCALES:
        raise ValueError(f"{path}: POINT:UNITS {unit!r} is not one of {', '.join(SCALES)}")
    xyz = np.asarray(c["data"]["points"], float)[:3].transpose(2, 1, 0) * SCALES[unit]
    res = np.asarray(c["data"]["meta_points"]["residuals"], float)[0].T
    xyz[res < 0] = np.nan
    return xyz, point_labels(point, xyz.shape[1]), float(point["RATE"]["value"][0])


def point_labels(point: dict, n: int) -> list[str]:
    """The ``n`` point labels of a C3D POINT group: LABELS, then LABELS2, LABELS3, … (the
    standard's continuation past 255 labels); a point with none is ``point <i>``."""
    labels: list[str] = []
    for key in ["LABELS", *(f"LABELS{i}" for i in range(2, 2 + n // 255 + 1))]:
        if key in point:
            labels += [str(v).strip() for v in point[key]["value"]]
    return labels[:n] + [f"point {i}" for i in range(len(labels), n)]
