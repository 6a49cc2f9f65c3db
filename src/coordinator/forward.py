"""The coordinator's table relay (forward exchange, :mod:`coordinator.relay`) and the tables it
keeps for the memory of matches (``--memory``, :mod:`coordinator.memory`): the halves of
:class:`coordinator.node.Coordinator` that take the camnodes' ``tables`` messages."""

from __future__ import annotations

import time

from camsel import wire
from camsel.runspec import RELAY_FRACTION
from coordinator.frames import _BUNDLE_PUB, _RELAY_CPU, AHEAD, FrameRows
from coordinator.memory import MatchMemory
from coordinator.relay import SHARED, TableRelay


class Tables:
    """The table-taking half of :class:`coordinator.node.Coordinator` (a mixin on its state)."""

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
                row[_BUNDLE_PUB] = self.clock.now_ns()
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
