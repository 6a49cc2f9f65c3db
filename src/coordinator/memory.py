"""Memory of matches (``--memory``): higher levels of the association tree score a pair of groups
only by the markers not yet reconstructed below, so merges that add nothing are not preferred.

The variant, exactly. The coordinator knows each camera j's table T_j = {marker id → p(i, j)}
(its identified markers, SPEC §6), the cost matrix C of the frame, the rig's optical axes and the
run's r (rays, SPEC §9); it does not know the truth.

- A marker i is *reconstructed at level ℓ* when some group of level ℓ holds ≥ r cameras whose
  tables identify i. Groups of a level contain those below them, so the markers reconstructed by
  level ℓ are exactly R_ℓ = {i : some group g of level ℓ has |{j ∈ g : i ∈ T_j}| ≥ r}.
- Level 0 is the run's first level on C, unchanged.
- Level ℓ + 1 is the report's greedy pass over the groups of level ℓ (SPEC §8: each unmerged g in
  order merges with the unmerged h > g of largest score, ties smallest h; one left passes up alone
  with score 0; zero scores still merge, so the tree is complete), with
  score(g, h) = max over a ∈ g, b ∈ h of c'_ℓ(a, b), where c'_ℓ is the run's cost computed on the
  tables with the markers of R_ℓ removed:
  ``quantity``: c'(a, b) = |sin θ_ab| Σ_{i ∈ I'_ab} p(i, a) p(i, b), ``quality``: that divided by
  |I'_ab| (0 when I'_ab is empty), I'_ab = (T_a ∩ T_b) \\ R_ℓ; and c'(a, b) = 0 wherever
  C[a, b] = 0, so the overlap graph (and a neighbour cap) prune exactly as before.
  c' is exactly symmetric (its upper triangle is mirrored), its diagonal 0.
- A camera whose table never came has an empty table (it identifies nothing).

With r = 2 a positive score means the merge reconstructs a marker (by the tables): an unreconstructed
marker identified by a ∈ g and b ∈ h. With r = 3 it is a heuristic (a shared unreconstructed pair
across the groups, the third ray may be missing).

Vectorised: the frame's tables as the non-zero entries (camera, marker, p) of an (N, M') matrix P
(M' = the markers some table identifies); per level one bincount of (group, marker) pairs gives
R_ℓ, one sparse product P' P'ᵀ over the markers left gives the sums of the pairs that share one,
and a scatter-max of those pairs gives the group scores: the work follows the markers left, which
shrink fast level by level. The product is single threaded and deterministic: the offline and the
distributed run call this same code on the same inputs, so their trees agree bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from camsel.costs import DYNAMIC_COSTS, averaged, dynamic_cost
from camsel.geometry import axis_sines

if TYPE_CHECKING:
    from scipy import sparse

Table = tuple[np.ndarray, np.ndarray]
MEMORY_COSTS = DYNAMIC_COSTS


def _coo(tables: Sequence[Table | None], n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                          int]:
    """(camera, column, p) of every identified (camera, marker), columns = the markers some table
    identifies in ascending id order, and their count M'; tables[j] None is an empty row."""
    ids, p, owner = [], [], []
    for j, t in enumerate(tables[:n]):
        if t is None or len(t[0]) == 0:
            continue
        ids.append(np.asarray(t[0], dtype=np.int64))
        p.append(np.asarray(t[1], dtype=np.float64))
        owner.append(np.full(len(t[0]), j, dtype=np.intp))
    if not ids:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0), 0
    cols, col = np.unique(np.concatenate(ids), return_inverse=True)
    return np.concatenate(owner), col.astype(np.intp), np.concatenate(p), int(cols.size)


def dense_tables(tables: Sequence[Table | None], n: int) -> tuple[np.ndarray, np.ndarray]:
    """(P (n, M') float64 p, B (n, M') bool identified) over the markers some table identifies,
    in ascending id order; tables[j] None (or j ≥ len(tables)) is an empty row."""
    cam, col, p, m = _coo(tables, n)
    P = np.zeros((n, m))
    B = np.zeros((n, m), dtype=bool)
    P[cam, col] = p
    B[cam, col] = True
    return P, B


def _gram(cam: np.ndarray, col: np.ndarray, w: np.ndarray, n: int, m: int) -> sparse.csr_array:
    """Σ_i W[a, i] W[b, i] (n, n) of the sparse W given by its entries, as a sparse product
    (single threaded, deterministic, and its work follows the entries left, which shrink fast
    level by level; a threaded BLAS product of the dense matrices is slower on a busy machine)."""
    # scipy only when memory is on: every coordinator and sim imports this module, and
    # scipy.sparse adds about 0.1 s to a start-up (a memory coordinator's warm-up loads it).
    from scipy import sparse

    # The entries come by camera, each camera's columns ascending: CSR as they are.
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(cam, minlength=n), out=indptr[1:])
    W = sparse.csr_array((w, col, indptr), shape=(n, m))
    return W @ W.T


_NO_PAIRS = (np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0))


