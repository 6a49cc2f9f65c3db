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

Implementation. The sparse candidate list (blob, marker, w) is built vectorised: blobs are bucketed
into horizontal bands and sorted by (band, u); each marker's circle queries the bands it spans with
a ``searchsorted`` window (slightly widened, so a superset) and the exact test d ≤ r_m then filters.
A dense B × M table is never built. The sequential column removal is resolved in two phases:
1. vectorised "rounds": a blob whose still-present candidate columns are claimed by no earlier
   unresolved blob cannot be affected by anything before it, so its row is final; all such blobs
   are resolved at once and their columns removed. Measured on realistic scenes (500 markers ×
   500 blobs, σ = 0.05 m) the first round settles most blobs; later rounds settle fewer and fewer
   while costing the same fixed numpy overhead, so only ``_ROUNDS`` rounds are run;
2. a tight loop over the remaining blobs in received order, on plain Python lists.
Both phases are exact; the tests check the result against a literal dense row-by-row reading.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import reduce
from itertools import compress
from operator import add

import numpy as np

from camsel.geometry import Rig, in_view, project, world_to_camera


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


def predicted_in_view(rig: Rig, j: int, predictions: np.ndarray) -> np.ndarray:
    """(k,) int64 ascending ids of the predictions (M, 3) in view of camera ``j`` (SPEC §2 test).

    Markers behind the camera, outside the image or outside [near, far] are excluded.
    """
    P = world_to_camera(np.asarray(predictions, float).reshape(-1, 3), rig.R_wc[j], rig.T_wc[j])
    ok = in_view(P, rig.K[j], int(rig.width[j]), int(rig.height[j]),
                 float(rig.near[j]), float(rig.far[j]))
    return np.flatnonzero(ok).astype(np.int64)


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
    u, v = blobs[:, 0], blobs[:, 1]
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
    du = blobs[bi, 0] - cu[mi]
    dv = blobs[bi, 1] - cv[mi]
    d = np.sqrt(du * du + dv * dv)
    r = radius[mi]
    hit = d <= r
    bi, mi = bi[hit], mi[hit]
    w = d[hit] / r[hit]
    srt = np.argsort(bi, kind="stable")  # stable: keeps ascending marker order within a blob
    return bi[srt], mi[srt], w[srt]


