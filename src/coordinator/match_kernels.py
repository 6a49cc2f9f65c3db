"""Kernels of the ray matching (SPEC §9b): sorted-sweep candidate searches, the one-to-one greedy,
the ray + ray gate, projections of points into cameras and the blobs near them.

Pure numpy functions on all the rays (:class:`camsel.rays.Rays`) of one frame, vectorised over
every candidate at once; :mod:`coordinator.reconstruct` walks the tree with them and
:mod:`sim.reconstruct`'s all-pairs baseline uses the same gates.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from camsel.geometry import Rig
from camsel.rays import GATE_1D, GATE_2D, MIN_SIN, Rays, closest_approach, dot3

MARGIN = 0.1  # m: a matched point may lie this far outside the capture volume
DEPTH_MARGIN = 0.03  # m: ... and this far outside a camera's depth range [near, far]
WIDE_SIN = 0.2  # rays closer than this (sin) to a pair's baseline have wide epipolar windows


def nz(mask: np.ndarray) -> np.ndarray:
    """Indices of the True entries of a 1-D mask."""
    return mask.nonzero()[0]


def clip(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``np.clip(x, lo, hi)`` of a float array (the same values, NaN kept) without its wrapper."""
    return np.minimum(np.maximum(x, lo), hi)


def ragged(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated ranges ``starts[i] : starts[i] + counts[i]`` → (owner i, index) per element."""
    counts = np.asarray(counts, dtype=np.int64)
    owner = np.arange(counts.size).repeat(counts)
    off = np.asarray(starts, dtype=np.int64) - (counts.cumsum() - counts)  # start − first slot
    return owner, np.arange(owner.size) + off[owner]


def window_pairs(query: np.ndarray, half: np.ndarray, keys: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with |query[i] − keys[j]| ≤ half[i]; ``keys`` sorted ascending. j indexes keys."""
    lo = keys.searchsorted(query - half, side="left")
    hi = keys.searchsorted(query + half, side="right")
    return ragged(lo, np.maximum(hi - lo, 0))


def equal_pairs(qkey: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with qkey[i] == keys[j] (int64 keys, ``keys`` sorted ascending)."""
    lo = keys.searchsorted(qkey, side="left")
    hi = keys.searchsorted(qkey, side="right")
    return ragged(lo, hi - lo)


def greedy_one_to_one(ka: np.ndarray, kb: np.ndarray, cost: np.ndarray,
                      sizes: tuple[int, int] | None = None, shared: bool = False) -> np.ndarray:
    """(C,) bool: the candidates (ka[c], kb[c]) kept when taking them in increasing cost (ties:
    smallest ka, then kb) and skipping any whose ka or kb is already taken.

    Computed in rounds: a candidate that is the cheapest left for both its ends is taken (the
    sequential greedy takes it too), the candidates touching a taken end are removed.
    ``sizes``: bounds (na, nb) of ka and kb when they are small non-negative ints (else they are
    renumbered). ``shared``: ka and kb name the same things (an item taken at either end is
    taken at both; needs ``sizes``, na = nb).
    """
    n = int(cost.size)
    take = np.zeros(n, dtype=bool)
    if n == 0:
        return take
    if sizes is None:
        ua, ia = np.unique(ka, return_inverse=True)
        ub, ib = np.unique(kb, return_inverse=True)
        na, nb = ua.size, ub.size
    else:
        (na, nb), ia, ib = sizes, ka, kb
    rank = np.empty(n, dtype=np.int64)
    rank[np.lexsort((kb, ka, cost))] = np.arange(n)
    live = np.arange(n)
    ba = np.empty(na, dtype=np.int64)
    bb = ba if shared else np.empty(nb, dtype=np.int64)
    while live.size:
        la, lb, lr = ia[live], ib[live], rank[live]
        ba[la] = n
        bb[lb] = n
        np.minimum.at(ba, la, lr)
        np.minimum.at(bb, lb, lr)
        won = (ba[la] == lr) & (bb[lb] == lr)
        take[live[won]] = True
        # A taken end's best is its winner's rank; every other candidate at that end loses.
        ba[la[won]] = -1
        bb[lb[won]] = -1
        live = live[~won & (ba[la] >= 0) & (bb[lb] >= 0)]
    return take


@dataclass(frozen=True, eq=False)
class _RigTables:
    """What the kernels gather per camera or camera pair, computed once per rig (a rig's arrays are
    not changed in place): of every ordered camera pair (i, j), an orthonormal p, q (N, N, 3)
    ⊥ the baseline i → j; each camera's fx, skew, cx, fy, cy (N, 5). ``K``, ``T_wc``: the
    arrays they came from (a rig rebuilt with others gets new tables)."""

    K: np.ndarray
    T_wc: np.ndarray
    p: np.ndarray
    q: np.ndarray
    k5: np.ndarray


_TABLES: weakref.WeakKeyDictionary[Rig, _RigTables] = weakref.WeakKeyDictionary()


def rig_tables(rig: Rig) -> _RigTables:
    """The rig's :class:`_RigTables` (built on first use)."""
    tab = _TABLES.get(rig)
    if tab is not None and tab.K is rig.K and tab.T_wc is rig.T_wc:
        return tab
    n = rig.T_wc.shape[0]
    ci, cj = np.repeat(np.arange(n), n), np.tile(np.arange(n), n)
    with np.errstate(divide="ignore", invalid="ignore"):  # i = j: no baseline (never used)
        _, p, q = (x.reshape(n, n, 3) for x in _baseline_frame(rig.T_wc, ci, cj))
    tab = _RigTables(rig.K, rig.T_wc, p, q,
                     np.ascontiguousarray(rig.K.reshape(-1, 9)[:, [0, 1, 2, 4, 5]]))
    _TABLES[rig] = tab
    return tab


def _baseline_frame(T_wc: np.ndarray, ci: np.ndarray, cj: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit baseline e (camera ci → cj) and an orthonormal p, q ⊥ e per camera pair (P, 3)."""
    e = T_wc[cj] - T_wc[ci]
    e /= np.sqrt(dot3(e, e))[:, None]
    helper = np.where((np.abs(e[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    p = _cross(e, helper)
    p /= np.sqrt(dot3(p, p))[:, None]
    return e, p, _cross(e, p)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b of (P, 3) arrays (np.cross costs more in Python than the product)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _circular_window(kq: np.ndarray, fq: np.ndarray, half: np.ndarray, kt: np.ndarray,
                     ft: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j): queries i and targets j of the same group k with |fq[i] − ft[j]| ≤ half[i] on the
    circle (angles in [−π, π], groups k ≥ 0)."""
    if kq.size == 0 or kt.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    wrap = float(min(half.max(), np.pi))
    lo_w, hi_w = nz(ft < -np.pi + wrap), nz(ft > np.pi - wrap)
    idx = np.concatenate([np.arange(ft.size), lo_w, hi_w])
    f = np.concatenate([ft, ft[lo_w] + 2 * np.pi, ft[hi_w] - 2 * np.pi])
    key = kt[idx] * 16.0 + f
    order = key.argsort(kind="stable")
    i, j = window_pairs(kq * 16.0 + fq, half, key[order])
    return i, idx[order[j]]


def epipolar_candidates(rays: Rays, ci: np.ndarray, cj: np.ndarray, eligible: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Ray pairs (a of camera ci[k], b of camera cj[k]) that may meet, for camera pairs k.

    ``eligible`` (B,) bool: the rays taking part. Each ray gets φ, the angle of its epipolar plane
    around the pair's baseline, and sin α, its angle to the baseline; rays of one point share φ,
    and noise moves φ by about σ / sin α. A pair is a candidate when the φ difference is within
    w_a + w_b, w = ``GATE_1D`` · σ / sin α (the closest-approach gate implies it: two lines at
    distance δ whose closest point is ρ from the baseline differ in φ by about δ / ρ). The few
    rays close to the baseline (sin α < ``WIDE_SIN``: wide windows) are swept from their own
    side, so that they do not widen everyone's window.
    """
    ci = np.asarray(ci, dtype=np.int64)
    cj = np.asarray(cj, dtype=np.int64)
    empty = np.zeros(0, dtype=np.int64)
    if ci.size == 0:
        return empty, empty
    idx = nz(eligible)
    cnt = np.bincount(rays.camera[idx], minlength=rays.n_cameras)
    start = cnt.cumsum() - cnt
    tab = rig_tables(rays.rig)
    p, q = tab.p[ci, cj], tab.q[ci, cj]
    sides = []
    for cams in (ci, cj):
        k, pos = ragged(start[cams], cnt[cams])
        r = idx[pos]
        d = rays.direction[r]
        x = dot3(d, p[k])
        y = dot3(d, q[k])
        sin_a = np.sqrt(x * x + y * y)  # (np.hypot is three times slower)
        ok = sin_a >= 1e-9
        w = GATE_1D * rays.sigma[r[ok]] / sin_a[ok]
        sides.append((k[ok], r[ok], np.arctan2(y[ok], x[ok]), w, sin_a[ok] < WIDE_SIN))
    (k0, r0, f0, w0, wide0), (k1, r1, f1, w1, wide1) = sides

    K = ci.size
    # Three sweeps in one: every side-0 ray against the narrow side-1 rays (case 0), the wide
    # side-1 rays against the narrow (case 1) and the wide (case 2) side-0 rays; the window is
    # the query's own w plus the largest w among the case's targets of the same camera pair.
    n1, w1i = ~wide1, wide1.nonzero()[0]
    tcase = np.concatenate([np.zeros(int(n1.sum()), np.int64), np.where(wide0, 2, 1)])
    tk = np.concatenate([k1[n1], k0]) + K * tcase
    tf = np.concatenate([f1[n1], f0])
    tw = np.concatenate([w1[n1], w0])
    tray = np.concatenate([r1[n1], r0])
    wmax = np.zeros(3 * K)
    np.maximum.at(wmax, tk, tw)
    qk = np.concatenate([k0, k1[w1i] + K, k1[w1i] + 2 * K])
    qf = np.concatenate([f0, f1[w1i], f1[w1i]])
    qw = np.concatenate([w0, w1[w1i], w1[w1i]])
    qray = np.concatenate([r0, r1[w1i], r1[w1i]])
    i, j = _circular_window(qk, qf, qw + wmax[qk], tk, tf)
    from_side0 = i < k0.size  # case 0: the query is the side-0 ray
    return np.where(from_side0, qray[i], tray[j]), np.where(from_side0, tray[j], qray[i])


def pair_test(rays: Rays, a: np.ndarray, b: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ray + ray gate of phase 3 (module docstring) on candidate pairs (a, b).

    Returns ok (C,) bool, cost (C,) = distance / gate, s, t (C,) m along each ray.
    """
    oa, da, ob, db = rays.origin[a], rays.direction[a], rays.origin[b], rays.direction[b]
    s, t, dist, sin2 = closest_approach(oa, da, ob, db)
    with np.errstate(invalid="ignore"):
        gate = GATE_1D * np.sqrt((rays.sigma[a] * s) ** 2 + (rays.sigma[b] * t) ** 2)
        mid = 0.5 * (oa + s[:, None] * da + ob + t[:, None] * db)
        lo, hi = rays.rig.bounds
        inside = ((mid >= lo - MARGIN) & (mid <= hi + MARGIN)).all(axis=1)
        rig = rays.rig
        ca, cb = rays.camera[a], rays.camera[b]
        reach = ((s >= rig.near[ca] - DEPTH_MARGIN) & (s <= rig.far[ca] + DEPTH_MARGIN)
                 & (t >= rig.near[cb] - DEPTH_MARGIN) & (t <= rig.far[cb] + DEPTH_MARGIN))
        ok = (sin2 >= MIN_SIN ** 2) & reach & (dist <= gate) & inside
        cost = dist / gate
    return ok, np.where(ok, cost, np.inf), s, t


def project_points(rays: Rays, X: np.ndarray, cov_trace: np.ndarray, cam: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points X (P, 3) m projected into cameras ``cam`` (P,): pixels (P, 2), depth z (P,), the
    variance (P,) px² of a blob of the point about the projection (σ_px² + f² · tr Σ / z², Σ the
    point's covariance, ``cov_trace`` its trace m²), in view (P,) bool (SPEC §2's test) and
    within reach (P,) bool: in front, in the camera's depth range ± ``DEPTH_MARGIN`` (a camera has no
    blob of a marker outside it)."""
    d = X - rays.rig.T_wc[cam]
    R = rays.rig.R_wc[cam]
    pc = np.einsum("pji,pj->pi", R, d)
    z = pc[:, 2]
    K = rig_tables(rays.rig).k5[cam]  # fx, skew, cx, fy, cy
    with np.errstate(divide="ignore", invalid="ignore"):
        xn, yn = pc[:, 0] / z, pc[:, 1] / z
        uv = np.empty((cam.size, 2))
        uv[:, 0] = K[:, 0] * xn + K[:, 1] * yn + K[:, 2]
        uv[:, 1] = K[:, 3] * yn + K[:, 4]
        var = rays.sigma_px ** 2 + K[:, 0] ** 2 * cov_trace / (z * z)
        dist = np.sqrt(dot3(pc, pc))
        near, far = rays.rig.near[cam], rays.rig.far[cam]
        inside = ((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < rays.rig.width[cam]) & (uv[:, 1] >= 0)
                  & (uv[:, 1] < rays.rig.height[cam]) & (dist >= near) & (dist <= far))
        reach = (z > 0) & (dist >= near - DEPTH_MARGIN) & (dist <= far + DEPTH_MARGIN)
    return uv, z, var, inside, reach


def ray_point_candidates(rays: Rays, free: np.ndarray, cam: np.ndarray, uv: np.ndarray,
                         reach: np.ndarray, var: np.ndarray, labels: np.ndarray | None = None,
                         point_label: np.ndarray | None = None, index: BlobIndex | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Blobs of the ``free`` rays that may be a point projected at ``uv`` in camera ``cam``
    (entries from :func:`project_points`, those within reach). Proposals: the blobs of camera
    ``cam`` whose u lies within the gate (geometry), or whose label equals ``point_label``
    (identity, ``labels`` given). ``index``: the frame's :class:`BlobIndex`, if there is one (it
    spares the sort). Confirmed when ‖blob − uv‖² ≤ ``GATE_2D``² · var. Returns (entry, ray,
    cost = that ratio) of the confirmed and the number of proposals tested."""
    front = nz(reach)
    if labels is not None:
        fr = nz(free & (labels >= 0))
        fkey = rays.camera[fr] * (1 << 32) + labels[fr]
        order = fkey.argsort(kind="stable")
        i, j = equal_pairs(cam[front] * (1 << 32) + point_label[front], fkey[order])
        i, ray = front[i], fr[order[j]]
    else:
        stride = 4.0 * float(np.abs(rays.rig.K[:, 0, 2]).max()) + 1e4
        if index is not None and index.stride == stride:
            fr, fkey = index.subset(free)
        else:
            fr = nz(free)
            fkey = rays.camera[fr] * stride + rays.uv[fr, 0]
            order = fkey.argsort(kind="stable")
            fr, fkey = fr[order], fkey[order]
        qu = clip(uv[front, 0], -0.5e4, 0.5 * stride)
        i, j = window_pairs(cam[front] * stride + qu, GATE_2D * np.sqrt(var[front]), fkey)
        i, ray = front[i], fr[j]
        same = rays.camera[ray] == cam[i]
        i, ray = i[same], ray[same]
    tests = int(ray.size)
    du = rays.uv[ray] - uv[i]
    cost = (du[:, 0] ** 2 + du[:, 1] ** 2) / (GATE_2D ** 2 * var[i])
    ok = cost <= 1.0
    return i[ok], ray[ok], cost[ok], tests


class BlobIndex:
    """Every blob of a frame sorted by (camera, u), to find the blobs near a pixel."""

    def __init__(self, rays: Rays) -> None:
        self.stride = 4.0 * float(np.abs(rays.rig.K[:, 0, 2]).max(initial=1.0)) + 1e4
        key = rays.camera * self.stride + rays.uv[:, 0]
        self.order = key.argsort(kind="stable")
        self.key = key[self.order]
        self.rays = rays

    def subset(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rays of ``mask`` (B,) bool in (camera, u) order (ties: by ray), and their keys."""
        keep = mask[self.order]
        return self.order[keep], self.key[keep]

    def near(self, cam: np.ndarray, uv: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """(P,) bool: camera cam[p] has a blob within radius[p] px of uv[p]."""
        qu = clip(uv[:, 0], -0.5e4, 0.5 * self.stride)
        i, j = window_pairs(cam * self.stride + qu, radius, self.key)
        ray = self.order[j]
        du = self.rays.uv[ray] - uv[i]
        d2 = du[:, 0] ** 2 + du[:, 1] ** 2
        hit = (self.rays.camera[ray] == cam[i]) & (d2 <= radius[i] ** 2)
        return np.bincount(i[hit], minlength=cam.size) > 0

    def covered(self, cam: np.ndarray, uv: np.ndarray, z: np.ndarray, var: np.ndarray,
                in_view: np.ndarray) -> np.ndarray:
        """(P,) bool: in view, and a blob lies where the point's own blob would be or could be
        merged into (2 · f · marker radius / z px, at least the gate)."""
        out = np.zeros(cam.size, dtype=bool)
        v = nz(in_view)
        if v.size:
            f = rig_tables(self.rays.rig).k5[cam[v], 0]
            radius = np.maximum(2.0 * f * self.rays.marker_radius / z[v],
                                GATE_2D * np.sqrt(var[v]))
            out[v] = self.near(cam[v], uv[v], radius)
        return out
