"""Cost rows of the association tree (SPEC §7), one row per camera.

With I_jk the markers in both cameras' tables and θ_jk = arccos(u_zj · u_zk):
- ``quantity``: c(j, k) = |sin θ_jk| · Σ_{i ∈ I_jk} p(i, j) p(i, k)
- ``quality``:  c(j, k) = quantity(j, k) / |I_jk|   (0 when I_jk is empty)
- ``static``:   c(j, k) = |sin θ_jk| · |V_j ∩ V_k|
Rows are zero on the diagonal and for non-neighbours (the overlap graph bounds whom a camera
talks to).

Bit-exactness (the distributed nodes must agree with the in-process simulation, and c(j, k) from
camera j must equal c(k, j) from camera k): every product p(i, j)·p(i, k) is commutative, the
common-marker sum is the left-to-right float64 sum in ascending marker-id order
(``np.bincount`` adds in input order), the sine row is :func:`camsel.geometry.axis_sines_row`
(symmetric bit for bit), and the final products/quotients are the same two operations on both
sides. Counts of voxels are exact integers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from camnode.partition import overlap_counts
from camsel.costs import check_dynamic, dynamic_cost
from camsel.geometry import axis_sines, axis_sines_row

Table = tuple[np.ndarray, np.ndarray]
"""(ids (n,) int64 ascending unique marker ids, p (n,) float64 confidences) of one camera."""

# cost_rows: (hosted camera, table entry) pairs per chunk.
_PAIR_CHUNK = 1 << 20


def cost_row(cost: str, j: int, own: Table, neighbours: Mapping[int, Table],
             sines_row: np.ndarray) -> np.ndarray:
    """(N,) float64 row j of the dynamic cost matrix (SPEC §7), N = ``sines_row.size``.

    own : camera j's table (ids ascending, p). neighbours : {k: camera k's table} for the cameras
    j talks to (an entry for j itself is ignored). sines_row : (N,) |sin θ_jk| =
    ``axis_sines_row(axes, j)``. Entries for non-neighbours and the diagonal are 0.
    """
    check_dynamic(cost)
    sines_row = np.asarray(sines_row, dtype=np.float64)
    row = np.zeros(sines_row.size, dtype=np.float64)
    ks = sorted(k for k in neighbours if k != j)
    own_ids = np.asarray(own[0], dtype=np.int64)
    n_own = own_ids.size
    if not ks or n_own == 0:
        return row
    own_p = np.asarray(own[1], dtype=np.float64)
    tabs = [neighbours[k] for k in ks]
    # One join of every neighbour's ids against camera j's. The casts are those of
    # np.asarray(·, dtype) per table (unsafe casting), applied by the concatenation.
    ids = np.concatenate([t[0] for t in tabs], dtype=np.int64, casting="unsafe")
    p = np.concatenate([t[1] for t in tabs], dtype=np.float64, casting="unsafe")
    owner = np.arange(len(ks)).repeat([len(t[0]) for t in tabs])
    # Dense lookup of camera j's table by marker id (ids are small non-negative integers); measured
    # faster than a searchsorted join (~12 µs for 1,600 ids into 90).
    top = int(own_ids.max()) + 1
    if ids.size:
        top = max(top, int(ids.max()) + 1)
    has = np.zeros(top, dtype=bool)
    has[own_ids] = True
    lut = np.zeros(top, dtype=np.float64)
    lut[own_ids] = own_p
    hit = has[ids].nonzero()[0]
    ho = owner[hit]
    prod = lut[ids[hit]] * p[hit]
    # Within one neighbour the hits keep that neighbour's ascending id order: bincount then adds
    # left to right in ascending common-marker id, the same sum camera k forms for c(k, j).
    total = np.bincount(ho, weights=prod, minlength=len(ks))
    kk = np.array(ks, dtype=np.int64)
    row[kk] = dynamic_cost(cost, sines_row[kk], total, lambda: np.bincount(ho, minlength=len(ks)))
    return row


def cost_rows(cost: str, cams: Sequence[int], tables: Mapping[int, Table], mask: np.ndarray,
              sines: np.ndarray) -> np.ndarray:
    """(K, N) float64 rows of the cameras ``cams`` (K,) of one process, in one pass.

    tables : {camera: table} holding every camera of ``cams`` and whichever neighbour tables are
    in (a camera absent from ``tables`` counts as no neighbour, as when a :func:`cost_row` caller
    leaves it out). mask : (K, N) bool, row i = camera ``cams[i]``'s neighbours (the overlap graph's
    row). sines : (K, N) row i = ``axis_sines_row(axes, cams[i])``.
    Row i equals ``cost_row(cost, cams[i], tables[cams[i]], {k: tables[k] for k in neighbours
    in tables}, sines[i])`` bit for bit: the same products, each (camera, neighbour) sum formed by
    one ``np.bincount`` over that neighbour's common ids in its table's order (left to right),
    the same final product and quotient.

    How: every table concerned is joined once; a (K, top) lookup of the hosted cameras' own
    tables by marker id finds, for every (hosted camera, neighbour entry), whether the id is
    common. Work ~ K × (entries of all tables concerned), chunked over the hosted cameras.
    """
    check_dynamic(cost)
    cams = [int(j) for j in cams]
    sines = np.asarray(sines, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    K, n = sines.shape
    out = np.zeros((K, n), dtype=np.float64)
    if K == 0:
        return out
    use = mask.copy()
    use[np.arange(K), cams] = False  # an entry for j itself is ignored
    has_table = np.zeros(n, dtype=bool)
    has_table[[k for k in tables if 0 <= k < n]] = True
    use &= has_table
    own = [tables[j] for j in cams]
    own_ids = [np.asarray(t[0], dtype=np.int64) for t in own]
    empty = np.array([x.size == 0 for x in own_ids])
    use[empty] = False
    ks = use.any(axis=0).nonzero()[0].tolist()
    if not ks:
        return out
    tabs = [tables[k] for k in ks]
    ids = np.concatenate([t[0] for t in tabs], dtype=np.int64, casting="unsafe")
    p = np.concatenate([t[1] for t in tabs], dtype=np.float64, casting="unsafe")
    owner = np.array(ks, dtype=np.int64).repeat([len(t[0]) for t in tabs])
    all_own = np.concatenate(own_ids)
    top = int(all_own.max()) + 1
    if ids.size:
        top = max(top, int(ids.max()) + 1)
    sizes = [x.size for x in own_ids]
    rows_of = np.arange(K).repeat(sizes)
    flat = rows_of * top + all_own
    has = np.zeros(K * top, dtype=bool)
    has[flat] = True
    lut = np.zeros(K * top, dtype=np.float64)
    lut[flat] = np.concatenate([t[1] for t in own], dtype=np.float64, casting="unsafe")
    use_flat = use.ravel()
    E = ids.size
    step = max(1, _PAIR_CHUNK // max(1, E))
    for a in range(0, K, step):  # one chunk unless the tables are huge
        b = min(K, a + step)
        at = np.arange(a, b)
        idx = (at * top)[:, None] + ids  # (b − a, E): each entry's id in each own lookup
        grp = (at * n)[:, None] + owner  # and its (hosted camera, neighbour) cell
        hit = has[idx]
        hit &= use_flat[grp]
        f = hit.ravel().nonzero()[0]  # row-major: per hosted camera, in the joined (table) order
        he = f % E
        prod = lut[idx.ravel()[f]] * p[he]
        g = grp.ravel()[f]
        g -= a * n
        span = (b - a) * n
        total = np.bincount(g, weights=prod, minlength=span).reshape(b - a, n)
        qty = dynamic_cost(cost, sines[a:b], total,
                           lambda g=g, span=span, k=b - a: np.bincount(g, minlength=span).reshape(k, n))
        out[a:b] = np.where(use[a:b], qty, 0.0)
    return out


def static_row(j: int, own_voxels: np.ndarray, neighbours: Mapping[int, np.ndarray],
               sines_row: np.ndarray) -> np.ndarray:
    """(N,) float64 static row j: |sin θ_jk| · |V_j ∩ V_k| for the neighbours k, 0 elsewhere.

    own_voxels : (V,) bool V_j; neighbours : {k: (V,) bool V_k}; sines_row : (N,).
    """
    sines_row = np.asarray(sines_row, dtype=np.float64)
    row = np.zeros(sines_row.size, dtype=np.float64)
    ks = sorted(k for k in neighbours if k != j)
    if not ks:
        return row
    own = np.asarray(own_voxels, dtype=bool)
    stack = np.stack([np.asarray(neighbours[k], dtype=bool) for k in ks])
    counts = np.count_nonzero(stack & own[None, :], axis=1).astype(np.float64)
    kk = np.array(ks, dtype=np.int64)
    row[kk] = sines_row[kk] * counts
    return row


def cost_matrix(cost: str, tables: list[Table], axes: np.ndarray,
                adjacency: np.ndarray) -> np.ndarray:
    """(N, N) dynamic cost matrix: row j is exactly ``cost_row(cost, j, tables[j], {k: tables[k]
    for neighbours k}, axis_sines_row(axes, j))``. adjacency : (N, N) bool overlap graph."""
    check_dynamic(cost)
    n = len(tables)
    # One pass over every camera (cost_rows equals cost_row per row, on the sine rows each
    # camnode computes), so C is exactly what the camnodes send.
    sines = np.stack([axis_sines_row(axes, j) for j in range(n)]) if n else np.zeros((0, 0))
    return cost_rows(cost, range(n), dict(enumerate(tables)), adjacency, sines)


def static_matrix(partition: np.ndarray, axes: np.ndarray,
                  adjacency: np.ndarray | None = None) -> np.ndarray:
    """(N, N) static cost matrix |sin θ_jk|·|V_j ∩ V_k| (SPEC §7), zero diagonal.

    partition : (N, V) bool; axes : (N, 3) optical axes; adjacency : optional (N, N) bool mask of
    the pairs kept (default every pair; pairs with no common voxel are 0 anyway). Row j equals
    :func:`static_row` bit for bit (exact integer counts, the same sine, one product).
    """
    counts = overlap_counts(partition).astype(np.float64)
    C = axis_sines(axes) * counts
    if adjacency is not None:
        C = np.where(np.asarray(adjacency, dtype=bool), C, 0.0)
    np.fill_diagonal(C, 0.0)
    return C
