"""Coordinator benchmarks (SPEC §8 tree, cost matrix assembly) for bench/core.py."""

from __future__ import annotations

import numpy as np

from camsel import wire
from coordinator.assemble import assemble_cost_matrix
from coordinator.tree import association_tree

_N = 200
_rng = np.random.default_rng(20100)
_A = _rng.random((_N, _N))
_C = _A + _A.T                      # random symmetric non-negative costs
np.fill_diagonal(_C, 0.0)
_REPORTED = _rng.random(_N) < 0.95  # a few rows missed the deadline



def _coordinator_frame() -> bytes:
    """The coordinator's own work for one frame (issue 4 target: < 1 ms at N = 200)."""
    C, dis = assemble_cost_matrix(_C, _REPORTED)
    tree = association_tree(C, "greedy", "quantity", trusted=True)
    missing = np.flatnonzero(~_REPORTED).tolist()
    return wire.encode(wire.make_tree("bench", 0, tree, missing, dis))


CASES = [
    ("tree greedy N=200", lambda: association_tree(_C, "greedy"), 2.0),
    ("tree max N=200", lambda: association_tree(_C, "max"), 2.0),
    ("assemble N=200", lambda: assemble_cost_matrix(_C, _REPORTED), 1.0),
    ("coordinator frame N=200 (assemble + tree + encode)", _coordinator_frame, 1.0),
]
