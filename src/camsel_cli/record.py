"""A finished run as a Rerun recording (``.rrd``), for the viewer users already have (``rerun FILE``).

The recording is made from a run directory (``camsel simulate --out``, ``camsel launch``): its
rig, its results and per-frame lines, and the world of every frame made again from the run's seed
(one seed gives one world, so the blobs and markers are the ones the cameras had). On the
``frame`` timeline (one step per frame of the take; ``time`` in seconds at the take's rate):

* ``world/volume`` — the capture volume (a box), static;
* ``world/cameras/<name>`` — each camera's pose (``R_wc``, ``T_wc``) and, below it, ``image``: a
  pinhole with the camera's ``K`` and image size (OpenCV axes: x right, y down, z forward), static;
* ``world/cameras/<name>/image/blobs`` — the camera's 2D blobs of each frame, in pixels;
* ``world/markers/truth`` — the true marker positions of each frame (absent markers left out);
* ``world/markers/reconstructed`` — the 3D points the tree rebuilt, where the run has them (a
  per-frame line's ``points``, else the run's ``markers.c3d``, :mod:`sim.c3d`: its true
  positives green, its ghosts and duplicates red, each labelled with its C3D slot);
* ``world/tree/level_<ℓ>`` — each merge of level ℓ as a 3D line between the camera centres of
  its two groups (their means);
* ``metrics/kept`` — frames kept so far (tree within the budget; every frame offline);
  ``metrics/latency_ms`` — the frame's latency in ms (due → tree at the sim), where the run
  measured it (a take's raw stamps, :func:`frame_latency_ms`);
  ``metrics/reconstructed/level_<ℓ>`` — the share of the reconstructable markers rebuilt by level ℓ.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from camsel.errors import InputError
from camsel.geometry import Rig

APP_ID = "camsel"
POINT_SCORES = ("true_positives", "ghosts", "missed", "rms_mm")  # logged per frame, as scored
KEPT = ("kept", None)  # outcomes that count as kept (None: an offline frame, which always is)


def _frame_lines(run_dir: Path, results: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """The per-frame lines by frame: DIR/frames.jsonl's (a take's; a torn last line is skipped),
    else results.json's ``frames`` (an offline run's)."""
    path = run_dir / "frames.jsonl"
    out: dict[int, dict[str, Any]] = {}
    if not path.is_file():
        return {int(e["frame"]): e for e in results.get("frames") or []
                if isinstance(e, dict) and isinstance(e.get("frame"), int)}
    for line in path.read_text().splitlines():
        try:
            e = json.loads(line)
            out[int(e["frame"])] = e
        except (ValueError, KeyError, TypeError):
            continue
    return out


def frame_latency_ms(results: dict[str, Any], frames: int) -> np.ndarray:
    """(F,) ms from a frame's due time to its tree back at the sim (results.json's raw stamps,
    from raw.first_frame); NaN where the run has no tree or no stamps of that frame."""
    raw = results.get("raw") or {}
    out = np.full(frames, np.nan)
    due, rx = raw.get("due_ns"), raw.get("tree_rx_ns")
    if not isinstance(due, list) or not isinstance(rx, list) or len(due) != len(rx):
        return out
    first = int(raw.get("first_frame") or 0)
    d, r = np.asarray(due, dtype=np.float64), np.asarray(rx, dtype=np.float64)
    idx = first + np.arange(d.size)
    ok = (r > 0) & (d > 0) & (idx >= 0) & (idx < frames)
    out[idx[ok]] = (r[ok] - d[ok]) / 1e6
    return out


def _merge_lines(rig: Rig, tree: dict[str, Any]) -> Iterator[tuple[int, np.ndarray]]:
    """(level, (P, 2, 3) line ends) of every merge of two groups in ``tree`` (SPEC §8 JSON)."""
    below: list[list[int]] = [[j] for j in range(rig.n_cameras)]
    for ell, groups in enumerate(tree.get("levels", [])):
        ends = [(below[a], below[b]) for g in groups
                if len(ch := g.get("children", [])) == 2 for a, b in [ch]]
        if ends:
            yield ell, np.array([[rig.T_wc[a].mean(axis=0), rig.T_wc[b].mean(axis=0)]
                                 for a, b in ends])
        below = [list(g["cameras"]) for g in groups]


def _world_frames(params: dict[str, Any], rig: Rig) -> Iterator[Any]:
    from sim.simulate import RunParams, frame_source

    return frame_source(RunParams(**params), rig)


def require_rerun() -> Any:
    """The ``rerun`` module; InputError (one line, how to install it) without the package."""
    try:
        import rerun as rr
    except ImportError:
        raise InputError("recordings need the rerun-sdk package: pip install 'camsel[record]'") from None
    return rr


class NothingPlayed(InputError):
    """A take cut short or failed before it played a frame: there is nothing to record."""


def played_frames(results: dict[str, Any], lines: dict[int, dict[str, Any]]) -> int:
    """How many frames the recording holds: all the run's (``params.frames``) for an offline run
    or a complete take; for a take cut short or failed (results.json ``status``), the frames it
    played: 0 .. the last one with a per-frame line (the sim writes none for the frames a stop
    left unplayed)."""
    total = int((results.get("params") or {}).get("frames", 0))
    if results.get("status") in (None, "complete"):
        return total
    return min(total, max(lines) + 1) if lines else 0


def write_recording(run_dir: str | Path, path: str | Path, show_progress: bool = False) -> dict[str, Any]:
    """Write the Rerun recording of the run in ``run_dir`` to ``path``; returns what it holds
    (``{"frames", "cameras", "path"}``, and for a take cut short or failed its ``status`` and
    ``take_frames``, the frames it was to play). InputError for a directory that is not a run, or
    without the rerun-sdk package; NothingPlayed (no file written) for a take that played no
    frame. ``show_progress``: a bar of the frames on stderr."""
    rr = require_rerun()
    from camsel.rigio import rig_from_dict
    from camsel_cli.progress import progress
    from camsel_cli.report import load_run

    run_dir = Path(run_dir)
    results, rig_dict = load_run(run_dir)
    rig = rig_from_dict(rig_dict, str(run_dir / "rig.json"))
    params = results.get("params")
    if not isinstance(params, dict):
        raise InputError(f"{run_dir}: results.json has no run parameters")
    rate = float(results.get("run", {}).get("rate") or params.get("markers_rate") or 120.0)
    lines = _frame_lines(run_dir, results)
    rebuilt = _c3d_points(run_dir / "markers.c3d")
    trees = results.get("trees") or []
    frames = played_frames(results, lines)
    status = results.get("status")
    if frames == 0 and status not in (None, "complete"):
        why = results.get("reason") or status.replace("_", " ")
        raise NothingPlayed(f"the take played no frame before it ended ({why})")
    latency = frame_latency_ms(results, frames)
    names = rig.camera_names
    rec = rr.RecordingStream(APP_ID, recording_id=f"{APP_ID}-{run_dir.resolve().name}")
    try:
        rec.save(str(path))
    except Exception as exc:  # noqa: BLE001 — rerun's own error types vary by version
        raise InputError(f"cannot write {path} ({exc})") from None
    try:
        _log_static(rec, rr, rig, names)
        kept = 0
        world = _world_frames(params, rig)
        bar = progress(frames, "camsel record", show_progress)
        for t in range(frames):
            frame = next(world)
            line = lines.get(t, {})
            rec.set_time("frame", sequence=t)
            rec.set_time("time", duration=t / rate)
            _log_frame(rec, rr, rig, names, frame, trees[t] if t < len(trees) else None, line)
            if not np.isnan(latency[t]):
                rec.log("metrics/latency_ms", rr.Scalars(float(latency[t])))
            if rebuilt is not None and "points" not in line and t < rebuilt[0].shape[0]:
                _log_c3d_frame(rec, rr, rebuilt[0][t], rebuilt[1])
            kept += line.get("outcome") in KEPT and (not lines or t in lines)
            rec.log("metrics/kept", rr.Scalars(float(kept)))
            bar.update()
        bar.close()
    finally:
        rec.flush()
        rec.disconnect()
    held = {"frames": frames, "cameras": rig.n_cameras, "path": str(path)}
    if status not in (None, "complete"):
        held.update(status=status, take_frames=int(params.get("frames", 0)))
    return held


def _c3d_points(path: Path) -> tuple[np.ndarray, list[str]] | None:
    """A simulate run's markers.c3d as ((F, P, 3) m, NaN where a slot is empty; P labels), or
    None where there is none; InputError if it cannot be read."""
    if not path.is_file():
        return None
    from sim.c3d import read_points

    try:
        xyz, labels, _ = read_points(path)
    except (RuntimeError, ValueError, KeyError) as exc:  # ezc3d raises plain errors on bad files
        raise InputError(f"{path}: not a readable C3D file ({exc})") from None
    return xyz, labels


def _log_c3d_frame(rec: Any, rr: Any, xyz: np.ndarray, labels: list[str]) -> None:
    """One frame of markers.c3d: the slots that hold a point, true positives green, others red."""
    have = np.flatnonzero(~np.isnan(xyz).any(axis=1))
    names = [labels[i] for i in have]
    bad = np.array([n.startswith(("GHOST_", "DUP_")) for n in names], dtype=bool)
    colors = np.where(bad[:, None], [[220, 50, 40]], [[30, 160, 60]]).astype(np.uint8)
    rec.log("world/markers/reconstructed",
            rr.Points3D(xyz[have], radii=0.012, colors=colors, labels=names))


def _log_static(rec: Any, rr: Any, rig: Rig, names: list[str]) -> None:
    lo, hi = rig.bounds
    rec.log("world/volume", rr.Boxes3D(mins=[lo], sizes=[hi - lo]), static=True)
    for j, name in enumerate(names):
        rec.log(f"world/cameras/{name}", rr.Transform3D(translation=rig.T_wc[j],
                                                        mat3x3=rig.R_wc[j]), static=True)
        rec.log(f"world/cameras/{name}/image", rr.Pinhole(
            image_from_camera=rig.K[j], width=int(rig.width[j]), height=int(rig.height[j]),
            camera_xyz=rr.ViewCoordinates.RDF), static=True)


def _log_frame(rec: Any, rr: Any, rig: Rig, names: list[str], frame: Any,
               tree: dict[str, Any] | None, line: dict[str, Any]) -> None:
    truth = frame.truth[~np.isnan(frame.truth).any(axis=1)]
    rec.log("world/markers/truth", rr.Points3D(truth, radii=0.01, colors=[[90, 90, 90]]))
    for j, name in enumerate(names):
        rec.log(f"world/cameras/{name}/image/blobs", rr.Points2D(frame.images.blobs(j), radii=2.0))
    points = line.get("points")  # the reconstruction's 3D points of this frame, where logged
    if points:
        rec.log("world/markers/reconstructed",
                rr.Points3D(np.asarray(points, float).reshape(-1, 3), radii=0.012,
                            colors=[[30, 160, 60]]))
    for ell, ends in _merge_lines(rig, tree) if tree else ():
        rec.log(f"world/tree/level_{ell}", rr.LineStrips3D(ends))
    for lv in line.get("levels", []):
        rec.log(f"metrics/reconstructed/level_{lv['level']}",
                rr.Scalars(float(lv.get("cumulative_share", 0.0))))
    scored = (line.get("reconstruction") or {}).get("tree")  # this frame's 3D points, scored
    if isinstance(scored, dict):
        for key in POINT_SCORES:
            if isinstance(scored.get(key), int | float):
                rec.log(f"metrics/points/{key}", rr.Scalars(float(scored[key])))
