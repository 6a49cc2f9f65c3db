"""`sim`: plays the world over Zenoh and scores the trees it gets back (SPEC §10).

It waits until the coordinator and the expected camera nodes are ready (liveliness tokens), asks
every camnode process which cameras it hosts (``host/<h>``; dynamic cost only), then per frame t
sends each process one ``input/<h>`` message (the predictions and its cameras' blobs, in shuffled
order) and the coordinator one small ``frame`` message, keeps the ground truth, and scores each
tree that comes back on ``tree`` (SPEC §9).

Pacing: ``realtime`` — frame t is due at t0 + t/rate, by the clock, whatever the trees do; frames
overlap (t+1 goes out before tree t is in). Every frame carries its latency budget
(``--budget-ms``): a tree within it is *kept* if whole, *partial* if it lists missing cameras, and
*late* past it. Work is skipped, never queued: a frame is not sent (``skipped``, by reason) while
as many frames as fit in the budget still wait for their trees (``in_flight``), or when the sim
itself is more than a period behind (``behind``); frames an operator's stop cut off are
``stopped``. ``lockstep`` — frame t+1 goes out as soon as the tree of t is in (for runs larger
than the machine plays in real time; the sustained rate is reported). At the end it collects every
node's report (stamps, counters, CPU), tells all nodes to stop and writes the scores, latency,
deliveries and drops as one JSON file.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from camsel import profiling, wire
from camsel.config import COSTS, DEFAULT_RATE_HZ, FIRST_LEVELS, RAYS
from camsel.errors import InputError
from camsel.rigio import load_rig
from camsel.runtime import Node, add_node_arguments, check_node_arguments, cpu_seconds, parse_ids, rss_mb
from sim.evaluate import evaluate_tree
from sim.simulate import RunParams, frame_source, summarise_run

PACES = wire.PACES
SKIP_REASONS = ("in_flight", "behind", "stopped")


class Sim(Node):
    """The I/O shell around the world (frame source) and the evaluation."""

    role = "sim"

    def __init__(self, params: RunParams, rig_path: str, run: str, rate: float, pace: str,
                 budget_ms: float, expect: list[int], startup_timeout_s: float,
                 tree_timeout_s: float, save_trees: bool, floor: bool = False) -> None:
        super().__init__("sim", run)
        self.floor = floor
        self.params, self.rate, self.pace = params, rate, pace
        self.rig = load_rig(rig_path)
        self.n = self.rig.n_cameras
        self.expect = expect
        self.budget_ns = int(budget_ms * 1e6)
        self.startup_timeout_s, self.tree_timeout_s = startup_timeout_s, tree_timeout_s
        self.save_trees = save_trees
        F = params.frames
        self.due = np.zeros(F, np.int64)
        self.pub = np.zeros(F, np.int64)
        self.tree_rx = np.zeros(F, np.int64)
        self.partial = np.zeros(F, bool)
        self.skipped: dict[str, int] = dict.fromkeys(SKIP_REASONS, 0)
        self.in_flight: set[int] = set()
        self.observed: dict[int, np.ndarray] = {}
        self.evaluations: dict[int, dict] = {}
        self.trees: dict[int, dict] = {}
        self.missing: dict[int, list[int]] = {}
        self.hosts: list[np.ndarray] = []
        self.disagreements = 0
        self.startup_s = 0.0
        self._want_tree = False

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
        observed = self.observed.pop(t)
        if not self.floor:
            self.evaluations[t] = evaluate_tree(tree, observed, self.params.rays)
        if msg["missing"]:
            self.missing[t] = msg["missing"]
            self.partial[t] = True
        self.disagreements += msg["disagreements"]
        if self.save_trees:
            self.trees[t] = tree
        if self._want_tree:  # only a wait for a tree needs the player woken (lockstep, the end)
            self._cond.notify_all()

    def _wait(self, until_ns: int, want: int | None = None) -> None:
        """Sleep (trees keep arriving) until the clock reaches ``until_ns`` or, with ``want``, the
        tree of that frame is in. Call under the lock."""
        self._want_tree = want is not None
        try:
            while not self.stop.is_set():
                if want is not None and self.tree_rx[want]:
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
        self.token("alive", wire.alive_key(run, "sim", 0))
        presence = self.presence("ready", wire.ready_wildcard(run))
        t0 = time.monotonic()
        want = [wire.ready_key(run, "coordinator", 0)]
        want += [wire.ready_key(run, "camnode", j) for j in self.expect]
        missing = presence.wait_for(want, self.startup_timeout_s, self.stop)
        self.startup_s = time.monotonic() - t0
        if wire.ready_key(run, "coordinator", 0) in missing:
            raise InputError(f"no coordinator ready after {self.startup_timeout_s:.0f} s")
        if missing:
            self.log.warning("starting without %d expected camera(s)", len(missing))
        if self.params.cost != "static":
            for msg in self.query("host", wire.kind_wildcard(run, "host"), self.startup_timeout_s,
                                  n_cameras=self.n):
                self.hosts.append(np.array(msg["cams"], dtype=np.int64))
            self.hosts.sort(key=lambda c: int(c[0]))
        self.input_pubs = [self.publisher("input", wire.input_key(run, int(c[0]))) for c in self.hosts]
        self.frame_pub = self.publisher("frame", wire.frame_key(run))
        self.cpu_ready_s = cpu_seconds()
        self.log.info("ready: %d camnode processes host %d cameras", len(self.hosts),
                      sum(c.size for c in self.hosts))

    def _on_control(self, key: str, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "control", self.drops, run=self.run)
        if msg is not None and msg["cmd"] == "stop":
            self.request_stop()

    def _send(self, t: int, frame: Any, due: int) -> None:
        """Frame t's inputs (one per camnode process) and its frame message (coordinator)."""
        images, pred = frame.images, frame.predictions
        self.due[t] = due
        self.observed[t] = images.observed
        self.in_flight.add(t)
        stamps = {"frame_pub": wire.now_ns()}
        self.pub[t] = stamps["frame_pub"]
        for cams, pub in zip(self.hosts, self.input_pubs, strict=True):
            starts, ends = images.offsets[cams], images.offsets[cams + 1]
            xy = np.concatenate([images.centroids[a:b] for a, b in zip(starts, ends, strict=True)])
            offsets = np.concatenate([[0], np.cumsum(ends - starts)])
            pub.put(wire.encode(wire.make_input(self.run, t, cams, pred, offsets, xy, due,
                                                self.budget_ns, self.pace, stamps)))
        self.frame_pub.put(wire.encode(wire.make_frame(self.run, t, pred.shape[0], due,
                                                       self.budget_ns, self.pace, stamps)))

    def play(self) -> None:
        period = int(1e9 / self.rate)
        max_in_flight = max(1, self.budget_ns // period)
        horizon = max(10 * self.budget_ns, 1_000_000_000)
        source = frame_source(self.params, self.rig)
        first = next(source)  # rendered before the clock starts: the first render is the slowest
        t0 = wire.now_ns() + 2 * period
        for t in range(self.params.frames):
            if self.stop.is_set():  # an operator's stop: the frames not played are counted
                self.skipped["stopped"] += self.params.frames - t
                break
            # The world moves on every frame, played or skipped: same seed, same world.
            # Bus floor: frame 0's images and predictions again and again, no rendering.
            frame = first if t == 0 or self.floor else next(source)
            with self.lock:
                if self.pace == "realtime":
                    due = t0 + t * period
                    self._wait(due)
                    now = wire.now_ns()
                    # A frame is in flight until its tree is in, late or not: counting only those
                    # within their budget would let a backlog build behind a slow coordinator.
                    # Past the horizon a tree is given up on (a coordinator that died).
                    self.in_flight = {f for f in self.in_flight if self.due[f] + horizon > now}
                    if now > due + period:  # the sim itself fell behind: latest frame wins
                        self.skipped["behind"] += 1
                        continue
                    if len(self.in_flight) >= max_in_flight:
                        self.skipped["in_flight"] += 1
                        continue
                else:
                    if t > 0:
                        self._wait(wire.now_ns() + int(self.tree_timeout_s * 1e9), want=t - 1)
                    due = wire.now_ns()
                self._send(t, frame, due)
        # The last trees: wait for every frame still in flight, bounded by its budget.
        with self.lock:
            if self.in_flight:
                last = max(self.in_flight)
                limit = self.due[last] + self.budget_ns + 2 * period
                if self.pace == "lockstep":
                    limit = wire.now_ns() + int(self.tree_timeout_s * 1e9)
                self._wait(int(limit), want=last)
                self._wait(wire.now_ns() + 2 * period)  # stragglers of earlier frames

    def collect_reports(self) -> dict[str, Any]:
        """Every node's report (queryables ``stats/<role>/<id>``), keyed by ``role/id``."""
        reports: dict[str, Any] = {}
        for msg in self.query("stats", wire.stats_wildcard(self.run), 10.0, n_cameras=self.n):
            if "role" in msg:
                reports[f"{msg['role']}/{msg['ident']}"] = msg
        return reports

    def stop_everyone(self) -> None:
        self.put("control", wire.control_key(self.run),
                 wire.encode(wire.make_control(self.run, "stop")))

    def result(self, reports: dict[str, Any], wall_s: float) -> dict[str, Any]:
        F = self.params.frames
        scored = sorted(self.evaluations)
        out = summarise_run(self.params, self.n, [self.evaluations[t] for t in scored], scored)
        cams = [profiling.Report(r["stages"], r["frames"], r["table"]) for k, r in
                sorted(reports.items()) if k.startswith("camnode/")]
        coord = reports.get("coordinator/0")
        coord_rep = profiling.Report(coord["stages"], coord["frames"], coord["table"]) if coord else None
        frames = np.arange(F, dtype=np.int64)
        samples = profiling.stage_samples(frames, self.pub, cams, coord_rep)
        period_ns = int(1e9 / self.rate)
        outcome = profiling.frame_outcomes(self.due, self.tree_rx, period_ns)
        take = profiling.take_outcomes(self.pub, self.due, self.tree_rx, self.partial,
                                       self.budget_ns)
        take["skipped_by_reason"] = dict(self.skipped)
        sim_e2e = (self.tree_rx - self.pub)[(self.tree_rx > 0) & (self.pub > 0)]
        latency = profiling.summarise(samples)
        latency["sim_round_trip"] = profiling.percentiles_us(sim_e2e)
        latency["growth"] = profiling.growth(self.pub, self.tree_rx)
        latency["box"] = profiling.split_and_project(frames, self.pub, cams, coord_rep)
        span = (self.pub[self.pub > 0].max() - self.pub[self.pub > 0].min()) / 1e9 \
            if (self.pub > 0).sum() > 1 else 0.0
        drops = {"sim": self.drops.as_dict()}
        cpu = {"sim": cpu_seconds()}
        cpu_run = {"sim": cpu["sim"] - self.cpu_ready_s}  # after start-up: the frames' own CPU
        rss = {"sim": rss_mb()}
        counters = {"sim/0": dict(self.counts)}
        for k, r in sorted(reports.items()):
            drops[k] = {c[5:]: v for c, v in r["counters"].items() if c.startswith("drop:")}
            cpu[k] = r["cpu_s"]
            cpu_run[k] = max(0.0, r["cpu_s"] - r.get("cpu_ready_s", 0.0))
            rss[k] = r.get("rss_mb", 0.0)
            counters[k] = {c: v for c, v in r["counters"].items() if not c.startswith("drop:")}
        published = int((self.pub > 0).sum())
        out["latency"] = {
            **latency, "frames": outcome, "take": take, "pace": self.pace, "rate_hz": self.rate,
            "budget_ms": round(self.budget_ns / 1e6, 3),
            "sustained_rate_hz": round((published - 1) / span, 2) if span > 0 else None,
            "startup_s": round(self.startup_s, 3), "wall_s": round(wall_s, 3),
            "clock": wire.get_clock(),
        }
        out["deliveries"] = profiling.deliveries(counters, published)
        out["drops"] = {
            "total": int(sum(sum(d.values()) for d in drops.values())),
            "by_process": {k: d for k, d in drops.items() if d},
            "trees_with_missing_cameras": len(self.missing),
            "missing_cameras": sorted({j for m in self.missing.values() for j in m}),
            "row_disagreements": self.disagreements,
            "reports_received": len(reports),
        }
        out["processes"] = {"cpu_s": cpu, "cpu_run_s": cpu_run, "rss_mb": rss, "counters": counters}
        out["raw"] = {"samples_ns": {k: v.tolist() for k, v in samples.items()},
                      "frame_pub_ns": self.pub.tolist(), "tree_rx_ns": self.tree_rx.tolist(),
                      "due_ns": self.due.tolist(), "partial": self.partial.tolist()}
        if self.save_trees:
            out["trees"] = [self.trees.get(t) for t in range(F)]
        return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rig", required=True, help="rig file (SPEC §3 JSON)")
    add_node_arguments(p)
    p.add_argument("--markers", type=int, required=True, help="number of markers M")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="frame rate in Hz (default 120)")
    p.add_argument("--frames", type=int, required=True, help="number of frames F")
    p.add_argument("--seed", type=int, default=0, help="seed of the world (default 0)")
    p.add_argument("--pace", choices=PACES, default="realtime",
                   help="realtime: frames at t0 + t/rate; lockstep: next frame when the tree is in")
    p.add_argument("--budget-ms", type=float, default=None,
                   help="latency budget of a frame's tree after its due time (default 3 frame "
                        "periods in real time; the tree timeout in lockstep)")
    p.add_argument("--rays", type=int, choices=RAYS, default=2, help="rays required (SPEC §9)")
    p.add_argument("--cost", choices=COSTS, default="quantity",
                   help="cost function (static: no inputs are sent; recorded in the results)")
    p.add_argument("--first-level", choices=FIRST_LEVELS, default="greedy",
                   help="recorded in the results")
    p.add_argument("--cap", type=int, default=None, help="neighbour cap, recorded in the results")
    p.add_argument("--sigma", type=float, default=0.05, help="prediction error σ, m")
    p.add_argument("--dropout", type=float, default=0.0, help="blob dropout probability")
    p.add_argument("--spurious", type=float, default=0.0, help="mean spurious blobs per camera")
    p.add_argument("--occluders", type=int, default=0, help="opaque spheres in the volume")
    p.add_argument("--pixel-noise", type=float, default=0.3, help="centroid noise, px")
    p.add_argument("--expect", default=None,
                   help="camera ids to wait for at start-up (default: every camera of the rig)")
    p.add_argument("--tree-timeout", type=float, default=5.0,
                   help="seconds to wait for a tree in lockstep, and for the last one (default 5)")
    p.add_argument("--out", default=None, help="write the result JSON here (default: stdout)")
    p.add_argument("--save-trees", action="store_true", help="include every tree in the result")
    p.add_argument("--floor", action="store_true",
                   help="bus floor: replay frame 0 without rendering, do not score (bench)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        endpoints = check_node_arguments(args)
        rig = load_rig(args.rig)
        if args.markers < 1 or args.frames < 1:
            raise InputError("--markers and --frames must be >= 1")
        if not (0 < args.rate < 1e6):
            raise InputError(f"--rate must be a number of Hz > 0, got {args.rate}")
        if not (0 < args.tree_timeout < 1e6):
            raise InputError(f"--tree-timeout must be a number of seconds > 0, got {args.tree_timeout}")
        budget = args.budget_ms
        if budget is None:
            budget = 3e3 / args.rate if args.pace == "realtime" else args.tree_timeout * 1e3
        if not (0 < budget < 1e9):
            raise InputError(f"--budget-ms must be a number of ms > 0, got {budget}")
        expect = parse_ids(args.expect, rig.n_cameras) if args.expect else list(range(rig.n_cameras))
        params = RunParams(cameras=rig.n_cameras, markers=args.markers, cost=args.cost,
                           first_level=args.first_level, rays=args.rays, frames=args.frames,
                           sigma=args.sigma, seed=args.seed, rig=None, cap=args.cap,
                           dropout=args.dropout, spurious=args.spurious, occluders=args.occluders,
                           pixel_noise=args.pixel_noise)
        node = Sim(params, args.rig, args.run, args.rate, args.pace, budget, expect,
                   args.startup_timeout, args.tree_timeout, args.save_trees, args.floor)
        t_start = time.monotonic()
        node.start(endpoints)
    except InputError as exc:
        print(f"sim: error: {exc}", file=sys.stderr)
        return 2
    try:
        try:
            node.setup()
        except InputError as exc:
            print(f"sim: error: {exc}", file=sys.stderr)
            node.stop_everyone()
            return 3
        t_play = time.monotonic()
        node.play()
        wall = time.monotonic() - t_play
        reports = node.collect_reports()
        node.stop_everyone()
        result = node.result(reports, wall)
    finally:
        node.close()
    result["latency"]["process_s"] = round(time.monotonic() - t_start, 3)
    text = json.dumps(result)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    take = result["latency"]["take"]
    node.log.info("done: %d/%d trees, e2e p50 %s µs, take %s", len(node.evaluations), args.frames,
                  result["latency"]["end_to_end"].get("p50_us"), take)
    return 0


if __name__ == "__main__":
    sys.exit(main())
