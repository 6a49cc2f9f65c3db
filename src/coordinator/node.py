"""`coordinator`: assembles the cost matrix per frame, builds the association tree, broadcasts it.

Per frame (SPEC §10 step 4): the rows messages (``rows/<h>``, one per camnode process) are
collected by frame id; the tree is built as soon as every ready camera has reported, or at the
frame's deadline (its due time + ``--deadline-ms``, by default 0.85 × the frame's latency budget)
from what is there, zero for the missing, which the tree message lists. Frames overlap: rows of
frame t+1 are taken while t still waits. Rows of a frame already built, forgotten or far ahead are
dropped and counted. The symmetry of the rows (c(j,k) from j against c(k,j) from k) is checked and
disagreements counted.

``--exchange forward``: the coordinator also relays the tables (``coordinator.relay``): it
subscribes to every ``tables/<h>`` and sends each camnode process whose cameras need tables of
other processes one bundle per frame with those tables, as soon as they are in (or at the run
spec's ``relay_wait_ms`` after the due time, by default 0.4 × the budget): on ``bundle/<h>``,
or, for the processes that need every other camera's table (a dense rig), one shared
``bundle/all`` that the router fans out.

``--memory``: the levels above 0 are scored by :mod:`coordinator.memory` from every camera's table
of the frame, kept in the frame's slot until its tree is built (the relay's ``tables/*`` with
forward; a subscription of its own to ``tables/*`` with mesh); a table that never came counts as
empty (drop ``tables/missing``).

Static cost: the static rows are fetched once at start-up, one tree is built and kept, and it is
sent with each frame id. With ``--reconstruct`` the rows of such frames (and of the frames between
two builds) carry only the blobs, for the points (:mod:`coordinator.points`).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from camsel import profiling, wire
from camsel.clock import Clock
from camsel.costs import is_static, tree_from_rows
from camsel.errors import InputError
from camsel.runtime import Node, NodeInputs, token_of
from coordinator.assemble import assemble_cost_matrix
from coordinator.forward import Tables
from coordinator.frames import (
    _RELAY_CPU,
    _TREE_PUB,
    AHEAD,
    COORD_STAGES,
    KEEP_BUILT,
    FrameRows,
    row_deadline,
    run_due,
)
from coordinator.memory import MatchMemory
from coordinator.points import Points, PointsConfig, points_config
from coordinator.relay import TableRelay
from coordinator.reuse import Reuse
from coordinator.tree import association_tree


class Coordinator(Points, Tables, Reuse, Node):
    """The I/O shell around assembly, the tree algorithms and the table relay."""

    role = "coordinator"

    def __init__(self, n: int, run: str, cost: str, first_level: str, exchange: str,
                 deadline_ms: float | None, startup_timeout_s: float, floor: bool = False,
                 expect: list[int] | None = None,
                 history: int = profiling.DEFAULT_HISTORY, *, memory: bool = False,
                 rays: int = 2, rebuild_every: int = 1, axes: np.ndarray | None = None,
                 relay_wait_ms: float | None = None, clock: Clock | None = None,
                 points: PointsConfig | None = None) -> None:
        super().__init__("coordinator", run, exchange, clock)
        self._init_points(points)
        self.memory, self.rays, self.rebuild_every = memory, rays, rebuild_every
        if memory and not is_static(cost) and axes is None:
            raise InputError("--memory needs the rig's optical axes")
        self.axes = axes
        self.expect = list(range(n)) if expect is None else expect
        self.n, self.cost, self.first_level, self.exchange = n, cost, first_level, exchange
        self.deadline_ns = None if deadline_ms is None else int(deadline_ms * 1e6)
        self.relay_wait_ns = None if relay_wait_ms is None else int(relay_wait_ms * 1e6)
        self.startup_timeout_s = startup_timeout_s
        self.slots: dict[int, FrameRows] = {}
        self.built: set[int] = set()
        self.newest = -1
        self.oldest_kept = 0
        self.ready: set[int] = set()
        self.static_tree: dict | None = None
        self.static_missing: list[int] = []
        self.relay: TableRelay | None = None
        self.host_of: dict[int, int] = {}  # camera → host id (forward exchange)
        self.bundle_pubs: dict[int, object] = {}
        self.relay_due: dict[int, tuple[int, int]] = {}  # frame → (due, budget) while relaying
        # The last `history` frames' COORD_STAGES values (the relay's two columns are written
        # as it relays, the others when the tree goes out): fixed memory however long the take.
        self.records = profiling.StampRing(history, len(COORD_STAGES))
        # --rebuild-every K: the trees of the latest base frames (t % K == 0) as built, and the
        # frames between that wait for their base frame's tree (base → [(t, rec, due, budget)]).
        self.base_trees: dict[int, tuple[dict, list[int], list[int]]] = {}
        self.held: dict[int, list[tuple[int, dict[str, int], int, int]]] = {}
        self.stats = {"trees": 0, "trees_partial": 0, "rows": 0, "disagreements": 0,
                      "trees_reused": 0, "trees_reused_fallback": 0,
                      "bundles": 0, "bundles_partial": 0}
        # Bus floor: one tree of the real shape and size, sent as is for every frame.
        self.floor_tree = association_tree(np.zeros((n, n)), first_level, cost) if floor else None

    # ---- start-up -------------------------------------------------------------------------
    def _on_presence(self, key: str, alive: bool) -> None:
        if (tok := token_of(key)) is None:
            return
        j = tok[1]
        if alive:
            self.ready.add(j)
            return
        self.ready.discard(j)
        self._blobs_not_awaited(j)
        for t, slot in list(self.slots.items()):  # its rows are no longer awaited
            slot.awaiting.discard(j)
            if not slot.awaiting:
                self._build(t)
        if self.relay is not None:
            for t in list(self.relay.frames):
                self._send_bundles(t, self.relay.recheck(t, self._relay_hosts(t)))

    def report(self, ident: int = 0) -> bytes:
        """Counters, CPU, memory (peak, VmRSS at ready and now) and the stamps of the last
        ``history`` trees built."""
        frames, table = self.records.window(self.records.table[:, _TREE_PUB] > 0)
        return self.stamps_report(0, COORD_STAGES, frames, table,
                                  {**self.stats, **self.counters()})

    def _static_tree(self) -> None:
        rows = np.zeros((self.n, self.n))
        reported = np.zeros(self.n, dtype=bool)
        for msg in self.query("rows", wire.kind_wildcard(self.run, "rows"), self.startup_timeout_s,
                              n_cameras=self.n):
            if msg["frame"] != -1 or not is_static(msg["cost"]):
                self.drops.drop("rows/not-static", f"host {msg['cam']} frame {msg['frame']}")
                continue
            rows[msg["cams"]] = msg["rows"]
            reported[msg["cams"]] = True
        C, dis = assemble_cost_matrix(rows, reported)
        self.stats["disagreements"] += dis
        self.static_tree = association_tree(C, self.first_level, self.cost)
        self.static_missing = [int(j) for j in np.flatnonzero(~reported)]
        self.log.info("static tree built from %d/%d rows, %d disagreements",
                      int(reported.sum()), self.n, dis)

    def setup(self) -> None:
        run = self.run
        self.declare_reports()
        self.subscribe("control", wire.control_key(run), self._on_control)
        self.subscribe("frame", wire.frame_key(run), self._on_frame)
        if not is_static(self.cost) or self.points_cfg is not None:  # static: the blobs only
            self.subscribe("rows", wire.kind_wildcard(run, "rows"), self._on_rows)
        presence = self.presence("ready", wire.ready_wildcard(run, "camnode"), self._on_presence)
        self.token("alive", wire.alive_key(run, "coordinator", 0))
        everyone = [wire.ready_key(run, "camnode", j) for j in self.expect]
        missing = presence.wait_for(everyone, self.startup_timeout_s, self.stop)
        if missing:
            self.log.warning("start-up: %d camera(s) not ready after %.1f s", len(missing),
                             self.startup_timeout_s)
        if is_static(self.cost):
            self._static_tree()
        elif self.exchange == "forward":
            self._setup_relay()
        elif self.memory:  # mesh: the tree's memory needs every camera's table too
            self.subscribe("tables", wire.kind_wildcard(run, "tables"), self._on_tables)
        self.tree_pub = self.publisher("tree", wire.tree_key(run))
        self._setup_points()
        # Warm up the frame path (first calls of numpy routines) outside any frame's budget.
        C, _ = assemble_cost_matrix(np.zeros((self.n, self.n)), np.ones(self.n, bool))
        wire.encode(wire.make_tree(run, 0, association_tree(C, self.first_level, self.cost)))
        if self.memory and not is_static(self.cost):
            fake = [(np.array([j]), np.ones(1)) for j in range(self.n)]  # nothing reconstructed
            association_tree(C + 1.0 - np.eye(self.n), self.first_level, self.cost, trusted=True,
                             memory=MatchMemory(fake, self.axes, self.cost, self.rays))
        self.mark_ready()
        self.token("ready", wire.ready_key(run, "coordinator", 0))
        self.log.info("ready: %d cameras, cost %s, first level %s, exchange %s", self.n, self.cost,
                      self.first_level, self.exchange)

    # ---- per frame ------------------------------------------------------------------------
    def _slot(self, t: int, due: int, budget: int) -> FrameRows | None:
        slot = self.slots.get(t)
        if slot is None:
            if t in self.built or t < self.oldest_kept:
                return None
            slot = self.slots[t] = FrameRows(np.zeros((self.n, self.n)), np.zeros(self.n, bool),
                                             due, budget, row_deadline(due, budget, self.deadline_ns),
                                             set(self.ready), frozenset(self.ready))
            self.newest = max(self.newest, t)
            self.wake_at(slot.deadline)
        return slot

    def _publish(self, t: int, tree: dict, missing: list[int], dis: int, rec: dict[str, int],
                 due: int, budget: int, t_assemble: int, t_tree: int, cpu0: int,
                 expected: frozenset[int] | None = None, partial_rows: list[int] = (),
                 reused_from: int | None = None) -> None:
        rec["tree_built"] = self.clock.now_ns()
        # Absent: not ready for the whole frame (down, restarting, or gone mid-frame); the
        # others missing were late.
        ready = self.ready if expected is None else self.ready & expected
        absent = [j for j in missing if j not in ready]
        msg = wire.make_tree(self.run, t, tree, missing, dis, due, budget,
                             stamps={k: v for k, v in rec.items() if k in wire.STAGES},
                             absent=absent, partial_rows=partial_rows, reused_from=reused_from)
        t0 = time.perf_counter_ns()
        payload = wire.encode(msg)
        t_encode = time.perf_counter_ns() - t0
        rec["tree_pub"] = self.clock.now_ns()  # after encoding: it lives in the report, not the message
        self.tree_pub.put(payload)
        row = self.records.row(t)
        if row is not None:
            row[:_RELAY_CPU] = [rec.get("frame_rx", 0), rec.get("rows_in", 0),
                                rec["tree_built"], rec["tree_pub"], t_assemble, t_tree, t_encode,
                                time.thread_time_ns() - cpu0]  # the relay's columns: as it relays
        self.rss_trace.tick(t)
        self.stats["trees"] += 1
        if missing:
            self.stats["trees_partial"] += 1

    def _build(self, t: int) -> None:
        cpu0 = time.thread_time_ns()
        slot = self.slots.pop(t)
        self.built.add(t)
        rec = slot.rec
        rec["rows_in"] = self.clock.now_ns()
        t0 = time.perf_counter_ns()
        if self.floor_tree is None:
            C, dis = assemble_cost_matrix(slot.rows, slot.reported)
            t1 = time.perf_counter_ns()
            tree = association_tree(C, self.first_level, self.cost, trusted=True,
                                    memory=self._memory(t, slot))
        else:
            dis, t1, tree = 0, t0, self.floor_tree
        t2 = time.perf_counter_ns()
        self.stats["disagreements"] += dis
        missing = [int(j) for j in np.flatnonzero(~slot.reported)]
        slot.flag_lacking_present_tables()
        self._publish(t, tree, missing, dis, rec, slot.due, slot.budget, t1 - t0, t2 - t1, cpu0,
                      slot.expected, slot.partial_rows)
        self._publish_points(t, tree)
        if self.rebuild_every > 1 and t % self.rebuild_every == 0:
            self._base_built(t, tree, missing, slot.partial_rows)
        if len(self.built) > 2 * KEEP_BUILT:
            cut = max(self.built) - KEEP_BUILT
            self.built = {f for f in self.built if f >= cut}
            self.oldest_kept = max(self.oldest_kept, cut)
            if self.relay is not None:
                self.relay.forget_before(cut)

    def _on_frame(self, key: str, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "frame", self.drops, run=self.run)
        if msg is None:
            return
        t, due, budget = msg["frame"], msg["due_ns"], msg["budget_ns"]
        if not self.gate.admit(t, rx, due):  # not a frame the sim can have sent: not the newest
            self.drops.drop("frame/future", f"frame {t}, newest {self.gate.newest}")
            return
        if self.static_tree is not None:
            if t in self.built:
                self.drops.drop("frame/duplicate", f"frame {t}")
                return
            self.built.add(t)
            rec = {"frame_pub": msg["stamps"].get("frame_pub", 0), "frame_rx": rx, "rows_in": rx}
            self._publish(t, self.static_tree, self.static_missing, 0, rec, due, budget, 0, 0,
                          time.thread_time_ns())
            self._tree_for_points(t, self.static_tree, due, budget)
            return
        if self.rebuild_every > 1 and t % self.rebuild_every:
            self._reuse(t, msg["stamps"].get("frame_pub", 0), rx, due, budget)
            return
        slot = self._slot(t, due, budget)
        if slot is None:
            self.drops.drop("frame/stale", f"frame {t}")
            return
        slot.rec["frame_pub"] = msg["stamps"].get("frame_pub", 0)
        slot.rec["frame_rx"] = rx
        if self.relay is not None and self.relay.pending(t):
            self.relay_due[t] = (due, budget)
            self.wake_at(self._relay_at(due, budget))

    def _on_rows(self, key: str, payload: bytes, rx: int) -> None:
        msg = wire.decode_or_drop(payload, "rows", self.drops, run=self.run, key=key, n_cameras=self.n)
        if msg is None:
            return
        t, cams = msg["frame"], msg["cams"]
        if msg["cost"] != self.cost:
            self.drops.drop("rows/cost", f"host {msg['cam']} sent {msg['cost']} rows, run uses {self.cost}")
            return
        if t > self.newest + AHEAD and self.newest >= 0:
            self.drops.drop("rows/unknown-frame", f"host {msg['cam']} frame {t}, newest {self.newest}")
            return
        if self.points_cfg is not None and not tree_from_rows(self.cost, self.rebuild_every, t):
            self._blob_rows(t, msg)  # the static or a reused tree: the rows carry the blobs only
            return
        slot = self._slot(t, msg["due_ns"], msg["budget_ns"])
        if slot is None:
            self.drops.drop("rows/late", f"host {msg['cam']} frame {t} (tree already built)")
            return
        if slot.reported[cams].any():
            self.drops.drop("rows/duplicate", f"host {msg['cam']} frame {t}")
            return
        slot.rows[cams] = msg["rows"]
        slot.reported[cams] = True
        self._take_blobs(t, msg)
        if msg["partial"]:
            slot.partial_rows.extend(cams)
        if msg["without"]:
            slot.without.append((cams, msg["without"]))
        slot.awaiting.difference_update(cams)
        self.stats["rows"] += len(cams)
        if not slot.awaiting:
            self._build(t)

    def on_deadline(self, now: int) -> int | None:
        """Build every tree whose deadline passed, release overdue bundles and the points of
        overdue blobs-only frames; the next deadline."""
        nxt = (self._blob_deadlines(now),
               run_due({t: self._relay_at(*w) for t, w in self.relay_due.items()}, now,
                       self._expire_relay),
               run_due({t: slot.deadline for t, slot in self.slots.items()}, now, self._build))
        return min((d for d in nxt if d is not None), default=None)

    def _expire_relay(self, t: int) -> None:
        """Frame ``t``'s relay deadline passed: its bundles go with the tables they have."""
        self._send_bundles(t, self.relay.expire(t), partial=True)
        self.relay_due.pop(t, None)

    @classmethod
    def from_inputs(cls, inputs: NodeInputs, _args: argparse.Namespace) -> Coordinator:
        spec, rig, p = inputs.spec, inputs.rig, inputs.spec.params
        return cls(rig.n_cameras, spec.run, p.cost, p.first_level, spec.exchange,
                   spec.deadline_ms, spec.startup_timeout_s, spec.floor,
                   spec.expected(rig.n_cameras), spec.history, memory=p.memory, rays=p.rays,
                   rebuild_every=p.rebuild_every, axes=rig.optical_axes,
                   relay_wait_ms=spec.relay_wait_ms, clock=inputs.clock,
                   points=points_config(spec, rig))


main = Coordinator.main
entry = Coordinator.entry


if __name__ == "__main__":
    entry()
