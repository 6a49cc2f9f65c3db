"""Real motion: recorded marker trajectories (a C3D file or a JSON list of frames) played as the
world's truth, with the prediction of SPEC §5 (x̂(t|t−1) = x(t−1)).

Reading (:func:`read_take`), in metres, NaN where a marker is absent:

* **C3D** (``.c3d``, read with ezc3d): ``data/points`` (4, M, T) in ``POINT:UNITS`` (mm, cm or m),
  the rate ``POINT:RATE``, the names ``POINT:LABELS``, the up axis ``POINT:Y_SCREEN`` (the axis
  drawn upwards, e.g. ``+Z`` for Vicon; default ``+Z``). A sample is a *gap* (the marker absent
  in that frame) when a coordinate is NaN, all three are exactly 0 (how many writers store a gap)
  or its residual (``meta_points/residuals``) is < 0 (the C3D standard's "invalid").
* **JSON** (any other name): either a plain list of frames or ``{"rate": Hz, "frames": [...],
  "labels": [...], "up": "+Z"}`` (all keys but ``frames`` optional). A frame is a list of M
  entries, each ``[x, y, z]`` in metres or ``null`` (absent); every frame has the same M. Without
  ``rate`` the take has no clock of its own: sample i is played as frame i at any run rate.
  ``[0, 0, 0]`` is a position here, not a gap (``null`` is the gap).

Markers never present in the take are dropped (M counts the others).

Placement (:func:`placement`): the take's up axis is turned onto +z (a proper rotation), then by
default it is translated so that the centre of the bounding box of all present samples lands on
the x, y centre of the rig's box, and z keeps the take's own heights above its floor: the offset
is ``floor − min(0, z_min)`` with floor = the rig box's min z, so a take recorded with its floor
at z = 0 stands on the rig's floor and one with samples below its z = 0 is lifted until its
lowest sample is on the floor. ``--markers-transform`` overrides it: a number ``"s"`` scales
the take (x = s · R_up p) before that same default placement (a human take in a mouse rig);
``"tx,ty,tz[,s]"`` (metres) gives x = s · R_up p + t; a JSON 4×4 matrix ``"[[...], ...]"`` (row-major) gives
x = (A [p; 1])[:3] on the file's own axes (metres, no up rotation). Samples that end up outside the
rig's box are counted and warned about (cameras may still see them), never moved.

Timing (:func:`resample`): frame k of the run is at time k / rate; it takes the take at sample
s = k · rate_take / rate, linearly interpolated between samples ⌊s⌋ and ⌊s⌋ + 1 (exactly sample s
when s is whole); absent if either of the two it needs is absent. The take lasts n = ⌊(T − 1) ·
rate / rate_take⌋ + 1 frames. At its end it stops (a run of more frames is refused) or, with
``--markers-loop``, starts again from its first frame.

Prediction (:meth:`Motion.frame`): x̂(t) = the marker's last present position before t; a marker
not present before t (frame 0, or the start of each loop, or a marker that appears later) is
predicted at its first present position at or after t — the tracker starts locked on, so frame 0's
error is 0. A loop restart is a new take: its first frame is predicted like frame 0, not from the
end of the previous loop. Predictions are therefore always finite.

σ (:func:`sigma_from_errors`): im_overlap draws a circle of radius 3σ (projected) around each
prediction, so σ = p99(‖x(t) − x̂(t)‖) / 3 makes the 3σ ball hold 99 % of the real errors (for
the Gaussian errors of SPEC §5 this gives 1.12 σ). Errors are taken over one pass of the played
take, frames 1.. n−1 of each loop, every marker present at t.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from camsel.config import WorldConfig
from camsel.errors import InputError
from camsel.geometry import Rig
from sim.render import Images, render_images

UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
SIGMA_FLOOR_M = 1e-4   # a still take gives σ = 0, which im_overlap cannot use
UP_AXES: dict[str, np.ndarray] = {  # proper rotations taking the named axis onto +z
    "+Z": np.eye(3), "-Z": np.diag([1.0, -1.0, -1.0]),
    "+Y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "-Y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
    "+X": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
    "-X": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
}


@dataclass(frozen=True, eq=False)
class Take:
    """A recorded take. positions : (T, M, 3) metres, NaN where absent; rate : samples per second
    (None: no clock, sample i = frame i); labels : M names; units : the file's unit in metres
    (1e-3 for mm); up : the file's up axis (a key of :data:`UP_AXES`); gaps : absent samples of
    the markers kept; dropped : markers never present (not in ``positions``)."""

    path: str
    positions: np.ndarray
    rate: float | None
    labels: tuple[str, ...]
    units: float
    up: str = "+Z"
    gaps: int = 0
    dropped: int = 0

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.positions.shape[1])


def _up(value: Any, where: str) -> str:
    up = str(value).strip().upper()
    if up in ("X", "Y", "Z"):
        up = "+" + up
    if up not in UP_AXES:
        raise InputError(f"{where}: up axis must be one of {', '.join(UP_AXES)}, got {value!r}")
    return up


def _finish(path: str, pos: np.ndarray, rate: float | None, labels: list[str], units: float,
            up: str) -> Take:
    """Drop markers never present; count gaps; check sizes."""
    if pos.shape[0] < 1:
        raise InputError(f"--markers-from {path}: the take has no frames")
    present = ~np.isnan(pos).any(axis=2)                     # (T, M)
    keep = present.any(axis=0)
    if not keep.any():
        raise InputError(f"--markers-from {path}: no marker is present in any frame")
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise InputError(f"--markers-from {path}: rate must be a number of Hz > 0, got {rate}")
    labels = (list(labels) + [f"m{i}" for i in range(len(labels), pos.shape[1])])[:pos.shape[1]]
    return Take(path=path, positions=np.ascontiguousarray(pos[:, keep]), rate=rate,
                labels=tuple(lb for lb, k in zip(labels, keep, strict=True) if k), units=units,
                up=up, gaps=int((~present[:, keep]).sum()), dropped=int((~keep).sum()))


def read_c3d(path: str) -> Take:
    """A C3D take (see the module docstring); InputError naming the file if it cannot be read."""
    import ezc3d

    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:  # ezc3d raises plain RuntimeError/ValueError on bad files
        raise InputError(f"--markers-from {path}: not a readable C3D file ({exc})") from None
    point = c["parameters"].get("POINT", {})

    def param(name: str, default: Any) -> Any:
        v = point.get(name, {}).get("value", [])
        return v[0] if len(v) else default

    unit = str(param("UNITS", "mm")).strip().lower()
    if unit not in UNITS:
        raise InputError(f"--markers-from {path}: POINT:UNITS {unit!r} is not one of "
                         f"{', '.join(UNITS)}")
    rate = float(param("RATE", c["header"]["points"].get("frame_rate", 0.0)))
    up = _up(param("Y_SCREEN", "+Z"), f"--markers-from {path}: POINT:Y_SCREEN")
    raw = np.asarray(c["data"]["points"], dtype=float)      # (4, M, T)
    if raw.ndim != 3 or raw.shape[1] == 0:
        raise InputError(f"--markers-from {path}: the C3D file has no marker points")
    xyz = raw[:3].transpose(2, 1, 0)                          # (T, M, 3)
    gap = np.isnan(xyz).any(axis=2) | (xyz == 0).all(axis=2)
    res = c["data"].get("meta_points", {}).get("residuals")
    if res is not None and np.shape(res)[1:] == raw.shape[1:]:
        gap |= (np.asarray(res, dtype=float)[0] < 0).T
    pos = np.where(gap[..., None], np.nan, xyz * UNITS[unit])
    labels = [str(s) for s in point.get("LABELS", {}).get("value", [])]
    return _finish(str(path), pos, rate, labels, UNITS[unit], up)


def read_json(path: str) -> Take:
    """A JSON take (see the module docstring); InputError naming the frame and marker if bad."""
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as exc:
        raise InputError(f"--markers-from {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise InputError(f"--markers-from {path}: not JSON ({exc})") from None
    rate, labels, up = None, [], "+Z"
    if isinstance(doc, dict):
        if "frames" not in doc:
            raise InputError(f"--markers-from {path}: a JSON object needs \"frames\"")
        rate = doc.get("rate")
        if rate is not None and (isinstance(rate, bool) or not isinstance(rate, int | float)):
            raise InputError(f"--markers-from {path}: \"rate\" must be a number of Hz, got {rate!r}")
        labels = [str(s) for s in doc.get("labels") or []]
        up = _up(doc.get("up", "+Z"), f"--markers-from {path}: \"up\"")
        frames = doc["frames"]
    else:
        frames = doc
    if not isinstance(frames, list) or not frames or not all(isinstance(f, list) for f in frames):
        raise InputError(f"--markers-from {path}: expected a non-empty list of frames, each a "
                         "list of [x, y, z] or null")
    m = len(frames[0])
    pos = np.full((len(frames), m, 3), np.nan)
    for t, fr in enumerate(frames):
        if len(fr) != m:
            raise InputError(f"--markers-from {path}: frame {t} has {len(fr)} markers, frame 0 "
                             f"has {m}")
        for i, p in enumerate(fr):
            if p is None:
                continue
            ok = isinstance(p, list) and len(p) == 3 and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in p)
            if not ok:
                raise InputError(f"--markers-from {path}: frame {t} marker {i}: expected [x, y, z] "
                                 f"finite numbers or null, got {json.dumps(p)[:40]}")
            pos[t, i] = p
    return _finish(str(path), pos, None if rate is None else float(rate), labels, 1.0, up)


@functools.lru_cache(maxsize=4)
def _read_cached(path: str, mtime_ns: int, size: int) -> Take:
    return read_c3d(path) if path.lower().endswith(".c3d") else read_json(path)


def read_take(path: str) -> Take:
    """The take in ``path`` (``.c3d``: C3D, else JSON), cached by path, size and mtime: the
    CLI checks, the run and its summary read it once."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise InputError(f"--markers-from {path}: {exc.strerror or exc}") from None
    if not os.path.isfile(path):
        raise InputError(f"--markers-from {path}: not a file")
    return _read_cached(str(path), st.st_mtime_ns, st.st_size)


