"""The coordinator's reconstruction of a take (``--reconstruct``; SPEC §9b, §10): from the blobs
that ride on the rows to each frame's 3D points on ``camsel/<run>/points``.

Each camnode process's ``rows`` message carries its cameras' blob centroids (and, for identity
matching, im_overlap's labels; :mod:`camnode.blobs`). Once a frame's tree is out, the blobs of
every camera whose rows came in are concatenated in camera order, back-projected through the
coordinator's rig (:func:`camsel.rays.back_project`) and matched along the tree
(:func:`coordinator.reconstruct.reconstruct_tree`), the call `camsel simulate` makes on the same
blobs; the points go out in one ``points`` message per frame (docs/protocol.md §4). A camera whose
rows are missing from the tree has no blobs either: the points are made without it, and the
message says so (``missing``). The work runs on the coordinator's handler thread after the tree is
published: it delays no tree of its own frame, only what queues behind it.

Where the tree is not made from the frame's rows (the static tree, a reused one) the rows carry
the blobs only (:class:`BlobFrame`): the points go once the tree is out and every camera ready at
the frame's first rows has sent its blobs, or at the frame's row deadline without the rest.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from camsel import wire
from camsel.geometry import Rig
from camsel.process import cores
from camsel.rays import back_project, point_residuals
from camsel.runspec import points_workers_for
from coordinator.frames import row_deadline, run_due
from coordinator.reconstruct import Reconstruction, reconstruct_tree

#: Frames the points thread may have queued: lock-step waits beyond it (every frame gets its
#: points, in bounded memory); real time gives up a queued frame's points for a newer frame's.
LOCKSTEP_BACKLOG, REALTIME_BACKLOG = 8, 1
KEEP_BLOB_FRAMES = 64  # frames of blobs kept behind the newest one whose rows came


@dataclass
class BlobFrame:
    """A frame whose tree is not made from its rows (the static tree, a reused one): what the
    coordinator has of it until its points go out."""

    deadline: int  # the frame's row deadline: the points go without the blobs not in by then
    awaiting: set[int]  # the cameras ready when the frame was first seen, whose blobs are not in
    seen: set[int] = field(default_factory=set)
    tree: dict[str, Any] | None = None


@dataclass(frozen=True)
class PointsConfig:
    """What the coordinator needs to rebuild points: the rig (calibration and volume), the mode
    (``geometry`` | ``identity``), r (rays a point needs), the centroid noise σ px the gates
    assume and the markers' radius, m (the run's params), and the take's pace."""

    rig: Rig
    mode: str
    rays: int
    pixel_noise: float
    marker_radius: float
    pace: str = "lockstep"
    workers: int = 0  # where it matches: 0, a thread of the coordinator; P, P processes


def points_config(spec: Any, rig: Rig) -> PointsConfig | None:
    """The run spec's reconstruction settings (None: ``reconstruct`` off)."""
    if spec.reconstruct == "off":
        return None
    p = spec.params
    workers = points_workers_for(spec.points_workers, spec.pace, cores())
    return PointsConfig(rig, spec.reconstruct, p.rays, p.pixel_noise, p.marker_radius, spec.pace,
                        workers)


def frame_points(cfg: PointsConfig, blobs: dict[int, tuple[np.ndarray, np.ndarray | None]],
                 tree: dict[str, Any]) -> tuple[Reconstruction, np.ndarray, int]:
    """One frame's reconstruction from ``blobs`` (camera → (centroids (B_j, 2) px, labels (B_j,)
    or None); a camera absent has none) along ``tree``: (the reconstruction, each point's
    residual (P,) mm, ns taken by back-projection, matching and triangulation)."""
    n = cfg.rig.n_cameras
    counts = np.zeros(n, dtype=np.int64)
    for j, (xy, _) in blobs.items():
        counts[j] = xy.shape[0]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    cams = sorted(blobs)
    xy = np.concatenate([blobs[j][0] for j in cams]) if cams else np.zeros((0, 2))
    labels = None
    if cfg.mode == "identity":
        labels = np.concatenate([blobs[j][1] for j in cams]) if cams else np.zeros(0, np.int64)
    t0 = time.perf_counter_ns()
    rays = back_project(cfg.rig, xy, offsets, cfg.pixel_noise, cfg.marker_radius)
    rec = reconstruct_tree(rays, tree, cfg.rays, cfg.mode, labels)
    ns = time.perf_counter_ns() - t0
    # A corrected (merged) blob's own ray misses its point by the merge: left out.
    own = np.where(rec.corrected, -1, rec.ray_point)
    return rec, 1e3 * point_residuals(rays, own, rec.points), ns


