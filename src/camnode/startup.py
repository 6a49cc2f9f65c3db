"""A camnode process's start-up (:mod:`camnode.node`), then a warm-up of the frame path.

Start-up:
  1. compute V_j (SPEC §4); answer queries for it (``voxels/<j>``) and for what this process hosts
     (``host/<h>``); subscribe to its inputs and the trees (taken only from the coordinator's
     session, learnt from its ``alive`` token); declare ``alive/camnode/<j>``;
  2. wait for every camera of the rig to be alive (or the start-up timeout), fetch every voxel set
     and derive the overlap graph (SPEC §7) exactly as the offline run does;
  3. dynamic cost: subscribe to the tables the hosted cameras need — each neighbour process's
     ``tables/<h>`` (``--exchange mesh``) or this process's ``bundle/<h>`` from the coordinator's
     relay (``--exchange forward``); static cost: compute the static rows and answer the
     coordinator's query for them;
  4. once the coordinator's session is learnt (or the start-up timeout), declare
     ``ready/camnode/<j>``.
"""

from __future__ import annotations

import time

import numpy as np

from camnode.cost import cost_rows, static_row
from camnode.im_overlap import hosted_overlaps, load_solver
from camnode.partition import neighbours, overlap_counts, overlap_graph
from camsel import wire
from camsel.costs import is_static
from camsel.geometry import axis_sines_row


class StartUp:
    """The start-up half of :class:`camnode.node.CamNode` (a mixin: it uses the node's state)."""

    def _host_reply(self) -> bytes:
        return wire.encode(wire.make_host(self.run, self.ids, sorted(self.needs)))

    def _static_reply(self) -> bytes | None:
        if self.static_rows is None:
            return None
        return wire.encode(wire.make_rows(self.run, -1, self.ids, self.static_rows, self.cost))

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

    def _declare(self) -> None:
        """Step 1: voxel, host and report queryables, the subscriptions, the alive tokens."""
        run = self.run
        for j in self.ids:
            payload = wire.encode(wire.make_voxels(run, j, self.voxels[j]))
            self.queryable("voxels", wire.voxels_key(run, j), lambda p=payload: p)
        self.declare_reports()
        self.queryable("host", wire.host_key(run, self.host), self._host_reply)
        self.subscribe("control", wire.control_key(run), self._on_control)
        self.subscribe("tree", wire.tree_key(run), self._on_tree, from_role="coordinator")
        if not is_static(self.cost) or self.reconstruct != "off":  # static: the blobs only
            self.subscribe("input", wire.input_key(run, self.host), self._on_input)
            self.rows_pub = self.publisher("rows", wire.rows_key(run, self.host))
        if not is_static(self.cost):
            self.tables_pub = self.publisher("tables", wire.tables_key(run, self.host))
        self._everyone = self.presence("alive", wire.alive_wildcard(run, "camnode"),
                                       self._on_presence)
        self.presence("ready", wire.ready_wildcard(run, "camnode"), self._on_presence)
        for j in self.ids:
            self.token("alive", wire.alive_key(run, "camnode", j))

    def setup(self) -> None:
        """Steps 1–4 of the module docstring."""
        run = self.run
        self._declare()
        everyone = [wire.alive_key(run, "camnode", k) for k in self.expect]
        missing = self._everyone.wait_for(everyone, self.startup_timeout_s, self.stop)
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
            if is_static(self.cost):
                self.static_rows = np.stack([
                    static_row(j, self.voxels[j], {k: partition[k] for k in self.nbrs[j]},
                               self.sines[j]) for j in self.ids])
        if is_static(self.cost):
            self.queryable("rows", wire.rows_key(run, self.host), self._static_reply)
        else:
            self._subscribe_tables()
        self._warm_up()
        self._await_coordinator()
        self.mark_ready()  # start-up's CPU and memory: imports, session, voxel sets
        with self.lock:
            self.is_ready = True
        for j in self.ids:
            self.token("ready", wire.ready_key(run, "camnode", j))
        self.take_held_input()
        degrees = [len(self.nbrs[j]) for j in self.ids]
        self.log.info("ready: cameras %s, neighbours %d..%d, needs %d other cameras' tables, "
                      "cost %s, exchange %s", self.ids[:8], min(degrees), max(degrees),
                      len(self.needs), self.cost, self.exchange)

    def _await_coordinator(self) -> None:
        """Before the ready tokens (the sim plays once they are up): the coordinator's session,
        learnt from its alive token, so that its first tree and bundle are not refused as from
        another session (a coordinator not there yet is learnt whenever it comes)."""
        deadline = time.monotonic() + self.startup_timeout_s
        while not self.senders.wait_learnt("coordinator", 1, 0.2):
            if self.stop.is_set():  # a stop ends the wait
                return
            if time.monotonic() >= deadline:
                self.log.warning("start-up: no coordinator session learnt after %.1f s: its "
                                 "trees and bundles are refused until it is",
                                 self.startup_timeout_s)
                return

    def _subscribe_tables(self) -> None:
        """Step 3, dynamic cost: the neighbour tables, from their processes or the relay."""
        run = self.run
        if self.exchange == "forward":
            # The relay sends a process that needs every other camera's table the shared bundle
            # (coordinator.relay.dense_hosts, from the same host replies), any other its own.
            # With other cameras expected, a view of the hosts that lacks them all (the link to
            # the router flapping as 100 processes started on 2 cores: only its own reply came)
            # still subscribes: the shared bundle holds every table, so it is never wrong to
            # take, and a dense process left without it made partial rows for the whole take.
            self.subscribe("bundle", wire.bundle_key(run, self.host), self._on_bundle,
                           from_role="coordinator")
            others = {c for cams in self._hosts().values() for c in cams} - set(self.ids)
            if set(self.expect) - set(self.ids) and others <= self.needs:
                self.subscribe("bundle", wire.bundle_all_key(run), self._on_bundle,
                               from_role="coordinator")
            return
        hosts = self._hosts()
        for h in sorted(h for h, cams in hosts.items()
                        if h != self.host and self.needs.intersection(cams)):
            self.subscribe("tables", wire.tables_key(run, h), self._on_tables)

    def _warm_up(self) -> None:
        """Run the frame path once on a made-up frame, so the first real frame does not pay for
        first calls (lazy imports, numpy's first use of each routine) inside its budget. A
        static cost runs im_overlap only for a reconstructing take's identity labels."""
        if self.floor or (is_static(self.cost) and self.reconstruct != "identity"):
            return
        if self.assign == "global":
            load_solver()
        j = self.ids[0]
        centre = self.rig.T_wc[j] + 2.0 * self.rig.optical_axes[j]
        pred = centre + np.linspace(-0.2, 0.2, 12).reshape(4, 3)
        k = len(self.ids)
        res = hosted_overlaps(self.rig, self.ids, pred, self.sigma, np.full((3 * k, 2), 512.0),
                              np.arange(0, 3 * k + 1, 3), assign=self.assign)
        if is_static(self.cost):  # the identity labels' im_overlap only
            return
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
