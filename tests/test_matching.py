"""`--first-level matching`: level 0 by a maximum-weight matching on C (SPEC §8 shape)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from fractions import Fraction
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_tree import ref_levels, sym

from camsel import wire
from camsel.config import FIRST_LEVELS
from coordinator.tree import (
    _max_weight_matching,
    association_tree,
    first_level_greedy,
    first_level_matching,
    first_level_max,
    tree_to_json,
    validate_tree,
)


def total(groups) -> Fraction:
    """Exact level-0 total score (Fractions: no rounding in the comparison)."""
    return sum((Fraction(g["score"]) for g in groups), Fraction(0))


def brute_max(C: np.ndarray) -> Fraction:
    """The largest total weight over every matching of C, by exhaustive search (exact)."""
    n = C.shape[0]
    w = [[Fraction(float(C[i, k])) for k in range(n)] for i in range(n)]

    @cache
    def best(free: frozenset) -> Fraction:
        if len(free) < 2:
            return Fraction(0)
        i = min(free)
        rest = free - {i}
        out = best(rest)  # i unmatched
        for k in rest:
            out = max(out, w[i][k] + best(rest - {k}))
        return out

    return best(frozenset(range(n)))


def check_level0_shape(C: np.ndarray, groups: list[dict]) -> None:
    """⌈N/2⌉ groups, ⌊N/2⌋ pairs by smaller id, the odd camera alone last, scores = C exactly."""
    n = C.shape[0]
    assert len(groups) == (n + 1) // 2
    pairs = groups[: n // 2]
    assert all(len(g["children"]) == 2 and g["children"][0] < g["children"][1] for g in pairs)
    assert [g["children"][0] for g in pairs] == sorted(g["children"][0] for g in pairs)
    if n % 2:
        assert len(groups[-1]["children"]) == 1 and groups[-1]["score"] == 0.0
    assert sorted(a for g in groups for a in g["cameras"]) == list(range(n))
    for g in groups:
        assert g["cameras"] == g["children"]
        ch = g["children"]
        expect = float(C[ch[0], ch[1]]) if len(ch) == 2 else 0.0
        assert g["score"] == expect and type(g["score"]) is float


@st.composite
def cost_matrices(draw, max_n: int = 12):
    n = draw(st.integers(1, max_n))
    m = n * (n - 1) // 2
    kind = draw(st.sampled_from(["ties", "floats", "sparse", "magnitudes"]))
    if kind == "ties":          # many ties and zeros
        vals = draw(st.lists(st.sampled_from([0.0, 0.0, 1.0, 2.0, 0.5, 3.0]), min_size=m, max_size=m))
    elif kind == "floats":
        vals = draw(st.lists(st.floats(0, 1e6, allow_nan=False, allow_infinity=False),
                             min_size=m, max_size=m))
    elif kind == "sparse":      # mostly zeros: many cameras the matching leaves free
        vals = draw(st.lists(st.one_of(st.just(0.0), st.just(0.0), st.just(0.0),
                                       st.floats(0, 10, allow_nan=False)), min_size=m, max_size=m))
    else:                       # exponent spans past rustworkx's i128: the networkx path
        vals = draw(st.lists(st.sampled_from([0.0, 1e-300, 3e-200, 1.0, 7.5, 1e200, 5e-324]),
                             min_size=m, max_size=m))
    C = np.zeros((n, n))
    C[np.triu_indices(n, 1)] = vals
    return C + C.T


# --------------------------------------------------------------------------------------------
# properties

@settings(max_examples=300, deadline=None)
@given(C=cost_matrices(max_n=40))
def test_matching_never_below_greedy_or_max(C):
    m = first_level_matching(C)
    check_level0_shape(C, m)
    assert total(m) >= total(first_level_greedy(C))
    assert total(m) >= total(first_level_max(C))


@settings(max_examples=300, deadline=None)
@given(C=cost_matrices(max_n=8))
def test_matching_equals_brute_force_maximum(C):
    assert total(first_level_matching(C)) == brute_max(C)


@settings(max_examples=100, deadline=None)
@given(C=cost_matrices(max_n=30))
def test_whole_tree_complete_and_valid(C):
    n = C.shape[0]
    t = association_tree(C, "matching", "quality")
    validate_tree(t, n)
    assert t["first_level"] == "matching" and t["n_cameras"] == n
    assert json.loads(tree_to_json(t)) == t
    check_level0_shape(C, t["levels"][0])
    assert t["levels"][1:] == ref_levels(C, t["levels"][0])   # higher levels unchanged
    assert len(t["levels"][-1]) == 1
    assert sorted(t["levels"][-1][0]["cameras"]) == list(range(n))
    msg = wire.decode(wire.encode(wire.make_tree("r", 0, t)))  # the tree message accepts it
    wire.validate(msg, "tree", n)
    assert msg["tree"]["first_level"] == "matching"


@settings(max_examples=100, deadline=None)
@given(C=cost_matrices(max_n=30))
def test_both_engines_reach_the_same_optimum(C):
    n = C.shape[0]
    rows, cols = np.nonzero(np.triu(C, 1) > 0)
    w = C[rows, cols]
    if w.size and np.ptp(np.frexp(w)[1]) > 60:
        return  # beyond i128 for rustworkx: only the networkx path applies
    res = {e: _max_weight_matching(n, rows, cols, w, engine=e) for e in ("rustworkx", "networkx")}
    for pairs in res.values():
        flat = [a for p in pairs for a in p]
        assert len(flat) == len(set(flat)) and all(C[i, k] > 0 for i, k in pairs)
    tot = {e: sum((Fraction(float(C[i, k])) for i, k in p), Fraction(0)) for e, p in res.items()}
    assert tot["rustworkx"] == tot["networkx"]


# --------------------------------------------------------------------------------------------
# hand-worked cases

def test_4x4_greedy_strictly_worse():
    # c01=3 c02=2 c13=2, the rest 0. greedy: i=0 takes its best k=1 (3), then (2,3) with 0 → 3.
    # max: the largest c is c01=3 too → 3. matching: (0,2) + (1,3) = 4, the optimum.
    C = sym(4, {(0, 1): 3, (0, 2): 2, (1, 3): 2})
    assert total(first_level_greedy(C)) == 3 and total(first_level_max(C)) == 3
    t = association_tree(C, "matching")
    # Level 1: {0,2} vs {1,3}: max(c01=3, c03=0, c21=0, c23=0) = 3.
    assert t["levels"] == [
        [{"children": [0, 2], "cameras": [0, 2], "score": 2.0},
         {"children": [1, 3], "cameras": [1, 3], "score": 2.0}],
        [{"children": [0, 1], "cameras": [0, 2, 1, 3], "score": 3.0}],
    ]


def test_5x5_free_cameras_paired_in_index_order():
    # Only c34 > 0: the matching is {(3,4)}; 0, 1, 2 are free → (0,1) with 0, and 2 alone, last.
    C = sym(5, {(3, 4): 1.5})
    assert first_level_matching(C) == [
        {"children": [0, 1], "cameras": [0, 1], "score": 0.0},
        {"children": [3, 4], "cameras": [3, 4], "score": 1.5},
        {"children": [2], "cameras": [2], "score": 0.0},
    ]


def test_huge_exponent_span_stays_exact():
    # 1e300 beside 1e-300: ~2000-bit integers, past rustworkx's i128 → the networkx path.
    # Optimum: (1,2) + (4,5) + (0,3) = 1e300 + 2 + 1e-300, one tiny edge more than (1,2) + (4,5)
    # alone — a difference a float sum would round away, the exact integers do not.
    C = sym(6, {(0, 1): 1e-300, (2, 3): 1e-300, (1, 2): 1e300, (4, 5): 2.0, (0, 3): 1e-300})
    m = first_level_matching(C)
    assert total(m) == brute_max(C) == Fraction(1e300) + Fraction(2.0) + Fraction(1e-300)
    assert [g["children"] for g in m] == [[0, 3], [1, 2], [4, 5]]


def test_wide_integers_on_the_rustworkx_path():
    # Exponents 60 bits apart: 113-bit integer weights, still inside rustworkx's i128 budget.
    tiny = 2.0 ** -60
    C = sym(6, {(0, 1): 1.0, (1, 2): 1.0 + 2 ** -52, (0, 3): tiny, (2, 5): tiny, (4, 5): 0.75,
                (3, 4): 0.75})
    rows, cols = np.nonzero(np.triu(C, 1) > 0)
    for engine in ("rustworkx", "networkx"):
        pairs = _max_weight_matching(6, rows, cols, C[rows, cols], engine=engine)
        assert sum((Fraction(float(C[i, k])) for i, k in pairs), Fraction(0)) == brute_max(C)
    assert total(first_level_matching(C)) == brute_max(C)


def test_a_non_maximal_engine_result_is_caught(monkeypatch):
    # Two free cameras with c > 0 cannot happen with a maximum matching; if an engine ever
    # returned one, the pass refuses it instead of building a tree below the optimum.
    import coordinator.tree as tree_mod
    monkeypatch.setattr(tree_mod, "_max_weight_matching", lambda *a, **k: [])
    with pytest.raises(RuntimeError, match="c > 0"):
        first_level_matching(sym(2, {(0, 1): 1.0}))


@pytest.mark.parametrize("n", [1, 2, 3])
def test_small_and_all_zero(n):
    t = association_tree(np.zeros((n, n)), "matching")
    validate_tree(t, n)
    expect = {1: [[0]], 2: [[0, 1]], 3: [[0, 1], [2]]}[n]
    assert [g["children"] for g in t["levels"][0]] == expect
    assert all(g["score"] == 0.0 for g in t["levels"][0])


def test_option_is_known_everywhere():
    assert "matching" in FIRST_LEVELS
    from camsel_cli.cli import main
    with pytest.raises(SystemExit) as exc:  # argparse accepts it (then --help exits 0)
        main(["simulate", "--first-level", "matching", "--help"])
    assert exc.value.code == 0


def test_same_tree_in_every_process():
    # Heavy ties (many maximum matchings): the chosen one must not depend on hash seeds or on
    # the process; the tree's JSON is compared bit for bit across interpreters.
    code = ("import numpy as np, sys; from coordinator.tree import association_tree, tree_to_json\n"
            "r = np.random.default_rng(5); n = 41\n"
            "W = r.integers(0, 3, (n, n)).astype(float); W = np.triu(W, 1); C = W + W.T\n"
            "sys.stdout.write(tree_to_json(association_tree(C, 'matching')))\n")
    outs = set()
    for seed in ("0", "1", "12345"):
        env = {**os.environ, "PYTHONHASHSEED": seed}
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env=env, timeout=120, check=True)
        outs.add(res.stdout)
    assert len(outs) == 1
    validate_tree(json.loads(outs.pop()), 41)


@pytest.mark.integration
async def test_launch_equals_simulate_with_matching(tmp_path):
    # The coordinator's matching trees equal the offline run's bit for bit (real processes).
    from test_distributed import launch_lockstep_equals_simulate
    run_args = ["--cameras", "8", "--markers", "100", "--frames", "30", "--cost", "quality",
                "--first-level", "matching", "--seed", "3"]
    full = await launch_lockstep_equals_simulate(tmp_path, run_args, 30)
    assert all(t["first_level"] == "matching" for t in full["trees"])
