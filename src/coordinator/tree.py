"""The association tree (SPEC §8): pair cameras, then pair the pairs, until one group holds all.

Vocabulary (the report's): the cost matrix C (N, N) holds c(j, k) ≥ 0, the score of cameras j and k
seeing the same markers from different angles; C is symmetric and its diagonal is ignored.
A *group* is the dict ``{"children": [int, ...], "cameras": [int, ...], "score": float}``:
at level 0 the children are camera ids, at level ℓ > 0 they index the groups of level ℓ − 1.
A group has one child (it passed up alone, score 0.0) or two (a merge, score = the pair's c, or for
groups the largest c over their cross pairs). Scores are Python floats copied exactly from C.

The tree is the SPEC §8 JSON object
``{"n_cameras": N, "first_level": "greedy"|"max"|"matching", "cost": "quantity"|"quality"|"static",
"levels": [[group, ...], ...]}`` whose last level has exactly one group.

Speed: every pass is a Python loop over groups (≤ N iterations) of vectorised row operations;
no loop touches single matrix cells. Masked entries are −inf, which can never tie with a real
score (C ≥ 0).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from camsel.config import COSTS, FIRST_LEVELS
from camsel.errors import InputError
from camsel.wire import WireError, check_tree

Group = dict[str, Any]
Tree = dict[str, Any]

_NEG = -np.inf
# Relative tolerance of the symmetry check: rows computed on different camera nodes may differ
# in the last bits only if someone reorders a sum; anything larger is a real disagreement.
SYMMETRY_RTOL = 1e-12


# ---------------------------------------------------------------------------------------------
# cost matrix

def validate_cost_matrix(C: Any) -> np.ndarray:
    """Check a cost matrix and return it as a clean float64 (N, N) array.

    Rejected (InputError, one line): not 2-D, not square, empty, a non-numeric entry, a
    non-finite or negative off-diagonal entry, or asymmetry beyond
    |C[j,k] − C[k,j]| ≤ 1e-12 · max(1, |C[j,k]|, |C[k,j]|).
    The diagonal is ignored (whatever it holds; it is 0 in the result). The result is exactly
    symmetric: its lower triangle is a copy of the upper one (the c(i, k), i < k, the first level
    reads), and −0.0 is normalised to 0.0.
    """
    try:
        A = np.array(C, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"cost matrix is not a numeric N×N array ({_first_line(exc)})") from None
    if A.ndim != 2:
        raise InputError(f"cost matrix must be 2-D, got {A.ndim}-D with shape {A.shape}")
    n, m = A.shape
    if n != m:
        raise InputError(f"cost matrix must be square, got shape {n}×{m}")
    if n == 0:
        raise InputError("cost matrix is empty (no cameras)")
    np.fill_diagonal(A, 0.0)
    lo, hi = A.min(), A.max()
    if not (lo >= 0 and hi < np.inf):  # NaN fails both comparisons; find the culprit
        bad = ~np.isfinite(A)
        if bad.any():
            j, k = np.argwhere(bad)[0]
            raise InputError(f"cost matrix has a non-finite entry C[{j},{k}] = {float(A[j, k])}")
        j, k = np.argwhere(A < 0)[0]
        raise InputError(f"cost matrix has a negative entry C[{j},{k}] = {float(A[j, k])!r}")
    if not np.array_equal(A, A.T):  # exact symmetry is the normal case; else allow a tolerance
        diff = np.abs(A - A.T)
        tol = SYMMETRY_RTOL * np.maximum(1.0, np.maximum(A, A.T))
        if (diff > tol).any():
            j, k = np.argwhere(diff > tol)[0]
            raise InputError(f"cost matrix is not symmetric: C[{j},{k}] = {float(A[j, k])!r} "
                             f"but C[{k},{j}] = {float(A[k, j])!r}")
        U = np.triu(A, 1)
        A = U + U.T  # the upper triangle (read by level 0) wins
    A += 0.0  # turns −0.0 into 0.0, every other value is unchanged
    return A


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


# ---------------------------------------------------------------------------------------------
# pairing passes on a validated, symmetric, non-negative score matrix M (n, n)

Pairing = list[tuple[int, int | None, float]]  # (i, k, score) or (i, None, 0.0) for "alone"


def _greedy_pass(M: np.ndarray) -> Pairing:
    """SPEC §8 greedy: each unpaired i in order takes the best unpaired k > i (ties: smallest k).

    Used for level 0 on C (`association`) and for every higher level on the group score matrix
    (`levels_association`): the rule is the same. Reads only M[i, k] with k > i.
    """
    n = M.shape[0]
    pen = np.zeros(n)      # 0.0 for free items, −inf once paired: row + pen masks paired columns
    paired = [False] * n   # Python mirror of pen, cheaper to test than a numpy scalar
    out: Pairing = []
    for i in range(n):
        if paired[i]:
            continue
        seg = M[i, i + 1:] + pen[i + 1:]
        if seg.size == 0:
            out.append((i, None, 0.0))
            continue
        j = int(seg.argmax())  # first maximum = smallest k
        if seg[j] == _NEG:     # every k > i already paired
            out.append((i, None, 0.0))
            continue
        k = i + 1 + j
        paired[k] = True
        pen[k] = _NEG
        out.append((i, k, float(M[i, k])))
    return out


def _max_pass(M: np.ndarray) -> Pairing:
    """SPEC §8 max: repeatedly pair the largest M[i, k] over free i < k (ties: smallest (i, k)).

    Keeps, per row i, the best free column k > i (first maximum = smallest k) and its value.
    The largest row best, first maximum = smallest i, is then the lexicographically smallest
    maximal pair. After a pairing only rows whose best column was just taken are recomputed
    (`pointers[c]` lists the rows whose best is column c). The leftover camera of an odd N comes
    last, alone, score 0.0.
    """
    n = M.shape[0]
    U = np.where(np.tri(n, dtype=bool), _NEG, M)  # strict upper triangle; k ≤ i masked
    arg = U.argmax(axis=1)
    best = U[np.arange(n), arg]                   # row n−1 is all −inf
    pointers: list[list[int]] = [[] for _ in range(n)]
    for r, a in enumerate(arg.tolist()):
        pointers[a].append(r)
    pen = np.zeros(n)      # 0.0 for free columns, −inf once paired
    free = [True] * n
    out: Pairing = []
    for _ in range(n // 2):
        i = int(best.argmax())
        k = int(arg[i])
        out.append((i, k, float(M[i, k])))
        pen[i] = pen[k] = _NEG
        best[i] = best[k] = _NEG
        free[i] = free[k] = False
        stale = [r for r in pointers[i] + pointers[k] if free[r]]
        if len(stale) <= 8:  # the usual case: a few rows, one small row op each
            for r in stale:
                row = U[r] + pen
                a = int(row.argmax())
                best[r] = row[a]
                arg[r] = a
                if row[a] != _NEG:
                    pointers[a].append(r)
        else:                # many rows shared the taken column: recompute them at once
            sub = U[stale] + pen
            a_s = sub.argmax(axis=1)
            v_s = sub[np.arange(len(stale)), a_s]
            best[stale] = v_s
            arg[stale] = a_s
            for r, a, v in zip(stale, a_s.tolist(), v_s.tolist(), strict=True):
                if v != _NEG:
                    pointers[a].append(r)
    if n % 2:
        out.append((free.index(True), None, 0.0))
    return out


# Exact integer weights for the matching engines: a double c > 0 is mant · 2^(e − 53) with a 53-bit
# integer mant, so c · 2^(53 − e_min) is an integer and sums of them compare exactly. rustworkx keeps
# weights and blossom duals in i128: past this many bits the exact (slower) networkx path runs.
_RX_BITS = 120


def _integer_weights(w: np.ndarray) -> tuple[list[int], int]:
    """Exact integers proportional to the positive doubles `w`, and their largest bit length."""
    frac, exp = np.frexp(w)
    mant = np.ldexp(frac, 53).astype(np.int64)  # frac ∈ [0.5, 1): exact
    shift = exp - exp.min()
    top = 53 + int(shift.max())
    if top <= 62:
        return (mant << shift).tolist(), top
    return [m << s for m, s in zip(mant.tolist(), shift.tolist(), strict=True)], top


def _max_weight_matching(n: int, rows: np.ndarray, cols: np.ndarray, w: np.ndarray,
                         engine: str | None = None) -> list[tuple[int, int]]:
    """A maximum-weight matching of the graph on 0..n−1 with edges (rows[e], cols[e]) of weight
    w[e] > 0, as pairs (i, k), i < k, sorted.

    Weights go in as exact integers, so the optimum is exact (no rounding in the duals). The
    engine is rustworkx (Rust; 25–340× networkx in bench/first_level.py) when the integers fit its
    i128, else networkx on Python integers (`engine` forces one, for tests). Both are deterministic
    for a given edge list (no hash-order dependence), and the edge list is built in row-major order.
    """
    if w.size == 0:
        return []
    ints, top = _integer_weights(w)
    if engine is None:
        engine = "rustworkx" if top + n.bit_length() + 4 <= _RX_BITS else "networkx"
    edges = list(zip(rows.tolist(), cols.tolist(), ints, strict=True))
    if engine == "rustworkx":
        import rustworkx as rx
        g = rx.PyGraph(multigraph=False)
        g.add_nodes_from(range(n))
        g.add_edges_from(edges)
        mate = rx.max_weight_matching(g, weight_fn=int)
    else:
        import networkx as nx
        h = nx.Graph()
        h.add_nodes_from(range(n))
        h.add_weighted_edges_from(edges)
        mate = nx.max_weight_matching(h)
    return sorted((min(a, b), max(a, b)) for a, b in mate)


def _matching_pass(M: np.ndarray) -> Pairing:
    """Level 0 by a maximum-weight matching over the pairs with M[i, k] > 0, i < k.

    Shaped like the other first levels: the cameras the matching leaves free are paired among
    themselves in index order (their M is 0: two free cameras with M > 0 would contradict the
    matching's maximality), so every camera but the odd one of an odd N is paired and the total
    score is the matching's. Order: pairs by their smaller camera id; the odd camera (the last free
    one) last, alone, score 0.0.
    """
    n = M.shape[0]
    rows, cols = np.nonzero(np.triu(M, 1) > 0)  # row-major: a deterministic edge order
    pairs = _max_weight_matching(n, rows, cols, M[rows, cols])
    matched = np.zeros(n, dtype=bool)
    for i, k in pairs:
        matched[i] = matched[k] = True
    free = np.flatnonzero(~matched).tolist()
    rest = list(zip(free[0:len(free) - 1:2], free[1::2], strict=True))
    if any(M[a, b] > 0 for a, b in rest):
        raise RuntimeError("maximum-weight matching left two cameras with c > 0 unpaired")
    out: Pairing = [(i, k, float(M[i, k])) for i, k in sorted(pairs + rest)]
    if len(free) % 2:
        out.append((free[-1], None, 0.0))
    return out


def _group_scores(M: np.ndarray, members: Sequence[Sequence[int]]) -> np.ndarray:
    """G[g, h] = max over a ∈ members[g], b ∈ members[h] of M[a, b] (the diagonal is meaningless).

    In the tree every group has one or two members (children), so the max is two row gathers
    then two column gathers (a single member is gathered twice); larger member lists (only from
    a caller's own level 0) take the general permute-and-reduceat path.
    """
    if all(len(m) <= 2 for m in members):
        first = np.fromiter((m[0] for m in members), dtype=np.intp, count=len(members))
        last = np.fromiter((m[-1] for m in members), dtype=np.intp, count=len(members))
        R = np.maximum(M[first], M[last])
        return np.maximum(R[:, first], R[:, last])
    order = np.fromiter((a for m in members for a in m), dtype=np.intp)
    starts = np.cumsum([0] + [len(m) for m in members[:-1]], dtype=np.intp)
    P = M[np.ix_(order, order)]
    return np.maximum.reduceat(np.maximum.reduceat(P, starts, axis=0), starts, axis=1)


def _level0(pairing: Pairing) -> list[Group]:
    return [{"children": [i] if k is None else [i, k],
             "cameras": [i] if k is None else [i, k],
             "score": s} for i, k, s in pairing]


def _levels(C: np.ndarray, groups: list[Group], memory: Any = None) -> list[list[Group]]:
    """Higher levels from level-0 `groups` over validated C (no checks). `memory` (a
    :class:`coordinator.memory.MatchMemory`) scores each level's groups instead of C."""
    levels: list[list[Group]] = []
    # G: score matrix between the groups of the current top level; max over a union of children is
    # the max of their maxima, so each level's G is reduced from the one below, not from C.
    G = _group_scores(C, [g["cameras"] for g in groups]) if memory is None \
        else memory.group_scores(C, [g["cameras"] for g in groups])
    prev = groups
    while len(prev) > 1:
        pairing = _greedy_pass(G)
        level = []
        for g, h, s in pairing:
            if h is None:
                level.append({"children": [g], "cameras": list(prev[g]["cameras"]), "score": 0.0})
            else:
                level.append({"children": [g, h],
                              "cameras": prev[g]["cameras"] + prev[h]["cameras"], "score": s})
        levels.append(level)
        prev = level
        if len(level) > 1:
            G = _group_scores(G, [grp["children"] for grp in level]) if memory is None \
                else memory.group_scores(C, [grp["cameras"] for grp in level])
    return levels


# ---------------------------------------------------------------------------------------------
# public API

def first_level_greedy(C: Any) -> list[Group]:
    """Level 0 by the report's `association` (SPEC §8), groups in the order they were formed.

    For i = 0..N−1, skipping paired cameras, pair i with the unpaired k > i of largest c(i, k)
    (ties: smallest k); with no unpaired k > i, camera i stays alone (one child, score 0.0).
    """
    return _level0(_greedy_pass(validate_cost_matrix(C)))


def first_level_max(C: Any) -> list[Group]:
    """Level 0 by the report's `association1`/`highest` (SPEC §8), groups in the order formed.

    Repeatedly pair the unpaired i < k of largest c(i, k) (ties: lexicographically smallest
    (i, k)) until at most one camera is left; that one comes last, alone, score 0.0.
    """
    return _level0(_max_pass(validate_cost_matrix(C)))


def first_level_matching(C: Any) -> list[Group]:
    """Level 0 by a maximum-weight matching on C: the pairing of largest total score.

    The matching runs over the pairs with c(i, k) > 0 (exact, on integer-scaled weights); the
    cameras it leaves free are paired among themselves in index order with their c, which is 0.
    So the shape is the other first levels' (⌊N/2⌋ pairs, the odd camera of an odd N alone) and the
    total score is never below greedy's or max's. Group order: pairs by their smaller camera id,
    the odd camera (the last one left free) last, alone, score 0.0. The same C gives the same
    groups in every process.
    """
    return _level0(_matching_pass(validate_cost_matrix(C)))


def levels_association(C: Any, groups: list[Group]) -> list[list[Group]]:
    """The higher levels above level-0 `groups` (the report's `levels_association`/`element_scan`).

    Each level: for each group g in order, skipping merged groups, merge g with the unmerged h > g
    of largest score(g, h) = max over a ∈ g, b ∈ h of c(a, b) (ties: smallest h); with no h left,
    g passes up alone (one child, same cameras, score 0.0). Zero scores still merge. Repeats until
    one group holds every camera; returns [] when `groups` is already a single group.
    The new group lists g's cameras then h's.
    """
    A = validate_cost_matrix(C)
    seen = sorted(a for g in groups for a in g["cameras"])
    if seen != list(range(A.shape[0])):
        raise InputError("level-0 groups must hold every camera 0..N−1 exactly once")
    return _levels(A, groups)


_FIRST_PASS = {"greedy": _greedy_pass, "max": _max_pass, "matching": _matching_pass}


def association_tree(C: Any, first_level: str = "greedy", cost: str = "quantity", *,
                     trusted: bool = False, memory: Any = None) -> Tree:
    """The full association tree of cost matrix C (N, N) as the SPEC §8 JSON object.

    `first_level` picks level 0 (`greedy`, `max` or `matching`); `cost` is only a label recorded in the tree
    (which cost function produced C). N = 1 gives one level with one single-child group; N = 2 one
    level with one pair. Raises InputError for a bad matrix or an unknown option.
    `trusted=True` skips the O(N²) matrix checks for a C that is valid by construction: float64,
    exactly symmetric, finite, ≥ 0, zero diagonal (the coordinator's assembly of validated rows).
    `memory`: a fresh :class:`coordinator.memory.MatchMemory` of the frame (``--memory``) scores
    the levels above 0; the tree then carries ``"memory": true``.
    """
    if first_level not in FIRST_LEVELS:
        raise InputError(f"first_level must be one of {', '.join(FIRST_LEVELS)}, "
                         f"got {first_level!r}")
    if cost not in COSTS:
        raise InputError(f"cost must be one of {', '.join(COSTS)}, got {cost!r}")
    A = C if trusted else validate_cost_matrix(C)
    level0 = _level0(_FIRST_PASS[first_level](A))
    tree = {"n_cameras": int(A.shape[0]), "first_level": first_level, "cost": cost,
            "levels": [level0, *_levels(A, level0, memory)]}
    if memory is not None:
        tree["memory"] = True
    return tree


def validate_tree(tree: Any, n_cameras: int | None = None) -> None:
    """Check the structure of a (received) association tree; raise InputError (one line) if bad.

    The rules are :func:`camsel.wire.check_tree`'s, the one validator every receiver of a tree
    applies: known n_cameras (equal to `n_cameras` when given), first_level, cost; groups of
    exactly children, cameras, score with 1 or 2 children, a finite score ≥ 0 (0 for a single
    child); each level's children use every camera (level 0) or group of the level below exactly
    once, cameras follow the children; every level ℓ > 0 merges something; only the last level
    has one group. Extra top-level keys (e.g. frame id, missing cameras) are allowed.
    """
    try:
        check_tree(tree, n_cameras)
    except WireError as exc:
        raise InputError(str(exc)) from None


def tree_to_json(tree: Tree, indent: int | None = None) -> str:
    """The tree as JSON text (compact one line by default; `indent` as in json.dumps)."""
    if indent is None:
        return json.dumps(tree, separators=(",", ":"), allow_nan=False)
    return json.dumps(tree, indent=indent, allow_nan=False)


def tree_from_json(text: str | bytes) -> Tree:
    """Parse and validate a tree from JSON text (InputError, one line, if bad); scores as floats."""
    try:
        tree = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"tree is not valid JSON ({_first_line(exc)})") from None
    validate_tree(tree)
    for level in tree["levels"]:
        for grp in level:
            grp["score"] = float(grp["score"])
    return tree