def _full_rows(bi: np.ndarray, mi: np.ndarray, w: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each blob's row read with every column present, vectorised.

    Returns (blobs (G,), starts (G,), ends (G,) into the entries, best marker (G,), p (G,)).
    """
    starts = np.flatnonzero(np.r_[True, bi[1:] != bi[:-1]])
    ends = np.r_[starts[1:], bi.size]
    cnt = ends - starts
    grp = np.repeat(np.arange(starts.size), cnt)
    # bincount adds left to right in input order = ascending marker id within a blob, the same
    # sum the sequential loop forms.
    tot = np.bincount(grp, weights=w, minlength=starts.size)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(tot[grp] == 0.0, 1.0 / cnt[grp], w / tot[grp])
    qmin = np.minimum.reduceat(q, starts)
    cand = np.flatnonzero(q == qmin[grp])
    g = grp[cand]
    best = mi[cand[np.r_[True, g[1:] != g[:-1]]]]  # first minimum = lowest marker id on ties
    p = np.where(cnt == 1, 1.0, 1.0 - qmin)
    return bi[starts], starts, ends, best, p


def _resolve(bi: np.ndarray, mi: np.ndarray, w: np.ndarray, k: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sequential reading of SPEC §6 over the sorted candidate entries → (marker, blob, p).

    Exact and cheap: (1) every row is first read vectorised as if all its columns were present;
    (2) a blob that is the first claimant of each of its candidate columns ("free") cannot lose a
    column to an earlier blob, so that reading is final — all free blobs are settled at once and
    their columns removed (free blobs are pairwise column-disjoint); (3) the other blobs are read
    in received order by a tight loop on Python lists, which reuses the vectorised reading when
    none of the blob's columns has actually been taken and re-reads the row otherwise.
    """
    if bi.size == 0:
        e = np.empty(0, np.int64)
        return e, e, np.empty(0)
    gb, starts, ends, best, p = _full_rows(bi, mi, w)
    first = np.full(k, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(first, mi, bi)
    shared = (first[mi] != bi).astype(np.int64)
    free = np.add.reduceat(shared, starts) == 0
    taken = np.zeros(k, dtype=bool)
    taken[best[free]] = True
    out_m, out_b, out_p = [best[free]], [gb[free]], [p[free]]

    dep = np.flatnonzero(~free)
    if dep.size:
        cols = mi.tolist()
        ws = w.tolist()
        tk = bytearray(taken.tobytes())  # 0/1 per column
        get = tk.__getitem__
        rm: list[int] = []
        rb: list[int] = []
        rp: list[float] = []
        # C-level builtins (map, all, compress, reduce, min, index) do the per-candidate work.
        for a, e, b, c, pb in zip(starts[dep].tolist(), ends[dep].tolist(), gb[dep].tolist(),
                                  best[dep].tolist(), p[dep].tolist(), strict=True):
            cs = cols[a:e]
            present = [not f for f in map(get, cs)]
            if not all(present):
                pw = list(compress(ws[a:e], present))
                n = len(pw)
                if n == 0:
                    continue  # unassigned
                pc = list(compress(cs, present))
                if n == 1:
                    c, pb = pc[0], 1.0
                else:
                    # Left to right in ascending marker id, as bincount (w ≥ 0, so 0.0 + w0 = w0).
                    tot = reduce(add, pw)
                    if tot == 0.0:
                        c, pb = pc[0], 1.0 - 1.0 / n  # all 1/n: the lowest id wins the tie
                    else:
                        q = [x / tot for x in pw]
                        qb = min(q)
                        c, pb = pc[q.index(qb)], 1.0 - qb  # index: first = lowest id
            # else: no column of this row taken, the vectorised reading stands
            tk[c] = 1
            rm.append(c)
            rb.append(b)
            rp.append(pb)
        out_m.append(np.array(rm, dtype=np.int64))
        out_b.append(np.array(rb, dtype=np.int64))
        out_p.append(np.array(rp, dtype=np.float64))
    return np.concatenate(out_m), np.concatenate(out_b), np.concatenate(out_p)


def im_overlap(rig: Rig, j: int, pred_ids: np.ndarray, pred_pos: np.ndarray, sigma: float,
               blobs: np.ndarray) -> OverlapTable:
    """Identify camera ``j``'s blobs as predicted markers (SPEC §6).

    pred_ids : (k,) int64 unique marker ids (normally :func:`predicted_in_view`; any order).
    pred_pos : (k, 3) float64 predicted positions x̂_m, world metres, row-aligned with ``pred_ids``.
    sigma : prediction standard deviation σ, metres (> 0).
    blobs : (B, 2) float64 blob centroids (u, v) in pixels, in the order received.

    A predicted marker with non-positive depth (or a non-finite projection) has no circle: it is
    certainly occluded. A blob with a non-finite centroid matches nothing.
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    pid = np.asarray(pred_ids, dtype=np.int64).ravel()
    pos = np.asarray(pred_pos, dtype=float).reshape(-1, 3)
    if pid.size != pos.shape[0]:
        raise ValueError(f"pred_ids ({pid.size}) and pred_pos ({pos.shape[0]}) differ in length")
    srt = np.argsort(pid, kind="stable")
    pid, pos = pid[srt], pos[srt]
    if pid.size > 1 and np.any(pid[1:] == pid[:-1]):
        raise ValueError("pred_ids must be unique")
    blobs = np.asarray(blobs, dtype=float).reshape(-1, 2)
    k, B = pid.size, blobs.shape[0]

    P = world_to_camera(pos, rig.R_wc[j], rig.T_wc[j])
    z = P[:, 2]
    centres = project(P, rig.K[j])
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = rig.K[j, 0, 0] * (3.0 * sigma) / z
    circ = np.flatnonzero((z > 0) & np.isfinite(centres).all(axis=1) & np.isfinite(radius))
    fin = np.flatnonzero(np.isfinite(blobs).all(axis=1))
    bi, mi, w = _candidates(centres[circ], radius[circ], blobs[fin])
    bi, mi = fin[bi], circ[mi]  # back to received-blob rows and sorted-marker indices

    rm, rb, rp = _resolve(bi, mi, w, k)
    o = np.argsort(rm)
    had = np.zeros(k, dtype=bool)
    had[mi] = True
    taken = np.zeros(k, dtype=bool)
    taken[rm] = True
    return OverlapTable(
        ids=pid[rm[o]],
        p=rp[o],
        blob=rb[o],
        certainly_occluded=pid[~had],
        probably_occluded=pid[had & ~taken],
    )
