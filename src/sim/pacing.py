"""How the sim plays a take frame by frame (SPEC §10; docs/protocol.md §6): real time or lock-step.

:class:`Pacing` is the part of :class:`sim.node.Sim` that sends the frames: the waits on the clock
and on trees, the render of a frame only when it will be sent, the skip decision (by reason,
before the render), the frame's messages, and the last trees of the take. It runs on the sim's
own thread and takes the node's lock around what the tree handler shares with it.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from camsel import wire
from camsel.costs import tree_from_rows
from coordinator.tree import association_tree
from sim.evaluate import evaluate_tree, present_markers
from sim.frames import Frame

REJOIN_S = 5.0  # lock-step, coordinator back: how long to wait for the cameras to be ready again
# Lock-step: this many tree timeouts in a row with no tree at all coming back (the coordinator's
# token up) end the take, instead of waiting out the timeout on every frame left.
SILENT_WAITS = 3
SKIP_REASONS = ("in_flight", "predicted_late", "behind", "no_coordinator", "no_trees", "stopped")
# Frames awaiting a tree whose ground truth the sim keeps; a tree of an older one is not scored.
OBSERVED_MAX = 1024


class Pacing:
    """The play loops of :class:`sim.node.Sim` (a mixin: it reads and writes the sim's state)."""

    def _wait(self, until_ns: int, want: int | None = None, points: bool = False) -> None:
        """Sleep (trees keep arriving) until the clock reaches ``until_ns`` or, with ``want``, the
        tree of that frame is in (``points``: and its 3D points). Call under the lock."""
        self._want_tree = want is not None
        try:
            while not self.stop.is_set():
                if want is not None and not self.coordinator_up:
                    return
                if want is not None and self.tree_rx[want] and (not points or self.points_rx[want]):
                    return
                left = until_ns - self.clock.now_ns()
                if left <= 0:
                    return
                self._cond.wait(left / 1e9)
        finally:
            self._want_tree = False

    def _send(self, t: int, frame: Frame, due: int, budget: int | None = None) -> None:
        """Frame t's inputs (one per camnode process) and its frame message (coordinator), with
        ``budget`` (ns) on the wire if given, else the take's (real time: the admission's)."""
        images, pred = frame.images, frame.predictions
        self._tally_until(t - self.ring.capacity)  # the frame whose place t takes leaves
        self.ring.row(t)
        self.rss_trace.tick(t)
        self.due[t] = due
        self.observed[t] = (images.observed, present_markers(frame.truth), frame.truth)
        self._keep_for_baselines(t, frame)
        if len(self.observed) > OBSERVED_MAX:  # fixed memory: the oldest awaited frame is given up
            oldest = next(iter(self.observed))  # (insertion order = frame order)
            del self.observed[oldest]
            self.in_flight.discard(oldest)
        stamps = {"frame_pub": self.clock.now_ns()}
        self.pub[t] = stamps["frame_pub"]
        if budget is None and self.pace == "realtime":
            budget = self.admission.frame_budget(self.in_flight)
            self.lone_frames += budget > self.budget_ns
            self.admission.sent(t, stamps["frame_pub"], self.in_flight)
        budget = self.budget_ns if budget is None else budget
        self.in_flight.add(t)
        # Where the tree is not made from the frame's rows (a static cost, between two builds of
        # --rebuild-every) the camnodes get nothing: the coordinator sends the static or base
        # frame's tree on the frame message alone. A reconstructing take's camnodes get every
        # frame: its points need the blobs.
        rebuild = tree_from_rows(self.params.cost, self.params.rebuild_every, t) or \
            self.points_mode != "off"
        for cams, pub in zip(self.hosts, self.input_pubs, strict=True) if rebuild else ():
            pub.put(self._input_payload(t, frame, cams, due, budget, stamps))
        self.frame_pub.put(wire.encode(wire.make_frame(self.run, t, pred.shape[0], due,
                                                       budget, self.pace, stamps)))

    def _input_payload(self, t: int, frame: Frame, cams: np.ndarray, due: int, budget: int,
                       stamps: dict[str, int]) -> bytes:
        """Frame t's input for the camnode process hosting ``cams``: their blobs and the
        predictions."""
        images = frame.images
        starts, ends = images.offsets[cams], images.offsets[cams + 1]
        xy = np.concatenate([images.centroids[a:b] for a, b in zip(starts, ends, strict=True)])
        offsets = np.concatenate([[0], np.cumsum(ends - starts)])
        return wire.encode(wire.make_input(self.run, t, cams, frame.predictions, offsets, xy, due,
                                           budget, self.pace, stamps))

    def _warm_up(self, frame: Frame) -> None:
        """Run the per-frame path once on frame 0 before the clock starts (an input encoded, a
        tree decoded and scored), so the first frames of the take do not pay for first calls
        (numpy's first use of each routine) inside their budget, as the camnodes and the
        coordinator do at their start. Nothing is sent."""
        if self.floor:
            return
        tree = association_tree(np.zeros((self.n, self.n)), self.params.first_level, self.params.cost)
        msg = wire.make_tree(self.run, 0, tree, [], 0, 0, self.budget_ns, {})
        got = wire.decode_or_drop(wire.encode(msg), "tree", self.drops, run=self.run, n_cameras=self.n)
        evaluate_tree(got["tree"] if got else tree, frame.images.observed, self.params.rays,
                      present_markers(frame.truth))
        for cams in self.hosts:
            self._input_payload(0, frame, cams, 0, self.budget_ns, {"frame_pub": 0})

    def _render(self, source: Any, t: int, pred: np.ndarray, truth: np.ndarray) -> Frame:
        """Frame t's images (timed: the admission counts a render still to do)."""
        t0 = time.perf_counter_ns()
        images = source.render(t, truth)
        took = time.perf_counter_ns() - t0
        self.render_ns = took if self.render_ns == 0 else int(0.8 * self.render_ns + 0.2 * took)
        self.counts["render"] = self.counts.get("render", 0) + 1
        return Frame(frame=t, predictions=pred, images=images, truth=truth)

    def _skip(self, t: int, reason: str, frames: int = 1) -> None:
        """Frames t .. t + frames − 1 are not sent: counted by reason. A frame skipped during the
        take gets its line in the frames file; the rest of a take that ends early (``frames`` >
        1: stopped, or the coordinator lost in lock-step) gets none, however long it was."""
        self.skipped[reason] += frames
        if frames > 1:  # the take ends here: frames t on are counted at once, not one by one
            self.play_end = t
        if self.rendered_ahead == t:  # rendered while waiting, then not sent after all
            self.counts["render:unsent"] = self.counts.get("render:unsent", 0) + 1
        if frames == 1 and not self.floor:
            self._write_line({"frame": t, "outcome": "skipped", "reason": reason})

    def _skip_reason(self, due: int, at: int, now: int, render_ns: int) -> str | None:
        """Why a real-time frame due at ``due`` is not sent at ``at`` (None: it is). Under the
        lock."""
        if at > due + self.period_ns:  # the sim itself fell behind: latest frame wins
            return "behind"
        if not self.coordinator_up:  # no tree could come back
            return "no_coordinator"
        return self.admission.decide(due, at, now, render_ns, self.in_flight)
    def _stopped(self, t: int) -> bool:
        """Frame t is next; True if an operator's stop came: the frames not played are counted."""
        self.next_frame = t
        if not self.stop.is_set():
            return False
        with self.lock:
            self._skip(t, "stopped", self.params.frames - t)
        return True

    def _play_lockstep(self, source: Any, first: Frame) -> None:
        """Every frame goes, when the tree of the one before is in; frame t is rendered while the
        tree of t − 1 is out (the bus floor sends frame 0 again and again, nothing rendered).
        :data:`SILENT_WAITS` tree timeouts in a row during which no tree came back at all, the
        coordinator up, end the take (the rest skipped as ``no_trees``)."""
        silent = 0
        for t in range(self.params.frames):
            if self._stopped(t):
                break
            frame = first if t == 0 or self.floor else self._render(source, *source.advance())
            with self.lock:
                if t > 0:
                    heard = self.trees_heard
                    self._wait(self.clock.now_ns() + int(self.tree_timeout_s * 1e9), want=t - 1)
                    timed_out = not self.tree_rx[t - 1] and self.coordinator_up
                    silent = silent + 1 if timed_out and self.trees_heard == heard else 0
                    if silent >= SILENT_WAITS and not self.stop.is_set():
                        self._trees_stopped(t)
                        break
                if not self.coordinator_up and not self._await_coordinator(t):
                    self._skip(t, "no_coordinator", self.params.frames - t)
                    break
                if self.stop.is_set():
                    self._skip(t, "stopped", self.params.frames - t)
                    break
                self._send(t, frame, self.clock.now_ns())

    def _trees_stopped(self, t: int) -> None:
        """Lock-step, under the lock: no tree came back for :data:`SILENT_WAITS` tree timeouts in
        a row while the coordinator's token was up; frames t on are not played."""
        self.log.error("no tree came back for %d frames in a row (%g s each, the tree timeout) with "
                       "the coordinator up: the take ends at frame %d", SILENT_WAITS,
                       self.tree_timeout_s, t)
        self._skip(t, "no_trees", self.params.frames - t)

    @property
    def trees_stopped(self) -> bool:
        """Lock-step ended early (:meth:`_trees_stopped`): frames were skipped as ``no_trees``."""
        return self.skipped["no_trees"] > 0

    def _play_realtime(self, source: Any, first: Frame) -> None:
        """Frame 0 alone (:meth:`_first_alone`), then frame t is due at t0 + t × period whatever
        the trees do; the world moves on every frame, a frame is rendered only if it is sent (the
        bus floor: frame 0 again and again)."""
        if self._stopped(0):
            return
        t0 = self._first_alone(first)
        for t in range(1, self.params.frames):
            if self._stopped(t):
                break
            frame: Frame | None = first
            world = None
            if not self.floor:
                world = source.advance()  # the world moves on every frame, sent or skipped
                frame = None
            self._realtime_frame(source, t, t0 + t * self.period_ns, frame, world)

    def _first_alone(self, first: Frame) -> int:
        """Real time, before the clock starts: frame 0 is sent alone, as in lock-step, and its tree
        awaited (at most the tree timeout; a stop or the coordinator going ends the wait). Every
        process's first messages and first real frame are paid here, outside the schedule (with
        --reconstruct its points too: the first matching and scoring). It
        carries the lock-step budget (the tree timeout) on the wire so that the cameras' waits
        and the coordinator's deadline let it come back whole; it is judged, as any frame,
        against the take's budget from its send time, and its round trip is not fed to the
        admission (one-off costs). Returns t0: when tree 0 came in (with points: when they were
        scored), or the wait ended."""
        wait_ns = int(self.tree_timeout_s * 1e9)
        with self.lock:
            if not self.coordinator_up:
                self._skip(0, "no_coordinator")
                return self.clock.now_ns()
            now = self.clock.now_ns()
            self._send(0, first, now, budget=wait_ns)
            points = self.points_mode != "off"
            self._wait(now + wait_ns, want=0, points=points)
            # Past its wait the coordinator's deadline for it is long gone: frame 0 no longer
            # holds a place in flight (a tree that still comes is scored, late).
            self.in_flight.discard(0)
            # With points: once they are in and scored (a first matching's one-off costs, outside
            # the clock).
            if not self.tree_rx[0] or points:
                return self.clock.now_ns()
            return int(self.tree_rx[0])

    def _realtime_frame(self, source: Any, t: int, due: int, frame: Frame | None,
                        world: tuple[int, np.ndarray, np.ndarray] | None) -> None:
        """Frame t, due at ``due``: sent at its due time or skipped (the decision before the
        render; rendered ahead while waiting if it is predicted to go)."""
        if frame is None:  # render ahead while waiting, if it will be sent at its due time
            with self.lock:
                now = self.clock.now_ns()
                ahead = now + self.render_ns <= due and \
                    self._skip_reason(due, due, now, self.render_ns) is None
            if ahead:
                frame = self._render(source, *world)
                self.rendered_ahead = t
        with self.lock:
            self._wait(due)
            now = self.clock.now_ns()
            # A frame is in flight until its tree is in, late or not: counting only those within
            # their budget would let a backlog build behind a slow coordinator. Past the horizon
            # a tree is given up on (a coordinator that died).
            horizon = max(10 * self.budget_ns, 1_000_000_000)
            self.in_flight = {f for f in self.in_flight if self.due[f] + horizon > now}
            reason = self._skip_reason(due, now, now, 0 if frame is not None else self.render_ns)
            if reason is not None:
                self._skip(t, reason)
                return
            if frame is not None:
                self._send(t, frame, due)
                return
        frame = self._render(source, *world)  # admitted: rendered now, outside the lock
        with self.lock:
            if not self.coordinator_up:  # it went during the render
                self._skip(t, "no_coordinator")
                return
            self._send(t, frame, due)

    def _last_trees(self) -> None:
        """The take's end: wait for every frame still in flight, bounded by its budget (lock-step:
        the tree timeout), then briefly for stragglers of earlier frames."""
        period = self.period_ns
        with self.lock:
            self.playing = False  # token changes from here on are the take's own end
            if self.in_flight and not self.trees_stopped:  # (trees stopped: waited out already)
                last = max(self.in_flight)
                limit = self.due[last] + self.budget_ns + 2 * period
                if self.pace == "lockstep":
                    limit = self.clock.now_ns() + int(self.tree_timeout_s * 1e9)
                self._wait(int(limit), want=last)
                self._wait(self.clock.now_ns() + 2 * period)  # stragglers of earlier frames

    def _await_coordinator(self, t: int) -> bool:
        """Lock-step with the coordinator down: wait for its ready token (up to the start-up
        timeout). False if it did not come back: the rest of the take is not played."""
        self.log.warning("frame %d: waiting up to %.0f s for the coordinator", t,
                         self.startup_timeout_s)
        deadline = time.monotonic() + self.startup_timeout_s
        with self.lock:
            while not (self.coordinator_up or self.stop.is_set()) and time.monotonic() < deadline:
                self._cond.wait(max(0.01, min(1.0, deadline - time.monotonic())))
            if self.coordinator_up or self.stop.is_set():
                # After a router restart every node re-declares itself; a frame sent before a
                # camera's subscriptions are back would wait out the tree deadline for its rows.
                rejoin = time.monotonic() + REJOIN_S
                while not (set(self.expect) <= self.ready_cams or self.stop.is_set()) and \
                        time.monotonic() < rejoin:
                    self._cond.wait(max(0.01, rejoin - time.monotonic()))
                return True
        self.log.error("no coordinator for %.0f s: the take ends at frame %d",
                       self.startup_timeout_s, t)
        self.coordinator_lost = True
        return False
