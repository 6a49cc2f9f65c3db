"""`sim`: plays the world over Zenoh and scores the trees it gets back (SPEC §10).

It waits until the coordinator and the expected camera nodes are ready (liveliness tokens), asks
every camnode process which cameras it hosts (``host/<h>``; dynamic cost only), then per frame t
sends each process one ``input/<h>`` message (the predictions and its cameras' blobs, in shuffled
order) and the coordinator one small ``frame`` message, keeps the ground truth, and scores each
tree that comes back on ``tree`` (SPEC §9).

Pacing: ``realtime`` — frame t is due at t0 + t/rate, by the clock, whatever the trees do; frames
overlap (t+1 goes out before tree t is in). Every frame carries its latency budget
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
restart), and the frames in flight when it went are given up (no tree). Cameras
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
from camsel.errors import InputError
from camsel.geometry import Rig
from camsel.rigio import load_rig
from camsel.runspec import DEADLINE_FRACTION, Outputs
from camsel.runtime import Node, NodeInputs, cpu_seconds, node_main, node_parser, rss_mb
from coordinator.tree import association_tree
from sim.evaluate import evaluate_tree, present_markers
from sim.frames import Frame
from sim.limits import check_sim_params
from sim.motion import check_take
from sim.simulate import EvaluationMean, RunParams, frame_source, summarise_run

PACES = wire.PACES
REJOIN_S = 5.0  # lock-step, coordinator back: how long to wait for the cameras to be ready again
SKIP_REASONS = ("in_flight", "predicted_late", "behind", "no_coordinator", "stopped")
# Frames awaiting a tree whose ground truth the sim keeps; a tree of an older one is not scored.
OBSERVED_MAX = 1024


# A lone frame under overload (Admission.frame_budget): its wire budget is this many measured
# round trips, at most LONE_CAP take budgets (a frame in flight longer than 10 budgets is given up);
# DEADLINE_SHARE: the coordinator's default deadline share of a budget, below which a round trip
# still fits the take's own budget.
LONE_MARGIN, LONE_CAP, DEADLINE_SHARE = 3.0, 8.0, DEADLINE_FRACTION
# The coordinator's own start-up wait may run to the full start-up timeout (a camera absent): the
# sim waits this much longer for it.
COORDINATOR_MARGIN_S = 60.0


class Admission:
    """Whether a real-time frame goes out: its tree can come back whole within the budget
    (SPEC §10; docs/protocol.md §6).

    Fed with every tree the sim gets: its round trip (frame sent → tree in, ns) and whether it
    came *in time* (whole — no camera missing but those down, no partial row — and by due +
    budget). Two limits, and a frame with nothing in flight always goes (the take never sends
    less than lock-step would, however slow one frame is):

    * a window of frames in flight, ``window`` (1 … ``max_in_flight`` = max(1, ⌊budget /
      period⌋)): + 1/window for a tree in time, × ``cut`` for one that was not (at most once
      per round trip: not again for frames sent before the last cut), so the take carries as
      many frames at once as the machine turns into whole trees → ``"in_flight"``;
    * a prediction: a first-in first-out model of the pipeline with ``lone`` = the median of the
      last ``samples`` round trips (a tree not in time counts as one period past its budget at
      least) and ``spacing`` = an exponential mean of the time between two trees whose frames
      were in flight together (halved for each second without such a pair, so a second frame is
      tried again after the load eased). A frame sent at ``send`` is predicted back at
      ``max(send + lone, back(youngest in flight) + spacing)`` (back(f): f's own prediction, at
      least the decision's time); past due + budget → ``"predicted_late"``.
    """

    def __init__(self, budget_ns: int, period_ns: int, samples: int = 9,
                 spacing_weight: float = 0.2, cut: float = 0.75) -> None:
        self.budget_ns, self.period_ns = int(budget_ns), int(period_ns)
        self.max_in_flight = max(1, self.budget_ns // self.period_ns)
        self.window, self.cut = float(self.max_in_flight), float(cut)
        self._cut_at = 0  # when the window was last halved
        self._rt: list[int] = []
        self.samples, self.weight = int(samples), float(spacing_weight)
        self.lone: int | None = None
        self._spacing = 0.0
        self._spacing_at = 0  # when spacing was last measured
        self._last_rx = 0
        self.back: dict[int, int] = {}  # in-flight frame → when its tree is predicted in

    def spacing(self, now: int) -> float:
        idle_s = max(0, now - self._spacing_at) / 1e9
        return self._spacing * 0.5 ** idle_s

    def _predict(self, send: int, ahead: list[int], at: int) -> int:
        lone = self.lone or 0
        if not ahead:
            return send + lone
        back = max(self.back.get(max(ahead), at), at)  # an overdue frame: at least until `at`
        return int(max(send + lone, back + self.spacing(at)))

    def decide(self, due: int, at: int, now: int, render_ns: int, in_flight: set[int]) -> str | None:
        """The skip reason of a frame due at ``due`` decided for time ``at`` (= ``now``, or its
        due time when deciding ahead: frames predicted back by then count as back), sent after
        ``render_ns`` more; None: send it."""
        ahead = [f for f in in_flight if not now < self.back.get(f, 0) <= at]
        if not ahead:
            return None
        if len(ahead) >= min(self.max_in_flight, int(self.window)):
            return "in_flight"
        if self.lone is None:
            return None  # nothing measured yet
        if self._predict(at + render_ns, ahead, at) > due + self.budget_ns:
            return "predicted_late"
        return None

    def frame_budget(self, in_flight: set[int]) -> int:
        """The budget frame t carries on the wire, from which the cameras' table wait and the
        coordinator's deadline are fractions: the take's budget, except for a frame sent alone
        while round trips exceed that budget (overload). That frame gets ``LONE_MARGIN`` × the
        measured round trip (at most ``LONE_CAP`` × the budget), so it comes back as a whole
        tree, late, instead of a tree cut at a deadline it could not make; it is still judged
        against the take's budget."""
        if in_flight or self.lone is None or self.lone <= self.budget_ns * DEADLINE_SHARE:
            return self.budget_ns
        return int(min(LONE_CAP * self.budget_ns, max(self.budget_ns, LONE_MARGIN * self.lone)))

    def sent(self, t: int, pub: int, in_flight: set[int]) -> None:
        """Frame t went out at ``pub``; ``in_flight`` the frames in flight before it."""
        if len(self.back) > 4 * self.max_in_flight + 16:  # frames given up: forget them
            self.back = {f: b for f, b in self.back.items() if f in in_flight}
        self.back[t] = self._predict(pub, [f for f in in_flight if f != t], pub)

    def tree(self, t: int, pub: int, rx: int, due: int, whole: bool = True) -> None:
        """Frame t's tree came in at ``rx`` (it was due at ``due``, sent at ``pub``); ``whole``:
        no camera missing (but those down) and no partial row."""
        self.back.pop(t, None)
        in_time = whole and rx <= due + self.budget_ns
        if in_time:
            self.window = min(float(self.max_in_flight), self.window + 1.0 / self.window)
        elif pub >= self._cut_at:  # sent after the last cut: this window did not carry it
            self.window, self._cut_at = max(1.0, self.window * self.cut), rx
        rt = rx - pub if whole else max(rx - pub, due + self.budget_ns + self.period_ns - pub)
        self._rt.append(rt)
        if len(self._rt) > self.samples:
            del self._rt[0]
        self.lone = int(np.median(self._rt))
        if self._last_rx and pub < self._last_rx < rx:  # in flight when the previous tree came
            gap = rx - self._last_rx
            self._spacing = gap if self._spacing_at == 0 else \
                (1 - self.weight) * self.spacing(rx) + self.weight * gap
            self._spacing_at = rx
        self._last_rx = max(self._last_rx, rx)


class CameraGaps:
    """Which frames each camera was missing from, as runs of consecutive frames.

    ``add(t, missing, absent)`` takes one tree's lists (trees may come in any order); memory
    grows with the number of gaps, not frames. ``as_list()`` gives one entry per run:
    ``{"camera", "first", "last", "frames", "absent"}`` where ``absent`` counts the frames of the
    run in which the camera's ready token was down (the rest were late rows).
    """

    def __init__(self) -> None:
        self._runs: dict[int, list[list[int]]] = {}  # camera → [first, last, frames, absent]

    def add(self, t: int, missing: list[int], absent: list[int]) -> None:
        gone = set(absent)
        for j in missing:
            runs = self._runs.setdefault(int(j), [])
            a = int(j in gone)
            near = [r for r in runs if r[0] - 1 <= t <= r[1] + 1]  # runs the frame extends
            if not near:
                runs.append([t, t, 1, a])
                continue
            # It may join two runs (7 between 5..6 and 8..8): merge them into one.
            merged = [min(t, *(r[0] for r in near)), max(t, *(r[1] for r in near)),
                      1 + sum(r[2] for r in near), a + sum(r[3] for r in near)]
            runs[:] = [r for r in runs if r not in near] + [merged]

    def as_list(self) -> list[dict[str, int]]:
        return [{"camera": j, "first": r[0], "last": r[1], "frames": r[2], "absent": r[3]}
                for j in sorted(self._runs) for r in sorted(self._runs[j])]


def _trace(x: Any) -> list[list[float]]:
    """A report's RSS trace ([[frame, MiB], ...]) if it is one, else []."""
    if not isinstance(x, list) or len(x) > 4096:
        return []
    ok = all(isinstance(p, (list, tuple)) and len(p) == 2 and isinstance(p[0], int)
             and isinstance(p[1], (int, float)) and np.isfinite(p[1]) for p in x)
    return [[int(p[0]), float(p[1])] for p in x] if ok else []


def _open_out(path: str | None, option: str) -> Any:
    """A text file to stream JSON lines to (None for no path); InputError if it cannot be."""
    if path is None:
        return None
    try:
        return open(path, "w")  # noqa: SIM115 — closed by Sim.result
    except OSError as exc:
        raise InputError(f"cannot write the {option} file {path} ({exc.strerror or exc})") from None


def scene_message(run: str, scene: tuple[int, dict[str, Any], np.ndarray, np.ndarray,
                                         dict[str, Any]],
                  rays: int, rig: Any = None) -> dict[str, Any]:
    """The scene message of a scored frame ``(t, tree, observed, truth, evaluation)``: each
    marker's status is the first level with a group of ``rays`` cameras that see it (SPEC §9,
    the rule of sim.evaluate and of the offline report's marker_levels)."""
    t, tree, observed, truth, evaluation = scene
    obs = np.asarray(observed, dtype=bool)
    n, m = obs.shape
    cams, marks = np.nonzero(obs)  # one entry per ray: O(rays · levels), not a (G, N) @ (N, M)
    status = np.full(m, wire.SCENE_FEW_RAYS, dtype=np.int32)
    for ell in range(len(tree["levels"]) - 1, -1, -1):  # downwards: the lowest level wins
        groups = tree["levels"][ell]
        group_of = np.empty(n, dtype=np.int64)
        for g, group in enumerate(groups):
            group_of[group["cameras"]] = g
        pairs, rays_in = np.unique(group_of[cams] * m + marks, return_counts=True)
        status[pairs[rays_in >= rays] % m] = ell
    status[np.isnan(truth).any(axis=1)] = wire.SCENE_ABSENT
    return wire.make_scene(run, t, obs.shape[0], rays, truth, obs.sum(axis=0), status,
                           evaluation["levels"], evaluation["reconstructable"], rig)


class Sim(Node):
    """The I/O shell around the world (frame source) and the evaluation."""

    role = "sim"

    def __init__(self, params: RunParams, rig: Rig | str, run: str, rate: float, pace: str,
                 budget_ms: float, expect: list[int], startup_timeout_s: float,
                 tree_timeout_s: float, save_trees: bool, floor: bool = False,
                 history: int = profiling.DEFAULT_HISTORY, trees_out: str | None = None,
                 frames_out: str | None = None, outputs: Outputs | None = None) -> None:
        super().__init__("sim", run)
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
        self.ring = profiling.StampRing(min(params.frames, history), 4)
        self.due, self.pub, self.tree_rx, self.partial = (
            profiling.RingColumn(self.ring.table[:, k]) for k in range(4))
        self.period_ns = int(1e9 / rate)
        self.tally = profiling.TakeTally(self.budget_ns, self.period_ns)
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
        self.rss_end_mb = profiling.vmrss_mb()  # the take's end, before the reports come in
        reports = self.collect_reports()
        self.stop_everyone()
        result = self.result(reports, wall)
        result["latency"]["process_s"] = round(time.monotonic() - self.t_start, 3)
        text = json.dumps(result)
        if self.outputs.result is not None:
            Path(self.outputs.result).write_text(text + "\n")
        else:
            print(text)
        self.log.info("done: %d/%d trees, e2e p50 %s µs, take %s", self.scores.n, self.params.frames,
                      result["latency"]["end_to_end"].get("p50_us"), result["latency"]["take"])
        return 0

    def open_outputs(self, frames_out: str | None, trees_out: str | None) -> None:
        """Per-frame evaluations and trees stream to JSONL files (one line a frame), not to RAM;
        InputError if one cannot be written. A second sim of a running take opens them only after
        it was let in (:meth:`refuse_if_running`): it must not truncate the first one's files."""
        self.frames_file = _open_out(frames_out, "frames")
        self.trees_file = _open_out(trees_out, "trees")
        self.save_trees = trees_out is not None

    def _on_tree(self, key: str, payload: bytes, rx: int) -> None:
        """Score a tree of a frame still awaited (runs on Zenoh's thread, under the lock)."""
        msg = wire.decode_or_drop(payload, "tree", self.drops, run=self.run, n_cameras=self.n)
        if msg is None:
            return
        t = msg["frame"]
        if not 0 <= t < self.params.frames or self.tree_rx[t] or t not in self.observed:
            self.drops.drop("tree/unexpected", f"frame {t}")
            return
        self.tree_rx[t] = rx
        self.in_flight.discard(t)
        tree = msg["tree"]
        observed, present, truth = self.observed.pop(t)
        if msg["missing"]:
            self.trees_with_missing += 1
            self.missing_cameras.update(msg["missing"])
            self.gaps.add(t, msg["missing"], msg["absent"])
            self.partial[t] = profiling.PARTIAL_MISSING
        if msg["partial_rows"]:  # whole in cameras, but some rows lacked a neighbour's table
            self.trees_with_partial_rows += 1
            self.partial[t] = int(self.partial[t]) | profiling.PARTIAL_ROWS
        if self.pace == "realtime":  # cut short by a deadline? (a camera down is not lateness)
            in_time = not msg["partial_rows"] and set(msg["missing"]) <= set(msg["absent"])
            self.admission.tree(t, int(self.pub[t]), rx, int(self.due[t]), in_time)
        if not self.floor:
            evaluation = evaluate_tree(tree, observed, self.params.rays, present)
            outcome = ("partial" if self.partial[t] else "kept") \
                if rx <= self.due[t] + self.budget_ns else "late"
            self._scored(t, evaluation, {"outcome": outcome, "missing": msg["missing"],
                                         "partial": msg["partial_rows"]})
            if self.scene is None or t > self.scene[0]:
                self.scene = (t, tree, observed, truth, evaluation)
        self.disagreements += msg["disagreements"]
        base = msg.get("reused_from", t)
        self.rebuild["built" if base == t else "reused"] += 1
        self.rebuild["reused_other"] += base not in (t, t - t % self.params.rebuild_every)
        if self.trees_file is not None:
            self.trees_file.write(json.dumps({"frame": t, "tree": tree}) + "\n")
        if self._want_tree:  # only a wait for a tree needs the player woken (lockstep, the end)
            self._cond.notify_all()

    def _wait(self, until_ns: int, want: int | None = None) -> None:
        """Sleep (trees keep arriving) until the clock reaches ``until_ns`` or, with ``want``, the
        tree of that frame is in. Call under the lock."""
        self._want_tree = want is not None
        try:
            while not self.stop.is_set():
                if want is not None and (self.tree_rx[want] or not self.coordinator_up):
                    return
                left = until_ns - wire.now_ns()
                if left <= 0:
                    return
                self._cond.wait(left / 1e9)
        finally:
            self._want_tree = False

    def setup(self) -> None:
        run = self.run
        self.subscribe("tree", wire.tree_key(run), self._on_tree)
        self.subscribe("control", wire.control_key(run), self._on_control)
        for rig in (False, True):  # a view's live scene: built only when asked, from self.scene
            self.queryable("scene", wire.scene_key(run, rig), lambda rig=rig: self._scene_reply(rig))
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
        if self.params.cost != "static":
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
        self.events.append({"frame": self.next_frame, "t_s": round(
            (wire.now_ns() - self.t_play_ns) / 1e9, 3), "node": f"{role}/{ident}",
            "ready": up})
        if role == "coordinator":
            self.log.warning("coordinator %s at frame %d", "back" if up else "gone",
                             self.next_frame)
        self._cond.notify_all()

    def _send(self, t: int, frame: Frame, due: int) -> None:
        """Frame t's inputs (one per camnode process) and its frame message (coordinator)."""
        images, pred = frame.images, frame.predictions
        self._tally_until(t - self.ring.capacity)  # the frame whose place t takes leaves
        self.ring.row(t)
        self.rss_trace.tick(t)
        self.due[t] = due
        self.observed[t] = (images.observed, present_markers(frame.truth), frame.truth)
        if len(self.observed) > OBSERVED_MAX:  # fixed memory: the oldest awaited frame is given up
            oldest = next(iter(self.observed))  # (insertion order = frame order)
            del self.observed[oldest]
            self.in_flight.discard(oldest)
        stamps = {"frame_pub": wire.now_ns()}
        self.pub[t] = stamps["frame_pub"]
        budget = self.budget_ns
        if self.pace == "realtime":
            budget = self.admission.frame_budget(self.in_flight)
            self.lone_frames += budget > self.budget_ns
            self.admission.sent(t, stamps["frame_pub"], self.in_flight)
        self.in_flight.add(t)
        # Between two builds (--rebuild-every) the camnodes get nothing: the coordinator sends
        # the base frame's tree again on the frame message alone.
        rebuild = t % self.params.rebuild_every == 0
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
        if frames == 1 and self.frames_file is not None and not self.floor:
            self.frames_file.write(json.dumps({"frame": t, "outcome": "skipped", "reason": reason})
                                   + "\n")

    def _skip_reason(self, due: int, at: int, now: int, render_ns: int) -> str | None:
        """Why a real-time frame due at ``due`` is not sent at ``at`` (None: it is). Under the
        lock."""
        if at > due + self.period_ns:  # the sim itself fell behind: latest frame wins
            return "behind"
        if not self.coordinator_up:  # no tree could come back
            return "no_coordinator"
        return self.admission.decide(due, at, now, render_ns, self.in_flight)

    def play(self) -> None:
        period = self.period_ns
        horizon = max(10 * self.budget_ns, 1_000_000_000)
        source = frame_source(self.params, self.rig)
        # Frame 0 is rendered before the clock starts (the first render is the slowest); in
        # real time the others only when they will be sent, the skip decided first.
        first = self._render(source, *source.advance())
        self._warm_up(first)
        t0 = wire.now_ns() + 2 * period
        with self.lock:
            self.playing, self.t_play_ns = True, wire.now_ns()
        for t in range(self.params.frames):
            self.next_frame = t
            if self.stop.is_set():  # an operator's stop: the frames not played are counted
                with self.lock:
                    self._skip(t, "stopped", self.params.frames - t)
                break
            frame: Frame | None = first
            if t > 0 and not self.floor:  # bus floor: frame 0 again and again, nothing rendered
                world = source.advance()  # the world moves on every frame, sent or skipped
                frame = self._render(source, *world) if self.pace == "lockstep" else None
            if self.pace == "lockstep":  # every frame goes; rendered while the tree of t−1 is out
                with self.lock:
                    if t > 0:
                        self._wait(wire.now_ns() + int(self.tree_timeout_s * 1e9), want=t - 1)
                    if not self.coordinator_up and not self._await_coordinator(t):
                        self._skip(t, "no_coordinator", self.params.frames - t)
                        break
                    if self.stop.is_set():
                        self._skip(t, "stopped", self.params.frames - t)
                        break
                    self._send(t, frame, wire.now_ns())
                continue
            due = t0 + t * period
            if frame is None:  # render ahead while waiting, if it will be sent at its due time
                with self.lock:
                    now = wire.now_ns()
                    ahead = now + self.render_ns <= due and \
                        self._skip_reason(due, due, now, self.render_ns) is None
                if ahead:
                    frame = self._render(source, *world)
                    self.rendered_ahead = t
            with self.lock:
                self._wait(due)
                now = wire.now_ns()
                # A frame is in flight until its tree is in, late or not: counting only those
                # within their budget would let a backlog build behind a slow coordinator.
                # Past the horizon a tree is given up on (a coordinator that died).
                self.in_flight = {f for f in self.in_flight if self.due[f] + horizon > now}
                reason = self._skip_reason(due, now, now, 0 if frame is not None else self.render_ns)
                if reason is not None:
                    self._skip(t, reason)
                    continue
                if frame is not None:
                    self._send(t, frame, due)
                    continue
            frame = self._render(source, *world)  # admitted: rendered now, outside the lock
            with self.lock:
                if not self.coordinator_up:  # it went during the render
                    self._skip(t, "no_coordinator")
                    continue
                self._send(t, frame, due)
        # The last trees: wait for every frame still in flight, bounded by its budget.
        with self.lock:
            self.playing = False  # token changes from here on are the take's own end
            if self.in_flight:
                last = max(self.in_flight)
                limit = self.due[last] + self.budget_ns + 2 * period
                if self.pace == "lockstep":
                    limit = wire.now_ns() + int(self.tree_timeout_s * 1e9)
                self._wait(int(limit), want=last)
                self._wait(wire.now_ns() + 2 * period)  # stragglers of earlier frames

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

    def _scored(self, t: int, evaluation: dict[str, Any], outcome: dict[str, Any]) -> None:
        self.scores.add(evaluation)
        if self.frames_file is not None:
            self.frames_file.write(json.dumps({"frame": t, **outcome, **evaluation}) + "\n")

    def _tally_until(self, last: int) -> None:
        """Tally every frame up to ``last`` (in order) and forget what the sim held of it: a
        tree that comes after this is not awaited any more."""
        for f in range(self.tally.next, min(last, self.params.frames - 1) + 1):
            if self.ring.has(f):
                self.observed.pop(f, None)
                self.in_flight.discard(f)
                rx = int(self.tree_rx[f])
                self.tally.add(f, int(self.pub[f]), int(self.due[f]), rx, int(self.partial[f]))
                if rx == 0 and self.frames_file is not None and not self.floor:
                    self.frames_file.write(json.dumps({"frame": f, "outcome": "no_tree"}) + "\n")
            else:  # never sent (its line was written when it was skipped)
                self.tally.add(f, 0, 0, 0, False)

    def _window(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The frames of full detail (the last ``history`` of the frames played: a take stopped
        early ends where it stopped) and their due, pub, tree_rx and partial (0 for a frame not
        sent)."""
        F = self.play_end if self.play_end is not None else self.params.frames
        frames = np.arange(max(0, F - self.ring.capacity), F, dtype=np.int64)
        i = frames % self.ring.capacity
        held = self.ring.frames[i] == frames
        cols = {}
        for k, name in enumerate(("due", "pub", "tree_rx", "partial")):
            cols[name] = np.where(held, self.ring.table[i, k], 0)
        cols["partial"] = cols["partial"].astype(bool)
        return frames, cols

    def collect_reports(self) -> dict[str, Any]:
        """Every node's report (queryables ``stats/<role>/<id>``), keyed by ``role/id``: asked
        again, for at most 10 s, until every ready camera and the coordinator (if up) have
        answered, so a reply missing from one get is not a report lost."""
        def covers(msg: dict[str, Any]) -> list[int]:  # camera j, or −1 for the coordinator
            role = msg.get("role")
            return [int(msg["ident"])] if role == "camnode" else [-1] if role == "coordinator" else []

        return {f"{msg['role']}/{msg['ident']}": msg for msg in self.query_covering(
            "stats", wire.stats_wildcard(self.run), 10.0, covers,
            lambda: self.ready_cams | ({-1} if self.coordinator_up else set()), n_cameras=self.n)}

    def stop_everyone(self) -> None:
        self.put("control", wire.control_key(self.run),
                 wire.encode(wire.make_control(self.run, "stop")))

    def _by_process(self, reports: dict[str, Any]) -> tuple[dict, dict, dict]:
        """Drops, message counters and the processes' figures (CPU, CPU after start-up, peak
        memory, VmRSS at ready and at the take's end, a trace by frame and its growth after the
        first tenth of the take, start-up's allocations left out), by ``role/id``: the sim's own
        and every node report's."""
        drops = {"sim": self.drops.as_dict()}
        cpu = {"sim": cpu_seconds()}
        cpu_run = {"sim": cpu["sim"] - self.cpu_ready_s}  # after start-up: the frames' own CPU
        rss = {"sim": rss_mb()}
        rss_ready, rss_end = {"sim": self.rss_ready_mb}, {"sim": self.rss_end_mb}
        traces = {"sim": self.rss_trace.points()}
        counters = {"sim/0": dict(self.counts)}
        for k, r in sorted(reports.items()):
            drops[k] = {c[5:]: v for c, v in r["counters"].items() if c.startswith("drop:")}
            cpu[k] = r["cpu_s"]
            cpu_run[k] = max(0.0, r["cpu_s"] - r.get("cpu_ready_s", 0.0))
            rss[k] = r.get("rss_mb", 0.0)
            for into, field in ((rss_ready, "rss_ready_mb"), (rss_end, "rss_end_mb")):
                v = r.get(field)
                if isinstance(v, (int, float)) and np.isfinite(v) and v > 0:
                    into[k] = float(v)
            trace = _trace(r.get("rss_trace"))
            if trace:
                traces[k] = trace
            counters[k] = {c: v for c, v in r["counters"].items() if not c.startswith("drop:")}
        warmup = max(profiling.RSS_WARMUP_FRAMES, self.params.frames // 10)
        growth = {k: g for k, tr in traces.items()
                  if (g := profiling.rss_growth(tr, warmup)) is not None}
        return drops, counters, {"cpu_s": cpu, "cpu_run_s": cpu_run, "rss_mb": rss,
                                 "rss_ready_mb": rss_ready, "rss_end_mb": rss_end,
                                 "rss_trace_mb": traces, "rss_growth": growth, "counters": counters}

    def result(self, reports: dict[str, Any], wall_s: float) -> dict[str, Any]:
        with self.lock:  # every frame tallied; a tree that comes after this is not counted
            # Frames from where the play stopped on were never sent: counted at once, so a
            # stop keeps its results whatever the take's length.
            end = self.play_end if self.play_end is not None else self.params.frames
            self._tally_until(end - 1)
            self.tally.add_unsent(self.params.frames - self.tally.next)
            for f in (self.frames_file, self.trees_file):
                if f is not None:
                    f.close()
            self.frames_file = self.trees_file = None
        tally = self.tally
        out = summarise_run(self.params, self.n, self.scores, rig=self.rig)
        cams = [profiling.Report(r["stages"], r["frames"], r["table"]) for k, r in
                sorted(reports.items()) if k.startswith("camnode/")]
        coord = reports.get("coordinator/0")
        coord_rep = profiling.Report(coord["stages"], coord["frames"], coord["table"]) if coord else None
        # Stage figures: over the window of full detail (the last `history` frames).
        frames, w = self._window()
        samples = profiling.stage_samples(frames, w["pub"], cams, coord_rep)
        take = {**tally.take, "skipped_by_reason": dict(self.skipped),
                "sent_alone_with_longer_budget": self.lone_frames,
                "partial_by_cause": dict(tally.partial_by_cause),
                "late_by_cause": dict(tally.late_by_cause)}
        sim_e2e = (w["tree_rx"] - w["pub"])[(w["tree_rx"] > 0) & (w["pub"] > 0)]
        latency = profiling.summarise(samples)
        latency["sim_round_trip"] = profiling.percentiles_us(sim_e2e)
        latency["growth"] = profiling.growth(w["pub"], w["tree_rx"])
        latency["box"] = profiling.split_and_project(frames, w["pub"], cams, coord_rep)
        latency["window"] = {"first": int(frames[0]) if frames.size else 0,
                             "last": int(frames[-1]) if frames.size else -1,
                             "frames": int(frames.size), "history": self.ring.capacity,
                             "whole_take": int(frames.size) == self.params.frames}
        latency["windows"] = tally.windows()
        span = (tally.last_pub - tally.first_pub) / 1e9 if tally.sent > 1 else 0.0
        drops, counters, processes = self._by_process(reports)
        published = tally.sent
        out["latency"] = {
            **latency, "frames": dict(tally.frames), "take": take, "pace": self.pace, "rate_hz": self.rate,
            "budget_ms": round(self.budget_ns / 1e6, 3),
            "sustained_rate_hz": round((published - 1) / span, 2) if span > 0 else None,
            "startup_s": round(self.startup_s, 3), "wall_s": round(wall_s, 3),
            "clock": wire.get_clock(),
        }
        out["deliveries"] = profiling.deliveries(counters, published)
        out["drops"] = {
            "total": int(sum(sum(d.values()) for d in drops.values())),
            "by_process": {k: d for k, d in drops.items() if d},
            "trees_with_missing_cameras": self.trees_with_missing,
            "trees_with_partial_rows": self.trees_with_partial_rows,
            "missing_cameras": sorted(self.missing_cameras),
            "row_disagreements": self.disagreements,
            "reports_received": len(reports),
        }
        out["rebuild"] = dict(self.rebuild)
        out["faults"] = {"cameras_missing": self.gaps.as_list(), "events": self.events,
                         "coordinator_lost": self.coordinator_lost,
                         "frames_without_coordinator": self.skipped["no_coordinator"]}
        out["processes"] = processes
        # Per frame of the window (latency.window): frame ids from its "first".
        out["raw"] = {"samples_ns": {k: v.tolist() for k, v in samples.items()},
                      "first_frame": int(frames[0]) if frames.size else 0,
                      "frame_pub_ns": w["pub"].tolist(), "tree_rx_ns": w["tree_rx"].tolist(),
                      "due_ns": w["due"].tolist(), "partial": w["partial"].tolist()}
        return out


def build_parser() -> argparse.ArgumentParser:
    """``--spec FILE`` (the run: world, pace, budget, outputs), router and credentials."""
    return node_parser("sim", __doc__)


def _build(inputs: NodeInputs, _args: argparse.Namespace) -> Sim:
    spec, rig = inputs.spec, inputs.rig
    # The rig file decides N; a take's file must be the launcher's (same M, long enough).
    params = dataclasses.replace(spec.params, cameras=rig.n_cameras, rig=None)
    if params.markers_from is not None:
        check_take(params)
    check_sim_params(params)
    return Sim(params, rig, spec.run, spec.rate, spec.pace, spec.budget_ms,
               spec.expected(rig.n_cameras), spec.startup_timeout_s, spec.tree_timeout_s, False,
               spec.floor, spec.history, outputs=spec.outputs)


def main(argv: list[str] | None = None) -> int:
    return node_main(build_parser(), argv, _build)


if __name__ == "__main__":
    sys.exit(main())