def _pairs(cost: str, cam: np.ndarray, col: np.ndarray, p: np.ndarray, n: int, m: int,
           S: np.ndarray, C: np.ndarray, keep: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, c'(a, b)) of the pairs a < b that share a kept marker and have C[a, b] > 0; every
    other c' is 0."""
    sel = keep[col]
    if not sel.any():
        return _NO_PAIRS
    cam, col, w = cam[sel], col[sel], p[sel]
    G = _gram(cam, col, w, n, m)
    count = None
    if averaged(cost):
        K = _gram(cam, col, np.ones(cam.size), n, m)
        G.sort_indices()  # the same order as K's, to pair each sum with its count
        K.sort_indices()
        if not (np.array_equal(K.indptr, G.indptr) and np.array_equal(K.indices, G.indices)):
            # Only with p = 0 entries (im_overlap never makes one): G's values on K's pattern.
            rows = np.repeat(np.arange(n), np.diff(K.indptr))
            G, G.data = K.copy(), G.toarray()[rows, K.indices]
        count = K.data
    a = np.repeat(np.arange(n), np.diff(G.indptr))
    b, v = G.indices.astype(np.intp), G.data
    up = a < b
    a, b = a[up], b[up]
    v = dynamic_cost(cost, S[a, b], v[up], lambda: count[up])
    ok = C[a, b] > 0
    return a[ok], b[ok], v[ok]


def reduced_cost(cost: str, P: np.ndarray, B: np.ndarray, S: np.ndarray, C: np.ndarray,
                 keep: np.ndarray) -> np.ndarray:
    """c' (N, N) of the module docstring over the markers ``keep`` (M',) bool: the run's cost
    on P, B restricted to those columns, |sin θ| matrix S, zero wherever C is 0 (dense; the
    tree uses the same values through its sparse pairs)."""
    cam, col = np.nonzero(B)
    n = P.shape[0]
    a, b, v = _pairs(cost, cam, col, P[cam, col], n, P.shape[1], S, C, keep)
    out = np.zeros((n, n))
    out[a, b] = v
    out[b, a] = v
    return out


@lru_cache(maxsize=8)
def _sines(axes: bytes, n: int) -> np.ndarray:
    S = axis_sines(np.frombuffer(axes, dtype=np.float64).reshape(n, 3))
    S.flags.writeable = False
    return S


class MatchMemory:
    """The memory of one frame's tree: pass it to ``association_tree(..., memory=)``, one per tree.

    ``tables``: camera j's (ids, p) (None: it never came); ``axes`` (N, 3) optical axes;
    ``cost`` quantity | quality; ``rays`` r. :meth:`group_scores` is called once per level, in
    order, with the cameras of that level's groups; it records the markers they reconstruct.
    """

    def __init__(self, tables: Sequence[Table | None], axes: np.ndarray, cost: str,
                 rays: int) -> None:
        if cost not in MEMORY_COSTS:
            raise ValueError(f"memory needs a per-frame cost {MEMORY_COSTS}, got {cost!r}")
        if rays < 1:
            raise ValueError(f"rays must be >= 1, got {rays}")
        self.cost, self.rays = cost, int(rays)
        a = np.ascontiguousarray(axes, dtype=np.float64)
        self.n = a.shape[0]
        self.S = _sines(a.tobytes(), self.n)  # the rig's, computed once per run
        self.cam, self.col, self.p, self.m = _coo(tables, self.n)
        self.reconstructed = np.zeros(self.m, dtype=bool)
        self.label = np.zeros(self.n, dtype=np.intp)  # group of each camera, at the last level
        self.history: list[int] = []  # markers newly reconstructed (by the tables) per level

    def reconstruct(self, groups: Sequence[Sequence[int]]) -> np.ndarray:
        """Mark the markers the ``groups`` (camera lists of one level) reconstruct; the mask."""
        for g, cams in enumerate(groups):
            self.label[list(cams)] = g
        counts = np.bincount(self.label[self.cam] * self.m + self.col, minlength=len(groups) * self.m)
        new = (counts.reshape(len(groups), self.m) >= self.rays).any(axis=0) & ~self.reconstructed
        self.history.append(int(new.sum()))
        self.reconstructed |= new
        return self.reconstructed

    def group_scores(self, C: np.ndarray, groups: Sequence[Sequence[int]]) -> np.ndarray:
        """(G, G) scores of the groups of one level (their cameras) for the next level's pass."""
        keep = ~self.reconstruct(groups)
        a, b, v = _pairs(self.cost, self.cam, self.col, self.p, self.n, self.m, self.S, C, keep)
        # score(g, h) = max of c' over the cross pairs: a scatter-max of the few non-zero pairs
        # (c' ≥ 0, so the pairs with c' = 0 are the zeros G starts from).
        G = np.zeros((len(groups), len(groups)))
        la, lb = self.label[a], self.label[b]
        cross = la != lb
        la, lb, v = la[cross], lb[cross], v[cross]
        np.maximum.at(G, (la, lb), v)
        np.maximum.at(G, (lb, la), v)
        return G