class Points:
    """The coordinator's reconstruction (a mixin of :class:`coordinator.node.Coordinator`): the
    blobs of each frame as its rows come in, and its points once its tree is out."""

    def _init_points(self, cfg: PointsConfig | None) -> None:
        """The settings (None: off) and no blobs yet."""
        self.points_cfg = cfg
        self.frame_blobs: dict[int, dict[int, tuple[np.ndarray, np.ndarray | None]]] = {}
        self.blob_frames: dict[int, BlobFrame] = {}
        self.points_out: set[int] = set()  # blobs-only frames whose points went out
        self.points_pool: Any = None  # coordinator.points_pool.PointsPool once set up
        self.points_jobs: queue.Queue = queue.Queue(
            LOCKSTEP_BACKLOG if cfg is not None and cfg.pace == "lockstep" else REALTIME_BACKLOG)

    def _setup_points(self) -> None:
        """Declare the ``points`` publisher, start the matching (:mod:`coordinator.points_pool`:
        a thread, or the run's ``points_workers`` processes) and warm it up outside any frame's
        budget; nothing when off."""
        from coordinator.points_pool import PointsPool  # it builds on this module

        cfg = self.points_cfg
        if cfg is None:
            return
        self.points_pub = self.publisher("points", wire.route_key(self.run, "points"))
        self.stats.update({"points_frames": 0, "points_skipped": 0, "rows_without_blobs": 0})
        for k in ("tx:points", "txb:points"):  # the thread's counters exist before it runs
            self.counts.setdefault(k, 0)
        self.points_pool = PointsPool(cfg, self._send_points, self.log)
        threading.Thread(target=self.points_pool.run, args=(self.points_jobs,), name="points",
                         daemon=True).start()

    def process_cpu_s(self) -> float:
        """This process's CPU seconds and its matching processes' (``points_workers``)."""
        pool = self.points_pool
        return super().process_cpu_s() + (0.0 if pool is None else pool.cpu_s())

    def close(self) -> None:
        """Stop the matching processes, if any, then the node's session."""
        if self.points_pool is not None:
            self.points_pool.close()
        super().close()

    def _take_blobs(self, t: int, msg: dict[str, Any]) -> None:
        """Keep the blobs of a validated rows message of frame ``t``, per camera."""
        if self.points_cfg is None:
            return
        if "blobs" not in msg or (self.points_cfg.mode == "identity" and "blob_labels" not in msg):
            self.stats["rows_without_blobs"] += 1  # its cameras count as missing from the points
            return
        xy, o, lab = msg["blobs"], msg["blob_offsets"], msg.get("blob_labels")
        got = self.frame_blobs.setdefault(t, {})
        for i, j in enumerate(msg["cams"]):
            got[j] = (xy[o[i]:o[i + 1]], None if lab is None else lab[o[i]:o[i + 1]])

    # ---- frames whose tree is not made from rows: the rows carry the blobs only ----------
    def _blob_frame(self, t: int, due: int, budget: int) -> BlobFrame | None:
        """Frame ``t``'s :class:`BlobFrame`, made at its first rows or tree (None: its points
        went out, or it is long gone)."""
        w = self.blob_frames.get(t)
        if w is not None or t in self.points_out or \
                (self.points_out and t < max(self.points_out) - KEEP_BLOB_FRAMES):
            return w
        w = self.blob_frames[t] = BlobFrame(row_deadline(due, budget, self.deadline_ns),
                                            set(self.ready))
        self.wake_at(w.deadline)
        for old in [f for f in self.blob_frames if f < t - KEEP_BLOB_FRAMES]:  # never had a tree
            del self.blob_frames[old]
            self.frame_blobs.pop(old, None)
        return w

    def _blob_rows(self, t: int, msg: dict[str, Any]) -> None:
        """A validated rows message of a frame whose tree is not made from rows: its blobs."""
        w = self._blob_frame(t, msg["due_ns"], msg["budget_ns"])
        cams = set(msg["cams"])
        if w is None:
            self.drops.drop("rows/late", f"host {msg['cam']} frame {t} (its points went out)")
            return
        if w.seen & cams:
            self.drops.drop("rows/duplicate", f"host {msg['cam']} frame {t}")
            return
        w.seen |= cams
        w.awaiting -= cams
        self._take_blobs(t, msg)
        self.stats["rows"] += len(cams)
        self._points_if_complete(t)

    def _tree_for_points(self, t: int, tree: dict[str, Any], due: int, budget: int) -> None:
        """The static or a reused tree went out for frame ``t``: its points once its blobs are
        in (every camera ready when the frame was first seen), or at its deadline."""
        if self.points_cfg is None or (w := self._blob_frame(t, due, budget)) is None:
            return
        w.tree = tree
        self._points_if_complete(t)

    def _points_if_complete(self, t: int) -> None:
        w = self.blob_frames[t]
        if w.tree is None or (w.awaiting and self.clock.now_ns() < w.deadline):
            return
        del self.blob_frames[t]
        self.points_out.add(t)
        if len(self.points_out) > 2 * KEEP_BLOB_FRAMES:
            self.points_out = {f for f in self.points_out if f >= t - KEEP_BLOB_FRAMES}
        self._publish_points(t, w.tree)

    def _blob_deadlines(self, now: int) -> int | None:
        """The points of every blobs-only frame whose deadline passed and whose tree is out;
        the next deadline."""
        return run_due({t: w.deadline for t, w in self.blob_frames.items()}, now,
                       self._points_if_complete)

    def _blobs_not_awaited(self, j: int) -> None:
        """Camera ``j``'s ready token went: its blobs are no longer awaited."""
        for t in list(self.blob_frames):
            self.blob_frames[t].awaiting.discard(j)
            self._points_if_complete(t)

    def _publish_points(self, t: int, tree: dict[str, Any]) -> None:
        """Hand frame ``t``'s blobs and ``tree`` to the points thread (after the tree went out).
        Lock-step: every frame, waiting while :data:`LOCKSTEP_BACKLOG` frames are queued; real
        time: the frame still queued, if any, is given up (counted ``points_skipped``) for this
        newer one, so that the points the thread makes next are the freshest."""
        if self.points_cfg is None:
            return
        blobs = self.frame_blobs.pop(t, {})
        for old in [f for f in self.frame_blobs if f < t - 64]:  # frames never built: forgotten
            del self.frame_blobs[old]
        job = (t, tree, blobs)
        if self.points_cfg.pace == "lockstep":
            self.points_jobs.put(job)
            return
        try:  # the newest frame waits, an older one still waiting is given up: fresher points
            self.points_jobs.put_nowait(job)
        except queue.Full:
            try:
                self.points_jobs.get_nowait()
                self.stats["points_skipped"] += 1
            except queue.Empty:  # the thread took it meanwhile
                pass
            self.points_jobs.put_nowait(job)  # room: this thread is the only one that puts

    def _send_points(self, t: int, fields: dict[str, Any] | None) -> None:
        """Frame ``t``'s points on ``points`` (the matching's thread; None: none, logged). Off
        the handlers' lock: the trees never wait for the matching (only for the interpreter, a
        fraction of a millisecond), and a lock-step take's handler waiting on a full queue
        cannot block it."""
        if fields is None:
            return
        cfg = self.points_cfg
        msg = wire.make("points", self.run, t, n_cameras=cfg.rig.n_cameras, mode=cfg.mode,
                        **fields)
        self.points_pub.put(wire.encode(msg))
        self.stats["points_frames"] += 1  # only the matching's thread writes it
