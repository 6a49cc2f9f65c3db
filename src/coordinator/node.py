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
sent with each frame id.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from camsel import profiling, wire
from camsel.errors import InputError
from camsel.runspec import DEADLINE_FRACTION, RELAY_FRACTION
from camsel.runtime import Node, NodeInputs, cpu_seconds, node_main, node_parser, rss_mb
from coordinator.assemble import assemble_cost_matrix
from coordinator.memory import MatchMemory
from coordinator.relay import SHARED, TableRelay
from coordinator.tree import association_tree

# Per-frame stamps the coordinator reports (SPEC §11), then its compute split (ns) and the CPU
# time of its thread for the frame's rows/tree (build_cpu_ns) and relaying (relay_cpu_ns).
COORD_STAGES = ("frame_rx", "rows_in", "tree_built", "tree_pub", "assemble_ns", "tree_ns",
                "encode_ns", "build_cpu_ns", "relay_cpu_ns", "bundle_pub")
_TREE_PUB, _RELAY_CPU, _BUNDLE_PUB = (COORD_STAGES.index(s)
                                      for s in ("tree_pub", "relay_cpu_ns", "bundle_pub"))
AHEAD = 64  # a row this many frames past the newest known frame is treated as bogus
KEEP_BUILT = 256  # frames remembered as built, to refuse their late rows


@dataclass
class FrameRows:
    rows: np.ndarray
    reported: np.ndarray
    due: int
    budget: int
    deadline: int
    awaiting: set[int] = field(default_factory=set)  # ready cameras whose row is not in yet
    expected: frozenset[int] = frozenset()  # the cameras ready when the frame was first seen
    partial_rows: list[int] = field(default_factory=list)  # rows made without some table
    rec: dict[str, int] = field(default_factory=dict)
    tables: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # --memory


