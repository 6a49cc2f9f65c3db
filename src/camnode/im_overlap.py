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

Implementation (500 predictions × 500 blobs ≈ 0.8 ms on the reference machine):
- candidates: blobs are bucketed in a row-major grid of cells (edge ≈ the mean radius); each
  circle's bounding box spans contiguous runs of blobs, one slice per grid row, and the exact
  test d ≤ r_m filters them. No dense B × M table is built (measured ~1 ms for 500 × 500 alone).
- resolution: see :func:`_resolve`. The sequential loop only picks columns (first present
  candidate in (w, id) order, C-level builtins); p is computed afterwards, vectorised, from which
  columns were present when each row was read. Vectorised "rounds" (settle every blob none of
  whose columns an earlier unresolved blob claims, repeat) were measured slower on realistic
  frames: most blobs share a column with an earlier one, so tens of ~100 µs rounds are needed.
The tests check the result, bit for bit, against a literal dense row-by-row reading.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import reduce
from itertools import filterfalse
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

    ``bi, mi, w`` (E,) are sorted by (blob, marker). Exact, in two phases:
    1. the sequential part only decides *which* column each blob takes. Dividing by the positive
       Σw preserves order, so the argmin of the normalised row is the present candidate with the
       smallest raw w (ties: lowest id) — unless two different w of the row are within a few ulps
       (the division could round them equal; such "near-tie" rows are re-read literally). So a
       tight loop walks each row's candidates in (w, id) order and takes the first column still
       present: C-level builtins, no arithmetic;
    2. p is then computed vectorised: entry (b, c) was present when row b was read iff column c
       was not taken by an earlier blob; Σw over those entries (bincount: left to right in
       ascending marker id), p = 1 − w*/Σw (1 − 1/k if Σw = 0; 1 if one entry).
    Measured against vectorised "rounds" (settle all blobs whose columns no earlier unresolved
    blob claims, repeat): a realistic 500 × 500 frame needs tens of rounds at ~100 µs each, while
    this loop costs ~0.3 µs per blob.
    """
    if bi.size == 0:
        e = np.empty(0, np.int64)
        return e, e, np.empty(0)
    starts = np.flatnonzero(np.r_[True, bi[1:] != bi[:-1]])
    ends = np.r_[starts[1:], bi.size]
    grp = np.repeat(np.arange(starts.size), ends - starts)
    # (blob, w, marker) order: key = blob + w/2 keeps blobs apart (w ∈ [0, 1]) and is monotone
    # in w; a stable sort breaks equal keys by the input order, ascending marker id. Distinct w
    # that collapse to one key, or differ by a few ulps, are flagged as near-ties below.
    key = bi + 0.5 * w
    ow = np.argsort(key, kind="stable")  # input is nearly sorted: cheap
    wo, ko = w[ow], key[ow]
    same = np.r_[False, bi[ow][1:] == bi[ow][:-1]]
    gap = np.r_[0.0, wo[1:] - wo[:-1]]
    near = same & (gap != 0.0) & ((gap <= wo * 2.0 ** -48) | (np.r_[0.0, np.diff(ko)] == 0.0))
    near |= (wo > 0.0) & (wo < 2.0 ** -900)  # a quotient could underflow to a tie with 0
    near_blob = np.zeros(starts.size, dtype=bool)
    near_blob[grp[ow][near]] = True

    colw = mi[ow].tolist()
    tk = bytearray(k)
    choice = [-1] * starts.size
    special = near_blob.any()
    if special:
        cols, ws = mi.tolist(), w.tolist()
        nb = near_blob.tolist()
    for g, (a, e) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        if special and nb[g]:
            c = _exact_choice(cols[a:e], ws[a:e], tk)
        else:
            c = next(filterfalse(tk.__getitem__, colw[a:e]), -1)  # first column not taken
        if c >= 0:
            tk[c] = 1
            choice[g] = c
    ch = np.array(choice, dtype=np.int64)
    got = np.flatnonzero(ch >= 0)
    taker = np.full(k, B, dtype=np.int64)
    gb = bi[starts]
    taker[ch[got]] = gb[got]
    present = taker[mi] >= bi  # not taken by an earlier blob (taken by b itself counts)
    n = np.bincount(grp, weights=present, minlength=starts.size)
    # Adding +0.0 for absent entries leaves a non-negative running sum unchanged.
    tot = np.bincount(grp, weights=np.where(present, w, 0.0), minlength=starts.size)
    sel = np.flatnonzero(present & (mi == ch[grp]))  # the chosen entry of each assigned blob
    sg = grp[sel]
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(tot[sg] == 0.0, 1.0 / n[sg], w[sel] / tot[sg])
    p = np.where(n[sg] == 1, 1.0, 1.0 - q)
    return mi[sel], gb[sg], p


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

    rm, rb, rp = _resolve(bi, mi, w, k, B)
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
