"""`sim`: plays the world over Zenoh and scores the trees it gets back (SPEC §10).

It waits until the coordinator and the expected camera nodes are ready (liveliness tokens), then per
frame t publishes every camera's blobs (``blobs/<j>``, shuffled order) and the predictions
(``frame``), keeps the ground truth, and scores each tree that comes back on ``tree`` (SPEC §9).

Pacing: ``realtime`` — frame t is due at t0 + t/rate (no drift; a frame whose tree arrives after the
next frame is due is *late*, one with no tree is *dropped*); ``lockstep`` — frame t+1 goes out as
soon as the tree of t is in (for runs larger than the machine can play in real time; the sustained
rate is reported). At the end it collects every node's report (stamps, counters, CPU), tells all
nodes to stop and writes the scores, latency and drops as one JSON file.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from camsel import profiling, wire
from camsel.config import COSTS, DEFAULT_RATE_HZ, FIRST_LEVELS, RAYS
from camsel.errors import InputError
from camsel.rigio import load_rig
from camsel.runtime import (
    Inbox,
    Presence,
    cpu_seconds,
    open_client,
    parse_ids,
    publisher,
    rss_mb,
    setup_logging,
    stop_on_signals,
)
from camsel.zconf import check_endpoint
from sim.evaluate import evaluate_tree
from sim.simulate import RunParams, frame_source, summarise_run

PACES = ("realtime", "lockstep")


class SimProcess:
    """The I/O shell around the world (frame source) and the evaluation."""

    def __init__(self, params: RunParams, rig_path: str, run: str, rate: float, pace: str,
                 expect: list[int], startup_timeout_s: float, tree_timeout_s: float,
                 save_trees: bool, floor: bool = False) -> None:
        self.floor = floor
        self.params, self.run, self.rate, self.pace = params, run, rate, pace
        self.rig = load_rig(rig_path)
        self.n = self.rig.n_cameras
        self.expect = expect
        self.startup_timeout_s, self.tree_timeout_s = startup_timeout_s, tree_timeout_s
        self.save_trees = save_trees
        self.inbox = Inbox()
        self.stop = threading.Event()
        self.drops = wire.DropCounter("sim")
        self.log = setup_logging("sim")
        F = params.frames
        self.due = np.zeros(F, np.int64)
        self.pub = np.zeros(F, np.int64)
        self.tree_rx = np.zeros(F, np.int64)
        self.observed: dict[int, np.ndarray] = {}
        self.evaluations: dict[int, dict] = {}
        self.trees: dict[int, dict] = {}
        self.missing: dict[int, list[int]] = {}
        self.disagreements = 0
        self.startup_s = 0.0
        self.cpu_ready_s = 0.0

    def _on_tree(self, payload: bytes, rx: int) -> bool:
        """Score a tree; True if it was the tree of a frame still awaited."""
        msg = wire.decode_or_drop(payload, "tree", self.drops, run=self.run, n_cameras=self.n)
        if msg is None:
            return False
        t = msg["frame"]
        if not 0 <= t < self.params.frames or self.tree_rx[t] or t not in self.observed:
            self.drops.drop("tree/unexpected", f"frame {t}")
            return False
        self.tree_rx[t] = rx
        tree = msg["tree"]
        observed = self.observed.pop(t)
        if not self.floor:
            self.evaluations[t] = evaluate_tree(tree, observed, self.params.rays)
        if msg["missing"]:
            self.missing[t] = msg["missing"]
        self.disagreements += msg["disagreements"]
        if self.save_trees:
            self.trees[t] = tree
        return True

    def _drain(self, until_ns: int | None, want: int | None = None) -> None:
        """Handle events until the clock reaches ``until_ns`` or the tree of ``want`` is in."""
        while not self.stop.is_set():
            if want is not None and self.tree_rx[want]:
                return
            now = wire.now_ns()
            if until_ns is not None and now >= until_ns:
                return
            ev = self.inbox.get(None if until_ns is None else (until_ns - now) / 1e9)
            if ev is not None and ev[0] == "tree":
                self._on_tree(ev[2], ev[3])

    def _wait_ready(self, session: zenoh.Session) -> Presence:
        presence = Presence(session, wire.ready_wildcard(self.run))
        t0 = time.monotonic()
        want = [wire.ready_key(self.run, "coordinator", 0)]
        want += [wire.ready_key(self.run, "camnode", j) for j in self.expect]
        missing = presence.wait_for(want, self.startup_timeout_s, self.stop)
        self.startup_s = time.monotonic() - t0
        self.cpu_ready_s = cpu_seconds()
        if wire.ready_key(self.run, "coordinator", 0) in missing:
            raise InputError(f"no coordinator ready after {self.startup_timeout_s:.0f} s")
        if missing:
            self.log.warning("starting without %d expected camera(s)", len(missing))
        return presence

    def play(self, session: zenoh.Session) -> None:
        period_ns = int(1e9 / self.rate)
        frame_key = wire.frame_key(self.run)
        pubs = [publisher(session, wire.blobs_key(self.run, j)) for j in range(self.n)]
        frame_pub = publisher(session, frame_key)
        source = frame_source(self.params, self.rig)
        t0 = wire.now_ns() + 20_000_000  # first frame 20 ms out: room to render it
        first = None
        render_ns: deque[int] = deque(maxlen=32)
        for t in range(self.params.frames):
            if self.stop.is_set():
                break
            if self.pace == "realtime":
                self.due[t] = t0 + t * period_ns
                if t > 0 and render_ns:
                    # Render in the gap after the previous frame's tree, not while the camera
                    # nodes work on it (they share these cores), but early enough to be ready
                    # at the due time: 1.5 × the slowest recent render + 0.5 ms ahead.
                    lead = min(period_ns, int(1.5 * max(render_ns)) + 500_000)
                    self._drain(int(self.due[t]) - lead, want=t - 1)
            r0 = wire.now_ns()
            # Bus floor: frame 0's images and predictions again and again, no rendering.
            frame = next(source) if first is None or not self.floor else first
            first = first or frame
            render_ns.append(wire.now_ns() - r0)
            images = frame.images
            self.observed[t] = images.observed
            if self.pace == "realtime":
                self._drain(int(self.due[t]))
            else:
                if t > 0:
                    self._drain(wire.now_ns() + int(self.tree_timeout_s * 1e9), want=t - 1)
                self.due[t] = wire.now_ns()
            for j in range(self.n):
                pubs[j].put(wire.encode(wire.make_blobs(self.run, t, j, images.blobs(j))))
            msg = wire.make_frame(self.run, t, frame.predictions, int(self.due[t]), self.pace)
            self.pub[t] = wire.stamp(msg, "frame_pub")
            frame_pub.put(wire.encode(msg))
        # Last trees: wait for them, bounded.
        last = self.params.frames - 1
        self._drain(wire.now_ns() + int(self.tree_timeout_s * 1e9), want=last)
        self._drain(wire.now_ns() + 3 * period_ns)  # stragglers of earlier frames
        for p in pubs:
            p.undeclare()
        frame_pub.undeclare()

    def collect_reports(self, session: zenoh.Session) -> dict[str, Any]:
        """Every node's report (queryables ``stats/<role>/<id>``), keyed by ``role/id``."""
        reports: dict[str, Any] = {}
        for reply in session.get(wire.stats_wildcard(self.run), timeout=10.0):
            if reply.ok is None:
                continue
            msg = wire.decode_or_drop(reply.ok.payload.to_bytes(), "stats", self.drops, run=self.run,
                                      n_cameras=self.n)
            if msg is None or "role" not in msg:
                continue
            reports[f"{msg['role']}/{msg['ident']}"] = msg
        return reports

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
        sim_e2e = (self.tree_rx - self.pub)[(self.tree_rx > 0) & (self.pub > 0)]
        latency = profiling.summarise(samples)
        latency["sim_round_trip"] = profiling.percentiles_us(sim_e2e)
        span = (self.pub[self.pub > 0].max() - self.pub[self.pub > 0].min()) / 1e9 \
            if (self.pub > 0).sum() > 1 else 0.0
        drops = {"sim": self.drops.as_dict()}
        cpu = {"sim": cpu_seconds()}
        cpu_run = {"sim": cpu["sim"] - self.cpu_ready_s}  # after start-up: the frames' own CPU
        rss = {"sim": rss_mb()}
        for k, r in sorted(reports.items()):
            drops[k] = {c[5:]: v for c, v in r["counters"].items() if c.startswith("drop:")}
            cpu[k] = r["cpu_s"]
            cpu_run[k] = max(0.0, r["cpu_s"] - r.get("cpu_ready_s", 0.0))
            rss[k] = r.get("rss_mb", 0.0)
        out["latency"] = {
            **latency, "frames": outcome, "pace": self.pace, "rate_hz": self.rate,
            "sustained_rate_hz": round((F - 1) / span, 2) if span > 0 else None,
            "startup_s": round(self.startup_s, 3), "wall_s": round(wall_s, 3),
            "clock": wire.get_clock(),
        }
        out["drops"] = {
            "total": int(sum(sum(d.values()) for d in drops.values())),
            "by_process": {k: d for k, d in drops.items() if d},
            "trees_with_missing_cameras": len(self.missing),
            "missing_cameras": sorted({j for m in self.missing.values() for j in m}),
            "row_disagreements": self.disagreements,
            "reports_received": len(reports),
        }
        out["processes"] = {"cpu_s": cpu, "cpu_run_s": cpu_run, "rss_mb": rss,
                            "counters": {k: {c: v for c, v in r["counters"].items()
                                             if not c.startswith("drop:")}
                                         for k, r in sorted(reports.items())}}
        out["raw"] = {"samples_ns": {k: v.tolist() for k, v in samples.items()},
                      "frame_pub_ns": self.pub.tolist(), "tree_rx_ns": self.tree_rx.tolist(),
                      "due_ns": self.due.tolist()}
        if self.save_trees:
            out["trees"] = [self.trees.get(t) for t in range(F)]
        return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rig", required=True, help="rig file (SPEC §3 JSON)")
    p.add_argument("--markers", type=int, required=True, help="number of markers M")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="frame rate in Hz (default 120)")
    p.add_argument("--frames", type=int, required=True, help="number of frames F")
    p.add_argument("--connect", required=True, action="append",
                   help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--run", default="run0", help="run id: the key prefix camsel/<run>/ (default run0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the world (default 0)")
    p.add_argument("--pace", choices=PACES, default="realtime",
                   help="realtime: frames at t0 + t/rate; lockstep: next frame when the tree is in")
    p.add_argument("--rays", type=int, choices=RAYS, default=2, help="rays required (SPEC §9)")
    p.add_argument("--cost", choices=COSTS, default="quantity", help="recorded in the results")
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
    p.add_argument("--startup-timeout", type=float, default=60.0,
                   help="seconds to wait for the nodes to be ready (default 60)")
    p.add_argument("--tree-timeout", type=float, default=5.0,
                   help="seconds to wait for a tree (lockstep, and the last frame) (default 5)")
    p.add_argument("--out", default=None, help="write the result JSON here (default: stdout)")
    p.add_argument("--save-trees", action="store_true", help="include every tree in the result")
    p.add_argument("--floor", action="store_true",
                   help="bus floor: replay frame 0 without rendering, do not score (bench)")
    p.add_argument("--clock", choices=("monotonic", "wall"), default="monotonic",
                   help="stamp clock: monotonic on one host, wall across hosts")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        endpoints = [check_endpoint(e) for e in args.connect]
        wire.check_run(args.run)
        wire.set_clock(args.clock)
        rig = load_rig(args.rig)
        if args.markers < 1 or args.frames < 1:
            raise InputError("--markers and --frames must be >= 1")
        if not args.rate > 0:
            raise InputError(f"--rate must be > 0, got {args.rate}")
        expect = parse_ids(args.expect, rig.n_cameras) if args.expect else list(range(rig.n_cameras))
        params = RunParams(cameras=rig.n_cameras, markers=args.markers, cost=args.cost,
                           first_level=args.first_level, rays=args.rays, frames=args.frames,
                           sigma=args.sigma, seed=args.seed, rig=None, cap=args.cap,
                           dropout=args.dropout, spurious=args.spurious, occluders=args.occluders,
                           pixel_noise=args.pixel_noise)
        node = SimProcess(params, args.rig, args.run, args.rate, args.pace, expect,
                          args.startup_timeout, args.tree_timeout, args.save_trees, args.floor)
    except InputError as exc:
        print(f"sim: error: {exc}", file=sys.stderr)
        return 2
    stop_on_signals(node.stop, node.inbox)
    t_start = time.monotonic()
    try:
        session = open_client(endpoints)
    except InputError as exc:
        print(f"sim: error: {exc}", file=sys.stderr)
        return 2
    with session:
        sub = session.declare_subscriber(wire.tree_key(args.run), node.inbox.handler("tree"))
        token = session.liveliness().declare_token(wire.alive_key(args.run, "sim", 0))
        try:
            presence = node._wait_ready(session)
        except InputError as exc:
            print(f"sim: error: {exc}", file=sys.stderr)
            session.put(wire.control_key(args.run), wire.encode(wire.make_control(args.run, "stop")))
            return 3
        t_play = time.monotonic()
        node.play(session)
        wall = time.monotonic() - t_play
        reports = node.collect_reports(session)
        session.put(wire.control_key(args.run), wire.encode(wire.make_control(args.run, "stop")))
        presence.undeclare()
        token.undeclare()
        sub.undeclare()
    result = node.result(reports, wall)
    result["latency"]["process_s"] = round(time.monotonic() - t_start, 3)
    text = json.dumps(result)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    e2e = result["latency"]["end_to_end"]
    node.log.info("done: %d/%d trees, e2e p50 %s µs, %s", len(node.evaluations), args.frames,
                  e2e.get("p50_us"), result["latency"]["frames"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
