"""Association tree (SPEC §8), cost matrix checks and assembly, and `camsel tree`."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import camsel_cli.cli
from camsel.errors import InputError
from coordinator.assemble import assemble_cost_matrix
from coordinator.tree import (
    association_tree,
    first_level_greedy,
    first_level_max,
    levels_association,
    tree_from_json,
    tree_to_json,
    validate_cost_matrix,
    validate_tree,
)


def sym(n: int, upper: dict[tuple[int, int], float]) -> np.ndarray:
    """Symmetric n×n matrix from its upper-triangle entries {(i, k): c(i,k)}, the rest 0."""
    C = np.zeros((n, n))
    for (i, k), v in upper.items():
        C[i, k] = C[k, i] = v
    return C


def grp(children, cameras, score):
    return {"children": children, "cameras": cameras, "score": float(score)}


# --------------------------------------------------------------------------------------------
# hand-worked examples

# 4 cameras: c01=1 c02=2 c03=0 c12=9 c13=3 c23=4.
C4 = sym(4, {(0, 1): 1, (0, 2): 2, (0, 3): 0, (1, 2): 9, (1, 3): 3, (2, 3): 4})


def test_4x4_greedy():
    # i=0: c01=1, c02=2, c03=0 → k=2, score 2. i=1: only 3 is unpaired above it → (1,3), 3.
    # Level 1: {0,2} vs {1,3}: max(c01=1, c03=0, c21=9, c23=4) = 9.
    t = association_tree(C4, "greedy")
    assert t["levels"] == [
        [grp([0, 2], [0, 2], 2), grp([1, 3], [1, 3], 3)],
        [grp([0, 1], [0, 2, 1, 3], 9)],
    ]
    assert t["n_cameras"] == 4 and t["first_level"] == "greedy" and t["cost"] == "quantity"


def test_4x4_max():
    # Largest c is c12=9 → (1,2). Left {0,3}: (0,3) with c03=0 (zero scores still pair).
    # Level 1: {1,2} vs {0,3}: max(c10=1, c13=3, c20=2, c23=4) = 4.
    t = association_tree(C4, "max")
    assert t["levels"] == [
        [grp([1, 2], [1, 2], 9), grp([0, 3], [0, 3], 0)],
        [grp([0, 1], [1, 2, 0, 3], 4)],
    ]


# 5 cameras (odd N, and a level where a group passes up alone).
C5 = sym(5, {(0, 1): 5, (0, 2): 1, (0, 3): 0, (0, 4): 2,
             (1, 2): 0, (1, 3): 7, (1, 4): 0,
             (2, 3): 3, (2, 4): 6,
             (3, 4): 1})


def test_5x5_greedy():
    # Level 0: i=0: c01=5 c02=1 c03=0 c04=2 → (0,1) 5. i=2: c23=3 c24=6 → (2,4) 6.
    #   i=3: the only k > 3 (4) is paired → 3 alone. Order = order formed: (0,1), (2,4), [3].
    # Level 1 over G0={0,1}, G1={2,4}, G2={3}:
    #   s(G0,G1) = max(c02=1, c04=2, c12=0, c14=0) = 2; s(G0,G2) = max(c03=0, c13=7) = 7
    #   g=0 → h=2 (7), cameras [0,1,3]; g=1 has no unmerged h > 1 → passes up alone.
    # Level 2: {0,1,3} vs {2,4}: max(1, 2, 0, 0, c32=3, c34=1) = 3.
    t = association_tree(C5, "greedy")
    assert t["levels"] == [
        [grp([0, 1], [0, 1], 5), grp([2, 4], [2, 4], 6), grp([3], [3], 0)],
        [grp([0, 2], [0, 1, 3], 7), grp([1], [2, 4], 0)],
        [grp([0, 1], [0, 1, 3, 2, 4], 3)],
    ]


def test_5x5_max():
    # Level 0: largest c13=7 → (1,3); of {0,2,4}: c02=1 c04=2 c24=6 → (2,4); 0 left, last.
    # Level 1 over M0={1,3}, M1={2,4}, M2={0}:
    #   s(M0,M1) = max(c12=0, c14=0, c32=3, c34=1) = 3; s(M0,M2) = max(c10=5, c30=0) = 5
    #   g=0 → h=2 (5), cameras [1,3,0]; g=1 alone.
    # Level 2: {1,3,0} vs {2,4}: max(0, 0, 3, 1, c02=1, c04=2) = 3.
    t = association_tree(C5, "max")
    assert t["levels"] == [
        [grp([1, 3], [1, 3], 7), grp([2, 4], [2, 4], 6), grp([0], [0], 0)],
        [grp([0, 2], [1, 3, 0], 5), grp([1], [2, 4], 0)],
        [grp([0, 1], [1, 3, 0, 2, 4], 3)],
    ]


# 6 cameras with ties.
C6 = sym(6, {(0, 1): 1, (0, 2): 1, (0, 3): 2, (0, 4): 2, (0, 5): 0,
             (1, 2): 2, (1, 3): 0, (1, 4): 0, (1, 5): 2,
             (2, 3): 0, (2, 4): 0, (2, 5): 3,
             (3, 4): 2, (3, 5): 0,
             (4, 5): 1})


def test_6x6_greedy_ties_smallest_k():
    # i=0: c03 = c04 = 2 tie → smallest k = 3. i=1: of {2,4,5}: c12 = c15 = 2 tie → k = 2.
    # i=4: (4,5) with c45=1. (c25=3 is never seen by greedy: 2 is taken by 1.)
    # Level 1 over G0={0,3}, G1={1,2}, G2={4,5}:
    #   s(G0,G1) = max(c01=1, c02=1, c31=0, c32=0) = 1
    #   s(G0,G2) = max(c04=2, c05=0, c34=2, c35=0) = 2
    #   g=0 → h=2 (2), cameras [0,3,4,5]; g=1 alone.
    # Level 2: {0,3,4,5} vs {1,2}: c51=2, c52=3 are the largest → 3.
    assert first_level_greedy(C6) == [grp([0, 3], [0, 3], 2), grp([1, 2], [1, 2], 2),
                                      grp([4, 5], [4, 5], 1)]
    t = association_tree(C6, "greedy", cost="static")
    assert t["cost"] == "static"
    assert t["levels"][1:] == [
        [grp([0, 2], [0, 3, 4, 5], 2), grp([1], [1, 2], 0)],
        [grp([0, 1], [0, 3, 4, 5, 1, 2], 3)],
    ]


def test_6x6_max_ties_lexicographic():
    # Largest c25=3 → (2,5). Left {0,1,3,4}: value 2 at (0,3), (0,4), (3,4) → lexicographically
    # smallest (0,3). Left {1,4}: (1,4) with 0.
    # Level 1 over M0={2,5}, M1={0,3}, M2={1,4}:
    #   s(M0,M1) = max(c20=1, c23=0, c50=0, c53=0) = 1
    #   s(M0,M2) = max(c21=2, c24=0, c51=2, c54=1) = 2
    #   g=0 → h=2 (2), cameras [2,5,1,4]; g=1 alone.
    # Level 2: {2,5,1,4} vs {0,3}: c40 = c43 = 2 largest → 2.
    assert first_level_max(C6) == [grp([2, 5], [2, 5], 3), grp([0, 3], [0, 3], 2),
                                   grp([1, 4], [1, 4], 0)]
    t = association_tree(C6, "max")
    assert t["levels"][1:] == [
        [grp([0, 2], [2, 5, 1, 4], 2), grp([1], [0, 3], 0)],
        [grp([0, 1], [2, 5, 1, 4, 0, 3], 2)],
    ]


def test_max_tie_prefers_smaller_i_over_smaller_k():
    # c03 = c12 = 5 tie: (0,3) < (1,2) lexicographically, although 2 < 3.
    C = sym(4, {(0, 3): 5, (1, 2): 5, (0, 1): 1})
    assert first_level_max(C) == [grp([0, 3], [0, 3], 5), grp([1, 2], [1, 2], 5)]


def test_higher_level_tie_smallest_h():
    # Level 0 greedy: i=0: c01=5 beats c02=c04=4 → (0,1); then (2,3) 5 and (4,5) 5.
    # Level 1: s(G0,G1) = c02 = 4, s(G0,G2) = c04 = 4 tie → h = 1; G2 passes up alone.
    # Level 2: {0,1,2,3} vs {4,5}: c04 = 4.
    C = sym(6, {(0, 1): 5, (2, 3): 5, (4, 5): 5, (0, 2): 4, (0, 4): 4})
    t = association_tree(C)
    assert t["levels"][1] == [grp([0, 1], [0, 1, 2, 3], 4), grp([2], [4, 5], 0)]
    assert t["levels"][2] == [grp([0, 1], [0, 1, 2, 3, 4, 5], 4)]


@pytest.mark.parametrize("first", ["greedy", "max"])
def test_all_zero_5(first):
    # Every score ties at 0: greedy and max both pair (0,1), (2,3), leave 4; zero scores merge.
    t = association_tree(np.zeros((5, 5)), first)
    assert t["levels"] == [
        [grp([0, 1], [0, 1], 0), grp([2, 3], [2, 3], 0), grp([4], [4], 0)],
        [grp([0, 1], [0, 1, 2, 3], 0), grp([2], [4], 0)],
        [grp([0, 1], [0, 1, 2, 3, 4], 0)],
    ]


@pytest.mark.parametrize("first", ["greedy", "max"])
def test_n1_and_n2(first):
    assert association_tree([[7.0]], first)["levels"] == [[grp([0], [0], 0)]]
    assert association_tree([[0, 3.5], [3.5, 0]], first)["levels"] == [[grp([0, 1], [0, 1], 3.5)]]


def test_n3():
    # c01=1 c02=2 c12=5.
    C = sym(3, {(0, 1): 1, (0, 2): 2, (1, 2): 5})
    # greedy: 0 takes 2 (2); 1 has no free k > 1 → alone. Level 1: max(c01=1, c21=5) = 5.
    assert association_tree(C, "greedy")["levels"] == [
        [grp([0, 2], [0, 2], 2), grp([1], [1], 0)], [grp([0, 1], [0, 2, 1], 5)]]
    # max: (1,2) 5, 0 left over, last. Level 1: max(c10=1, c20=2) = 2.
    assert association_tree(C, "max")["levels"] == [
        [grp([1, 2], [1, 2], 5), grp([0], [0], 0)], [grp([0, 1], [1, 2, 0], 2)]]


def test_diagonal_ignored_and_scores_are_floats():
    C = C5.copy()
    np.fill_diagonal(C, [100, np.nan, 3, np.inf, -1])
    assert association_tree(C) == association_tree(C5)
    for level in association_tree(C5)["levels"]:
        for g in level:
            assert type(g["score"]) is float
            assert all(type(c) is int for c in g["children"] + g["cameras"])


def test_levels_association_alone():
    level0 = first_level_greedy(C5)
    assert levels_association(C5, level0) == association_tree(C5)["levels"][1:]
    assert levels_association([[0.0]], [grp([0], [0], 0)]) == []
    with pytest.raises(InputError):
        levels_association(C5, level0[:2])


def test_bad_options():
    with pytest.raises(InputError):
        association_tree(C4, "best")
    with pytest.raises(InputError):
        association_tree(C4, cost="dynamic")


# --------------------------------------------------------------------------------------------
# cost matrix validation

@pytest.mark.parametrize("bad, word", [
    ([], "2-D"),
    (np.zeros((0, 0)), "empty"),
    ([1.0, 2.0], "2-D"),
    (np.zeros((2, 3)), "square"),
    ([[0, 1], [2, 0]], "symmetric"),
    ([[0, -1], [-1, 0]], "negative"),
    ([[0, np.nan], [np.nan, 0]], "non-finite"),
    ([[0, np.inf], [np.inf, 0]], "non-finite"),
    ([[0, 1], [1]], "numeric"),
    ([["a", "b"], ["c", "d"]], "numeric"),
])
def test_validate_cost_matrix_rejects(bad, word):
    with pytest.raises(InputError, match=word) as err:
        validate_cost_matrix(bad)
    assert "\n" not in str(err.value)


def test_validate_cost_matrix_tolerance():
    a = 1e6
    C = np.array([[0, a], [a * (1 + 5e-13), 0]])
    out = validate_cost_matrix(C)
    assert out[0, 1] == out[1, 0] == a  # the upper triangle wins
    with pytest.raises(InputError):
        validate_cost_matrix(np.array([[0, a], [a * (1 + 1e-11), 0]]))
    out = validate_cost_matrix(np.array([[5.0, -0.0], [-0.0, 5.0]]))
    assert np.array_equal(out, np.zeros((2, 2))) and not np.signbit(out).any()


# --------------------------------------------------------------------------------------------
# slow literal reference (SPEC §8 read word for word) and properties

def ref_tree(C, first_level):
    n = len(C)
    c = [[float(C[i][k]) for k in range(n)] for i in range(n)]
    level0 = []
    if first_level == "greedy":
        paired = set()
        for i in range(n):
            if i in paired:
                continue
            best = None
            for k in range(i + 1, n):
                if k not in paired and (best is None or c[i][k] > c[i][best]):
                    best = k
            if best is None:
                level0.append(grp([i], [i], 0))
            else:
                paired |= {i, best}
                level0.append(grp([i, best], [i, best], c[i][best]))
    else:
        free = list(range(n))
        while len(free) >= 2:
            best = None
            for a in range(len(free)):
                for b in range(a + 1, len(free)):
                    i, k = free[a], free[b]
                    if best is None or c[i][k] > c[best[0]][best[1]]:
                        best = (i, k)
            i, k = best
            level0.append(grp([i, k], [i, k], c[i][k]))
            free.remove(i)
            free.remove(k)
        if free:
            level0.append(grp([free[0]], [free[0]], 0))
    return {"n_cameras": n, "first_level": first_level, "cost": "quantity",
            "levels": [level0, *ref_levels(C, level0)]}


def ref_levels(C, level0):
    """The levels above ``level0`` (SPEC §8 element_scan), read word for word, cell by cell."""
    n = len(C)
    c = [[float(C[i][k]) for k in range(n)] for i in range(n)]
    levels = [level0]
    while len(levels[-1]) > 1:
        prev, level, merged = levels[-1], [], set()
        for g in range(len(prev)):
            if g in merged:
                continue
            merged.add(g)
            best, best_s = None, None
            for h in range(g + 1, len(prev)):
                if h in merged:
                    continue
                s = max(c[a][b] for a in prev[g]["cameras"] for b in prev[h]["cameras"])
                if best is None or s > best_s:
                    best, best_s = h, s
            if best is None:
                level.append(grp([g], list(prev[g]["cameras"]), 0))
            else:
                merged.add(best)
                level.append(grp([g, best], prev[g]["cameras"] + prev[best]["cameras"], best_s))
        levels.append(level)
    return levels[1:]


@st.composite
def cost_matrices(draw):
    n = draw(st.integers(1, 40))
    m = n * (n - 1) // 2
    if draw(st.booleans()):   # many ties and zeros
        vals = draw(st.lists(st.sampled_from([0.0, 0.0, 1.0, 2.0, 0.5]), min_size=m, max_size=m))
    else:
        vals = draw(st.lists(st.floats(0, 1e6, allow_nan=False, allow_infinity=False),
                             min_size=m, max_size=m))
    C = np.zeros((n, n))
    C[np.triu_indices(n, 1)] = vals
    return C + C.T


@settings(max_examples=150, deadline=None)
@given(C=cost_matrices(), first=st.sampled_from(["greedy", "max"]))
def test_properties(C, first):
    n = C.shape[0]
    t = association_tree(C, first)
    validate_tree(t, n)
    assert json.loads(tree_to_json(t)) == t
    below = None
    for level in t["levels"]:
        cams = [a for g in level for a in g["cameras"]]
        assert sorted(cams) == list(range(n))             # every camera once per level
        kids = sorted(c for g in level for c in g["children"])
        assert kids == list(range(n if below is None else len(below)))  # each index once
        for g in level:
            ch = g["children"]
            if below is None:
                assert g["cameras"] == ch
                expect = C[ch[0], ch[1]] if len(ch) == 2 else 0.0
            else:
                assert g["cameras"] == [a for c in ch for a in below[c]["cameras"]]
                expect = (C[np.ix_(below[ch[0]]["cameras"], below[ch[1]]["cameras"])].max()
                          if len(ch) == 2 else 0.0)
            assert g["score"] == expect
        below = level
    assert len(t["levels"][-1]) == 1 and sorted(t["levels"][-1][0]["cameras"]) == list(range(n))
    assert t == ref_tree(C, first)


def test_many_rows_sharing_a_best_camera():
    # c(r,k) = max(r,k): every row's best is the last camera, so each max pairing makes many rows
    # recompute (the batched path); a dominant camera 7 does the same once.
    n = 60
    idx = np.arange(n)
    C = np.maximum(idx[:, None], idx[None, :]).astype(float)
    np.fill_diagonal(C, 0.0)
    D = np.random.default_rng(3).random((n, n))
    D = D + D.T
    D[7, :] = D[:, 7] = 10.0
    for M in (C, D):
        for first in ("greedy", "max"):
            assert association_tree(M, first) == ref_tree(M, first)


# --------------------------------------------------------------------------------------------
# tree validation and JSON

def test_validate_tree_rejects_broken_trees():
    good = association_tree(C5)
    validate_tree(good, 5)
    validate_tree({**good, "frame": 3, "missing": [1]})  # extra top-level keys are fine
    breakers = [
        lambda t: t.pop("levels"),
        lambda t: t.update(n_cameras=True),
        lambda t: t.update(first_level="best"),
        lambda t: t.update(cost="dynamic"),
        lambda t: t.update(levels=[]),
        lambda t: t["levels"].append([]),
        lambda t: t["levels"].pop(),                                 # last level has 2 groups
        lambda t: t["levels"][0][0].update(score=float("nan")),
        lambda t: t["levels"][0][0].update(score=-1.0),
        lambda t: t["levels"][0][2].update(score=1.0),               # single child, score ≠ 0
        lambda t: t["levels"][0][0].update(children=[0, 9], cameras=[0, 9]),
        lambda t: t["levels"][0][0].update(children=[0, 2], cameras=[0, 2]),  # 2 used twice
        lambda t: t["levels"][0][0].update(cameras=[1, 0]),
        lambda t: t["levels"][0][0].update(children=[0, 1, 3], cameras=[0, 1, 3]),
        lambda t: t["levels"][1][0].update(cameras=[0, 1]),
        lambda t: t["levels"][1][1].update(children=[2]),
        lambda t: t["levels"][1][0].pop("score"),
        lambda t: t["levels"].insert(1, [grp([0], [0, 1], 0), grp([1], [2, 4], 0),
                                         grp([2], [3], 0)]),         # a level merging nothing
    ]
    for i, breaker in enumerate(breakers):
        bad = copy.deepcopy(good)
        breaker(bad)
        with pytest.raises(InputError) as err:
            validate_tree(bad)
        assert "\n" not in str(err.value), i
    with pytest.raises(InputError):
        validate_tree(good, 6)
    with pytest.raises(InputError):
        validate_tree([1, 2])


def test_tree_json_round_trip():
    t = association_tree(C6, "max", "quality")
    assert tree_from_json(tree_to_json(t)) == t
    assert tree_from_json(tree_to_json(t, indent=2)) == t
    text = tree_to_json(association_tree(np.zeros((2, 2)))).replace("0.0", "0")
    assert type(tree_from_json(text)["levels"][0][0]["score"]) is float
    with pytest.raises(InputError):
        tree_from_json("{")


# --------------------------------------------------------------------------------------------
# assembly

def test_assemble_cost_matrix():
    rows = np.array([[9.0, 1.0, 2.0, 3.0],
                     [1.0, 9.0, 4.0, 5.0],
                     [2.5, 4.0, 9.0, 6.0],
                     [np.nan, np.nan, np.nan, np.nan]])  # camera 3 did not report
    C, dis = assemble_cost_matrix(rows, np.array([True, True, True, False]))
    expect = sym(4, {(0, 1): 1, (0, 2): 2, (0, 3): 3, (1, 2): 4, (1, 3): 5, (2, 3): 6})
    assert np.array_equal(C, expect)
    assert dis == 1  # only (0,2): 2.0 vs 2.5
    # j unreported, k reported → k's view; neither → 0
    C, dis = assemble_cost_matrix(rows, np.array([False, True, False, False]))
    assert np.array_equal(C, sym(4, {(0, 1): 1, (1, 2): 4, (1, 3): 5}))
    assert dis == 0
    with pytest.raises(InputError):
        assemble_cost_matrix(np.zeros((3, 4)), np.ones(3, bool))
    with pytest.raises(InputError):
        assemble_cost_matrix(np.zeros((3, 3)), np.ones(4, bool))


def test_assemble_random_matches_definition():
    rng = np.random.default_rng(5)
    n = 30
    rows = rng.integers(0, 3, (n, n)).astype(float)
    rep = rng.random(n) < 0.7
    C, dis = assemble_cost_matrix(rows, rep)
    want_dis = 0
    for j in range(n):
        assert C[j, j] == 0
        for k in range(j + 1, n):
            v = rows[j, k] if rep[j] else rows[k, j] if rep[k] else 0.0
            assert C[j, k] == C[k, j] == v
            want_dis += bool(rep[j] and rep[k] and rows[j, k] != rows[k, j])
    assert dis == want_dis


# --------------------------------------------------------------------------------------------
# camsel tree

@pytest.fixture
def cli(monkeypatch, capsys):
    # Only this command: the other subcommand modules are written in parallel.
    monkeypatch.setattr(camsel_cli.cli, "COMMANDS", ("tree",))

    def run(*argv):
        code = camsel_cli.cli.main(["tree", *argv])
        out, err = capsys.readouterr()
        return code, out, err
    return run


def test_cli_bare_array(cli, tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps(C5.tolist()))
    code, out, err = cli("--costs", str(f), "--first-level", "max")
    assert code == 0 and err == ""
    assert json.loads(out) == association_tree(C5, "max")
    code, out2, _ = cli("--costs", str(f), "--first-level", "max", "--json")
    assert code == 0 and len(out2.strip().splitlines()) == 1 and json.loads(out2) == json.loads(out)


def test_cli_object_and_labels(cli, tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"costs": C4.tolist(), "cost": "static"}))
    code, out, _ = cli("--costs", str(f), "--first-level", "greedy")
    assert code == 0 and json.loads(out) == association_tree(C4, "greedy", "static")
    code, out, _ = cli("--costs", str(f), "--first-level", "greedy", "--cost", "quality")
    assert json.loads(out)["cost"] == "quality"
    f.write_text(json.dumps({"costs": C4.tolist()}))
    code, out, _ = cli("--costs", str(f), "--first-level", "greedy")
    assert json.loads(out)["cost"] == "quantity"


def test_cli_stdin(cli, monkeypatch):
    import io
    monkeypatch.setattr("sys.stdin", io.StringIO(json.dumps(C4.tolist())))
    code, out, _ = cli("--costs", "-", "--first-level", "greedy")
    assert code == 0 and json.loads(out) == association_tree(C4)


@pytest.mark.parametrize("content", [
    json.dumps([[0, 1], [2, 0]]),                      # asymmetric
    json.dumps([[0, 1, 2], [1, 0, 3]]),                # non-square
    json.dumps([[0, 1], [1]]),                         # ragged
    json.dumps([[0, -1], [-1, 0]]),                    # negative
    json.dumps([[0, float("nan")], [float("nan"), 0]]),  # Python's json writes NaN
    json.dumps([[0, float("inf")], [float("inf"), 0]]),
    json.dumps({"cost": [[0]]}),                       # no "costs" key
    json.dumps(3),
    json.dumps([]),
    "[[0, 1], [1, 0]",                                 # invalid JSON
    "",
])
def test_cli_bad_matrix(cli, tmp_path, content):
    f = tmp_path / "c.json"
    f.write_text(content)
    code, out, err = cli("--costs", str(f), "--first-level", "greedy")
    assert code == 2 and out == ""
    assert err.startswith("camsel tree: error: ") and err.count("\n") == 1


def test_cli_missing_file(cli, tmp_path):
    code, out, err = cli("--costs", str(tmp_path / "nope.json"), "--first-level", "max")
    assert code == 2 and out == ""
    assert err.startswith("camsel tree: error: cannot read") and err.count("\n") == 1


# --------------------------------------------------------------------------------------------
# one validator: the coordinator's validate_tree and every receiver's wire check agree with a
# slow, literal reading of SPEC §8 on mutated trees

def spec_valid(tree, n=None) -> bool:
    """SPEC §8's tree rules, written out element by element (the reference)."""
    if type(tree) is not dict:
        return False
    nc = tree.get("n_cameras")
    if type(nc) is not int or nc < 1 or (n is not None and nc != n):
        return False
    if tree.get("first_level") not in ("greedy", "max") or type(tree["first_level"]) is not str:
        return False
    if tree.get("cost") not in ("quantity", "quality", "static") or type(tree["cost"]) is not str:
        return False
    levels = tree.get("levels")
    if type(levels) is not list or not levels:
        return False
    below = [[c] for c in range(nc)]  # "level −1": every camera on its own
    for li, level in enumerate(levels):
        if type(level) is not list or not level:
            return False
        if (li > 0 and len(level) >= len(below)) or (len(level) == 1 and li != len(levels) - 1):
            return False
        used, here = [], []
        for g in level:
            if type(g) is not dict or set(g) != {"children", "cameras", "score"}:
                return False
            ch, cams, s = g["children"], g["cameras"], g["score"]
            if type(ch) is not list or not 1 <= len(ch) <= 2 or any(type(c) is not int for c in ch):
                return False
            if type(cams) is not list or any(type(c) is not int for c in cams):
                return False
            if type(s) not in (int, float) or not 0 <= s < float("inf") or (len(ch) == 1 and s != 0):
                return False
            if any(not 0 <= c < len(below) for c in ch):
                return False
            used += ch
            if cams != (ch if li == 0 else [a for c in ch for a in below[c]]):
                return False
            here.append(cams)
        if sorted(used) != list(range(len(below))):
            return False
        below = here
    return len(levels[-1]) == 1