def add_motion_arguments(g: Any) -> None:
    """--markers-from, --markers-transform, --markers-loop (sim.motion)."""
    g.add_argument("--markers-from", default=None, metavar="FILE",
                   help="play recorded marker trajectories instead of the random walk: a C3D "
                        "file (.c3d) or a JSON list of frames of [x, y, z] metres or null "
                        "(see sim.motion); gaps are markers absent in that frame")
    g.add_argument("--markers-transform", default=None, metavar="T",
                   help="place the take by \"scale\" (the default placement of the scaled "
                        "take), \"tx,ty,tz[,scale]\" (metres, after turning its up axis onto +z) "
                        "or a JSON 4x4 matrix on the file's axes (default: its bounding box's "
                        "centre on the rig's x, y centre, its floor on the rig's)")
    g.add_argument("--markers-loop", action="store_true",
                   help="loop the take (default: it stops; --frames beyond its end is refused)")


def check_take(params: Any) -> None:
    """The sim node's check of its run's take (``params.markers_from``, resampled to
    ``params.markers_rate``): InputError unless this host's file has the launcher's M
    (``params.markers``) and covers the frames."""
    take = read_take(params.markers_from)
    if take.n_markers != params.markers:
        raise InputError(f"markers {params.markers} but {params.markers_from} has "
                         f"{take.n_markers} markers")
    if params.markers_transform is not None:
        parse_transform(params.markers_transform)
    n = played_length(take, params.markers_rate)
    if not params.markers_loop and params.frames > n:
        raise InputError(f"frames {params.frames} is longer than the take {params.markers_from} "
                         f"({n} frames): loop it (markers_loop) or play fewer frames")


