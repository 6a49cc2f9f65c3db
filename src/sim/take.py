"""What a take gives out (SPEC §10): its tally frame by frame, the result JSON, the cameras' gaps
and the live scene.

:class:`TakeReport` is the part of :class:`sim.node.Sim` that tallies every frame as it leaves the
ring of full detail and assembles the result from the tally, the scores and every node's report
(latency, deliveries, drops, faults, processes); :class:`CameraGaps` keeps which frames each camera
was missing from; :func:`scene_message` is a view's scene of the latest scored frame.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from camsel import profiling, wire
from camsel.drops import COUNTER_PREFIX, report_drops
from camsel.errors import InputError
from camsel.runtime import cpu_seconds, rss_mb
from sim.simulate import summarise_run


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


def open_out(path: str | None, option: str) -> Any:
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


class TakeReport:
    """The sim's tally, output files and result (a mixin of :class:`sim.node.Sim`, whose state it
    reads: the ring of stamps, the tally, the scores, the counters and the node reports)."""

    def open_outputs(self, frames_out: str | None, trees_out: str | None) -> None:
        """Per-frame evaluations and trees stream to JSONL files (one line a frame), not to RAM;
        InputError if one cannot be written. A second sim of a running take opens them only after
        it was let in (:meth:`refuse_if_running`): it must not truncate the first one's files."""
        self.frames_file = open_out(frames_out, "frames")
        self.trees_file = open_out(trees_out, "trees")
        self.save_trees = trees_out is not None

    def close(self) -> None:
        """The session, then the frames and trees files if a take that ended in an error left
        them open (the process exits without the interpreter's finalisation), the lines still
        waiting for their points written first."""
        super().close()  # no handler writes to them after this
        for t in list(self.lines_awaiting):  # written, without the points that did not come
            self._line_done(t, None)
        for f in (self.frames_file, self.trees_file):
            if f is not None:
                f.close()

    def _write_line(self, line: dict[str, Any]) -> None:
        """One frame's line of frames.jsonl (none without the file)."""
        if self.frames_file is not None:
            self.frames_file.write(json.dumps(line) + "\n")

    def _scored(self, t: int, evaluation: dict[str, Any], outcome: dict[str, Any]) -> None:
        self.scores.add(evaluation)
        self._frame_line(t, {"frame": t, **outcome, **evaluation})

    def _tally_until(self, last: int) -> None:
        """Tally every frame up to ``last`` (in order) and forget what the sim held of it: a
        tree, or points, that come after this are not awaited any more."""
        for f in range(self.tally.next, min(last, self.params.frames - 1) + 1):
            if self.ring.has(f):
                self.observed.pop(f, None)
                self.in_flight.discard(f)
                rx = int(self.tree_rx[f])
                self._forget_points(f)
                self.tally.add(f, int(self.pub[f]), int(self.due[f]), rx, int(self.partial[f]),
                               int(self.points_rx[f]))
                if rx == 0 and not self.floor:
                    self._write_line({"frame": f, "outcome": "no_tree"})
            else:  # never sent (its line was written when it was skipped)
                self.tally.add(f, 0, 0, 0, False)

    def _window(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The frames of full detail (the last ``history`` of the frames played: a take stopped
        early ends where it stopped) and their due, pub, tree_rx, partial and points_rx (0 for a
        frame not sent)."""
        F = self.play_end if self.play_end is not None else self.params.frames
        frames = np.arange(max(0, F - self.ring.capacity), F, dtype=np.int64)
        i = frames % self.ring.capacity
        held = self.ring.frames[i] == frames
        cols = {}
        for k, name in enumerate(("due", "pub", "tree_rx", "partial", "points_rx")):
            cols[name] = np.where(held, self.ring.table[i, k], 0)
        cols["partial"] = cols["partial"].astype(bool)
        return frames, cols

    def collect_reports(self) -> dict[str, Any]:
        """Every node's report (queryables ``stats/<role>/<id>``), keyed by ``role/id``: asked
        again, for at most 10 s, until every ready camera and the coordinator (if up) have
        answered, so a reply missing from one get is not a report lost."""
        # Camera j, or −1 for the coordinator; the sim's own reply (its queryable answers this get
        # too) covers nothing and is left out.
        def covers(msg: dict[str, Any]) -> list[int]:
            role = msg.get("role")
            return [int(msg["ident"])] if role == "camnode" else [-1] if role == "coordinator" else []

        return {f"{msg['role']}/{msg['ident']}": msg for msg in self.query_covering(
            "stats", wire.stats_wildcard(self.run), 10.0, covers,
            lambda: self.ready_cams | ({-1} if self.coordinator_up else set()), n_cameras=self.n)}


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
            drops[k] = report_drops(r["counters"])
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
            counters[k] = {c: v for c, v in r["counters"].items()
                           if not c.startswith(COUNTER_PREFIX)}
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
        if "points" in take:  # --reconstruct: frame sent → its 3D points in at the sim
            got = (w["points_rx"] > 0) & (w["pub"] > 0)
            latency["points_round_trip"] = profiling.percentiles_us((w["points_rx"] - w["pub"])[got])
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
            "clock": self.clock.name,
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
                         "frames_without_coordinator": self.skipped["no_coordinator"],
                         "trees_stopped": self.trees_stopped,
                         "frames_after_trees_stopped": self.skipped["no_trees"]}
        out["processes"] = processes
        # Per frame of the window (latency.window): frame ids from its "first".
        out["raw"] = {"samples_ns": {k: v.tolist() for k, v in samples.items()},
                      "first_frame": int(frames[0]) if frames.size else 0,
                      "frame_pub_ns": w["pub"].tolist(), "tree_rx_ns": w["tree_rx"].tolist(),
                      "due_ns": w["due"].tolist(), "partial": w["partial"].tolist()}
        if "points" in take:  # --reconstruct: when each frame's 3D points came (0: never)
            out["raw"]["points_rx_ns"] = w["points_rx"].tolist()
        return out
