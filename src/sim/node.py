"""`sim`: plays the world over Zenoh and scores the trees it gets back (SPEC §10).

It waits until the coordinator and the expected camera nodes are ready (liveliness tokens), asks
every camnode process which cameras it hosts (``host/<h>``; a static cost: only with
--reconstruct), then per frame t
sends each process one ``input/<h>`` message (the predictions and its cameras' blobs, in shuffled
order) and the coordinator one small ``frame`` message, keeps the ground truth, and scores each
tree that comes back on ``tree`` (SPEC §9).

Pacing: ``realtime`` — frame 0 goes first and alone, before the clock starts, with the lock-step
budget on the wire (the tree timeout), and its tree is awaited (at most the tree timeout): every
process's first messages are paid outside the schedule; it is judged as any frame, from its send.
Frame t ≥ 1 is due at t0 + t/rate, t0 = when tree 0 came in (with --reconstruct: once its points
are scored), by the clock, whatever the trees do;
frames overlap (t+1 goes out before tree t is in). Every frame carries its latency budget
(the run spec's ``budget_ms``): a tree within it is *kept* if whole, *partial* if it lists missing cameras or
partial rows, and *late* past it. Work is skipped, never queued, and decided before the frame is
rendered (the world moves on every frame; only frames that are sent are rendered, ahead of their
due time when the sim is idle): a frame is not sent (``skipped``, by reason) when the sim itself
is more than a period behind (``behind``), while its window of frames in flight is full (at most
as many as fit in the budget, fewer while trees come back cut short or late: ``in_flight``), or
when its tree is predicted back past the budget from the measured round trips and the frames in
flight (``predicted_late``; :class:`Admission`, a frame with nothing in flight always goes);
frames an operator's stop cut off are ``stopped``.
``lockstep`` — frame t+1 goes out as soon as the tree of t is in (for runs larger than the
machine plays in real time; the sustained rate is reported). The spec's ``outputs.frames`` gets one line per
frame of the take played: its ``outcome`` (kept, partial, late, no_tree, skipped with its
``reason``), and for a tree its ``missing`` and ``partial`` cameras and its scores (the frames
after a take ended early are only counted). At the end it collects every
node's report (stamps, counters, CPU), tells all nodes to stop and writes the scores, latency,
deliveries, drops and faults as one JSON file.

Faults: the sim watches the coordinator's ready token for the whole take. While it is down no
frame is sent (real time: skipped as ``no_coordinator``; lock-step: the take waits for it, up to
the start-up timeout, then up to 5 s for the cameras to be ready again, as after a router
restart), and the frames in flight when it went are given up (no tree). In lock-step, three tree
timeouts in a row with no tree at all, the coordinator up, end the take (``no_trees``). Cameras
missing from trees are reported per camera as frame ranges, ``absent`` (its ready token was down)
or ``late`` (its rows missed the coordinator's deadline), with every token change on a timeline.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from camsel import profiling, wire
from camsel.clock import Clock
from camsel.costs import is_static
from camsel.errors import InputError
from camsel.geometry import Rig
from camsel.rigio import load_rig
from camsel.runspec import Outputs
from camsel.runtime import Node, NodeInputs, cpu_seconds
from sim.admission import Admission
from sim.evaluate import evaluate_tree
from sim.limits import check_sim_params
from sim.motion import check_take
from sim.pacing import OBSERVED_MAX, SKIP_REASONS, Pacing
from sim.points import TakePoints
from sim.simulate import EvaluationMean, RunParams, frame_source
from sim.take import CameraGaps, TakeReport, scene_message

__all__ = ["OBSERVED_MAX", "SKIP_REASONS", "Admission", "CameraGaps", "Sim", "main", "scene_message"]

PACES = wire.PACES
# The coordinator's own start-up wait may run to the full start-up timeout (a camera absent): the
# sim waits this much longer for it.
COORDINATOR_MARGIN_S = 60.0
# The columns of the sim's stamp ring, as its report names them: stamps in ns (0: not reached,
# points_rx: when the frame's 3D points came, --reconstruct) and each frame's partial flags.
SIM_STAGES = ("due", "frame_pub", "tree_rx", "partial", "points_rx")


class Sim(TakePoints, Pacing, TakeReport, Node):
    """The I/O shell around the world (frame source) and the evaluation."""

    role = "sim"

    def __init__(self, params: RunParams, rig: Rig | str, run: str, rate: float, pace: str,
                 budget_ms: float, expect: list[int], startup_timeout_s: float,
                 tree_timeout_s: float, save_trees: bool, floor: bool = False,
                 history: int = profiling.DEFAULT_HISTORY, trees_out: str | None = None,
                 frames_out: str | None = None, outputs: Outputs | None = None,
                 clock: Clock | None = None, reconstruct: str = "off",
                 baseline_frames: int = 0) -> None:
        super().__init__("sim", run, clock=clock)
        self._init_points(reconstruct, baseline_frames)
        self.outputs = outputs if outputs is not None else Outputs()  # opened once admitted
        self.t_start = time.monotonic()
        self.floor = floor
        self.params, self.rate, self.pace = params, rate, pace
        self.rig = rig if isinstance(rig, Rig) else load_rig(rig)  # a rig, or its file
        self.n = self.rig.n_cameras
        self.expect = expect
        self.budget_ns = int(budget_ms * 1e6)
        self.startup_timeout_s, self.tree_timeout_s = startup_timeout_s, tree_timeout_s
        self.save_trees = save_trees
        # Full per-frame detail of the last `history` frames, indexed by frame id; every frame
        # is tallied (take, windows) as it leaves them: fixed memory however long the take.
        self.ring = profiling.StampRing(min(params.frames, history), len(SIM_STAGES))
        self.due, self.pub, self.tree_rx, self.partial, self.points_rx = (
            profiling.RingColumn(self.ring.table[:, k]) for k in range(len(SIM_STAGES)))
        self.period_ns = int(1e9 / rate)
        self.tally = profiling.TakeTally(self.budget_ns, self.period_ns,
                                         points=reconstruct != "off")
        self.admission = Admission(self.budget_ns, self.period_ns)
        self.render_ns = 0  # the recent render's time (exponential mean)
        self.lone_frames = 0  # frames sent alone under overload with a longer wire budget
        self.play_end: int | None = None  # the first frame not played of a take that ended early
        self.rendered_ahead = -1  # the last frame rendered before its due time
        self.scores = EvaluationMean()
        self.frames_file = self.trees_file = None
        self.open_outputs(frames_out, trees_out if save_trees else None)
        self.trees_with_missing = 0
        self.missing_cameras: set[int] = set()
        self.trees_with_partial_rows = 0
        self.rss_ready_mb = self.rss_end_mb = 0.0
        self.rss_trace = profiling.RssTrace()
        self.skipped: dict[str, int] = dict.fromkeys(SKIP_REASONS, 0)
        self.in_flight: set[int] = set()
        self.observed: dict[int, np.ndarray] = {}
        self.gaps = CameraGaps()
        self.events: list[dict[str, Any]] = []  # token changes during the take, in order
        self.coordinator_up = False
        self.ready_cams: set[int] = set()  # camnodes whose ready token is up
        self.coordinator_lost = False  # it went and did not come back within the start-up timeout
        self.trees_heard = 0  # tree messages of this run decoded, expected or not
        self.playing = False
        self.next_frame = 0
        self.hosts: list[np.ndarray] = []
        self.disagreements = 0
        # --rebuild-every K: trees built from their own frame's rows, sent again from their base
        # frame t − t % K, and sent again from another frame (the base was never built).
        self.rebuild = {"every": params.rebuild_every, "built": 0, "reused": 0, "reused_other": 0}
        self.startup_s = 0.0
        self._want_tree = False
        # The latest scored frame, for the scene queryable: references kept, nothing computed.
        self.scene: tuple[int, dict[str, Any], np.ndarray, np.ndarray, dict[str, Any]] | None = None

    @classmethod
    def from_inputs(cls, inputs: NodeInputs, _args: argparse.Namespace) -> Sim:
        spec, rig = inputs.spec, inputs.rig
        # The rig file decides N; a take's file must be the launcher's (same M, long enough).
        params = dataclasses.replace(spec.params, cameras=rig.n_cameras, rig=None)
        if params.markers_from is not None:
            check_take(params)
        check_sim_params(params)
        return cls(params, rig, spec.run, spec.rate, spec.pace, spec.budget_ms,
                   spec.expected(rig.n_cameras), spec.startup_timeout_s, spec.tree_timeout_s,
                   False, spec.floor, spec.history, outputs=spec.outputs, clock=inputs.clock,
                   reconstruct=spec.reconstruct, baseline_frames=spec.baseline_frames)

    def admitted(self) -> None:
        """The spec's output files, opened only now: a second sim of a running take, refused, must
        not truncate the first one's."""
        self.open_outputs(self.outputs.frames, self.outputs.trees)

    def serve(self) -> int:
        """Start-up, the take, the reports, the stop command to every node, the result (to the
        spec's ``outputs.result``, else stdout); exit 3 when no coordinator came."""
        try:
            self.setup()
        except InputError as exc:
            print(f"sim: error: {exc}", file=sys.stderr)
            self.stop_everyone()
            return 3
        t_play = time.monotonic()
        self.play()
        wall = time.monotonic() - t_play
        self._last_points()
        self.rss_end_mb = profiling.vmrss_mb()  # the take's end, before the reports come in
        reports = self.collect_reports()
        self.stop_everyone()
        result = self.result(reports, wall)
        self.finish_points(result)
        result["latency"]["process_s"] = round(time.monotonic() - self.t_start, 3)
        text = json.dumps(result)
        if self.outputs.result is not None:
            Path(self.outputs.result).write_text(text + "\n")
        else:
            print(text)
        self.log.info("done: %d/%d trees, e2e p50 %s µs, take %s", self.scores.n, self.params.frames,
                      result["latency"]["end_to_end"].get("p50_us"), result["latency"]["take"])
        return 0

    def _on_tree(self, key: str, payload: bytes, rx: int) -> None:
        """Score a tree of a frame still awaited (runs on Zenoh's thread, under the lock)."""
        msg = wire.decode_or_drop(payload, "tree", self.drops, run=self.run, n_cameras=self.n)
        if msg is None:
            return
        self.trees_heard += 1
        t = msg["frame"]
        if not 0 <= t < self.params.frames or self.tree_rx[t] or t not in self.observed:
            self.drops.drop("tree/unexpected", f"frame {t}")
            return
        self.tree_rx[t] = rx
        self.in_flight.discard(t)
        tree = msg["tree"]
        observed, present, truth = self.observed.pop(t)
        self._await_points(t, observed, truth, tree)
        if msg["missing"]:
            self.trees_with_missing += 1
            self.missing_cameras.update(msg["missing"])
            self.gaps.add(t, msg["missing"], msg["absent"])
            self.partial[t] = profiling.PARTIAL_MISSING
        if msg["partial_rows"]:  # whole in cameras, but some rows lacked a neighbour's table
            self.trees_with_partial_rows += 1
            self.partial[t] = int(self.partial[t]) | profiling.PARTIAL_ROWS
        if self.pace == "realtime" and t > 0:  # frame 0 (alone, one-off costs) is not a sample
            # Cut short by a deadline? (a camera down is not lateness)
            in_time = not msg["partial_rows"] and set(msg["missing"]) <= set(msg["absent"])
            self.admission.tree(t, int(self.pub[t]), rx, int(self.due[t]), in_time)
        if not self.floor:
            evaluation = evaluate_tree(tree, observed, self.params.rays, present)
            outcome = ("partial" if self.partial[t] else "kept") \
                if rx <= self.due[t] + self.budget_ns else "late"
            self._scored(t, evaluation, {"outcome": outcome, "missing": msg["missing"],
                                         "partial": msg["partial_rows"]})
            self._offer_scene((t, tree, observed, truth, evaluation))
        self.disagreements += msg["disagreements"]
        base = msg.get("reused_from", t)
        self.rebuild["built" if base == t else "reused"] += 1
        self.rebuild["reused_other"] += base not in (t, t - t % self.params.rebuild_every)
        if self.trees_file is not None:
            self.trees_file.write(json.dumps({"frame": t, "tree": tree}) + "\n")
        if self._want_tree:  # only a wait for a tree needs the player woken (lockstep, the end)
            self._cond.notify_all()

    def setup(self) -> None:
        run = self.run
        self.subscribe("tree", wire.tree_key(run), self._on_tree, from_role="coordinator")
        self._subscribe_points()
        self.subscribe("control", wire.control_key(run), self._on_control)
        for rig in (False, True):  # a view's live scene: built only when asked, from self.scene
            self.queryable("scene", wire.scene_key(run, rig), lambda rig=rig: self._scene_reply(rig))
        self.declare_reports()
        self.token("alive", wire.alive_key(run, "sim", 0))
        presence = self.presence("ready", wire.ready_wildcard(run), self._on_ready)
        t0 = time.monotonic()
        coordinator = wire.ready_key(run, "coordinator", 0)
        wait_s = self.startup_timeout_s + COORDINATOR_MARGIN_S
        if presence.wait_for([coordinator], wait_s, self.stop):
            raise InputError(f"no coordinator ready after {wait_s:.0f} s")
        # The coordinator waited for the cameras' alive tokens; their ready tokens follow.
        missing = presence.wait_for([wire.ready_key(run, "camnode", j) for j in self.expect],
                                    self.startup_timeout_s, self.stop)
        self.startup_s = time.monotonic() - t0
        if missing:
            self.log.warning("starting without %d expected camera(s)", len(missing))
        if not is_static(self.params.cost) or self.points_mode != "off":  # who gets inputs
            for msg in self.query_covering("host", wire.kind_wildcard(run, "host"),
                                           self.startup_timeout_s, lambda m: m["cams"],
                                           lambda: self.ready_cams, n_cameras=self.n):
                self.hosts.append(np.array(msg["cams"], dtype=np.int64))
            self.hosts.sort(key=lambda c: int(c[0]))
        self.input_pubs = [self.publisher("input", wire.input_key(run, int(c[0]))) for c in self.hosts]
        self.frame_pub = self.publisher("frame", wire.frame_key(run))
        self.cpu_ready_s = cpu_seconds()
        self.rss_ready_mb = profiling.vmrss_mb()
        self.log.info("ready: %d camnode processes host %d cameras", len(self.hosts),
                      sum(c.size for c in self.hosts))

    def report(self, ident: int = 0) -> bytes:
        """The take so far (``stats/sim/0``, for an operator's tools): the counters (messages by
        kind, drops by reason, ``skipped:<reason>``), CPU and memory, the take's length
        (``take_frames``), and for the last ``history`` frames sent their due, send and tree-in
        stamps and partial flags (:data:`camsel.profiling.PARTIAL_MISSING`, ``PARTIAL_ROWS``)."""
        with self.lock:
            frames, table = self.ring.window(self.pub.data > 0)  # the frames sent
            counters = {**self.counters(), **{f"skipped:{k}": v for k, v in self.skipped.items()}}
            return self.stamps_report(ident, SIM_STAGES, frames, table, counters,
                                      more={"take_frames": self.params.frames})

    def _scene_reply(self, with_rig: bool) -> bytes | None:
        if self.scene is None:
            return None
        return wire.encode(scene_message(self.run, self.scene, self.params.rays,
                                         self.rig if with_rig else None))

    def _on_ready(self, key: str, up: bool) -> None:
        """A ready token came or went (under the lock): the coordinator's gates the frames."""
        try:
            role, ident = wire.parse_role_id(key)
        except wire.WireError:
            return
        if role == "camnode":
            (self.ready_cams.add if up else self.ready_cams.discard)(int(ident))
        if role == "coordinator":
            self.coordinator_up = up
            if not up:  # frames in flight are given up: a tree for one later is not scored
                for f in self.in_flight:
                    self.observed.pop(f, None)
                self.in_flight.clear()
        if not self.playing:
            return
        self.events.append(self.presence_event({"frame": self.next_frame, "t_s": round(
            (self.clock.now_ns() - self.t_play_ns) / 1e9, 3), "node": f"{role}/{ident}",
            "ready": up}))
        if role == "coordinator":
            self.log.warning("coordinator %s at frame %d", "back" if up else "gone",
                             self.next_frame)
        self._cond.notify_all()

    def play(self) -> None:
        """The take, frame by frame, in the spec's pace (:class:`sim.pacing.Pacing`)."""
        source = frame_source(self.params, self.rig)
        # Frame 0 is rendered before the clock starts (the first render is the slowest); in
        # real time the others only when they will be sent, the skip decided first.
        first = self._render(source, *source.advance())
        self._warm_up(first)
        with self.lock:
            self.playing, self.t_play_ns = True, self.clock.now_ns()
        if self.pace == "lockstep":
            self._play_lockstep(source, first)
        else:
            self._play_realtime(source, first)
        self._last_trees()

    def stop_everyone(self) -> None:
        self.send_stop()  # with the take's token: a stop without it is refused


main = Sim.main
entry = Sim.entry


if __name__ == "__main__":
    entry()
