"""`camnode`: one smart camera, or several each its own node on the wire, over Zenoh (SPEC §10).

Start-up (:mod:`camnode.startup`): voxel sets, the overlap graph, the exchange's subscriptions,
then ``ready/camnode/<j>``.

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

Where the tree is not made from the frame's rows (a static cost, a frame between two builds) a
reconstructing take's input is answered at once by a ``rows`` message of zeros that carries only
the hosted cameras' blobs (``camsel.costs.tree_from_rows``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from camnode.cost import cost_rows
from camnode.frame import CAM_STAGES, Slot, blobs_riding, input_tables, stamp_row
from camnode.partition import voxel_set
from camnode.startup import StartUp
from camsel import profiling, wire
from camsel.clock import Clock
from camsel.costs import is_static, tree_from_rows
from camsel.errors import InputError
from camsel.geometry import Rig
from camsel.runspec import TABLE_WAIT_FRACTION
from camsel.runtime import Node, NodeInputs, parse_ids, token_of

KEEP_FRAMES = 16  # frames of state kept behind the newest; tables for older ones are dropped
AHEAD_FRAMES = 64  # a neighbour's table this far past the newest frame is bogus: it would
# move the newest frame and prune every real one (the sim's inputs set the frame clock)


class CamNode(StartUp, Node):
    """The I/O shell around the camera-side pure functions for the hosted cameras ``ids``."""

    role = "camnode"
    trust_token = "alive"  # the coordinator is ready only after the cameras: learn it earlier

    def __init__(self, rig: Rig, ids: list[int], run: str, cost: str, sigma: float,
                 cap: int | None, exchange: str, table_wait_ms: float | None,
                 startup_timeout_s: float, expect: list[int] | None = None,
                 floor: bool = False, history: int = profiling.DEFAULT_HISTORY, *,
                 assign: str = "greedy", clock: Clock | None = None, reconstruct: str = "off",
                 rebuild_every: int = 1) -> None:
        super().__init__(f"camnode[{ids[0]}..{ids[-1]}]", run, exchange, clock)
        self.assign, self.reconstruct, self.rebuild_every = assign, reconstruct, rebuild_every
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
        self.stats = {"frames": 0, "tables": 0, "rows": 0, "rows_partial": 0, "trees": 0,
                      "skip:expired": 0, "skip:stale": 0, "skip:starting": 0}
        self.is_ready = False
        # The newest input that came while starting (a restart mid-take): handled once ready,
        # since a process that saw this camera's ready token before that frame may await it.
        self.held_input: tuple[str, bytes, int] | None = None

    @classmethod
    def from_inputs(cls, inputs: NodeInputs, args: argparse.Namespace) -> CamNode:
        spec, rig, p = inputs.spec, inputs.rig, inputs.spec.params
        ids = [args.id] if args.id is not None else parse_ids(args.ids, rig.n_cameras)
        if ids[0] < 0 or ids[-1] >= rig.n_cameras:
            raise InputError(f"camera id {ids[-1]} is not in the rig (ids 0..{rig.n_cameras - 1})")
        return cls(rig, ids, spec.run, p.cost, p.sigma, p.cap, spec.exchange, spec.table_wait_ms,
                   spec.startup_timeout_s, spec.expected(rig.n_cameras), spec.floor, spec.history,
                   assign=p.assign, clock=inputs.clock, reconstruct=spec.reconstruct,
                   rebuild_every=p.rebuild_every)

    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        """The cameras of this process: ``--id`` or ``--ids``."""
        who = p.add_mutually_exclusive_group(required=True)
        who.add_argument("--id", type=int, help="camera id J of this node")
        who.add_argument("--ids", help="host several camera nodes in this process, e.g. 0-24 or "
                                       "0-9,20")

    # ---- start-up -------------------------------------------------------------------------
    def idents(self) -> list[int]:
        return self.ids

    def report(self, j: int) -> bytes:
        """Camera j's end-of-run report: its stamps for the last ``history`` frames it did; the
        process's counters, CPU and memory (peak, and VmRSS at ready and now) ride on the first
        camera's report only, so sums over reports count each process once."""
        frames, rows = self.records.window()
        table = rows[:, :len(CAM_STAGES)]
        table[:, 1] = rows[:, len(CAM_STAGES) + self.ids.index(j)]
        host = j == self.host
        counters = {**self.stats, **self.counters(), "hosted": len(self.ids)} if host \
            else {"hosted": 0}
        return self.stamps_report(j, CAM_STAGES, frames, table, counters, process=host)

    def _on_presence(self, key: str, up: bool) -> None:
        """A camera's alive or ready token came or went (SPEC §10 presence).

        Awaited tables: those of alive cameras, except a camera whose ready token went away and
        has not come back (down, or restarted and still in its start-up). At start-up a camera
        is awaited from its alive token on, so a frame sent right after the last ready token
        cannot miss a table whose token is still on its way.
        """
        if (tok := token_of(key)) is None:
            return
        token, k = tok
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
        if not self.gate.admit(t, rx, due):  # not a frame the sim can have sent: not the newest
            self.drops.drop("input/future", f"frame {t}, newest {self.gate.newest}")
            return
        if not self.is_ready:  # still starting: kept, the newest only, for once it is ready
            if self.held_input is not None:
                self.stats["skip:starting"] += 1
            self.held_input = (key, payload, rx)
            return
        if not tree_from_rows(self.cost, self.rebuild_every, t):  # the blobs only: no table
            blobs = blobs_riding(self.rig, self.ids, msg, self.sigma, self.assign, self.reconstruct)
            self._send_rows(t, np.zeros((len(self.ids), self.n)), due, budget,
                            msg["stamps"].get("frame_pub", 0), blobs)
            self.stats["frames"] += 1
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
        self.n_markers = msg["predictions"].shape[0]
        slot.frame_pub = msg["stamps"].get("frame_pub", 0)
        slot.rec["frame_rx"] = rx
        tables, n_certain, n_probable, slot.blobs = input_tables(
            self.rig, self.ids, msg, self.sigma, self.assign, self.reconstruct, self.floor)
        done = self.clock.now_ns()
        for j, table in zip(self.ids, tables, strict=True):
            slot.tables[j] = table
            slot.overlap_done[j] = done
        out = wire.make_tables(self.run, t, self.ids, tables, n_certain, n_probable, due, budget,
                               stamps={"frame_pub": slot.frame_pub})
        slot.rec["table_pub"] = self.clock.stamp(out, "table_pub")
        self.tables_pub.put(wire.encode(out))
        self.stats["tables"] += len(self.ids)
        slot.own_done = True
        slot.rec["input_cpu_ns"] = time.thread_time_ns() - cpu0
        if not self._try_rows(t, slot):
            self.wake_at(slot.wait_until)

    def take_held_input(self) -> None:
        """Once ready: the newest input that came while starting, handled as if it came now
        (too late for its frame's table wait: ``skip:expired``; a frame long gone: ``skip:stale``).
        The coordinator, the relay or a neighbour may have seen this camera's ready token before
        that frame and await its table and rows: without them the frame waited out its deadline
        (in lock-step, seconds) and listed the camera late, not absent."""
        with self.lock:
            held, self.held_input = self.held_input, None
            if held is not None:
                self._on_input(*held)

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
        slot.rec["tables_in"] = self.clock.now_ns()
        if self.floor:
            rows = np.zeros((len(self.ids), self.n))
        else:  # every hosted camera's row in one pass (SPEC §7 per camera)
            rows = cost_rows(self.cost, self.ids, slot.tables, *self._rows_inputs())
        slot.rec["row_pub"] = self._send_rows(t, rows, slot.due, slot.budget, slot.frame_pub,
                                              slot.blobs, partial, sorted(self.needs - slot.tables.keys()))
        if partial:
            self.stats["rows_partial"] += len(self.ids)
        slot.rec["row_cpu_ns"] = time.thread_time_ns() - cpu0
        return True

    def _send_rows(self, t: int, rows: np.ndarray, due: int, budget: int, frame_pub: int,
                   blobs: tuple | None, partial: bool = False, without: list[int] = ()) -> int:
        """Publish the hosted cameras' rows of frame ``t`` (and the blobs riding on them; its
        ``frame_pub`` stamp passed on); return the ``row_pub`` stamp."""
        msg = wire.make_rows(self.run, t, self.ids, rows, self.cost, due, budget,
                             stamps={"frame_pub": frame_pub}, partial=partial,
                             blobs=blobs, without=list(without))
        pub = self.clock.stamp(msg, "row_pub")
        self.rows_pub.put(wire.encode(msg))
        self.stats["rows"] += len(self.ids)
        return pub

    def _record(self, t: int, slot: Slot, tree_rx: int = 0) -> None:
        row = self.records.row(t)
        if row is None:  # older than the frames kept
            return
        row[:] = stamp_row(slot, self.ids, tree_rx)
        self.rss_trace.tick(t)

    def _on_tree(self, key: str, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "tree", self.drops, run=self.run, n_cameras=self.n)
        if msg is None:
            return
        t = msg["frame"]
        self.stats["trees"] += 1
        slot = self.slots.get(t)
        if slot is not None and slot.rows_sent:  # one before our rows: not this frame's, or ours are late
            self._record(t, self.slots.pop(t), rx)
        elif is_static(self.cost):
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


main = CamNode.main
entry = CamNode.entry


if __name__ == "__main__":
    entry()