# ---- placement ---------------------------------------------------------------------------------

def parse_transform(text: str) -> np.ndarray | tuple[np.ndarray | None, float]:
    """``--markers-transform``: a 4×4 matrix (from JSON), ``(t (3,), scale)`` or ``(None,
    scale)`` (one number: the default placement of the scaled take); InputError."""
    s = text.strip()
    if s.startswith("["):
        try:
            a = np.asarray(json.loads(s), dtype=float)
        except (ValueError, TypeError):
            raise InputError(f"--markers-transform: not a JSON 4x4 matrix: {text!r}") from None
        if a.shape != (4, 4) or not np.isfinite(a).all():
            raise InputError(f"--markers-transform: expected a 4x4 matrix of finite numbers, "
                             f"got shape {a.shape}")
        return a
    try:
        v = [float(x) for x in s.split(",")]
    except ValueError:
        raise InputError(f"--markers-transform: expected tx,ty,tz[,scale] or a JSON 4x4 matrix, "
                         f"got {text!r}") from None
    if len(v) not in (1, 3, 4) or not all(math.isfinite(x) for x in v) or \
            (len(v) in (1, 4) and v[-1] <= 0):
        raise InputError(f"--markers-transform: expected scale, tx,ty,tz or tx,ty,tz,scale "
                         f"(scale > 0), got {text!r}")
    if len(v) == 1:
        return None, v[0]
    return np.array(v[:3]), (v[3] if len(v) == 4 else 1.0)


