"""Trees reused between builds (``--rebuild-every K``, docs/protocol.md §2): a frame t with
t % K ≠ 0 is sent the tree of its base frame t − t % K, as soon as that one is built."""

from __future__ import annotations

import time

import numpy as np

from coordinator.tree import association_tree


class Reuse:
    """The reuse half of :class:`coordinator.node.Coordinator` (a mixin on its state)."""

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
        rec.setdefault("rows_in", self.clock.now_ns())
        if base not in self.base_trees:
            # The base frame will not be built (the sim skipped it, or it is long gone): the
            # newest tree there is, which reused_from names; none yet: a tree of no rows.
            self.stats["trees_reused_fallback"] += 1
            if self.base_trees:
                base = max(self.base_trees)
            else:
                tree = association_tree(np.zeros((self.n, self.n)), self.first_level, self.cost)
                self._publish(t, tree, list(range(self.n)), 0, rec, due, budget, 0, 0, cpu0)
                self._tree_for_points(t, tree, due, budget)
                return
        tree, missing, partial_rows = self.base_trees[base]
        self._publish(t, tree, missing, 0, rec, due, budget, 0, 0, cpu0,
                      partial_rows=partial_rows, reused_from=base)
        self.stats["trees_reused"] += 1
        self._tree_for_points(t, tree, due, budget)

    def _base_built(self, t: int, tree: dict, missing: list[int], partial_rows: list[int]) -> None:
        """Keep a base frame's tree and send it for the frames that waited on it."""
        self.base_trees[t] = (tree, missing, list(partial_rows))
        for b in sorted(self.base_trees)[:-4]:  # a few, for frames that come late
            del self.base_trees[b]
        for f, rec, due, budget in self.held.pop(t, []):
            self._send_reused(f, t, rec, due, budget)
