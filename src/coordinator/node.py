"""`coordinator`: assembles the cost matrix per frame, builds the association tree, broadcasts it.

Per frame (SPEC §10 step 4): rows ``row/<j>`` are collected by frame id; the tree is built as soon as
every ready camera has reported, or at the per-frame deadline (default half the frame period after
the frame message arrived) from what is there, zero for the missing, which the tree message lists.
Rows of a frame already built, of a forgotten frame or of a frame far ahead are dropped and counted.
The symmetry of the rows (c(j,k) from j against c(k,j) from k) is checked and disagreements counted.
Static cost: the static rows are fetched once at start-up, one tree is built and kept, and it is
re-broadcast with each frame id.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from camsel import wire
from camsel.config import COSTS, DEFAULT_RATE_HZ, FIRST_LEVELS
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
from coordinator.assemble import assemble_cost_matrix
from coordinator.tree import association_tree

# Per-frame stages the coordinator stamps (SPEC §11), plus its own compute split in ns.
COORD_STAGES = ("frame_rx", "rows_in", "tree_built", "tree_pub")
AHEAD = 64  # a row this many frames past the newest known frame is treated as bogus


@dataclass
class FrameRows:
    rows: np.ndarray
    reported: np.ndarray
    deadline_ns: int
    awaiting: set[int] = field(default_factory=set)  # ready cameras whose row is not in yet
    stamps: dict[str, int] = field(default_factory=dict)


class CoordinatorProcess:
    """The I/O shell around assembly and the tree algorithms."""

    def __init__(self, n: int, run: str, cost: str, first_level: str, deadline_s: float,
                 startup_timeout_s: float, floor: bool = False,
                 expect: list[int] | None = None) -> None:
        self.expect = list(range(n)) if expect is None else expect
        self.n, self.run, self.cost, self.first_level = n, run, cost, first_level
        self.deadline_ns = int(deadline_s * 1e9)
        self.startup_timeout_s = startup_timeout_s
        self.inbox = Inbox()
        self.stop = threading.Event()
        self.drops = wire.DropCounter("coordinator")
        self.slots: dict[int, FrameRows] = {}
        self.built: set[int] = set()
        self.newest = -1
        self.oldest_kept = 0
        self.ready_cams: set[int] = set()
        self.cpu_ready_s = 0.0
        self.static_tree: dict | None = None
        self.static_missing: list[int] = []
        self.records: dict[int, dict[str, int]] = {}
        self.compute_ns: dict[int, tuple[int, int, int]] = {}  # frame → (assemble, tree, encode)
        self.counters = {"trees": 0, "trees_partial": 0, "rows": 0, "disagreements": 0}
        self.log = setup_logging("coordinator")
        # Bus floor: one tree of the real shape and size, sent as is for every frame.
        self.floor_tree = association_tree(np.zeros((n, n)), first_level, cost) if floor else None

    # ---- start-up -------------------------------------------------------------------------
    def _on_presence(self, key: str, alive: bool) -> None:
        try:
            j = int(wire.parse_role_id(key)[1])
        except (wire.WireError, ValueError):
            return
        (self.ready_cams.add if alive else self.ready_cams.discard)(j)
        if not alive:
            self.inbox.post("gone", str(j))

    def _reply_report(self, query: zenoh.Query) -> None:
        records = dict(self.records)
        frames = np.array(sorted(records), dtype=np.int64)
        stages = COORD_STAGES + ("assemble_ns", "tree_ns", "encode_ns")
        table = np.array([[records[f].get(s, 0) for s in COORD_STAGES]
                          + list(self.compute_ns.get(f, (0, 0, 0))) for f in frames],
                         dtype=np.int64).reshape(len(frames), len(stages))
        counters = dict(self.counters, **{f"drop:{k}": v for k, v in self.drops.as_dict().items()})
        msg = wire.make_report(self.run, "coordinator", 0, counters, cpu_seconds(), rss_mb(),
                               stages, frames, table, cpu_ready_s=self.cpu_ready_s)
        query.reply(wire.stats_key(self.run, "coordinator", 0), wire.encode(msg))

    def _static_tree(self, session: zenoh.Session) -> None:
        rows = np.zeros((self.n, self.n))
        reported = np.zeros(self.n, dtype=bool)
        for reply in session.get(wire.row_wildcard(self.run), timeout=self.startup_timeout_s):
            if reply.ok is None:
                continue
            msg = wire.decode_or_drop(reply.ok.payload.to_bytes(), "row", self.drops, run=self.run,
                                      key=str(reply.ok.key_expr), n_cameras=self.n)
            if msg is None or msg["frame"] != -1 or msg["cost"] != "static":
                continue
            rows[msg["cam"]] = msg["row"]
            reported[msg["cam"]] = True
        C, dis = assemble_cost_matrix(rows, reported)
        self.counters["disagreements"] += dis
        self.static_tree = association_tree(C, self.first_level, self.cost)
        self.static_missing = [int(j) for j in np.flatnonzero(~reported)]
        self.log.info("static tree built from %d/%d rows, %d disagreements",
                      int(reported.sum()), self.n, dis)

    def setup(self, session: zenoh.Session) -> list:
        keep = [session.declare_queryable(wire.stats_key(self.run, "coordinator", 0), self._reply_report),
                session.declare_subscriber(wire.control_key(self.run), self.inbox.handler("control")),
                session.declare_subscriber(wire.frame_key(self.run), self.inbox.handler("frame"))]
        if self.cost != "static":
            keep.append(session.declare_subscriber(wire.row_wildcard(self.run), self.inbox.handler("row")))
        presence = Presence(session, wire.ready_wildcard(self.run, "camnode"), self._on_presence)
        keep.append(presence)
        keep.append(session.liveliness().declare_token(wire.alive_key(self.run, "coordinator", 0)))
        everyone = [wire.ready_key(self.run, "camnode", j) for j in self.expect]
        missing = presence.wait_for(everyone, self.startup_timeout_s, self.stop)
        if missing:
            self.log.warning("start-up: %d camera(s) not ready after %.1f s", len(missing),
                             self.startup_timeout_s)
        if self.cost == "static":
            self._static_tree(session)
        self.tree_pub = publisher(session, wire.tree_key(self.run))
        keep.append(self.tree_pub)
        self.cpu_ready_s = cpu_seconds()
        keep.append(session.liveliness().declare_token(wire.ready_key(self.run, "coordinator", 0)))
        self.log.info("ready: %d cameras, cost %s, first level %s", self.n, self.cost, self.first_level)
        return keep

    # ---- per frame ------------------------------------------------------------------------
    def _slot(self, t: int, now: int) -> FrameRows | None:
        slot = self.slots.get(t)
        if slot is None:
            if t in self.built or t < self.oldest_kept:
                return None
            slot = self.slots[t] = FrameRows(np.zeros((self.n, self.n)), np.zeros(self.n, bool),
                                             now + self.deadline_ns, set(self.ready_cams))
        return slot

    def _publish(self, session: zenoh.Session, t: int, tree: dict, missing: list[int], dis: int,
                 st: dict[str, int], t_assemble: int, t_tree: int) -> None:
        st["tree_built"] = wire.now_ns()
        msg = wire.make_tree(self.run, t, tree, missing, dis, stamps=st)
        t0 = time.perf_counter_ns()
        payload = wire.encode(msg)
        t_encode = time.perf_counter_ns() - t0
        # tree_pub is taken after encoding, so it lives in the coordinator's report, not the message.
        st["tree_pub"] = wire.now_ns()
        self.tree_pub.put(payload)
        self.records[t] = st
        self.compute_ns[t] = (t_assemble, t_tree, t_encode)
        self.counters["trees"] += 1
        if missing:
            self.counters["trees_partial"] += 1

    def _build(self, session: zenoh.Session, t: int) -> None:
        slot = self.slots.pop(t)
        self.built.add(t)
        st = slot.stamps
        st["rows_in"] = wire.now_ns()
        t0 = time.perf_counter_ns()
        if self.floor_tree is None:
            C, dis = assemble_cost_matrix(slot.rows, slot.reported)
            t1 = time.perf_counter_ns()
            tree = association_tree(C, self.first_level, self.cost, trusted=True)
        else:
            dis, t1, tree = 0, t0, self.floor_tree
        t2 = time.perf_counter_ns()
        self.counters["disagreements"] += dis
        missing = [int(j) for j in np.flatnonzero(~slot.reported)]
        self._publish(session, t, tree, missing, dis, st, t1 - t0, t2 - t1)
        self._forget(t)

    def _forget(self, t: int) -> None:
        # Frames are built in order almost always; keep the built set bounded.
        if len(self.built) > 4 * AHEAD:
            cut = max(self.built) - 2 * AHEAD
            self.built = {f for f in self.built if f >= cut}
            self.oldest_kept = max(self.oldest_kept, cut)

    def _complete(self, slot: FrameRows) -> bool:
        return not slot.awaiting

    def _on_frame(self, session: zenoh.Session, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "frame", self.drops, run=self.run)
        if msg is None:
            return
        t = msg["frame"]
        self.newest = max(self.newest, t)
        if self.static_tree is not None:
            st = {"frame_pub": msg["stamps"].get("frame_pub", 0), "frame_rx": rx, "rows_in": rx}
            self._publish(session, t, self.static_tree, self.static_missing, 0, st, 0, 0)
            return
        slot = self._slot(t, rx)
        if slot is None:
            self.drops.drop("frame/stale", f"frame {t}")
            return
        slot.stamps["frame_pub"] = msg["stamps"].get("frame_pub", 0)
        slot.stamps["frame_rx"] = rx
        slot.deadline_ns = rx + self.deadline_ns

    def _on_row(self, session: zenoh.Session, key: str, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "row", self.drops, run=self.run, key=key, n_cameras=self.n)
        if msg is None:
            return
        t, j = msg["frame"], msg["cam"]
        if msg["cost"] != self.cost:
            self.drops.drop("row/cost", f"camera {j} sent a {msg['cost']} row, run uses {self.cost}")
            return
        if t > self.newest + AHEAD:
            self.drops.drop("row/unknown-frame", f"camera {j} frame {t}, newest {self.newest}")
            return
        slot = self._slot(t, rx)
        if slot is None:
            self.drops.drop("row/late", f"camera {j} frame {t} (tree already built)")
            return
        if slot.reported[j]:
            self.drops.drop("row/duplicate", f"camera {j} frame {t}")
            return
        slot.rows[j] = msg["row"]
        slot.reported[j] = True
        slot.awaiting.discard(j)
        self.counters["rows"] += 1
        if self._complete(slot):
            self._build(session, t)

    def _expire(self, session: zenoh.Session, now: int) -> float | None:
        nxt = None
        for t in sorted(self.slots):
            slot = self.slots[t]
            if slot.deadline_ns <= now or self._complete(slot) and slot.reported.any():
                self._build(session, t)
            else:
                nxt = slot.deadline_ns if nxt is None else min(nxt, slot.deadline_ns)
        return None if nxt is None else max(0.0, (nxt - now) / 1e9)

    def _handle(self, session: zenoh.Session, ev: tuple) -> bool:
        """Dispatch one event; True when the run is over."""
        tag, key, payload, rx = ev
        if tag == "row":
            self._on_row(session, key, payload, rx)
        elif tag == "frame":
            self._on_frame(session, payload, rx)
        elif tag == "control":
            msg = wire.decode_or_drop(payload, "control", self.drops, run=self.run)
            return msg is not None and msg["cmd"] == "stop"
        elif tag == "gone":  # a camera left: its rows are no longer awaited (_expire builds)
            for slot in self.slots.values():
                slot.awaiting.discard(int(key))
        return False

    def loop(self, session: zenoh.Session) -> None:
        timeout: float | None = 0.5
        while not self.stop.is_set():
            ev = self.inbox.get(timeout if timeout is not None else 0.5)
            try:
                if ev is not None and self._handle(session, ev):
                    break
                timeout = self._expire(session, wire.now_ns())
            except Exception as exc:  # noqa: BLE001 — one bad event must not take the tree down
                self.drops.drop("internal", f"{type(exc).__name__}: {exc}")
                timeout = 0.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="coordinator", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rig", required=True, help="rig file (SPEC §3 JSON)")
    p.add_argument("--connect", required=True, action="append",
                   help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--run", default="run0", help="run id: the key prefix camsel/<run>/ (default run0)")
    p.add_argument("--cost", choices=COSTS, default="quantity", help="cost function (SPEC §7)")
    p.add_argument("--first-level", choices=FIRST_LEVELS, default="greedy",
                   help="first level of the tree (SPEC §8)")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                   help="frame rate in Hz; the default deadline is half its period")
    p.add_argument("--deadline-ms", type=float, default=None,
                   help="per-frame deadline after the frame message (default: half the frame period)")
    p.add_argument("--startup-timeout", type=float, default=60.0,
                   help="seconds to wait for every camera to be ready (default 60)")
    p.add_argument("--clock", choices=("monotonic", "wall"), default="monotonic",
                   help="stamp clock: monotonic on one host, wall across hosts")
    p.add_argument("--floor", action="store_true",
                   help="bus floor: send a same-size tree at once, no assembly or tree (bench)")
    p.add_argument("--expect", default=None,
                   help="camera ids to wait for at start-up (default: every camera of the rig)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rig = load_rig(args.rig)
        endpoints = [check_endpoint(e) for e in args.connect]
        wire.check_run(args.run)
        wire.set_clock(args.clock)
        if not args.rate > 0:
            raise InputError(f"--rate must be > 0, got {args.rate}")
        deadline_ms = args.deadline_ms if args.deadline_ms is not None else 500.0 / args.rate
        if not deadline_ms > 0:
            raise InputError(f"--deadline-ms must be > 0, got {deadline_ms}")
        expect = parse_ids(args.expect, rig.n_cameras) if args.expect else None
    except InputError as exc:
        print(f"coordinator: error: {exc}", file=sys.stderr)
        return 2
    node = CoordinatorProcess(rig.n_cameras, args.run, args.cost, args.first_level,
                              deadline_ms / 1e3, args.startup_timeout, args.floor, expect)
    stop_on_signals(node.stop, node.inbox)
    try:
        session = open_client(endpoints)
    except InputError as exc:
        print(f"coordinator: error: {exc}", file=sys.stderr)
        return 2
    with session:
        keep = node.setup(session)
        node.loop(session)
        for decl in keep:
            decl.undeclare()
    node.log.info("stopped: %s drops %s", node.counters, node.drops.as_dict())
    return 0


if __name__ == "__main__":
    sys.exit(main())
