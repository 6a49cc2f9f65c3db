"""Coordinator benchmarks (SPEC §8 tree, cost matrix assembly) for bench/core.py."""

from __future__ import annotations

import numpy as np

from coordinator.assemble import assemble_cost_matrix
from coordinator.tree import association_tree

_N = 200
_rng = np.random.default_rng(20100)
_A = _rng.random((_N, _N))
_C = _A + _A.T                      # random symmetric non-negative costs
np.fill_diagonal(_C, 0.0)
_REPORTED = _rng.random(_N) < 0.95  # a few rows missed the deadline

CASES = [
    ("tree greedy N=200", lambda: association_tree(_C, "greedy"), 2.0),
    ("tree max N=200", lambda: association_tree(_C, "max"), 2.0),
    ("assemble N=200", lambda: assemble_cost_matrix(_C, _REPORTED), 1.0),
]
