"""`camnode`: one smart camera, or several each its own node on the wire, over Zenoh (SPEC §10).

Start-up:
  1. compute V_j (SPEC §4); answer queries for it (``voxels/<j>``) and for what this process hosts
     (``host/<h>``); subscribe to its inputs and the trees; declare ``alive/camnode/<j>``;
  2. wait for every camera of the rig to be alive (or the start-up timeout), fetch every voxel set
     and derive the overlap graph (SPEC §7) exactly as the offline run does;
  3. dynamic cost: subscribe to the tables the hosted cameras need — each neighbour process's
     ``tables/<h>`` (``--exchange mesh``) or this process's ``bundle/<h>`` from the coordinator's
     relay (``--exchange forward``); static cost: compute the static rows and answer the
     coordinator's query for them;
  4. declare ``ready/camnode/<j>``.

A neighbour's table is awaited only while its ready token is up: a camera that is down, or
restarting and not ready yet, costs its neighbours no wait; one whose token vanishes mid-frame
stops being waited for at once.

Per frame (dynamic), a handler per message, run on Zenoh's thread:
  input (predictions + the hosted cameras' blobs) → im_overlap of every hosted camera in one
  vectorised pass (SPEC §6 per camera) → one ``tables`` message; the needed tables in (or the
  table deadline, or the relay's bundle) → the hosted cameras' cost rows in one pass (SPEC §7) →
  one ``rows`` message; the tree in → the frame is done. Frames overlap: frame
  t+1's input is handled while t waits for tables. An input that arrives past its table deadline
  is skipped, not queued (counted as ``skip:expired``). Every received payload is validated; a bad
  one is counted and logged, never fatal.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from camnode.cost import cost_rows, static_row
from camnode.im_overlap import hosted_overlaps, load_solver
from camnode.partition import neighbours, overlap_counts, overlap_graph, voxel_set
from camsel import profiling, wire
from camsel.errors import InputError
from camsel.geometry import Rig, axis_sines_row
from camsel.runspec import TABLE_WAIT_FRACTION
from camsel.runtime import Node, NodeInputs, cpu_seconds, node_main, node_parser, parse_ids, rss_mb

# Per-frame stamps a camnode reports for each camera (SPEC §11), then the CPU time (ns) of its
# handlers' thread for the frame, and the slowest neighbour table's time on the wire.
CAM_STAGES = ("frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "tree_rx",
              "input_cpu_ns", "row_cpu_ns", "table_wire_ns")
KEEP_FRAMES = 16  # frames of state kept behind the newest; tables for older ones are dropped
AHEAD_FRAMES = 64  # a neighbour's table this far past the newest frame is bogus: it would
# move the newest frame and prune every real one (the sim's inputs set the frame clock)


@dataclass
class Slot:
    """What this process has of one frame."""

    due: int
    budget: int
    tables: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    waiting: set[int] = field(default_factory=set)  # needed, alive cameras whose table is not in
    own_done: bool = False
    rows_sent: bool = False
    bundle_in: bool = False
    wait_until: int = 0
    frame_pub: int = 0
    rec: dict[str, int] = field(default_factory=dict)
    overlap_done: dict[int, int] = field(default_factory=dict)


class CamNode(Node):
    """The I/O shell around the camera-side pure functions for the hosted cameras ``ids``."""

    role = "camnode"

    def __init__(self, rig: Rig, ids: list[int], run: str, cost: str, sigma: float,
                 cap: int | None, exchange: str, table_wait_ms: float | None,
                 startup_timeout_s: float, expect: list[int] | None = None,
                 floor: bool = False, history: int = profiling.DEFAULT_HISTORY, *,
                 assign: str = "greedy") -> None:
        super().__init__(f"camnode[{ids[0]}..{ids[-1]}]", run, exchange)
        self.assign = assign
        self.rig, self.cost, self.sigma, self.cap, self.exchange = rig, cost, sigma, cap, exchange
        self.ids = list(ids)
        self.host = self.ids[0]
        self.table_wait_ns = None if table_wait_ms is None else int(table_wait_ms * 1e6)
        self.floor = floor
        self.startup_timeout_s = startup_timeout_s
        self.n = rig.n_cameras
        self.expect = list(range(self.n)) if expect is None else expect
        self.voxels = {j: voxel_set(rig, j) for j in ids}
        self.nbrs: dict[int, list[int]] = {}  # Python ints: looked up per frame
        self.sines: dict[int, np.ndarray] = {}
        self._row_inputs: tuple[np.ndarray, np.ndarray] | None = None  # see _rows_inputs
        self.static_rows: np.ndarray | None = None
        self.needs: frozenset[int] = frozenset()  # other processes' cameras whose tables we need
        self.alive: set[int] = set()  # cameras whose alive token is up
        self.down: set[int] = set()  # cameras whose ready token went away and is not back
        self.slots: dict[int, Slot] = {}
        self.newest = -1
        self.n_markers: int | None = None
        # The last `history` frames' CAM_STAGES stamps (column 1 unused), then overlap_done of
        # each hosted camera: fixed memory however long the take.
        self.records = profiling.StampRing(history, len(CAM_STAGES) + len(self.ids))
        self.rss_ready_mb = 0.0
        self.rss_trace = profiling.RssTrace()
        self.stats = {"frames": 0, "tables": 0, "rows": 0, "rows_partial": 0, "trees": 0,
                      "skip:expired": 0, "skip:stale": 0, "skip:starting": 0}
        self.is_ready = False

    # ---- start-up -------------------------------------------------------------------------
    def idents(self) -> list[int]:
        return self.ids

    def _host_reply(self) -> bytes:
        return wire.encode(wire.make_host(self.run, self.ids, sorted(self.needs)))

    def _static_reply(self) -> bytes | None:
        if self.static_rows is None:
            return None
        return wire.encode(wire.make_rows(self.run, -1, self.ids, self.static_rows, "static"))

    def report(self, j: int) -> bytes:
        """Camera j's end-of-run report: its stamps for the last ``history`` frames it did; the
        process's counters, CPU and memory (peak, and VmRSS at ready and now) ride on the first
        camera's report only, so sums over reports count each process once."""
        frames, rows = self.records.window()
        table = rows[:, :len(CAM_STAGES)]
        table[:, 1] = rows[:, len(CAM_STAGES) + self.ids.index(j)]
        if j == self.host:
            counters = {**self.stats, **self.counters(), "hosted": len(self.ids)}
            cpu, rss, cpu_ready = cpu_seconds(), rss_mb(), self.cpu_ready_s
            memory = {"rss_ready_mb": self.rss_ready_mb, "rss_end_mb": profiling.vmrss_mb(),
                      "rss_trace": self.rss_trace.points()}
        else:
            counters, cpu, rss, cpu_ready, memory = {"hosted": 0}, 0.0, 0.0, 0.0, {}
        msg = wire.make_report(self.run, "camnode", j, counters, cpu, rss, CAM_STAGES, frames,
                               table, cpu_ready_s=cpu_ready)
        return wire.encode({**msg, **memory, "history": self.records.capacity})

    def _on_presence(self, key: str, up: bool) -> None:
        """A camera's alive or ready token came or went (SPEC §10 presence).

        Awaited tables: those of alive cameras, except a camera whose ready token went away and
        has not come back (down, or restarted and still in its start-up). At start-up a camera
        is awaited from its alive token on, so a frame sent right after the last ready token
        cannot miss a table whose token is still on its way.
        """
        try:
            token, (_, ident) = key.rsplit("/", 3)[-3], wire.parse_role_id(key)
            k = int(ident)
        except (wire.WireError, ValueError, IndexError):
            return
        if up:
            (self.alive.add if token == "alive" else self.down.discard)(k)
            return
        if token == "alive":
            self.alive.discard(k)
        else:
            self.down.add(k)
        for t, slot in list(self.slots.items()):  # stop waiting for a camera that left
            if k in slot.waiting:
                slot.waiting.discard(k)
                self._try_rows(t, slot)

    def _gather_voxels(self) -> np.ndarray:
        """(N, V) voxel sets of every camera that answered; a silent camera's row stays empty."""
        n_vox = next(iter(self.voxels.values())).size
        partition = np.zeros((self.n, n_vox), dtype=bool)
        for msg in self.query_covering("voxels", wire.kind_wildcard(self.run, "voxels"),
                                       self.startup_timeout_s, lambda m: [m["cam"]],
                                       lambda: self.alive, n_cameras=self.n, n_voxels=n_vox):
            partition[msg["cam"]] = wire.unpack_voxels(msg)
        return partition

    def _hosts(self) -> dict[int, list[int]]:
        """Host id → cameras, of every camnode process (from their ``host/<h>`` queryables)."""
        return {msg["cam"]: msg["cams"] for msg in self.query_covering(
            "host", wire.kind_wildcard(self.run, "host"), self.startup_timeout_s,
            lambda m: m["cams"], lambda: self.alive, n_cameras=self.n)}

    def setup(self) -> None:
        """Steps 1–4 of the module docstring."""
        run = self.run
        for j in self.ids:
            payload = wire.encode(wire.make_voxels(run, j, self.voxels[j]))
            self.queryable("voxels", wire.voxels_key(run, j), lambda p=payload: p)
        self.declare_reports()
        self.queryable("host", wire.host_key(run, self.host), self._host_reply)
        self.subscribe("control", wire.control_key(run), self._on_control)
        self.subscribe("tree", wire.tree_key(run), self._on_tree)
        if self.cost != "static":
            self.subscribe("input", wire.input_key(run, self.host), self._on_input)
            self.tables_pub = self.publisher("tables", wire.tables_key(run, self.host))
            self.rows_pub = self.publisher("rows", wire.rows_key(run, self.host))
        presence = self.presence("alive", wire.alive_wildcard(run, "camnode"), self._on_presence)
        self.presence("ready", wire.ready_wildcard(run, "camnode"), self._on_presence)
        for j in self.ids:
            self.token("alive", wire.alive_key(run, "camnode", j))
        everyone = [wire.alive_key(run, "camnode", k) for k in self.expect]
        missing = presence.wait_for(everyone, self.startup_timeout_s, self.stop)
        if missing:
            self.log.warning("start-up: %d camera(s) not alive after %.1f s: %s", len(missing),
                             self.startup_timeout_s, sorted(wire.parse_role_id(k)[1] for k in missing))
        partition = self._gather_voxels()
        adjacency = overlap_graph(overlap_counts(partition), self.cap)
        axes = self.rig.optical_axes
        with self.lock:
            for j in self.ids:
                self.nbrs[j] = [int(k) for k in neighbours(adjacency, j)]
                self.sines[j] = axis_sines_row(axes, j)
            self.needs = frozenset(k for j in self.ids for k in self.nbrs[j]) - set(self.ids)
            if self.cost == "static":
                self.static_rows = np.stack([
                    static_row(j, self.voxels[j], {k: partition[k] for k in self.nbrs[j]},
                               self.sines[j]) for j in self.ids])
        if self.cost == "static":
            self.queryable("rows", wire.rows_key(run, self.host), self._static_reply)
        elif self.exchange == "forward":
            # The relay sends a process that needs every other camera's table the shared bundle
            # (coordinator.relay.dense_hosts, from the same host replies), any other its own.
            self.subscribe("bundle", wire.bundle_key(run, self.host), self._on_bundle)
            others = {c for cams in self._hosts().values() for c in cams} - set(self.ids)
            if others and others <= self.needs:
                self.subscribe("bundle", wire.bundle_all_key(run), self._on_bundle)
        else:
            hosts = self._hosts()
            for h in sorted(h for h, cams in hosts.items()
                            if h != self.host and self.needs.intersection(cams)):
                self.subscribe("tables", wire.tables_key(run, h), self._on_tables)
        self._warm_up()
        self.cpu_ready_s = cpu_seconds()  # start-up's CPU: imports, session, voxel sets
        self.rss_ready_mb = profiling.vmrss_mb()
        with self.lock:
            self.is_ready = True
        for j in self.ids:
            self.token("ready", wire.ready_key(run, "camnode", j))
        degrees = [len(self.nbrs[j]) for j in self.ids]
        self.log.info("ready: cameras %s, neighbours %d..%d, needs %d other cameras' tables, "
                      "cost %s, exchange %s", self.ids[:8], min(degrees), max(degrees),
                      len(self.needs), self.cost, self.exchange)

    def _warm_up(self) -> None:
        """Run the frame path once on a made-up frame, so the first real frame does not pay for
        first calls (lazy imports, numpy's first use of each routine) inside its budget."""
        if self.cost == "static" or self.floor:
            return
        if self.assign == "global":
            load_solver()
        j = self.ids[0]
        centre = self.rig.T_wc[j] + 2.0 * self.rig.optical_axes[j]
        pred = centre + np.linspace(-0.2, 0.2, 12).reshape(4, 3)
        k = len(self.ids)
        res = hosted_overlaps(self.rig, self.ids, pred, self.sigma, np.full((3 * k, 2), 512.0),
                              np.arange(0, 3 * k + 1, 3), assign=self.assign)
        table = (res[0].ids, res[0].p)
        cost_rows(self.cost, self.ids, {c: (r.ids, r.p) for c, r in zip(self.ids, res, strict=True)},
                  *self._rows_inputs())
        msg = wire.make_tables(self.run, 0, self.ids[:1], [table], [0], [0], 0, 1)
        wire.validate(wire.decode(wire.encode(msg)), "tables", n_cameras=self.n)

    def _rows_inputs(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, N) bool neighbour mask and (K, N) sine rows of the hosted cameras, made once from
        ``nbrs`` and ``sines`` (fixed after start-up) for :func:`camnode.cost.cost_rows`."""
        if self._row_inputs is None:
            mask = np.zeros((len(self.ids), self.n), dtype=bool)
            for i, j in enumerate(self.ids):
                mask[i, self.nbrs[j]] = True
            self._row_inputs = (mask, np.stack([self.sines[j] for j in self.ids]))
        return self._row_inputs

    # ---- per frame ------------------------------------------------------------------------
    def _slot(self, t: int, due: int, budget: int) -> Slot | None:
        """The frame's slot, made on first sight; None for a frame already done or forgotten."""
        slot = self.slots.get(t)
        if slot is None:
            if t <= self.newest - KEEP_FRAMES or self.records.has(t):
                return None
            slot = self.slots[t] = Slot(due, budget, waiting=set(self.needs & self.alive) - self.down,
                                        wait_until=due + self._wait_ns(budget))
            if t > self.newest:
                self.newest = t
                self._prune()
        return slot

    def _wait_ns(self, budget: int) -> int:
        return self.table_wait_ns if self.table_wait_ns is not None \
            else int(TABLE_WAIT_FRACTION * budget)

    def _prune(self) -> None:
        old = self.newest - KEEP_FRAMES
        for t in [t for t in self.slots if t < old]:
            slot = self.slots.pop(t)
            if slot.own_done:
                self._record(t, slot)

    def _on_input(self, key: str, payload: bytes, rx: int) -> None:
        cpu0 = time.thread_time_ns()
        msg = wire.decode_or_drop(payload, "input", self.drops, key=key, run=self.run,
                                  n_cameras=self.n)
        if msg is None:
            return
        t, due, budget = msg["frame"], msg["due_ns"], msg["budget_ns"]
        if msg["cams"] != self.ids:
            self.drops.drop("input/cams", f"frame {t} carries cameras {msg['cams'][:8]}")
            return
        if not self.is_ready:  # still starting: nobody awaits this camera's table yet
            self.stats["skip:starting"] += 1
            return
        slot = self._slot(t, due, budget)
        if slot is None or slot.own_done:
            self.stats["skip:stale"] += 1
            return
        self.stats["frames"] += 1
        # The sim's timing wins over whatever a neighbour's early table said.
        slot.due, slot.budget, slot.wait_until = due, budget, due + self._wait_ns(budget)
        if rx > slot.wait_until:
            # Too late to make the frame's budget: skip it rather than queue behind it.
            self.stats["skip:expired"] += 1
            slot.own_done = slot.rows_sent = True
            return
        pred, offsets, xy = msg["predictions"], msg["offsets"], msg["centroids"]
        self.n_markers = pred.shape[0]
        slot.frame_pub = msg["stamps"].get("frame_pub", 0)
        slot.rec["frame_rx"] = rx
        if self.floor:  # bus floor: tables of the size the real ones have, no compute
            tables = [(np.arange(n, dtype=np.int64), np.ones(n)) for n in
                      (min(offsets[i + 1] - offsets[i], len(pred)) for i in range(len(self.ids)))]
            n_certain = n_probable = [0] * len(self.ids)
        else:  # every hosted camera in one pass (SPEC §6 per camera)
            res = hosted_overlaps(self.rig, self.ids, pred, self.sigma, xy, offsets,
                                  assign=self.assign)
            tables = [(r.ids, r.p) for r in res]
            n_certain = [r.certainly_occluded.size for r in res]
            n_probable = [r.probably_occluded.size for r in res]
        done = wire.now_ns()
        for j, table in zip(self.ids, tables, strict=True):
            slot.tables[j] = table
            slot.overlap_done[j] = done
        out = wire.make_tables(self.run, t, self.ids, tables, n_certain, n_probable, due, budget,
                               stamps={"frame_pub": slot.frame_pub})
        slot.rec["table_pub"] = wire.stamp(out, "table_pub")
        self.tables_pub.put(wire.encode(out))
        self.stats["tables"] += len(self.ids)
        slot.own_done = True
        slot.rec["input_cpu_ns"] = time.thread_time_ns() - cpu0
        if not self._try_rows(t, slot):
            self.wake_at(slot.wait_until)

    def _take_tables(self, slot: Slot, msg: dict, rx: int) -> None:
        for k, table in wire.split_tables(msg).items():
            if k in self.needs:
                slot.tables[k] = table
                slot.waiting.discard(k)
        # The fastest table hop of the frame (the last table of a bundle, the only one of a
        # tables message): what the projection of split_and_project takes as the wire time.
        pubs = msg.get("table_pub") or [msg["stamps"].get("table_pub", 0)]
        if pubs and max(pubs) > 0:
            hop = rx - max(pubs)
            prev = slot.rec.get("table_wire_ns")
            slot.rec["table_wire_ns"] = hop if prev is None else min(prev, hop)

    def _on_tables(self, key: str, payload: bytes, rx: int) -> None:
        self._on_neighbour_tables("tables", key, payload, rx)

    def _on_bundle(self, key: str, payload: bytes, rx: int) -> None:
        self._on_neighbour_tables("bundle", key, payload, rx)

    def _on_neighbour_tables(self, kind: str, key: str, payload: bytes, rx: int) -> None:
        """A neighbour process's tables (mesh) or the relay's bundle (forward) of one frame."""
        msg = wire.decode_or_drop(payload, kind, self.drops, key=key, run=self.run,
                                  n_cameras=self.n, n_markers=self.n_markers)
        if msg is None:
            return
        t = msg["frame"]
        if self.newest >= 0 and t > self.newest + AHEAD_FRAMES:
            self.drops.drop(f"{kind}/future", f"{kind} of host {msg['cam']} frame {t}, newest "
                            f"{self.newest}")
            return
        slot = self._slot(t, msg["due_ns"], msg["budget_ns"])
        if slot is None or slot.rows_sent:
            self.drops.drop(f"{kind}/late", f"{kind} of host {msg['cam']} frame {t}")
            return
        self._take_tables(slot, msg, rx)
        if kind == "bundle":  # the relay's one word on this frame: what it lacks is not coming
            slot.bundle_in = True
        self._try_rows(t, slot)

    def _try_rows(self, t: int, slot: Slot, expired: bool = False) -> bool:
        """Send the hosted cameras' rows if their tables are in (or the wait is over)."""
        if slot.rows_sent or not slot.own_done:
            return slot.rows_sent
        partial = bool(slot.waiting)
        if partial and not (expired or slot.bundle_in):
            return False
        cpu0 = time.thread_time_ns()
        slot.rows_sent = True  # first: rows that fail to compute are not retried forever
        slot.rec["tables_in"] = wire.now_ns()
        if self.floor:
            rows = np.zeros((len(self.ids), self.n))
        else:  # every hosted camera's row in one pass (SPEC §7 per camera)
            rows = cost_rows(self.cost, self.ids, slot.tables, *self._rows_inputs())
        msg = wire.make_rows(self.run, t, self.ids, rows, self.cost, slot.due, slot.budget,
                             stamps={"frame_pub": slot.frame_pub}, partial=partial)
        slot.rec["row_pub"] = wire.stamp(msg, "row_pub")
        self.rows_pub.put(wire.encode(msg))
        self.stats["rows"] += len(self.ids)
        if partial:
            self.stats["rows_partial"] += len(self.ids)
        slot.rec["row_cpu_ns"] = time.thread_time_ns() - cpu0
        return True

    def _record(self, t: int, slot: Slot, tree_rx: int = 0) -> None:
        row = self.records.row(t)
        if row is None:  # older than the frames kept
            return
        rec = slot.rec
        row[:len(CAM_STAGES)] = [rec.get("frame_rx", 0), 0, rec.get("table_pub", 0),
                                 rec.get("tables_in", 0), rec.get("row_pub", 0), tree_rx,
                                 rec.get("input_cpu_ns", 0), rec.get("row_cpu_ns", 0),
                                 rec.get("table_wire_ns", 0)]
        row[len(CAM_STAGES):] = [slot.overlap_done.get(j, 0) for j in self.ids]
        self.rss_trace.tick(t)

    def _on_tree(self, key: str, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "tree", self.drops, run=self.run, n_cameras=self.n)
        if msg is None:
            return
        t = msg["frame"]
        self.stats["trees"] += 1
        slot = self.slots.pop(t, None)
        if slot is not None:
            self._record(t, slot, rx)
        elif self.cost == "static":
            if not self.records.has(t) and (row := self.records.row(t)) is not None:
                row[CAM_STAGES.index("tree_rx")] = rx

    def on_deadline(self, now: int) -> int | None:
        """Send the rows of every frame whose table deadline passed; return the next deadline."""
        nxt = None
        for t, slot in list(self.slots.items()):
            if slot.rows_sent or not slot.own_done:
                continue
            if slot.wait_until <= now:
                self._try_rows(t, slot, expired=True)
            elif nxt is None or slot.wait_until < nxt:
                nxt = slot.wait_until
        return nxt


def build_parser() -> argparse.ArgumentParser:
    """``--spec FILE`` (the run's settings), the cameras of this process, router and credentials."""
    p = node_parser("camnode", __doc__)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", type=int, help="camera id J of this node")
    who.add_argument("--ids", help="host several camera nodes in this process, e.g. 0-24 or 0-9,20")
    return p


def _build(inputs: NodeInputs, args: argparse.Namespace) -> CamNode:
    spec, rig, p = inputs.spec, inputs.rig, inputs.spec.params
    ids = [args.id] if args.id is not None else parse_ids(args.ids, rig.n_cameras)
    if ids[0] < 0 or ids[-1] >= rig.n_cameras:
        raise InputError(f"camera id {ids[-1]} is not in the rig (ids 0..{rig.n_cameras - 1})")
    return CamNode(rig, ids, spec.run, p.cost, p.sigma, p.cap, spec.exchange, spec.table_wait_ms,
                   spec.startup_timeout_s, spec.expected(rig.n_cameras), spec.floor, spec.history,
                   assign=p.assign)


def main(argv: list[str] | None = None) -> int:
    return node_main(build_parser(), argv, _build)


if __name__ == "__main__":
    sys.exit(main())
