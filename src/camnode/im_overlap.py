"""im_overlap: identify predicted markers among a camera's blobs (SPEC §6, camera side, per frame).

For predicted marker m (position x̂_m in world, metres) the circle centre c_m is the projection of
x̂_m (pixels) and its radius is r_m = f · 3σ / z_c,m pixels (f = K[0, 0], z_c,m the depth of x̂_m).
For blob i with centroid b_i (pixels), d_im = ‖b_i − c_m‖ and w_im = d_im / r_m if d_im ≤ r_m, else ∞.

Rows (blobs) are read in the order received. When row i is read, its finite entries over the
columns (markers) still present are normalised, w ← w / Σw (Σ = 0 → each of the k entries is 1/k):
one finite entry → blob i is that marker with p = 1; several → m* = argmin w (ties: lowest marker
id), p = 1 − w*; none → blob i is unassigned. An assigned column is removed.

Numerical conventions (they make the result exactly reproducible, and the tests pin them):
- d = sqrt(du·du + dv·dv) with du = u_i − u_m, dv = v_i − v_m (float64, this order).
- Σw is the left-to-right float64 sum of the present finite entries in ascending marker-id order.
- The argmin compares the normalised values w/Σw (not the raw w), ties to the lowest marker id.

Implementation (measured on the 2-core reference machine: ~100 predictions × ~100 blobs, the
typical camera of N = 20, M = 300, in ≲ 150 µs; 500 × 500 ≈ 0.8 ms). At these sizes the cost is
the number of numpy calls (~1 µs each), not the arithmetic, so every step is written to make few:
- per-camera constants (R, T, K, image size, depth range) are read once into a
  :class:`CameraModel`, cached per rig object (weakly keyed, so never stale for a new rig);
- camera coordinates: one broadcast product per row of R (same element-wise sums as
  :func:`camsel.geometry.world_to_camera`), projection of both coordinates in one array;
- candidates: small tables (k·B ≤ ``_SWEEP_CELLS``) sort the blobs by u and take, per circle,
  the run of blobs whose u lies in its (widened) u-range (two ``searchsorted``); larger ones bucket
  the blobs in a row-major grid of cells (edge ≈ the mean radius), each circle's bounding box
  spanning one contiguous run per grid row. Either way the exact test d ≤ r_m decides, on the same
  arithmetic, so both give the same entries. No dense B × M table is built (~1 ms at 500 × 500);
- resolution: see :func:`_resolve`. A blob whose best candidate column appears in no earlier blob
  takes it without the sequential loop; the loop (C-level builtins) only visits the others; p is
  computed afterwards, vectorised, from which columns were present when each row was read.
  Vectorised "rounds" (settle every blob none of whose columns an earlier unresolved blob claims,
  repeat) were measured slower on realistic frames: tens of ~100 µs rounds at 500 × 500.
The tests check the result, bit for bit, against a literal dense row-by-row reading.

A camnode process runs all its hosted cameras in one pass, :func:`hosted_overlaps`: the same
element-wise operations broadcast over the cameras, one sweep and one reading for all of them
(equal, camera by camera, to :func:`predicted_in_view` + :func:`im_overlap`).

Variant ``assign="global"`` (not the report's): instead of reading rows in order, a minimum-cost
assignment of blobs to markers on the same w_im = d_im / r_m — as many blobs identified as any
one-to-one choice allows, and among those the least Σ w (see :func:`_assign_global`, which also
defines its p and its ties). The candidates, the table and the occlusion split are the same.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from functools import reduce
from itertools import filterfalse
from operator import add
from typing import Any

import numpy as np

from camsel.config import ASSIGNS
from camsel.geometry import Rig

# Candidate search: the u-sweep below this many (circle, blob) pairs, the 2-D grid above.
_SWEEP_CELLS = 1 << 16


@dataclass(frozen=True, eq=False)
class OverlapTable:
    """Result of :func:`im_overlap` for one camera and one frame (SPEC §6).

    ids : (n,) int64 ascending — identified marker ids.
    p : (n,) float64 — identification confidence p(i, j) of each id, in [0, 1].
    blob : (n,) int64 — row index (in the received blob order) of the blob assigned to each id.
    certainly_occluded : (a,) int64 ascending — predicted markers with no blob inside their circle.
    probably_occluded : (b,) int64 ascending — predicted markers with ≥ 1 blob inside their circle,
        all of which were taken by other markers.
    """

    ids: np.ndarray
    p: np.ndarray
    blob: np.ndarray
    certainly_occluded: np.ndarray
    probably_occluded: np.ndarray

    @property
    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """The (ids, p) pair consumed by :mod:`camnode.cost`."""
        return self.ids, self.p


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Per-camera constants of :func:`predicted_in_view` and :func:`im_overlap`, read once.

    Values are those of the rig (same dtypes: float64 arrays and numpy float64 scalars), so the
    arithmetic is the one of :mod:`camsel.geometry` bit for bit: camera coordinate c of a world
    point is ``(d0·R[0, c] + d1·R[1, c]) + d2·R[2, c]`` with d = P_w − T_wc, u = (f·(x/z) +
    K[0, 1]·(y/z)) + c_x, v = K[1, 1]·(y/z) + c_y, r = f·(3σ)/z. Arrays are coordinate-major
    ((3, M) and (2, M)): numpy's inner loops then run over the points, not over 3 coordinates.
    """

    R0: np.ndarray     # (3, 1) row 0 of R_wc as a column: the d0 coefficient of (x, y, z)
    R1: np.ndarray     # (3, 1) row 1
    R2: np.ndarray     # (3, 1) row 2
    T: np.ndarray      # (3, 1) T_wc
    f: np.float64      # K[0, 0]
    kdiag: np.ndarray  # (2, 1) (K[0, 0], K[1, 1])
    k01: np.float64    # K[0, 1] (skew)
    koff: np.ndarray   # (2, 1) (K[0, 2], K[1, 2])
    size: np.ndarray   # (2, 1) (W, H) float64
    near: float
    far: float

    @classmethod
    def of(cls, rig: Rig, j: int) -> CameraModel:
        """The model of camera ``j`` of ``rig`` (copies: later edits of the rig are not seen)."""
        R = np.array(rig.R_wc[j], dtype=np.float64)
        K = np.asarray(rig.K[j], dtype=np.float64)
        col = np.array(rig.T_wc[j], dtype=np.float64).reshape(3, 1)
        return cls(R[0].reshape(3, 1).copy(), R[1].reshape(3, 1).copy(), R[2].reshape(3, 1).copy(),
                   col, K[0, 0], np.array([[K[0, 0]], [K[1, 1]]]), K[0, 1],
                   np.array([[K[0, 2]], [K[1, 2]]]),
                   np.array([[int(rig.width[j])], [int(rig.height[j])]], dtype=np.float64),
                   float(rig.near[j]), float(rig.far[j]))

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """(M, 3) world points → (3, M) camera coordinates (x, y, z rows), equal bit for bit to
        ``world_to_camera(points, R_wc, T_wc).T``."""
        d = np.subtract(points.T, self.T, order="C")
        P = d[0] * self.R0
        P += d[1] * self.R1
        P += d[2] * self.R2
        return P

    def project(self, P: np.ndarray) -> np.ndarray:
        """(3, M) camera coordinates → (2, M) pixels (u, v rows), = ``camsel.geometry.project``.

        Call under ``np.errstate(divide="ignore", invalid="ignore")`` (z may be 0)."""
        n = P[:2] / P[2]
        uv = n * self.kdiag
        uv[0] += self.k01 * n[1]
        uv += self.koff
        return uv


_MODELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def camera_model(rig: Rig, j: int) -> CameraModel:
    """The :class:`CameraModel` of camera ``j``, cached per rig object.

    The cache is weakly keyed by the rig itself (not its ``id``): an entry dies with its rig, so a
    new rig never sees another's constants. A :class:`Rig` is treated as an immutable value
    (nothing edits its arrays in place); pass ``camera=CameraModel.of(rig, j)`` explicitly if it
    may be.
    """
    return _per_rig(_MODELS, rig, j, CameraModel.of)


def _per_rig(cache: weakref.WeakKeyDictionary, rig: Rig, key: Any, build: Any) -> Any:
    """``build(rig, key)``, kept in ``cache`` (weakly keyed by the rig) under ``key``."""
    try:
        entries = cache.setdefault(rig, {})
    except TypeError:  # not weak-referenceable: build every time
        return build(rig, key)
    got = entries.get(key)
    if got is None:
        got = entries[key] = build(rig, key)
    return got


def predicted_in_view(rig: Rig, j: int, predictions: np.ndarray,
                      camera: CameraModel | None = None) -> np.ndarray:
    """(k,) int64 ascending ids of the predictions (M, 3) in view of camera ``j`` (SPEC §2 test).

    Markers behind the camera, outside the image or outside [near, far] are excluded. The test
    is :func:`camsel.geometry.in_view` on :func:`camsel.geometry.world_to_camera`, bit for bit
    (same element-wise operations, fewer numpy calls). ``camera``: optional precomputed model of
    camera ``j`` (default: cached from ``rig``).
    """
    cam = camera if camera is not None else camera_model(rig, j)
    P = cam.to_camera(np.asarray(predictions, dtype=float).reshape(-1, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam.project(P)
        s = P * P
        dist = s[0] + s[1]
        dist += s[2]
        np.sqrt(dist, out=dist)
        box = uv >= 0
        box &= uv < cam.size
        ok = box[0] & box[1]
        ok &= P[2] > 0
        ok &= dist >= cam.near
        ok &= dist <= cam.far
    return ok.nonzero()[0].astype(np.int64, copy=False)


def _sweep_candidates(cu: np.ndarray, cv: np.ndarray, radius: np.ndarray, u: np.ndarray,
                      v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_candidates` for small tables: the same entries, found by a sweep over u.

    Blobs are sorted by u; each circle takes the run of blobs whose u lies in its widened u-range
    (a superset, like the grid's boxes: d ≤ r implies |u_b − c_u| ≤ r up to a few ulps), then the
    exact test d ≤ r_m, on the same arithmetic as the grid path, filters. One camera's case of
    :func:`_sweep_cameras`.
    """
    return _sweep_cameras(None, cu, cv, radius, None, u, v, 0.0)


def _candidates(centres: np.ndarray, radius: np.ndarray, blobs: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (blob, marker) with d ≤ r_m → (blob (E,), marker (E,), w (E,)), sorted by (blob, marker).

    ``centres`` (k, 2) and ``radius`` (k,) of markers that have a circle (finite centre, r > 0);
    ``blobs`` (B, 2) finite centroids; indices are row indices of these arrays.

    Blobs are bucketed in a grid of square cells (edge ≈ the mean radius) stored row-major as
    CSR, so the cells of one grid row that a circle's bounding box spans hold a contiguous run
    of blobs: each (marker, grid row) pair is one slice, with no search and no dense table.
    """
    k, B = radius.size, blobs.shape[0]
    if k == 0 or B == 0:
        e = np.empty(0, np.int64)
        return e, e, np.empty(0)
    u, v = blobs[:, 0].copy(), blobs[:, 1].copy()  # contiguous for the gathers below
    umin, vmin = float(u.min()), float(v.min())
    # Cell edge ~ the typical radius, with the grid capped at 2**20 cells.
    g = max(float(radius.mean()), (float(u.max()) - umin) / 1024.0,
            (float(v.max()) - vmin) / 1024.0, 1e-9)
    bx = np.floor((u - umin) / g).astype(np.int64)
    by = np.floor((v - vmin) / g).astype(np.int64)
    nx, ny = int(bx.max()) + 1, int(by.max()) + 1
    cell = by * nx + bx
    order = np.argsort(cell, kind="stable")
    cell_off = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(np.bincount(cell, minlength=nx * ny), out=cell_off[1:])
    # Widened bounding box: d ≤ r is decided below on the exact formula, the box need only be a
    # superset (|du| can exceed the rounded d by an ulp); floor(fl(·)) is monotone.
    cu, cv = centres[:, 0], centres[:, 1]
    pad = radius + 1e-6 * (1.0 + np.abs(cu) + np.abs(cv) + radius)
    x0 = np.clip(np.floor((cu - pad - umin) / g), 0, nx).astype(np.int64)
    x1 = np.clip(np.floor((cu + pad - umin) / g), -1, nx - 1).astype(np.int64)
    y0 = np.clip(np.floor((cv - pad - vmin) / g), 0, ny).astype(np.int64)
    y1 = np.clip(np.floor((cv + pad - vmin) / g), -1, ny - 1).astype(np.int64)
    nrow = np.where(x1 >= x0, np.maximum(y1 - y0 + 1, 0), 0)
    # (marker, grid row) queries, marker-major so the pairs come out in ascending marker order.
    qm = np.repeat(np.arange(k), nrow)
    qy = y0[qm] + np.arange(qm.size) - np.repeat(np.cumsum(nrow) - nrow, nrow)
    lo = cell_off[qy * nx + x0[qm]]
    cnt = cell_off[qy * nx + x1[qm] + 1] - lo
    mi = np.repeat(qm, cnt)
    bi = order[np.arange(mi.size) + np.repeat(lo - (np.cumsum(cnt) - cnt), cnt)]
    du = u[bi] - cu[mi]
    dv = v[bi] - cv[mi]
    d = np.sqrt(du * du + dv * dv)
    r = radius[mi]
    hit = d <= r
    bi, mi = bi[hit], mi[hit]
    w = d[hit] / r[hit]
    srt = np.argsort(bi, kind="stable")  # stable: keeps ascending marker order within a blob
    return bi[srt], mi[srt], w[srt]


def _exact_choice(cs: list[int], ws: list[float], tk: bytearray) -> int:
    """Literal reading of one row (SPEC §6) → chosen column or −1; ``cs`` ascending marker order."""
    pc = [c for c in cs if not tk[c]]
    pw = [x for c, x in zip(cs, ws, strict=True) if not tk[c]]
    if not pc:
        return -1
    tot = reduce(add, pw)
    if tot == 0.0:
        return pc[0]
    q = [x / tot for x in pw]
    return pc[q.index(min(q))]


def _resolve(bi: np.ndarray, mi: np.ndarray, w: np.ndarray, k: int, B: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sequential reading of SPEC §6 over the candidate entries → (marker, blob, p).

    ``bi, mi, w`` (E,) are sorted by (blob, marker); the result is in blob order. Exact, in
    two phases:
    1. decide *which* column each blob takes. Dividing by the positive Σw preserves order, so the
       argmin of the normalised row is the present candidate with the smallest raw w (ties: lowest
       id) — unless two different w of the row are within a few ulps (the division could round
       them equal; such "near-tie" rows are re-read literally). So each row's candidates are put
       in (w, id) order and the row takes the first column still present. A row whose first
       column appears in no earlier row (and is no near-tie) takes it whatever came before — the
       column cannot have been taken — and marking all those columns up front changes no other
       row: a later row's column is not among an earlier row's candidates. Only the remaining
       rows are read in a sequential loop (C-level builtins, no arithmetic) — after a second
       look settles, the same way, each row whose first column is listed earlier only by settled
       rows that take other columns;
    2. p is then computed vectorised: entry (b, c) was present when row b was read iff column c
       was not taken by an earlier blob; Σw over those entries (bincount: left to right in
       ascending marker id), p = 1 − w*/Σw (1 − 1/k if Σw = 0; 1 if one entry).
    Measured against vectorised "rounds" (settle all blobs whose columns no earlier unresolved
    blob claims, repeat): a realistic 500 × 500 frame needs tens of rounds at ~100 µs each.
    """
    E = bi.size
    if E == 0:
        e = np.empty(0, np.int64)
        return e, e, np.empty(0)
    new = np.empty(E, dtype=bool)  # first entry of its blob
    new[0] = True
    np.not_equal(bi[1:], bi[:-1], out=new[1:])
    starts = new.nonzero()[0]
    grp = new.cumsum()
    grp -= 1
    gb = bi[starts]
    # (blob, w, marker) order: key = blob + w/2 keeps blobs apart (w ∈ [0, 1]) and is monotone
    # in w, so the blobs keep their positions; a stable sort breaks equal keys by the input order,
    # ascending marker id.
    ow = (bi + 0.5 * w).argsort(kind="stable")  # input is nearly sorted: cheap
    wo, mo = w[ow], mi[ow]
    near_blob = _near_rows(wo, new, grp, starts.size, B)
    fc = mo[starts]  # each blob's first column in (w, id) order
    ch, free, rest = _settle(bi, mi, grp, gb, fc, near_blob, k, B)
    if rest.size:
        ch[rest] = _read_rows(starts, rest, fc[free], mo, mi, w, near_blob, k)
    return _chosen_p(bi, mi, w, grp, gb, ch, k, B)


def _near_rows(wo: np.ndarray, new: np.ndarray, grp: np.ndarray, G: int, B: int
               ) -> np.ndarray | None:
    """(G,) bool: the blobs whose row must be read literally (near-ties), or None for none.

    ``wo`` (E,) w in (blob, w, marker) order. Near-ties: consecutive w of a blob that differ by
    ≤ 2^-48 relative, or by ≤ ``thr`` absolute — this covers distinct w whose keys collapse
    (|Δw| ≤ 2 ulp(B) ≤ thr), whose order the sort then does not see — and w so small that a
    quotient could underflow to a tie with 0.
    """
    thr = 2.0 ** (int(B).bit_length() - 50)
    gap = wo[1:] - wo[:-1]
    lim = wo[1:] * 2.0 ** -48
    lim += thr
    near = gap <= lim
    near &= gap != 0.0
    near &= ~new[1:]
    tiny = wo < 2.0 ** -900
    if tiny.any():
        tiny &= wo > 0.0
        near |= tiny[1:]
        near_any = bool(near.any()) or bool(tiny[0])
    else:
        tiny = None
        near_any = bool(near.any())
    if not near_any:
        return None
    near_blob = np.zeros(G, dtype=bool)
    near_blob[grp[1:][near]] = True
    if tiny is not None and tiny[0]:
        near_blob[0] = True
    return near_blob


def _settle(bi: np.ndarray, mi: np.ndarray, grp: np.ndarray, gb: np.ndarray, fc: np.ndarray,
            near_blob: np.ndarray | None, k: int, B: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The blobs whose column is settled without a sequential read → (chosen column (G,), −1
    where unsettled; settled (G,) bool; the unsettled blobs' indices, ascending)."""
    # Column c is uncontested for its first blob (the lowest that lists it).
    first = np.empty(k, dtype=np.int64)
    first.fill(B)
    np.minimum.at(first, mi, bi)
    free = first[fc] == gb
    if near_blob is not None:
        free &= ~near_blob
    ch = np.where(free, fc, -1)
    rest = (~free).nonzero()[0]
    if rest.size:
        # Second look: a blob whose first column is listed earlier only by settled blobs that
        # take other columns takes it too (no earlier blob can have taken it), about half the
        # rest on realistic frames. Blocking entries: any of an unsettled blob, and the column
        # a settled blob takes.
        block = ~free[grp]
        block |= ch[grp] == mi
        blk = np.empty(k, dtype=np.int64)
        blk.fill(B)
        np.minimum.at(blk, mi[block], bi[block])
        two = blk[fc[rest]] == gb[rest]
        if near_blob is not None:
            two &= ~near_blob[rest]
        if two.any():
            got2 = rest[two]
            ch[got2] = fc[got2]
            free[got2] = True
            rest = rest[~two]
    return ch, free, rest


def _read_rows(starts: np.ndarray, rest: np.ndarray, settled_cols: np.ndarray, mo: np.ndarray,
               mi: np.ndarray, w: np.ndarray, near_blob: np.ndarray | None, k: int) -> list[int]:
    """The columns of the unsettled blobs ``rest``, read in blob order (−1: none left), the
    columns ``settled_cols`` being taken already; a near-tie row is read literally."""
    tka = np.zeros(k, dtype=np.uint8)
    tka[settled_cols] = 1
    tk = bytearray(tka)
    colw = mo.tolist()
    ends = np.empty(starts.size, dtype=np.int64)
    ends[:-1] = starts[1:]
    ends[-1] = mo.size
    got = []
    if near_blob is None:
        for a, e in zip(starts[rest].tolist(), ends[rest].tolist(), strict=True):
            c = next(filterfalse(tk.__getitem__, colw[a:e]), -1)  # first column not taken
            if c >= 0:
                tk[c] = 1
            got.append(c)
        return got
    cols, ws = mi.tolist(), w.tolist()
    for a, e, nb in zip(starts[rest].tolist(), ends[rest].tolist(), near_blob[rest].tolist(),
                        strict=True):
        if nb:
            c = _exact_choice(cols[a:e], ws[a:e], tk)
        else:
            c = next(filterfalse(tk.__getitem__, colw[a:e]), -1)
        if c >= 0:
            tk[c] = 1
        got.append(c)
    return got


def _chosen_p(bi: np.ndarray, mi: np.ndarray, w: np.ndarray, grp: np.ndarray, gb: np.ndarray,
              ch: np.ndarray, k: int, B: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(marker, blob, p) of every blob that took column ``ch`` (phase 2 of :func:`_resolve`)."""
    G = gb.size
    taker = np.empty(k, dtype=np.int64)  # B where a column is not taken
    taker.fill(B)
    ok = ch >= 0
    taker[ch[ok]] = gb[ok]
    present = taker[mi] >= bi  # not taken by an earlier blob (taken by b itself counts)
    n = np.bincount(grp, weights=present, minlength=G)
    # Adding +0.0 for absent entries leaves a non-negative running sum unchanged.
    tot = np.bincount(grp, weights=np.where(present, w, 0.0), minlength=G)
    present &= mi == ch[grp]
    sel = present.nonzero()[0]  # the chosen entry of each assigned blob
    sg = grp[sel]
    ns, ts = n[sg], tot[sg]
    zero = ts == 0.0
    if zero.any():
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(zero, 1.0 / ns, w[sel] / ts)
    else:
        q = w[sel] / ts
    p = np.where(ns == 1, 1.0, 1.0 - q)
    return mi[sel], gb[sg], p


# The global solver: dense below this many (contested blob, contested marker) cells, sparse above.
_DENSE_CELLS = 1 << 16


def load_solver() -> None:
    """Import (and run once) both solvers of ``assign="global"``: their first use costs about a
    second, which a camera node spends at start-up, not inside the first contested frame's
    budget (a frame without contested blobs never reaches the solver)."""
    e = np.arange(2)
    _solve(e, e, e, np.ones(2))  # dense
    big = np.arange(int(_DENSE_CELLS ** 0.5) + 1)
    _solve(big, big, big, np.ones(big.size))  # sparse: R·C = 257² > the dense limit


def _solve(idx: np.ndarray, rb: np.ndarray, rm: np.ndarray, rw: np.ndarray) -> np.ndarray:
    """The chosen entries (values of ``idx``) of the most pairs with the least Σ w among entries
    (``rb``, ``rm``, ``rw``), sorted by (blob, marker); see :func:`_assign_global`.

    Rows are the distinct blobs (ascending), columns the distinct markers (ascending). Dense
    (:func:`scipy.optimize.linear_sum_assignment`): non-entries cost L = n + 1, n = min(R, C).
    Sparse, for large crowded tables (:func:`scipy.sparse.csgraph.min_weight_full_bipartite_matching`,
    which needs every row matchable): entry cost 1 + w, plus one private dummy column per row
    of cost L = 2(n + 1); a row matched to its dummy is unassigned. Either way each extra pair
    lowers the solver's cost by more than n (by L dense, by L − 1 sparse), more than Σ w (≤ n)
    can differ between two assignments: the minimum of the solver's cost is the objective's.
    """
    from scipy.optimize import linear_sum_assignment  # lazy: only this variant needs scipy

    ub, ib = np.unique(rb, return_inverse=True)
    um, im = np.unique(rm, return_inverse=True)
    R, C = ub.size, um.size
    n = min(R, C)
    if R * C <= _DENSE_CELLS:
        cost = np.full((R, C), float(n + 1))
        cand = np.full((R, C), -1, dtype=np.int64)
        cost[ib, im] = rw
        cand[ib, im] = idx
        r, c = linear_sum_assignment(cost)
        got = cand[r, c]
        return got[got >= 0]
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import min_weight_full_bipartite_matching

    dummy = np.arange(R)
    A = csr_matrix((np.concatenate([rw + 1.0, np.full(R, 2.0 * (n + 1))]),
                    (np.concatenate([ib, dummy]), np.concatenate([im, dummy + C]))),
                   shape=(R, C + R))
    r, c = min_weight_full_bipartite_matching(A)
    real = c < C
    # (row, column) keys of the entries ascend (entries sorted by blob, then marker).
    return idx[(ib * C + im).searchsorted(r[real] * C + c[real])]


def _assign_global(bi: np.ndarray, mi: np.ndarray, w: np.ndarray, k: int, B: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The global reading over the candidate entries → (marker, blob, p), in no fixed order.

    ``bi, mi, w`` (E,) are sorted by (blob, marker), w = d/r ∈ [0, 1]. Objective: among all
    one-to-one sets of candidate pairs, those with the most pairs, and among them the least
    Σ w. Solved by :func:`scipy.optimize.linear_sum_assignment` on a dense cost matrix whose
    non-candidate entries cost L = n + 1 (n = min of its two sizes): an assignment with one more
    such entry costs more than any difference in Σ w (≤ n) can repay, so the solver's minimum is
    the objective's, and the L entries it is forced to take are dropped afterwards (a sparse
    solver above ``_DENSE_CELLS`` cells, same objective: :func:`_solve`).

    A pair that is its blob's only candidate and its marker's only candidate (an isolated edge:
    most of a realistic frame) is in every optimum and never reaches the solver; the matrix holds
    only the other blobs (rows, ascending received index) and markers (columns, ascending id).
    Exact ties between optimal assignments are broken by the solver's deterministic order on
    that matrix (no rule beyond it): the same inputs always give the same table.

    p of the pair (b, m): the normalisation of the greedy reading over *all* of row b's finite
    entries (no column is ever removed here): Σw is the left-to-right float64 sum of row b's
    entries in ascending marker id (bincount), p = 1 − w_bm/Σw; p = 1 − 1/k_b if Σw = 0 and the
    row has k_b ≥ 2 entries; p = 1 if it has one.
    """
    if bi.size == 0:
        e = np.empty(0, np.int64)
        return e, e, np.empty(0)
    nb = np.bincount(bi, minlength=B)
    nm = np.bincount(mi, minlength=k)
    alone = nb[bi] == 1
    alone &= nm[mi] == 1
    sel = alone.nonzero()[0]
    rest = (~alone).nonzero()[0]
    if rest.size:
        sel = np.concatenate([sel, _solve(rest, bi[rest], mi[rest], w[rest])])
    # p from each chosen blob's whole row (sums in ascending marker order, as bincount adds).
    tot = np.bincount(bi, weights=w, minlength=B)
    sb = bi[sel]
    ns, ts, ws = nb[sb], tot[sb], w[sel]
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(ts == 0.0, 1.0 / ns, ws / ts)
    p = np.where(ns == 1, 1.0, 1.0 - q)
    return mi[sel], sb, p


def _circles(cam: CameraModel, pos: np.ndarray, sigma: float
             ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
    """The markers ``pos`` (k, 3) that have a circle in ``cam``'s image → (their indices, None
    for all; centre u, v and radius r_m = f · 3σ / z_c in px of each, SPEC §6)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        P = cam.to_camera(pos)
        z = P[2]
        centres = cam.project(P)
        radius = cam.f * (3.0 * sigma) / z
        good = np.isfinite(centres)
        ok = good[0] & good[1]
        ok &= z > 0
        ok &= np.isfinite(radius)
    circ = None if ok.all() else ok.nonzero()[0]
    cu, cv = centres[0], centres[1]
    if circ is not None:
        cu, cv, radius = cu[circ], cv[circ], radius[circ]
    return circ, cu, cv, radius


def im_overlap(rig: Rig, j: int, pred_ids: np.ndarray, pred_pos: np.ndarray, sigma: float,
               blobs: np.ndarray, camera: CameraModel | None = None, assign: str = "greedy"
               ) -> OverlapTable:
    """Identify camera ``j``'s blobs as predicted markers (SPEC §6).

    pred_ids : (k,) int64 unique marker ids (normally :func:`predicted_in_view`; any order).
    pred_pos : (k, 3) float64 predicted positions x̂_m, world metres, row-aligned with ``pred_ids``.
    sigma : prediction standard deviation σ, metres (> 0).
    blobs : (B, 2) float64 blob centroids (u, v) in pixels, in the order received.
    camera : optional precomputed :class:`CameraModel` of camera ``j`` (default: cached from ``rig``).
    assign : ``"greedy"`` — SPEC §6's row-by-row reading (the report's; module docstring);
        ``"global"`` — a minimum-cost assignment on the same w_im = d_im / r_m: the most blobs
        identified, then the least total w (details, p and ties: :func:`_assign_global`). The
        table has the same meaning either way; the occlusion split is unchanged (under global a
        marker left without a blob but with candidates has them all taken: else the assignment
        could grow).

    A predicted marker with non-positive depth (or a non-finite projection) has no circle: it is
    certainly occluded. A blob with a non-finite centroid matches nothing.
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    if assign not in ASSIGNS:
        raise ValueError(f"assign must be one of {', '.join(ASSIGNS)}, got {assign!r}")
    pid = np.asarray(pred_ids, dtype=np.int64).ravel()
    pos = np.asarray(pred_pos, dtype=float).reshape(-1, 3)
    if pid.size != pos.shape[0]:
        raise ValueError(f"pred_ids ({pid.size}) and pred_pos ({pos.shape[0]}) differ in length")
    k = pid.size
    if k > 1 and not (pid[1:] > pid[:-1]).all():  # not already strictly ascending
        srt = np.argsort(pid, kind="stable")
        pid, pos = pid[srt], pos[srt]
        if np.any(pid[1:] == pid[:-1]):
            raise ValueError("pred_ids must be unique")
    blobs = np.asarray(blobs, dtype=float).reshape(-1, 2)
    B = blobs.shape[0]
    cam = camera if camera is not None else camera_model(rig, j)
    circ, cu, cv, radius = _circles(cam, pos, sigma)
    good = np.isfinite(blobs)
    fin = None if good.all() else np.flatnonzero(good[:, 0] & good[:, 1])
    fb = blobs if fin is None else blobs[fin]
    nk, nb = radius.size, fb.shape[0]
    if nk == 0 or nb == 0:
        e = np.empty(0, np.int64)
        bi, mi, w = e, e, np.empty(0)
    elif nk * nb <= _SWEEP_CELLS:
        bi, mi, w = _sweep_candidates(cu, cv, radius, fb[:, 0], fb[:, 1])
    else:
        bi, mi, w = _candidates(np.stack([cu, cv], axis=1), radius, fb)
    if fin is not None:
        bi = fin[bi]  # back to received-blob rows
    if circ is not None:
        mi = circ[mi]  # back to sorted-marker indices

    rm, rb, rp = (_resolve if assign == "greedy" else _assign_global)(bi, mi, w, k, B)
    had = np.zeros(k, dtype=bool)
    had[mi] = True
    taken = np.zeros(k, dtype=bool)
    taken[rm] = True
    o = rm.argsort()
    had &= ~taken
    return OverlapTable(
        ids=pid[rm[o]],
        p=rp[o],
        blob=rb[o],
        certainly_occluded=pid[~(had | taken)],
        probably_occluded=pid[had],
    )


# ---------------------------------------------------------------------------------------------
# Every hosted camera of a process in one pass


@dataclass(frozen=True, eq=False)
class CameraStack:
    """The :class:`CameraModel` constants of cameras ``cams`` stacked on a leading axis (K, …).

    Same values and dtypes as the per-camera models, so every element-wise operation of
    :func:`hosted_overlaps` is the one of :func:`predicted_in_view` and :func:`im_overlap`.
    """

    cams: tuple[int, ...]
    R0: np.ndarray     # (K, 3, 1) row 0 of each R_wc as a column
    R1: np.ndarray     # (K, 3, 1)
    R2: np.ndarray     # (K, 3, 1)
    T: np.ndarray      # (K, 3, 1) T_wc
    f: np.ndarray      # (K, 1) K[0, 0]
    kdiag: np.ndarray  # (K, 2, 1) (K[0, 0], K[1, 1])
    k01: np.ndarray    # (K, 1) K[0, 1]
    koff: np.ndarray   # (K, 2, 1) (K[0, 2], K[1, 2])
    size: np.ndarray   # (K, 2, 1) (W, H) float64
    near: np.ndarray   # (K, 1)
    far: np.ndarray    # (K, 1)
    stride: float      # power of two > 2 · the widest image: the sweep key's camera spacing

    @classmethod
    def of(cls, rig: Rig, cams: tuple[int, ...]) -> CameraStack:
        ms = [CameraModel.of(rig, j) for j in cams]

        def st(name: str) -> np.ndarray:
            return np.stack([getattr(m, name) for m in ms])

        col = [np.array([getattr(m, n) for m in ms], dtype=np.float64).reshape(-1, 1)
               for n in ("f", "k01", "near", "far")]
        wmax = float(max((m.size[0, 0] for m in ms), default=1.0))
        return cls(tuple(cams), st("R0"), st("R1"), st("R2"), st("T"), col[0], st("kdiag"),
                   col[1], st("koff"), st("size"), col[2], col[3],
                   float(2.0 ** math.ceil(math.log2(2.0 * wmax + 2.0))))


_STACKS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def camera_stack(rig: Rig, cams: tuple[int, ...]) -> CameraStack:
    """The :class:`CameraStack` of ``cams``, cached per rig object (as :func:`camera_model`)."""
    return _per_rig(_STACKS, rig, cams, CameraStack.of)


def _sweep_cameras(cc: np.ndarray | None, cu: np.ndarray, cv: np.ndarray, radius: np.ndarray,
                   cb: np.ndarray | None, u: np.ndarray, v: np.ndarray, stride: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The u-sweep candidates of several cameras at once → (blob, circle, w) sorted by blob.

    ``cc`` (k,) camera of each circle, ``cb`` (B,) camera of each blob (both non-decreasing
    integers; both None: one camera, the key is u itself). The sweep key is ``camera · stride +
    u``: each circle takes the run of keys in its widened u-range (widened again by a few ulps of
    the largest key, which covers the rounding of the key itself), entries of another camera are
    dropped (a blob's u far outside its image can land in a neighbour's range), and the exact
    test d ≤ r_m, the same arithmetic as the grid path, decides. Entries come out circle-major,
    then stably by blob: within a blob (one camera) in ascending circle order. (Array methods
    rather than ``np.*`` wrappers throughout: at ~100 × 100 the Python-level wrapper cost is
    measurable.)
    """
    k = radius.size
    one = cc is None
    if one:
        key, q = u, cu
    else:
        key = cb * stride
        key += u
        q = cc * stride
        q += cu
    ob = key.argsort(kind="stable")
    sk = key[ob]
    pad = np.abs(cu)
    pad += np.abs(cv)
    pad += radius
    pad += 1.0
    pad *= 1e-6
    pad += radius
    if not one:
        pad += 4.0 * float(np.spacing(float(np.abs(q).max()) + float(pad.max())))
    lo = sk.searchsorted(q - pad)
    cnt = sk.searchsorted(q + pad, "right")
    cnt -= lo
    np.maximum(cnt, 0, out=cnt)
    end = cnt.cumsum()
    E = int(end[-1])
    if E == 0:
        e = np.empty(0, np.int64)
        return e, e, np.empty(0)
    lo -= end
    lo += cnt
    mi = np.arange(k).repeat(cnt)
    at = np.arange(E)
    at += lo.repeat(cnt)
    bi = ob[at]
    du = u[bi] - cu[mi]
    dv = v[bi] - cv[mi]
    du *= du
    dv *= dv
    du += dv
    d = np.sqrt(du, out=du)
    r = radius[mi]
    ok = d <= r
    if not one:
        ok &= cb[bi] == cc[mi]
    hit = ok.nonzero()[0]
    b = bi[hit]
    if u.size > 1:
        hit = hit[b.argsort(kind="stable")]  # stable: keeps ascending circle order within a blob
    return bi[hit], mi[hit], d[hit] / r[hit]


def _stack_circles(st: CameraStack, pts: np.ndarray, sigma: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray]:
    """:func:`predicted_in_view` and the circles of :func:`_circles` for every camera of ``st``
    at once, from the (M, 3) predictions ``pts`` → (camera index, marker id, u, v, r, has a
    circle), one entry per (camera, predicted-in-view marker), camera-major, ids ascending."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # (K, 3, M): the element-wise sums of CameraModel.to_camera, per camera.
        d = np.subtract(pts.T[None], st.T)
        P = d[:, 0:1] * st.R0
        P += d[:, 1:2] * st.R1
        P += d[:, 2:3] * st.R2
        z = P[:, 2]
        n = P[:, :2] / P[:, 2:3]
        uv = n * st.kdiag
        uv[:, 0] += st.k01 * n[:, 1]
        uv += st.koff
        s = P * P
        dist = s[:, 0] + s[:, 1]
        dist += s[:, 2]
        np.sqrt(dist, out=dist)
        box = uv >= 0
        box &= uv < st.size
        ok = box[:, 0] & box[:, 1]
        ok &= z > 0
        ok &= dist >= st.near
        ok &= dist <= st.far
        M = pts.shape[0]
        flat = ok.ravel().nonzero()[0]  # the predicted ids of each camera: camera-major, ascending
        ci = flat // M
        mk = flat - ci * M
        at = ci * (3 * M) + mk  # (camera, coordinate, marker) flat index of coordinate 0
        zc = P.ravel()[at + 2 * M]
        at -= ci * M  # (camera, u|v, marker) of u
        uvf = uv.ravel()
        cu, cv = uvf[at], uvf[at + M]
        radius = st.f.ravel()[ci] * (3.0 * sigma) / zc
        good = np.isfinite(cu)
        good &= np.isfinite(cv)
        good &= zc > 0
        good &= np.isfinite(radius)
    return ci, mk, cu, cv, radius, good


def hosted_overlaps(rig: Rig, cams: list[int] | tuple[int, ...], predictions: np.ndarray,
                    sigma: float, centroids: np.ndarray, offsets: np.ndarray,
                    assign: str = "greedy") -> list[OverlapTable]:
    """:func:`predicted_in_view` then :func:`im_overlap` of every camera of ``cams``, in one pass.

    predictions : (M, 3) float64 x̂, world metres (NaN rows — absent markers — are in no view).
    centroids : (B, 2) float64 blob centroids, px; camera ``cams[i]``'s are rows
        ``offsets[i]:offsets[i + 1]`` (offsets (K+1,) non-decreasing, from 0 to B), in the order
        received. sigma, assign : as :func:`im_overlap`.
    Returns one :class:`OverlapTable` per camera of ``cams``, equal bit for bit (values and
    dtypes) to ``im_overlap(rig, j, ids, predictions[ids], sigma, blobs_j, assign=assign)`` with
    ``ids = predicted_in_view(rig, j, predictions)``.

    How: the K cameras' coordinates, projections and view tests are one (K, 3, M) broadcast of the
    same element-wise operations; the candidates are one sweep over all cameras' circles and blobs
    (:func:`_sweep_cameras`; a camera whose table exceeds ``_SWEEP_CELLS`` takes the grid, as
    alone); the greedy reading is one :func:`_resolve` over every camera's rows in camera order.
    That reading is exact per camera: a camera's columns appear only in its own rows, and a larger
    blob count only flags more rows as near-ties, which are then read literally. ``"global"`` runs
    its solver per camera (its tie order is the solver's on one camera's matrix).
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    if assign not in ASSIGNS:
        raise ValueError(f"assign must be one of {', '.join(ASSIGNS)}, got {assign!r}")
    cams = tuple(int(j) for j in cams)
    K = len(cams)
    pts = np.asarray(predictions, dtype=float).reshape(-1, 3)
    xy = np.asarray(centroids, dtype=float).reshape(-1, 2)
    off = np.asarray(offsets, dtype=np.int64).ravel()
    if off.size != K + 1 or (K and (off[0] != 0 or off[-1] != xy.shape[0] or (np.diff(off) < 0).any())):
        raise ValueError(f"offsets must be {K + 1} non-decreasing row bounds from 0 to {xy.shape[0]}")
    if K == 0:
        return []
    st = camera_stack(rig, cams)
    ci, mk, cu, cv, radius, good = _stack_circles(st, pts, sigma)
    ncol = np.bincount(ci, minlength=K)
    col_off = np.zeros(K + 1, dtype=np.int64)
    np.cumsum(ncol, out=col_off[1:])
    S, B = mk.size, xy.shape[0]
    circ = None if good.all() else good.nonzero()[0]
    cc = ci
    if circ is not None:
        cc, cu, cv, radius = ci[circ], cu[circ], cv[circ], radius[circ]
    fine = np.isfinite(xy)
    fin = None if fine.all() else np.flatnonzero(fine[:, 0] & fine[:, 1])
    nb_cam = np.diff(off)
    cb = np.arange(K).repeat(nb_cam)
    fb = xy if fin is None else xy[fin]
    if fin is not None:
        cb = cb[fin]
    bi, mi, w = _camera_candidates(st.stride, cc, cu, cv, radius, cb, fb)
    if fin is not None:
        bi = fin[bi]
    if circ is not None:
        mi = circ[mi]

    if assign == "greedy":
        rm, rb, rp = _resolve(bi, mi, w, S, B)
    else:
        rm, rb, rp = _global_per_camera(bi, mi, w, off, col_off, ncol)
    return _camera_tables(K, S, ci, mk, mi, off, rm, rb, rp)


def _global_per_camera(bi: np.ndarray, mi: np.ndarray, w: np.ndarray, off: np.ndarray,
                       col_off: np.ndarray, ncol: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_assign_global` of each camera alone (the solver's tie order is per camera: one
    matrix each) → (column, blob, p) of all; blobs ``off``, columns ``col_off`` per camera."""
    parts = []
    ends = bi.searchsorted(off)
    nb_cam = np.diff(off)
    for i in range(ncol.size):
        a, e = int(ends[i]), int(ends[i + 1])
        m_, b_, p_ = _assign_global(bi[a:e] - off[i], mi[a:e] - col_off[i], w[a:e],
                                    int(ncol[i]), int(nb_cam[i]))
        parts.append((m_ + col_off[i], b_ + off[i], p_))
    return tuple(np.concatenate(x) for x in zip(*parts, strict=True))


def _camera_tables(K: int, S: int, ci: np.ndarray, mk: np.ndarray, mi: np.ndarray,
                   off: np.ndarray, rm: np.ndarray, rb: np.ndarray, rp: np.ndarray
                   ) -> list[OverlapTable]:
    """Split the reading (column ``rm``, blob ``rb``, p ``rp``) of all S columns (camera ``ci``,
    marker ``mk``) into one :class:`OverlapTable` per camera; ``mi`` every candidate's column."""
    had = np.zeros(S, dtype=bool)
    had[mi] = True
    taken = np.zeros(S, dtype=bool)
    taken[rm] = True
    o = rm.argsort()
    col = rm[o]
    ccam = ci[col]
    ids, p, blob = mk[col], rp[o], rb[o] - off[ccam]
    had &= ~taken
    certain = (~(had | taken)).nonzero()[0]
    probable = had.nonzero()[0]
    bounds = [np.searchsorted(ccam, np.arange(K + 1)).tolist(),
              np.searchsorted(ci[certain], np.arange(K + 1)).tolist(),
              np.searchsorted(ci[probable], np.arange(K + 1)).tolist()]
    mc, mp = mk[certain], mk[probable]
    out = []
    for i in range(K):
        a, e = bounds[0][i], bounds[0][i + 1]
        out.append(OverlapTable(ids=ids[a:e], p=p[a:e], blob=blob[a:e],
                                certainly_occluded=mc[bounds[1][i]:bounds[1][i + 1]],
                                probably_occluded=mp[bounds[2][i]:bounds[2][i + 1]]))
    return out


def _camera_candidates(stride: float, cc: np.ndarray, cu: np.ndarray, cv: np.ndarray,
                       radius: np.ndarray, cb: np.ndarray, blobs: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (blob, circle) entry of every camera with d ≤ r_m, sorted by (blob, circle).

    Cameras whose table (circles × blobs) is at most ``_SWEEP_CELLS`` share one
    :func:`_sweep_cameras`; a larger one takes :func:`_candidates` alone (the grid: far fewer
    candidate pairs on crowded images). Each blob's entries come from one camera, so a stable
    sort of the joined lists by blob keeps every blob's ascending circle order.
    """
    e = np.empty(0, np.int64)
    if radius.size == 0 or cb.size == 0:
        return e, e, np.empty(0)
    K = int(max(cc[-1], cb[-1])) + 1
    nk = np.bincount(cc, minlength=K)
    nb = np.bincount(cb, minlength=K)
    big = (nk * nb > _SWEEP_CELLS).nonzero()[0]
    if big.size == 0:
        return _sweep_cameras(cc, cu, cv, radius, cb, blobs[:, 0].copy(), blobs[:, 1].copy(), stride)
    kofs = np.concatenate([[0], nk.cumsum()])
    bofs = np.concatenate([[0], nb.cumsum()])
    small_c = ~np.isin(cc, big)
    small_b = ~np.isin(cb, big)
    parts = []
    if small_c.any() and small_b.any():
        sc, sb = small_c.nonzero()[0], small_b.nonzero()[0]
        b_, m_, w_ = _sweep_cameras(cc[sc], cu[sc], cv[sc], radius[sc], cb[sb], blobs[sb, 0],
                                    blobs[sb, 1], stride)
        parts.append((sb[b_], sc[m_], w_))
    for c in big.tolist():
        k0, b0 = int(kofs[c]), int(bofs[c])
        sl, bl = slice(k0, int(kofs[c + 1])), slice(b0, int(bofs[c + 1]))
        b_, m_, w_ = _candidates(np.stack([cu[sl], cv[sl]], axis=1), radius[sl], blobs[bl])
        parts.append((b_ + b0, m_ + k0, w_))
    bi, mi, w = (np.concatenate(x) for x in zip(*parts, strict=True))
    srt = bi.argsort(kind="stable")
    return bi[srt], mi[srt], w[srt]