def placement(take: Take, rig: Rig, transform: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(A (3, 3), b (3,))``: world = A p + b for file points p in metres (module docstring)."""
    R = UP_AXES[take.up]
    if transform is not None:
        tf = parse_transform(transform)
        if isinstance(tf, np.ndarray):
            return tf[:3, :3].copy(), tf[:3, 3].copy()
        if tf[0] is not None:
            return tf[1] * R, tf[0]
        R = tf[1] * R  # a scale alone: the default placement of the scaled take
    up = take.positions.reshape(-1, 3) @ R.T
    up = up[~np.isnan(up).any(axis=1)]
    lo, hi = up.min(axis=0), up.max(axis=0)
    o, size = np.asarray(rig.origin, float), np.asarray(rig.volume, float)
    b = np.empty(3)
    b[:2] = o[:2] + size[:2] / 2 - (lo[:2] + hi[:2]) / 2
    b[2] = o[2] - min(0.0, float(lo[2]))
    return R, b


# ---- timing --------------------------------------------------------------------------------------

def played_length(take: Take, rate: float | None) -> int:
    """Frames one pass of the take lasts at the run's ``rate`` (module docstring)."""
    if take.rate is None or rate is None:
        return take.n_frames
    return int(math.floor((take.n_frames - 1) * rate / take.rate + 1e-9)) + 1


def resample(positions: np.ndarray, take_rate: float | None, rate: float | None) -> np.ndarray:
    """(n, M, 3) positions of the run's frames (linear interpolation, NaN-propagating: a frame
    between a present and an absent sample is absent)."""
    T = positions.shape[0]
    if take_rate is None or rate is None or take_rate == rate:
        return positions.copy()
    n = int(math.floor((T - 1) * rate / take_rate + 1e-9)) + 1
    s = np.arange(n) * float(take_rate) / float(rate)   # k·rate_take exact, one rounding
    i0 = np.minimum(np.floor(s + 1e-9).astype(np.int64), T - 1)
    f = np.clip(s - i0, 0.0, None)
    f[np.abs(f) < 1e-9] = 0.0
    i1 = np.minimum(i0 + 1, T - 1)
    a, b = positions[i0], positions[i1]
    out = (1.0 - f)[:, None, None] * a + f[:, None, None] * b
    # Whole s: exactly sample i0, whatever sample i0 + 1 holds (absent or the take's end).
    whole = f == 0.0
    out[whole] = a[whole]
    out[np.isnan(out).any(axis=2)] = np.nan  # a marker is absent as a whole
    return out


def predictions(truth: np.ndarray) -> np.ndarray:
    """(n, M, 3) x̂(t): the last present position before t, else the first at or after t
    (module docstring); truth (n, M, 3) with NaN where absent, each marker present somewhere."""
    n, m, _ = truth.shape
    present = ~np.isnan(truth).any(axis=2)
    idx = np.where(present, np.arange(n)[:, None], -1)
    last = np.maximum.accumulate(idx, axis=0)                       # last present at or before t
    prev = np.vstack([np.full((1, m), -1), last[:-1]])              # ... strictly before t
    nxt = np.where(present, np.arange(n)[:, None], n)
    first_after = np.minimum.accumulate(nxt[::-1], axis=0)[::-1]    # first present at or after t
    src = np.where(prev >= 0, prev, first_after)
    # A marker absent from here to the end and never before: its first present sample overall.
    first_any = np.argmax(present, axis=0)
    src = np.where(src >= n, first_any[None, :], src)
    return truth[src, np.arange(m)[None, :]]


def prediction_errors(truth: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(n, M) ‖x(t) − x̂(t)‖, NaN where the marker is absent at t; frame 0 (a pass's start) NaN."""
    err = np.sqrt(((truth - pred) ** 2).sum(axis=2))
    err[0] = np.nan
    return err


def sigma_from_errors(err: np.ndarray) -> float | None:
    """σ = p99 of the present errors / 3 (module docstring), at least :data:`SIGMA_FLOOR_M`;
    None when there is no error sample (a one-frame take)."""
    e = err[np.isfinite(err)]
    if e.size == 0:
        return None
    return max(float(np.percentile(e, 99)) / 3.0, SIGMA_FLOOR_M)


# ---- the played take -------------------------------------------------------------------------------

class Motion:
    """A take placed in a rig and timed for a run: :meth:`frame` gives (pred, truth) of frame t.

    truth (M, 3) has NaN rows for absent markers; pred (M, 3) is always finite.
    """

    def __init__(self, take: Take, rig: Rig, rate: float | None, transform: str | None = None,
                 loop: bool = False) -> None:
        self.take, self.rate, self.loop, self.transform = take, rate, loop, transform
        A, b = placement(take, rig, transform)
        world = take.positions @ A.T + b                 # NaN rows stay NaN
        self.truth = resample(world, take.rate, rate)    # (n, M, 3)
        self.pred = predictions(self.truth)
        self.n = int(self.truth.shape[0])
        o = np.asarray(rig.origin, float)
        hi = o + np.asarray(rig.volume, float)
        pts = self.truth[~np.isnan(self.truth).any(axis=2)]
        self.samples = int(pts.shape[0])
        self.outside = int((~((pts >= o) & (pts <= hi)).all(axis=1)).sum())

    @property
    def n_markers(self) -> int:
        return self.take.n_markers

    def check_frames(self, frames: int) -> None:
        """InputError if the run is longer than the take and does not loop."""
        if not self.loop and frames > self.n:
            at = f" at {self.rate:g} Hz" if self.rate and self.take.rate else ""
            raise InputError(f"--frames {frames} is longer than the take ({self.n} frames{at}, "
                             f"{self.take.path}): use --frames {self.n} or fewer, or --markers-loop")

    def frame(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(pred (M, 3), truth (M, 3)) of run frame t (copies)."""
        k = t % self.n if self.loop else t
        if not 0 <= k < self.n:
            raise IndexError(f"frame {t} is past the take's end ({self.n} frames)")
        return self.pred[k].copy(), self.truth[k].copy()

    def errors(self) -> np.ndarray:
        """(n, M) prediction errors of one pass (:func:`prediction_errors`)."""
        return prediction_errors(self.truth, self.pred)

    def summary(self, frames: int, sigma_used: float) -> dict[str, Any]:
        """The ``motion`` block of a run's results: the take, its gaps, placement and the
        prediction error (over one pass, and per played frame of the first pass)."""
        err = self.errors()
        e = err[np.isfinite(err)]
        pct = (lambda q: round(float(np.percentile(e, q)), 6)) if e.size else (lambda q: None)
        shown = min(frames, self.n)
        p50 = [None] + [_pct_or_none(err[t], 50) for t in range(1, shown)]
        p99 = [None] + [_pct_or_none(err[t], 99) for t in range(1, shown)]
        absent = np.isnan(self.truth).any(axis=2)
        sig = sigma_from_errors(err)
        return {"file": self.take.path, "take_frames": self.take.n_frames,
                "take_rate_hz": self.take.rate, "rate_hz": self.rate, "frames_per_pass": self.n,
                "loop": self.loop, "markers": self.n_markers, "markers_dropped": self.take.dropped,
                "gaps": self.take.gaps, "absent_per_pass": int(absent.sum()),
                "units_m": self.take.units, "up": self.take.up,
                "transform": self.transform or "default",
                "samples_outside_volume": self.outside, "samples": self.samples,
                "prediction_error_p50_m": pct(50), "prediction_error_p99_m": pct(99),
                "prediction_error_rms_axis_m": round(float(np.sqrt(np.mean(e ** 2) / 3)), 6)
                if e.size else None,
                "sigma_from_take_m": None if sig is None else round(sig, 6),
                "sigma_used": sigma_used,
                "per_frame": {"first": 0, "p50_m": p50, "p99_m": p99,
                              "absent": absent[:shown].sum(axis=1).tolist()}}


def _pct_or_none(row: np.ndarray, q: float) -> float | None:
    v = row[np.isfinite(row)]
    return round(float(np.percentile(v, q)), 6) if v.size else None


def motion_for(params: Any, rig: Rig) -> Motion:
    """The :class:`Motion` of a run's parameters (``markers_from``, ``markers_rate``,
    ``markers_transform``, ``markers_loop``), warning once on stderr if samples fall outside the
    rig's volume."""
    mo = Motion(read_take(params.markers_from), rig, params.markers_rate,
                params.markers_transform, params.markers_loop)
    if mo.outside:
        _warn_once(f"warning: {mo.outside} of {mo.samples} marker samples of {params.markers_from} "
                   "fall outside the rig's volume (they are kept; --markers-transform moves or "
                   "scales the take)")
    return mo


_WARNED: set[str] = set()


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.add(msg)
        print(msg, file=sys.stderr)


def linear_part(take: Take, transform: str | None) -> np.ndarray:
    """(3, 3) linear part of the placement (the translation does not change any error)."""
    R = UP_AXES[take.up]
    if transform is None:
        return R
    tf = parse_transform(transform)
    return tf[:3, :3].copy() if isinstance(tf, np.ndarray) else tf[1] * R


def take_sigma(path: str, rate: float | None, transform: str | None = None) -> float | None:
    """σ of a take as a run at ``rate`` plays it (:func:`sigma_from_errors`), without a rig:
    the placement's translation changes no error, so only its linear part is applied."""
    take = read_take(path)
    truth = resample(take.positions @ linear_part(take, transform).T, take.rate, rate)
    return sigma_from_errors(prediction_errors(truth, predictions(truth)))


def motion_bytes(path: str, rate: float | None, markers: int) -> float:
    """Estimated bytes the played take holds: the file's samples and, per played frame, truth,
    prediction and error."""
    take = read_take(path)
    n = played_length(take, rate)
    return 8.0 * 3 * markers * (take.n_frames + 3 * n)


def render_present(rig: Rig, truth: np.ndarray, rng: np.random.Generator,
                   config: WorldConfig, occluders: np.ndarray | None = None) -> Images:
    """:func:`sim.render.render_images` of the present markers only (rows without NaN): an absent
    marker has no blob in any camera and a False ``observed`` column. Ids stay the take's."""
    present = ~np.isnan(truth).any(axis=1)
    if present.all():
        return render_images(rig, truth, rng, config, occluders)
    ids = np.flatnonzero(present)
    im = render_images(rig, truth[present], rng, config, occluders)
    observed = np.zeros((im.observed.shape[0], truth.shape[0]), dtype=bool)
    observed[:, ids] = im.observed
    t = np.where(im.truth >= 0, ids[np.maximum(im.truth, 0)], -1).astype(np.int64)
    return Images(centroids=im.centroids, offsets=im.offsets, truth=t, observed=observed)