JUNK = [-1, 0, 1, 2, 7, 10**6, True, 1.0, 0.5, float("nan"), float("inf"), "x", None, [], {},
        [0], [0, 1], [1, 0], [0, 1, 2], [0.0, 1]]


def junk(draw):
    """A JUNK value, copied: a list put into a tree may be mutated by a later step, and JUNK's own
    lists must stay as they are for the next example (hypothesis replays the same draws)."""
    return copy.deepcopy(draw(st.sampled_from(JUNK)))


@st.composite
def mutated_trees(draw):
    C = draw(cost_matrices())
    t = association_tree(C, draw(st.sampled_from(["greedy", "max"])))
    for _ in range(draw(st.integers(1, 3))):
        levels = t["levels"]
        what = draw(st.sampled_from(["top", "group", "drop_key", "add_key", "dup_group",
                                     "drop_group", "swap_groups", "add_level", "drop_level",
                                     "level_junk"]))
        li = draw(st.integers(0, len(levels) - 1)) if levels else 0
        lvl = levels[li] if levels and type(levels[li]) is list else None
        gi = draw(st.integers(0, len(lvl) - 1)) if lvl else 0
        g = lvl[gi] if lvl and type(lvl[gi]) is dict else None
        if what == "top":
            t[draw(st.sampled_from(["n_cameras", "first_level", "cost", "levels"]))] = junk(draw)
        elif what == "group" and g is not None:
            g[draw(st.sampled_from(["children", "cameras", "score"]))] = junk(draw)
        elif what == "drop_key" and g is not None:
            g.pop(draw(st.sampled_from(["children", "cameras", "score"])), None)
        elif what == "add_key" and g is not None:
            g["extra"] = 1
        elif what == "dup_group" and lvl:
            lvl.append(copy.deepcopy(lvl[gi]))
        elif what == "drop_group" and lvl:
            lvl.pop(gi)
        elif what == "swap_groups" and lvl and len(lvl) > 1:
            lvl[0], lvl[-1] = lvl[-1], lvl[0]
        elif what == "add_level" and type(levels) is list:
            levels.append(copy.deepcopy(levels[-1]) if levels else [])
        elif what == "drop_level" and type(levels) is list and levels:
            levels.pop(li)
        elif what == "level_junk" and type(levels) is list and levels:
            levels[li] = junk(draw)
        if type(t.get("levels")) is not list:
            break
    return t