class Coordinator(Node):
    """The I/O shell around assembly, the tree algorithms and the table relay."""

    role = "coordinator"

    def __init__(self, n: int, run: str, cost: str, first_level: str, exchange: str,
                 deadline_ms: float | None, startup_timeout_s: float, floor: bool = False,
                 expect: list[int] | None = None,
                 history: int = profiling.DEFAULT_HISTORY, *, memory: bool = False,
                 rays: int = 2, rebuild_every: int = 1, axes: np.ndarray | None = None,
                 relay_wait_ms: float | None = None) -> None:
        super().__init__("coordinator", run, exchange)
        self.memory, self.rays, self.rebuild_every = memory, rays, rebuild_every
        if memory and cost != "static" and axes is None:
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
        self.rss_ready_mb = 0.0
        self.rss_trace = profiling.RssTrace()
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
        try:
            j = int(wire.parse_role_id(key)[1])
        except (wire.WireError, ValueError):
            return
        if alive:
            self.ready.add(j)
            return
        self.ready.discard(j)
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
        counters = {**self.stats, **self.counters()}
        msg = wire.make_report(self.run, "coordinator", 0, counters, cpu_seconds(), rss_mb(),
                               COORD_STAGES, frames, table, cpu_ready_s=self.cpu_ready_s)
        return wire.encode({**msg, "rss_ready_mb": self.rss_ready_mb,
                            "rss_end_mb": profiling.vmrss_mb(),
                            "rss_trace": self.rss_trace.points(),
                            "history": self.records.capacity})

    def _static_tree(self) -> None:
        rows = np.zeros((self.n, self.n))
        reported = np.zeros(self.n, dtype=bool)
        for msg in self.query("rows", wire.kind_wildcard(self.run, "rows"), self.startup_timeout_s,
                              n_cameras=self.n):
            if msg["frame"] != -1 or msg["cost"] != "static":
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

    def _setup_relay(self) -> None:
        hosts: dict[int, tuple[list[int], list[int]]] = {}
        for msg in self.query_covering("host", wire.kind_wildcard(self.run, "host"),
                                       self.startup_timeout_s, lambda m: m["cams"],
                                       lambda: self.ready, n_cameras=self.n):
            hosts[msg["cam"]] = (msg["cams"], msg["needs"])
        self.host_of = {c: h for h, (cams, _) in hosts.items() for c in cams}
        relay = TableRelay(hosts, shared=True)
        self.bundle_pubs = {h: self.publisher("bundle", wire.bundle_all_key(self.run)
                                              if h == SHARED else wire.bundle_key(self.run, h))
                            for h in sorted(relay.sources)}
        self.relay = relay
        if relay.sources or self.memory:  # else no table goes anywhere (one process hosts all)
            self.subscribe("tables", wire.kind_wildcard(self.run, "tables"), self._on_tables)
        self.log.info("relay: %d camnode processes, %d get a bundle of their own, %d share one",
                      len(hosts), len(relay.sources) - (SHARED in relay.sources), len(relay.dense))

    def setup(self) -> None:
        run = self.run
        self.declare_reports()
        self.subscribe("control", wire.control_key(run), self._on_control)
        self.subscribe("frame", wire.frame_key(run), self._on_frame)
        if self.cost != "static":
            self.subscribe("rows", wire.kind_wildcard(run, "rows"), self._on_rows)
        presence = self.presence("ready", wire.ready_wildcard(run, "camnode"), self._on_presence)
        self.token("alive", wire.alive_key(run, "coordinator", 0))
        everyone = [wire.ready_key(run, "camnode", j) for j in self.expect]
        missing = presence.wait_for(everyone, self.startup_timeout_s, self.stop)
        if missing:
            self.log.warning("start-up: %d camera(s) not ready after %.1f s", len(missing),
                             self.startup_timeout_s)
        if self.cost == "static":
            self._static_tree()
        elif self.exchange == "forward":
            self._setup_relay()
        elif self.memory:  # mesh: the tree's memory needs every camera's table too
            self.subscribe("tables", wire.kind_wildcard(run, "tables"), self._on_tables)
        self.tree_pub = self.publisher("tree", wire.tree_key(run))
        # Warm up the frame path (first calls of numpy routines) outside any frame's budget.
        C, _ = assemble_cost_matrix(np.zeros((self.n, self.n)), np.ones(self.n, bool))
        wire.encode(wire.make_tree(run, 0, association_tree(C, self.first_level, self.cost)))
        if self.memory and self.cost != "static":
            fake = [(np.array([j]), np.ones(1)) for j in range(self.n)]  # nothing reconstructed
            association_tree(C + 1.0 - np.eye(self.n), self.first_level, self.cost, trusted=True,
                             memory=MatchMemory(fake, self.axes, self.cost, self.rays))
        self.cpu_ready_s = cpu_seconds()
        self.rss_ready_mb = profiling.vmrss_mb()
        self.token("ready", wire.ready_key(run, "coordinator", 0))
        self.log.info("ready: %d cameras, cost %s, first level %s, exchange %s", self.n, self.cost,
                      self.first_level, self.exchange)

    # ---- per frame ------------------------------------------------------------------------
    def _slot(self, t: int, due: int, budget: int) -> FrameRows | None:
        slot = self.slots.get(t)
        if slot is None:
            if t in self.built or t < self.oldest_kept:
                return None
            wait = self.deadline_ns if self.deadline_ns is not None \
                else int(DEADLINE_FRACTION * budget)
            slot = self.slots[t] = FrameRows(np.zeros((self.n, self.n)), np.zeros(self.n, bool),
                                             due, budget, due + wait, set(self.ready),
                                             frozenset(self.ready))
            self.newest = max(self.newest, t)
            self.wake_at(slot.deadline)
        return slot

    def _publish(self, t: int, tree: dict, missing: list[int], dis: int, rec: dict[str, int],
                 due: int, budget: int, t_assemble: int, t_tree: int, cpu0: int,
                 expected: frozenset[int] | None = None, partial_rows: list[int] = (),
                 reused_from: int | None = None) -> None:
        rec["tree_built"] = wire.now_ns()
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
        rec["tree_pub"] = wire.now_ns()  # after encoding: it lives in the report, not the message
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
        rec["rows_in"] = wire.now_ns()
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
        self._publish(t, tree, missing, dis, rec, slot.due, slot.budget, t1 - t0, t2 - t1, cpu0,
                      slot.expected, slot.partial_rows)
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
        if self.static_tree is not None:
            if t in self.built:
                self.drops.drop("frame/duplicate", f"frame {t}")
                return
            self.built.add(t)
            rec = {"frame_pub": msg["stamps"].get("frame_pub", 0), "frame_rx": rx, "rows_in": rx}
            self._publish(t, self.static_tree, self.static_missing, 0, rec, due, budget, 0, 0,
                          time.thread_time_ns())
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

    # ---- reuse (--rebuild-every K) -----------------------------------------------------------
    def _reuse(self, t: int, frame_pub: int, rx: int, due: int, budget: int) -> None:
        """A frame between two builds: the tree of frame t − t % K, at once or, while that one
        is still being built, right after it."""
        if t in self.built or t < self.oldest_kept:
            self.drops.drop("frame/duplicate", f"frame {t}")
            return
        self.built.add(t)  # no rows for it are awaited: any that come are late
        self.newest = max(self.newest, t)
        base = t - t % self.rebuild_every
        rec = {"frame_pub": frame_pub, "frame_rx": rx}
        if base in self.slots:
            self.held.setdefault(base, []).append((t, rec, due, budget))
        else:
            self._send_reused(t, base, rec, due, budget)

    def _send_reused(self, t: int, base: int, rec: dict[str, int], due: int, budget: int) -> None:
        cpu0 = time.thread_time_ns()
        rec.setdefault("rows_in", wire.now_ns())
        if base not in self.base_trees:
            # The base frame will not be built (the sim skipped it, or it is long gone): the
            # newest tree there is, which reused_from names; none yet: a tree of no rows.
            self.stats["trees_reused_fallback"] += 1
            if self.base_trees:
                base = max(self.base_trees)
            else:
                tree = association_tree(np.zeros((self.n, self.n)), self.first_level, self.cost)
                self._publish(t, tree, list(range(self.n)), 0, rec, due, budget, 0, 0, cpu0)
                return
        tree, missing, partial_rows = self.base_trees[base]
        self._publish(t, tree, missing, 0, rec, due, budget, 0, 0, cpu0,
                      partial_rows=partial_rows, reused_from=base)
        self.stats["trees_reused"] += 1

    def _base_built(self, t: int, tree: dict, missing: list[int], partial_rows: list[int]) -> None:
        """Keep a base frame's tree and send it for the frames that waited on it."""
        self.base_trees[t] = (tree, missing, list(partial_rows))
        for b in sorted(self.base_trees)[:-4]:  # a few, for frames that come late
            del self.base_trees[b]
        for f, rec, due, budget in self.held.pop(t, []):
            self._send_reused(f, t, rec, due, budget)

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
        slot = self._slot(t, msg["due_ns"], msg["budget_ns"])
        if slot is None:
            self.drops.drop("rows/late", f"host {msg['cam']} frame {t} (tree already built)")
            return
        if slot.reported[cams].any():
            self.drops.drop("rows/duplicate", f"host {msg['cam']} frame {t}")
            return
        slot.rows[cams] = msg["rows"]
        slot.reported[cams] = True
        if msg["partial"]:
            slot.partial_rows.extend(cams)
        slot.awaiting.difference_update(cams)
        self.stats["rows"] += len(cams)
        if not slot.awaiting:
            self._build(t)

    # ---- memory of matches (--memory) ---------------------------------------------------------
    def _keep_tables(self, t: int, msg: dict) -> None:
        """Keep a process's tables of frame t in its slot until the tree is built. They come
        before its rows over the same session, so they are in when the rows complete the frame."""
        if self.rebuild_every > 1 and t % self.rebuild_every:
            return  # a frame that reuses its base frame's tree builds nothing
        slot = self._slot(t, msg["due_ns"], msg["budget_ns"])
        if slot is None:
            return
        tables = wire.split_tables(msg)
        if any(c in slot.tables for c in tables):  # the first copy of a frame's table stands
            self.drops.drop("tables/duplicate", f"host {msg['cam']} frame {t}")
            return
        slot.tables.update(tables)

    def _memory(self, t: int, slot: FrameRows) -> MatchMemory | None:
        if not self.memory:
            return None
        lost = [j for j in range(self.n) if j not in slot.tables]
        if lost:  # scored as empty tables: those cameras identify nothing
            self.drops.drop("tables/missing", f"frame {t}: no table of camera(s) {lost}")
        return MatchMemory([slot.tables.get(j) for j in range(self.n)], self.axes, self.cost,
                           self.rays)

    # ---- relay (forward exchange) -----------------------------------------------------------
    def _send_bundles(self, t: int, bundles: list, partial: bool = False) -> None:
        due, budget = self.relay_due.get(t, (0, 1))
        for dest, cams, entries in bundles:
            msg = wire.make_bundle(self.run, t, dest, cams, [e[0] for e in entries],
                                   [e[1] for e in entries], [e[2] for e in entries],
                                   [e[3] for e in entries], due, budget)
            self.bundle_pubs[dest].put(wire.encode(msg))
            self.stats["bundles"] += 1
            self.stats["bundles_partial"] += partial
        if bundles:
            row = self.records.row(t)
            if row is not None:
                row[_BUNDLE_PUB] = wire.now_ns()
        if not self.relay.pending(t):
            self.relay_due.pop(t, None)

    def _relay_hosts(self, t: int) -> set[int]:
        """The camnode processes whose tables frame t's bundles wait for: those with a camera
        ready when the frame was first seen here and still ready. A camera that became ready
        later got no input of that frame from the sim and sends no table for it."""
        slot = self.slots.get(t)
        cams = self.ready if slot is None else slot.expected & self.ready
        return {self.host_of[c] for c in cams if c in self.host_of}

    def _on_tables(self, key: str, payload: bytes, rx: int) -> None:
        cpu0 = time.thread_time_ns()
        msg = wire.decode_or_drop(payload, "tables", self.drops, run=self.run, key=key,
                                  n_cameras=self.n)
        if msg is None:
            return
        t = msg["frame"]
        if t in self.built or t < self.oldest_kept:
            self.drops.drop("tables/late", f"host {msg['cam']} frame {t}")
            return
        if t > self.newest + AHEAD and self.newest >= 0:  # bogus: relay state for no frame
            self.drops.drop("tables/future", f"host {msg['cam']} frame {t}, newest {self.newest}")
            return
        if self.memory:
            self._keep_tables(t, msg)
        if self.relay is None:
            return
        self.relay_due.setdefault(t, (msg["due_ns"], msg["budget_ns"]))
        if self.relay.pending(t):
            self.wake_at(self._relay_at(msg["due_ns"], msg["budget_ns"]))
        pub = msg["stamps"].get("table_pub", 0)
        entries = {c: (table, nc, npb, pub) for (c, table), nc, npb in zip(
            wire.split_tables(msg).items(), msg["n_certain"], msg["n_probable"], strict=True)}
        self._send_bundles(t, self.relay.add(t, msg["cam"], entries, self._relay_hosts(t)))
        row = self.records.row(t)
        if row is not None:
            row[_RELAY_CPU] += time.thread_time_ns() - cpu0

    def _relay_at(self, due: int, budget: int) -> int:
        """When the relay sends a frame's bundles with what it has (stamp clock, ns)."""
        return due + (self.relay_wait_ns if self.relay_wait_ns is not None
                      else int(RELAY_FRACTION * budget))

    def on_deadline(self, now: int) -> int | None:
        """Build every tree whose deadline passed, release overdue bundles; the next deadline."""
        nxt = None
        for t, (due, budget) in list(self.relay_due.items()):
            at = self._relay_at(due, budget)
            if at <= now:
                self._send_bundles(t, self.relay.expire(t), partial=True)
                self.relay_due.pop(t, None)
            elif nxt is None or at < nxt:
                nxt = at
        for t in sorted(self.slots):
            slot = self.slots[t]
            if slot.deadline <= now:
                self._build(t)
            elif nxt is None or slot.deadline < nxt:
                nxt = slot.deadline
        return nxt


def build_parser() -> argparse.ArgumentParser:
    """``--spec FILE`` (the run's settings), router and credentials."""
    return node_parser("coordinator", __doc__)


def _build(inputs: NodeInputs, _args: argparse.Namespace) -> Coordinator:
    spec, rig, p = inputs.spec, inputs.rig, inputs.spec.params
    return Coordinator(rig.n_cameras, spec.run, p.cost, p.first_level, spec.exchange,
                       spec.deadline_ms, spec.startup_timeout_s, spec.floor,
                       spec.expected(rig.n_cameras), spec.history, memory=p.memory, rays=p.rays,
                       rebuild_every=p.rebuild_every, axes=rig.optical_axes,
                       relay_wait_ms=spec.relay_wait_ms)


def main(argv: list[str] | None = None) -> int:
    return node_main(build_parser(), argv, _build)


if __name__ == "__main__":
    sys.exit(main())
