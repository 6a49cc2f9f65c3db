"""`camnode`: one smart camera (or several, each its own node on the wire) over Zenoh (SPEC §10).

Start-up:
  1. compute V_j (SPEC §4); answer queries for it on ``voxels/<j>``; declare ``alive/camnode/<j>``;
  2. wait for every camera of the rig to be alive (or the start-up timeout), query all voxel sets,
     and derive the overlap graph (SPEC §7) exactly as the offline run does;
  3. static cost: compute the static row and answer the coordinator's query for it;
     dynamic cost: subscribe to the neighbours' tables;
  4. declare ``ready/camnode/<j>``.
Per frame (dynamic): predictions + own blobs → im_overlap (SPEC §6) → publish the table; gather the
alive neighbours' tables (or the table deadline) → publish the cost row (SPEC §7); receive the tree.
Every received payload is validated; a bad one is counted and logged, never fatal.
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import dataclass, field

import numpy as np
import zenoh

from camnode.cost import cost_row, static_row
from camnode.im_overlap import im_overlap, predicted_in_view
from camnode.partition import neighbours, overlap_counts, overlap_graph, voxel_set
from camsel import wire
from camsel.config import COSTS
from camsel.errors import InputError
from camsel.geometry import Rig, axis_sines_row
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

# Per-frame stages a camnode stamps, in order (SPEC §11).
CAM_STAGES = ("frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "tree_rx")
KEEP_FRAMES = 16  # frames of state kept behind the newest (late tables for older ones are dropped)
_SHEDDABLE = frozenset({"frame", "blobs", "table"})  # per-frame inputs that go stale


@dataclass
class Slot:
    """What camera j has of one frame."""

    blobs: np.ndarray | None = None
    table: tuple[np.ndarray, np.ndarray] | None = None
    tables: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    pending: set[int] = field(default_factory=set)  # alive neighbours whose table is awaited
    deadline_ns: int | None = None
    row_sent: bool = False
    stamps: dict[str, int] = field(default_factory=dict)


@dataclass
class Camera:
    """One hosted camera node: its calibration-derived state and its frames in flight."""

    j: int
    voxels: np.ndarray
    token: object = None
    neighbours: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    neighbour_set: frozenset[int] = frozenset()
    sines_row: np.ndarray | None = None
    static_row: np.ndarray | None = None
    table_pub: zenoh.Publisher | None = None
    row_pub: zenoh.Publisher | None = None
    slots: dict[int, Slot] = field(default_factory=dict)
    records: dict[int, dict[str, int]] = field(default_factory=dict)


class CamNodeProcess:
    """The I/O shell around the camera-side pure functions for the cameras ``ids``."""

    def __init__(self, rig: Rig, ids: list[int], run: str, cost: str, sigma: float,
                 cap: int | None, table_wait_s: float, startup_timeout_s: float,
                 expect: list[int] | None = None, max_lag_s: float | None = None,
                 floor: bool = False) -> None:
        self.rig, self.run, self.cost, self.sigma, self.cap = rig, run, cost, sigma, cap
        self.table_wait_ns = int(table_wait_s * 1e9)
        # Load shedding: a frame that waited longer than this in our queue is skipped (its row
        # would miss the coordinator's deadline anyway); None never sheds (lockstep).
        self.max_lag_ns = None if max_lag_s is None else int(max_lag_s * 1e9)
        self.floor = floor
        self.startup_timeout_s = startup_timeout_s
        self.cams = {j: Camera(j, voxel_set(rig, j)) for j in ids}
        self.n = rig.n_cameras
        self.expect = list(range(self.n)) if expect is None else expect
        self.inbox = Inbox()
        self.stop = threading.Event()
        self.drops = wire.DropCounter(f"camnode[{ids[0]}..{ids[-1]}]")
        self.predictions: dict[int, np.ndarray] = {}
        self.n_markers: int | None = None  # M, known from the first frame
        self.finished: set[int] = set()  # frames whose tree is in: late data for them is dropped
        self.frame_pub: dict[int, int] = {}
        self.alive_cams: set[int] = set()
        self.cpu_ready_s = 0.0
        self.subscribers_of: dict[int, list[int]] = {}  # neighbour k → hosted cameras needing it
        self.newest = -1
        self.counters = {"frames": 0, "tables": 0, "rows": 0, "rows_partial": 0, "trees": 0,
                         "shed": 0}
        self.log = setup_logging(f"camnode[{ids[0]}..{ids[-1]}]")

    # ---- start-up -------------------------------------------------------------------------
    def _reply_voxels(self, j: int):
        payload = wire.encode(wire.make_voxels(self.run, j, self.cams[j].voxels))

        def reply(query: zenoh.Query) -> None:
            query.reply(wire.voxels_key(self.run, j), payload)
        return reply

    def _reply_static_row(self, j: int):
        def reply(query: zenoh.Query) -> None:
            cam = self.cams[j]
            if cam.static_row is not None:
                msg = wire.make_row(self.run, -1, j, cam.static_row, "static")
                query.reply(wire.row_key(self.run, j), wire.encode(msg))
        return reply

    def _reply_report(self, j: int):
        def reply(query: zenoh.Query) -> None:
            cam = self.cams[j]
            records = dict(cam.records)  # snapshot: the loop thread keeps writing
            frames = np.array(sorted(records), dtype=np.int64)
            table = np.array([[records[f].get(s, 0) for s in CAM_STAGES] for f in frames],
                             dtype=np.int64).reshape(len(frames), len(CAM_STAGES))
            # Counters, drops, CPU and memory are the process's: only its first camera reports
            # them, so sums over reports count each process once.
            if j == min(self.cams):
                counters = dict(self.counters, hosted=len(self.cams),
                                **{f"drop:{k}": v for k, v in self.drops.as_dict().items()})
                cpu, rss, cpu_ready = cpu_seconds(), rss_mb(), self.cpu_ready_s
            else:
                counters, cpu, rss, cpu_ready = {"hosted": 0}, 0.0, 0.0, 0.0
            msg = wire.make_report(self.run, "camnode", j, counters, cpu, rss,
                                   CAM_STAGES, frames, table, cpu_ready_s=cpu_ready)
            query.reply(wire.stats_key(self.run, "camnode", j), wire.encode(msg))
        return reply

    def _on_presence(self, key: str, alive: bool) -> None:
        try:
            _, ident = wire.parse_role_id(key)
            j = int(ident)
        except (wire.WireError, ValueError):
            return
        (self.alive_cams.add if alive else self.alive_cams.discard)(j)
        if not alive:
            self.inbox.post("gone", str(j))

    def _gather_voxels(self, session: zenoh.Session) -> np.ndarray:
        """(N, V) voxel sets of every camera that answered; a silent camera's row stays empty."""
        n_vox = self.cams[next(iter(self.cams))].voxels.size
        partition = np.zeros((self.n, n_vox), dtype=bool)
        for reply in session.get(wire.voxels_wildcard(self.run), timeout=self.startup_timeout_s):
            if reply.ok is None:
                continue
            msg = wire.decode_or_drop(reply.ok.payload.to_bytes(), "voxels", self.drops, run=self.run,
                                      key=str(reply.ok.key_expr), n_cameras=self.n, n_voxels=n_vox)
            if msg is not None:
                partition[msg["cam"]] = wire.unpack_voxels(msg)
        return partition

    def setup(self, session: zenoh.Session) -> list:
        """Steps 1–4 of the module docstring; returns the Zenoh declarations to keep alive."""
        keep = []
        for j in self.cams:
            keep.append(session.declare_queryable(wire.voxels_key(self.run, j), self._reply_voxels(j)))
            keep.append(session.declare_queryable(wire.stats_key(self.run, "camnode", j),
                                                  self._reply_report(j)))
        keep.append(session.declare_subscriber(wire.control_key(self.run), self.inbox.handler("control")))
        presence = Presence(session, wire.alive_wildcard(self.run, "camnode"), self._on_presence)
        keep.append(presence)
        for j in self.cams:
            keep.append(session.liveliness().declare_token(wire.alive_key(self.run, "camnode", j)))
        everyone = [wire.alive_key(self.run, "camnode", k) for k in self.expect]
        missing = presence.wait_for(everyone, self.startup_timeout_s, self.stop)
        if missing:
            self.log.warning("start-up: %d camera(s) not alive after %.1f s: %s", len(missing),
                             self.startup_timeout_s, sorted(wire.parse_role_id(k)[1] for k in missing))
        partition = self._gather_voxels(session)
        adjacency = overlap_graph(overlap_counts(partition), self.cap)
        axes = self.rig.optical_axes
        for j, cam in self.cams.items():
            cam.neighbours = neighbours(adjacency, j)
            cam.neighbour_set = frozenset(int(k) for k in cam.neighbours)
            cam.sines_row = axis_sines_row(axes, j)
            if self.cost == "static":
                cam.static_row = static_row(j, cam.voxels, {int(k): partition[k] for k in cam.neighbours},
                                            cam.sines_row)
                keep.append(session.declare_queryable(wire.row_key(self.run, j), self._reply_static_row(j)))
            for k in cam.neighbours:
                self.subscribers_of.setdefault(int(k), []).append(j)
        keep.append(session.declare_subscriber(wire.tree_key(self.run), self.inbox.handler("tree")))
        if self.cost != "static":
            keep.append(session.declare_subscriber(wire.frame_key(self.run), self.inbox.handler("frame")))
            for j in self.cams:
                keep.append(session.declare_subscriber(wire.blobs_key(self.run, j),
                                                       self.inbox.handler("blobs")))
            # Tables of co-hosted cameras are handed over in memory (_try_table); only the other
            # processes' tables come over Zenoh, each decoded once for all the cameras that need it.
            for k in sorted(set(self.subscribers_of) - set(self.cams)):
                keep.append(session.declare_subscriber(wire.table_key(self.run, k),
                                                       self.inbox.handler("table")))
        for j, cam in self.cams.items():
            cam.table_pub = publisher(session, wire.table_key(self.run, j))
            cam.row_pub = publisher(session, wire.row_key(self.run, j))
            keep += [cam.table_pub, cam.row_pub]
        self.cpu_ready_s = cpu_seconds()  # start-up's CPU: imports, session, voxel sets
        for j in self.cams:
            keep.append(session.liveliness().declare_token(wire.ready_key(self.run, "camnode", j)))
        degrees = [len(c.neighbours) for c in self.cams.values()]
        self.log.info("ready: cameras %s, neighbours %d..%d, cost %s", list(self.cams)[:8],
                      min(degrees), max(degrees), self.cost)
        return keep

    # ---- per frame ------------------------------------------------------------------------
    def _slot(self, j: int, frame: int) -> Slot | None:
        if frame < self.newest - KEEP_FRAMES or frame in self.finished:
            return None
        cam = self.cams[j]
        slot = cam.slots.get(frame)
        if slot is None:
            slot = cam.slots[frame] = Slot(pending=set(cam.neighbour_set & self.alive_cams))
        return slot

    def _try_table(self, session: zenoh.Session, j: int, frame: int) -> None:
        slot = self.cams[j].slots.get(frame)
        pred = self.predictions.get(frame)
        if slot is None or slot.table is not None or slot.row_sent or slot.blobs is None \
                or pred is None:
            return
        st = slot.stamps
        if self.max_lag_ns is not None and wire.now_ns() - st.get("frame_rx", 0) > self.max_lag_ns:
            slot.row_sent = True  # shed: skip the frame's table and row entirely
            self.counters["shed"] += 1
            return
        if self.floor:
            # Bus floor: a table of the size the real one has (about one entry per blob).
            n = min(len(slot.blobs), len(pred))
            table = (np.arange(n, dtype=np.int64), np.ones(n))
            n_certain = n_probable = 0
        else:
            ids = predicted_in_view(self.rig, j, pred)
            result = im_overlap(self.rig, j, ids, pred[ids], self.sigma, slot.blobs)
            table = (result.ids, result.p)
            n_certain, n_probable = result.certainly_occluded.size, result.probably_occluded.size
        st["overlap_done"] = wire.now_ns()
        msg = wire.make_table(self.run, frame, j, table[0], table[1], n_certain, n_probable,
                              stamps={"frame_pub": self.frame_pub.get(frame, 0), **st})
        st["table_pub"] = wire.stamp(msg, "table_pub")
        self.cams[j].table_pub.put(wire.encode(msg))
        slot.table = table
        slot.deadline_ns = st["frame_rx"] + self.table_wait_ns
        self.counters["tables"] += 1
        self._try_row(session, j, frame, slot)
        self._deliver_table(session, j, frame, table)

    def _try_row(self, session: zenoh.Session, j: int, frame: int, slot: Slot,
                 expired: bool = False) -> None:
        if slot.row_sent or slot.table is None:
            return
        cam = self.cams[j]
        partial = bool(slot.pending)
        if partial and not expired:
            return
        slot.row_sent = True  # first: a row that fails to compute is not retried forever
        st = slot.stamps
        st["tables_in"] = wire.now_ns()
        row = np.zeros(self.n) if self.floor else \
            cost_row(self.cost, j, slot.table, slot.tables, cam.sines_row)
        msg = wire.make_row(self.run, frame, j, row, self.cost,
                            stamps={"frame_pub": self.frame_pub.get(frame, 0), **st})
        st["row_pub"] = wire.stamp(msg, "row_pub")
        cam.row_pub.put(wire.encode(msg))
        self.counters["rows"] += 1
        if partial:
            self.counters["rows_partial"] += 1
        cam.records[frame] = st

    def _on_frame(self, session: zenoh.Session, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "frame", self.drops, run=self.run)
        if msg is None:
            return
        t = msg["frame"]
        if t <= self.newest - KEEP_FRAMES or t in self.predictions:
            self.drops.drop("frame/stale", f"frame {t}")
            return
        self.predictions[t] = msg["predictions"]
        self.n_markers = msg["n_markers"]  # tables are checked against it from now on
        self.frame_pub[t] = msg["stamps"].get("frame_pub", 0)
        self.newest = max(self.newest, t)
        self.counters["frames"] += 1
        for j in self.cams:
            slot = self._slot(j, t)
            slot.stamps["frame_rx"] = rx
            self._try_table(session, j, t)
        self._prune()

    def _on_blobs(self, session: zenoh.Session, key: str, payload: bytes) -> None:
        msg = wire.decode_or_drop(payload, "blobs", self.drops, run=self.run, key=key, n_cameras=self.n)
        if msg is None:
            return
        j, t = msg["cam"], msg["frame"]
        slot = self._slot(j, t) if j in self.cams else None
        if slot is None or slot.blobs is not None:
            self.drops.drop("blobs/stale", f"camera {j} frame {t}")
            return
        slot.blobs = msg["centroids"]
        self._try_table(session, j, t)

    def _on_table(self, session: zenoh.Session, key: str, payload: bytes) -> None:
        msg = wire.decode_or_drop(payload, "table", self.drops, run=self.run, key=key,
                                  n_cameras=self.n, n_markers=self.n_markers)
        if msg is None:
            return
        self._deliver_table(session, msg["cam"], msg["frame"], (msg["ids"], msg["p"]))

    def _deliver_table(self, session: zenoh.Session, k: int, t: int,
                       table: tuple[np.ndarray, np.ndarray]) -> None:
        """Give camera k's table of frame t to every hosted camera that has k as a neighbour."""
        for j in self.subscribers_of.get(k, ()):
            slot = self._slot(j, t)
            if slot is None or slot.row_sent:
                self.drops.drop("table/late", f"table of camera {k} frame {t} for camera {j}")
                continue
            slot.tables[k] = table
            slot.pending.discard(k)
            if not slot.pending:
                self._try_row(session, j, t, slot)

    def _on_tree(self, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "tree", self.drops, run=self.run, n_cameras=self.n)
        if msg is None:
            return
        t = msg["frame"]
        self.counters["trees"] += 1
        self.finished.add(t)
        for cam in self.cams.values():
            rec = cam.records.setdefault(t, {})
            rec.setdefault("tree_rx", rx)
            cam.slots.pop(t, None)

    def _prune(self) -> None:
        old = self.newest - KEEP_FRAMES
        for t in [t for t in self.predictions if t < old]:
            del self.predictions[t]
            self.frame_pub.pop(t, None)
        self.finished = {t for t in self.finished if t >= old}
        for cam in self.cams.values():
            for t in [t for t in cam.slots if t < old]:
                del cam.slots[t]

    def _expire(self, session: zenoh.Session, now: int) -> float | None:
        """Send rows whose table deadline passed; return seconds to the next deadline."""
        nxt = None
        for j, cam in self.cams.items():
            for t, slot in list(cam.slots.items()):
                if slot.row_sent or slot.deadline_ns is None:
                    continue
                if slot.deadline_ns <= now:
                    self._try_row(session, j, t, slot, expired=True)
                else:
                    nxt = slot.deadline_ns if nxt is None else min(nxt, slot.deadline_ns)
        return None if nxt is None else max(0.0, (nxt - now) / 1e9)

    def _handle(self, session: zenoh.Session, ev: tuple) -> bool:
        """Dispatch one event; True when the run is over."""
        tag, key, payload, rx = ev
        if self.max_lag_ns is not None and tag in _SHEDDABLE \
                and wire.now_ns() - rx > self.max_lag_ns:
            # Overload: this event waited past the frame's deadline in our queue; its work would
            # be late anyway, so it is dropped (counted) without even decoding it.
            self.drops.drop(f"{tag}/overload", f"waited {(wire.now_ns() - rx) / 1e6:.1f} ms")
            return False
        if tag == "frame":
            self._on_frame(session, payload, rx)
        elif tag == "blobs":
            self._on_blobs(session, key, payload)
        elif tag == "table":
            self._on_table(session, key, payload)
        elif tag == "tree":
            self._on_tree(payload, rx)
        elif tag == "control":
            msg = wire.decode_or_drop(payload, "control", self.drops, run=self.run)
            return msg is not None and msg["cmd"] == "stop"
        elif tag == "gone":  # a neighbour left: stop waiting for its tables
            k = int(key)
            for j, cam in self.cams.items():
                for t, slot in list(cam.slots.items()):
                    if k in slot.pending:
                        slot.pending.discard(k)
                        self._try_row(session, j, t, slot)
        return False

    def loop(self, session: zenoh.Session) -> None:
        timeout: float | None = 0.5
        while not self.stop.is_set():
            ev = self.inbox.get(timeout if timeout is not None else 0.5)
            try:
                if ev is not None and self._handle(session, ev):
                    break
                timeout = self._expire(session, wire.now_ns())
            except Exception as exc:  # noqa: BLE001 — one bad event must not take the camera down
                self.drops.drop("internal", f"{type(exc).__name__}: {exc}")
                timeout = 0.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="camnode", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", type=int, help="camera id J of this node")
    who.add_argument("--ids", help="host several camera nodes in this process, e.g. 0-24 or 0-9,20")
    p.add_argument("--rig", required=True, help="rig file (SPEC §3 JSON)")
    p.add_argument("--connect", required=True, action="append",
                   help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--run", default="run0", help="run id: the key prefix camsel/<run>/ (default run0)")
    p.add_argument("--cost", choices=COSTS, default="quantity", help="cost function (SPEC §7)")
    p.add_argument("--sigma", type=float, default=0.05, help="prediction error σ in m (SPEC §6)")
    p.add_argument("--cap", type=int, default=None,
                   help="keep only each camera's K strongest static overlaps as neighbours")
    p.add_argument("--table-wait-ms", type=float, default=2.5,
                   help="how long after its frame a camera waits for neighbour tables (default 2.5)")
    p.add_argument("--startup-timeout", type=float, default=60.0,
                   help="seconds to wait for every camera of the rig at start-up (default 60)")
    p.add_argument("--expect", default=None,
                   help="camera ids to wait for at start-up (default: every camera of the rig)")
    p.add_argument("--max-lag-ms", type=float, default=None,
                   help="skip a frame that waited longer than this before its turn (load "
                        "shedding under overload; default: never skip)")
    p.add_argument("--floor", action="store_true",
                   help="bus floor: forward same-size payloads at once, no compute (bench)")
    p.add_argument("--clock", choices=("monotonic", "wall"), default="monotonic",
                   help="stamp clock: monotonic on one host, wall across hosts")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rig = load_rig(args.rig)
        ids = [args.id] if args.id is not None else parse_ids(args.ids, rig.n_cameras)
        if ids[0] < 0 or ids[-1] >= rig.n_cameras:
            raise InputError(f"camera id {ids[-1]} is not in the rig (ids 0..{rig.n_cameras - 1})")
        endpoints = [check_endpoint(e) for e in args.connect]
        wire.check_run(args.run)
        wire.set_clock(args.clock)
        if not args.sigma > 0:
            raise InputError(f"--sigma must be > 0, got {args.sigma}")
        if args.cap is not None and args.cap < 1:
            raise InputError(f"--cap must be >= 1, got {args.cap}")
        expect = parse_ids(args.expect, rig.n_cameras) if args.expect else None
    except InputError as exc:
        print(f"camnode: error: {exc}", file=sys.stderr)
        return 2
    node = CamNodeProcess(rig, ids, args.run, args.cost, args.sigma, args.cap,
                          args.table_wait_ms / 1e3, args.startup_timeout, expect,
                          None if args.max_lag_ms is None else args.max_lag_ms / 1e3, args.floor)
    stop_on_signals(node.stop, node.inbox)
    try:
        session = open_client(endpoints)
    except InputError as exc:
        print(f"camnode: error: {exc}", file=sys.stderr)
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
