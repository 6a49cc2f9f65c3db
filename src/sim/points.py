"""The take's reconstructed points, scored (``--reconstruct``; SPEC §9b, §10): a part of the sim.

The coordinator publishes each frame's 3D points on ``camsel/<run>/points`` (docs/protocol.md §4);
the sim takes them from the tracked coordinator's session only, scores each frame against its
truth as `camsel simulate` scores its tree's points (:func:`sim.reconstruct.score_points`, one to
one within the marker radius), and at the end adds the per-frame means to the result as
``reconstruction`` (its ``tree`` entry; the baselines below fill ``all_pairs`` and ``oracle``,
else null). Each frame's line of frames.jsonl waits for its points and carries their scores as
``reconstruction`` = {"tree": ..., "all_pairs": null, "oracle": null}, or null when they never
came (shed by a coordinator short of time). At the end the sim writes ``truth.c3d`` and
``markers.c3d`` (:mod:`sim.c3d`) beside its result file, at the take's rate, in millimetres. A
frame whose points never came is a gap in markers.c3d (and its truth, if no tree came for it, a
gap in truth.c3d). The files' frames are kept as they come, in float32 (:class:`sim.c3d.RunC3D`).

The baselines (``baseline_frames`` of the run spec): the sim keeps the frames of every
``stride``-th frame it sends (at most that many, evenly spaced over the take) and, once the take
is over, runs on each, with the tree that came for it, what `camsel simulate` runs
(:func:`sim.reconstruct.reconstruct_frame`): the tree level by level, all camera pairs and the
oracle, on the same images. Their means are the result's ``all_pairs``, ``oracle`` and
``tree.by_level``; ``baselines`` says on which frames, with the tree's offline scores on those
same frames beside them, so that the three compare like with like, and gives each of those
frames' own scores (``by_frame``: the three parts, as simulate's ``frames`` entries have them).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from camsel import wire
from sim.c3d import RunC3D, marker_labels
from sim.pacing import OBSERVED_MAX
from sim.reconstruct import ReconstructionMean, load_scoring, score_points, score_summary

POINTS_IDLE_S = 0.5  # real time, the take's end: no points for this long, none is coming
SCENES_AWAITING = 16  # frames whose scene waits for their points (a view's scene, --reconstruct)


class TakePoints:
    """The points part of :class:`sim.node.Sim` (a mixin: it reads the sim's params, rate, lock,
    drops, observed frames and outputs)."""

    def _init_points(self, mode: str, baseline_frames: int = 0) -> None:
        """``mode``: the run spec's ``reconstruct`` (``off``: nothing is kept or subscribed);
        ``baseline_frames``: on how many frames the baselines run after the take."""
        self.points_mode = mode
        self.baseline_frames = baseline_frames if mode != "off" else 0
        self.baseline_kept: dict[int, Any] = {}  # t → the frame sent (sim.frames.Frame)
        self.baseline_trees: dict[int, dict[str, Any]] = {}  # t → the tree that came for it
        self.points_mean = ReconstructionMean()
        self.points_wanted: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # t → (truth, able)
        self.points_done: set[int] = set()
        self.c3d: RunC3D | None = None  # the C3D files' frames, kept as they come (--out)
        self.points_last = time.monotonic()  # when the last points came (the end's wait)
        self.scenes_awaiting: OrderedDict[int, tuple[Any, ...]] = OrderedDict()
        # frames.jsonl: a frame's line (tree in) waits for its points' scores, and scores that
        # came before their tree wait for its line; at most OBSERVED_MAX of each
        self.lines_awaiting: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.points_scores: OrderedDict[int, dict[str, Any]] = OrderedDict()

    def _frame_line(self, t: int, line: dict[str, Any]) -> None:
        """Frame ``t``'s frames.jsonl line (its tree scored): written at once, or with
        --reconstruct once its points' scores are in (:meth:`_line_done`), so that each frame
        has one line that says what it got."""
        if self.points_mode == "off":
            self._write_line(line)
            return
        scores = self.points_scores.pop(t, None)
        if scores is not None or t in self.points_done:
            self._write_line({**line, "reconstruction": scores})
            return
        self.lines_awaiting[t] = line
        while len(self.lines_awaiting) > OBSERVED_MAX:  # fixed memory: given up, as at the tally
            self._forget_points(next(iter(self.lines_awaiting)))

    def _forget_points(self, t: int) -> None:
        """Frame ``t`` is tallied (it left the sim's ring, or the take ended): its points are
        not awaited any more (they would be unexpected, as a tree is), and its line, if it still
        waits for them, is written without."""
        self.points_wanted.pop(t, None)
        self._line_done(t, None)

    def _line_done(self, t: int, scores: dict[str, Any] | None) -> None:
        """Frame ``t``'s points scored (``scores``: the tree's :func:`score_summary`), or given
        up (None): its line is written, or the scores wait for it."""
        line = self.lines_awaiting.pop(t, None)
        if line is not None:
            self._write_line({**line, "reconstruction": scores})
        elif scores is not None:
            self.points_scores[t] = scores
            while len(self.points_scores) > OBSERVED_MAX:
                self.points_scores.popitem(last=False)
        else:
            self.points_scores.pop(t, None)

    def _offer_scene(self, scene: tuple[Any, ...]) -> None:
        """Frame ``scene[0]``'s scene (tree in) for a view (``self.scene``, the newest): at once,
        or with --reconstruct once its points are in too. A view draws a scene's own points, and
        the frames whose points the coordinator shed would show none."""
        t = scene[0]
        if self.points_mode != "off" and t not in self.points_done:
            self.scenes_awaiting[t] = scene
            while len(self.scenes_awaiting) > SCENES_AWAITING:
                self.scenes_awaiting.popitem(last=False)
            return
        if self.scene is None or t > self.scene[0]:
            self.scene = scene

    def _subscribe_points(self) -> None:
        if self.points_mode == "off":
            return
        load_scoring()  # before the take's frames, not under the first one's points
        if self.outputs.result is not None:
            p = self.params
            labels = None
            if p.markers_from is not None:
                from sim.motion import read_take
                labels = read_take(p.markers_from).labels
            self.c3d = RunC3D(p.frames, p.markers, marker_labels(p.markers, labels))
        self.subscribe("points", wire.route_key(self.run, "points"), self._on_points,
                       from_role="coordinator")

    def _baseline_stride(self) -> int:
        return -(-self.params.frames // self.baseline_frames)  # ceil: at most K frames

    def _keep_for_baselines(self, t: int, frame: Any) -> None:
        """Frame ``t`` goes out: keep it if it is one the baselines run on."""
        if self.baseline_frames and t % self._baseline_stride() == 0:
            self.baseline_kept[t] = frame

    def _await_points(self, t: int, observed: np.ndarray, truth: np.ndarray,
                      tree: dict[str, Any] | None = None) -> None:
        """Frame ``t``'s tree is in: keep what scoring its points needs until they come."""
        if t in self.baseline_kept and tree is not None:
            self.baseline_trees[t] = tree
        if self.c3d is not None:  # its truth, whether its points come or not
            self.c3d.put(t, truth, None)
        if self.points_mode != "off" and t not in self.points_done:
            self.points_wanted[t] = (truth, observed.sum(axis=0) >= self.params.rays)
            if len(self.points_wanted) > OBSERVED_MAX:  # fixed memory: the oldest is given up
                del self.points_wanted[next(iter(self.points_wanted))]

    def _on_points(self, key: str, payload: bytes, rx: int) -> None:
        """Score one frame's points (Zenoh's thread, under the lock)."""
        msg = wire.decode_or_drop(payload, "points", self.drops, run=self.run, n_cameras=self.n)
        if msg is None:
            return
        t = msg["frame"]
        held = self.points_wanted.pop(t, None)
        if held is None and t in self.observed and t not in self.points_done:  # before its tree
            observed, _, truth = self.observed[t]
            held = (truth, observed.sum(axis=0) >= self.params.rays)
        if held is None:
            self.drops.drop("points/unexpected", f"frame {t}")
            return
        truth, able = held
        if self.ring.has(t):
            self.points_rx[t] = rx
        self.points_done.add(t)
        if len(self.points_done) > 2 * OBSERVED_MAX:  # a frame this old is unexpected anyway
            self.points_done = {f for f in self.points_done if f > t - OBSERVED_MAX}
        self.points_last = time.monotonic()
        sc = score_points(msg["points"], truth, able, self.params.marker_radius)
        assigned = sc["assigned"]
        tree = score_summary(sc, msg["ray_tests"], int(msg["reconstruct_ms"] * 1e6))
        self._line_done(t, {"tree": dict(tree), "all_pairs": None, "oracle": None})
        tree["by_level"] = []  # the points message carries the last level's points only
        self.points_mean.add({"mode": msg["mode"], "tree": tree, "all_pairs": {}, "oracle": {}})
        if self.c3d is not None:
            self.c3d.put(t, truth, {"points": msg["points"], "assigned": assigned,
                                    "residual_mm": msg["residual_mm"]})
        scene = self.scenes_awaiting.pop(t, None)
        if scene is not None:
            self._offer_scene(scene)
        if not self.points_wanted or self._want_tree:  # the end's wait, or frame 0's
            self._cond.notify_all()

    def _last_points(self) -> None:
        """The take's end: wait for the points of every tree in: lock-step at most the tree
        timeout; real time, where the coordinator skips the points of frames it has no time
        for, until none has come for :data:`POINTS_IDLE_S` (or four periods)."""
        if self.points_mode == "off":
            return
        end = time.monotonic() + self.tree_timeout_s
        idle = max(POINTS_IDLE_S, 4 / self.rate)
        with self.lock:
            while self.points_wanted and not self.stop.is_set():
                now = time.monotonic()
                quiet = now - self.points_last > idle if self.pace == "realtime" else False
                if now >= end or quiet:
                    return
                self._cond.wait(min(end - now, idle))

    def finish_points(self, result: dict[str, Any]) -> None:
        """The result's ``reconstruction`` and ``c3d``, and the C3D files beside the result."""
        if self.points_mode == "off":
            return
        with self.lock:
            if self.points_mean.n:
                result["reconstruction"] = self.points_mean.mean()
                # Trees in without points: skipped by a coordinator short of time (real time).
                take = result["latency"]["take"]
                result["reconstruction"]["frames_without_points"] = (
                    take["total"] - take["skipped"] - take["no_tree"] - take["points"])
            kept, trees = self.baseline_kept, self.baseline_trees
            self.baseline_kept, self.baseline_trees = {}, {}
        if "reconstruction" in result and trees:
            rec, (m, by_frame) = result["reconstruction"], self._baselines(kept, trees)
            rec["all_pairs"], rec["oracle"] = m["all_pairs"], m["oracle"]
            rec["tree"]["by_level"] = m["tree"].pop("by_level")
            rec["baselines"] = {"frames": m["frames"], "every": self._baseline_stride(),
                                "without_tree": len(kept) - m["frames"], "tree": m["tree"],
                                "by_frame": by_frame}
        if self.c3d is None:
            return
        end = self.play_end if self.play_end is not None else self.params.frames
        with self.lock:  # a frame without points is a gap in markers.c3d
            c3d, self.c3d = self.c3d, None
        written = c3d.write(Path(self.outputs.result).parent, self.rate, end)
        result["c3d"] = {"rate_hz": self.rate, "units": "mm", "files": [f.name for f in written]}

    def _baselines(self, kept: dict[int, Any], trees: dict[int, dict[str, Any]]
                   ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        """After the take: the tree level by level, all pairs and the oracle on the kept frames
        that got a tree (module docstring): their :class:`ReconstructionMean` mean, and each
        frame's own, ``{"frame", "tree", "all_pairs", "oracle"}`` in frame order (as an entry of
        simulate's ``frames`` has them, :func:`sim.simulate.frame_reconstruction`)."""
        from sim.reconstruct import ALL_PAIRS_MAX_S, BASELINES_ALL_PAIRS_S, reconstruct_frame
        from sim.simulate import frame_overlaps, frame_reconstruction

        p, mean, by_frame = self.params, ReconstructionMean(), []
        radius = p.world_config().marker_radius
        spent = 0.0  # s of all pairs so far: at most BASELINES_ALL_PAIRS_S after the take
        for t in sorted(trees):
            frame = kept[t]
            overlaps = (frame_overlaps(self.rig, frame, p.sigma, p.assign)
                        if self.points_mode == "identity" else None)
            bound = min(ALL_PAIRS_MAX_S, BASELINES_ALL_PAIRS_S - spent)
            rec = reconstruct_frame(self.rig, frame.images, frame.truth, trees[t], p.rays,
                                    p.pixel_noise, self.points_mode, overlaps, radius,
                                    all_pairs_max_s=bound)
            if not rec["all_pairs"]["skipped"]:
                spent += rec["all_pairs"]["ms"] / 1e3
            mean.add(rec)
            by_frame.append({"frame": t, **frame_reconstruction(rec)})
        return mean.mean(), by_frame