@settings(max_examples=150, deadline=None)
@given(tree=mutated_trees(), pass_n=st.booleans())
def test_validators_agree_with_the_spec(tree, pass_n):
    from camsel import wire
    n = tree.get("n_cameras") if pass_n and type(tree.get("n_cameras")) is int else None
    want = spec_valid(tree, n)
    try:
        wire.check_tree(tree, n)
        got = True
    except wire.WireError as exc:
        assert "\n" not in str(exc) and exc.reason in ("field", "range")
        got = False
    assert got == want
    try:
        validate_tree(tree, n)
        assert want
    except InputError:
        assert not want
    # and a tree message carrying it (through the codec) is taken by a receiver iff it is valid
    if type(tree.get("n_cameras")) is int and tree["n_cameras"] >= 1:
        msg = wire.make_tree("t1", 3, tree)
        try:
            payload = wire.encode(msg)
        except wire.WireError:
            return
        drops = wire.DropCounter("test")
        out = wire.decode_or_drop(payload, "tree", drops, run="t1")
        assert (out is not None) == spec_valid(wire.decode(payload)["tree"])
        assert drops.total == (out is None)


def test_trees_the_old_receivers_took_are_refused_everywhere():
    """A 3-child group and a lone child with a non-zero score (once taken by receivers), a
    level with one group below the last and one that merges nothing."""
    from camsel import wire
    t = association_tree(C5)
    bad = []
    b = copy.deepcopy(t)
    b["levels"][0] = [grp([0, 1, 2], [0, 1, 2], 1.0), grp([3, 4], [3, 4], 1.0)]
    b["levels"][1:] = [[grp([0, 1], [0, 1, 2, 3, 4], 1.0)]]
    bad.append(b)
    b = copy.deepcopy(t)
    lone = next(g for g in b["levels"][0] if len(g["children"]) == 1)
    lone["score"] = 0.5
    bad.append(b)
    b = copy.deepcopy(t)
    b["levels"].append([grp([0], list(t["levels"][-1][0]["cameras"]), 0)])
    bad.append(b)
    b = copy.deepcopy(t)
    b["levels"].insert(1, [grp([i], list(g["cameras"]), 0) for i, g in enumerate(t["levels"][0])])
    bad.append(b)
    for b in bad:
        assert not spec_valid(b)
        with pytest.raises(InputError):
            validate_tree(b, 5)
        drops = wire.DropCounter("test")
        assert wire.decode_or_drop(wire.encode(wire.make_tree("t1", 0, b)), "tree", drops,
                                   run="t1", n_cameras=5) is None
        assert drops.total == 1
