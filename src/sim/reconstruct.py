"""Real reconstruction of a simulated frame, scored against the truth, beside two baselines
(SPEC §9b).

Per frame, on the same blobs:

- **tree**: :func:`coordinator.reconstruct.reconstruct_tree` along the frame's association tree;
- **all pairs**: every camera pair's rays matched (N(N−1)/2 pairs, all rays, what the peers do),
  one to one per pair, each match verified against every other camera (:func:`all_pairs`);
- **oracle**: each marker triangulated from every ray whose blob truly is that marker
  (:func:`oracle`), the best the images allow.

All pairs grows as the hypotheses times the cameras (each pair's matches checked in every other
camera): 0.15 s a frame at N = 20, M = 300 here, 75 s at N = 100, M = 1,000, ~10 min at N = 200.
It runs on a frame only when :func:`all_pairs_estimate_s` expects it within ``all_pairs_max_s``
(default :data:`ALL_PAIRS_MAX_S`); otherwise its scores are None and the frame is counted as
skipped, with the estimate.

Scores (:func:`score_points`): a point is a *true positive* when the one-to-one assignment of
points to true markers within ``TP_TOLERANCE`` (the marker radius, 20 mm: the point lies inside
the marker) gives it a marker; a *ghost* when no true marker lies within that tolerance; a
*duplicate* when one does but was given to another point. *Missed*: markers seen by ≥ r cameras
(reconstructable, SPEC §9) that no point took. Errors (mm) are those of the true positives.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from camsel.rays import (
    MARKER_RADIUS,
    Rays,
    back_project,
    inv_sym3,
    normal_terms,
    point_residuals,
    solve_points,
    triangulate,
)
from coordinator.match_kernels import (
    BlobIndex,
    epipolar_candidates,
    equal_pairs,
    greedy_one_to_one,
    pair_test,
    project_points,
    ray_point_candidates,
)
from coordinator.reconstruct import MODES, PRUNE_MISSING, Reconstruction, reconstruct_tree

TP_TOLERANCE = MARKER_RADIUS  # m: a point within the marker's radius of it is that marker
# All pairs' cost on the 2-core AMD EPYC VM this was measured on (2026-12-25): about
# ALL_PAIRS_ENTRY_S per (hypothesis, other camera) entry of its step 2 (1.11–1.32 µs at N = 50 and
# 100, M = 300 and 1,000) above a fixed ALL_PAIRS_BASE_S; machines of the same size run 1.2–2.2×
# slower, so this is a guard against minutes a frame, not a prediction to the second.
ALL_PAIRS_ENTRY_S, ALL_PAIRS_BASE_S = 1.25e-6, 0.2
ALL_PAIRS_MAX_S = 30.0  # s a frame: beyond it all pairs is not run (N = 100, M = 300: ~25 s)
# s of all pairs a launch's baselines may take after the take, in all: a frame expected to take
# longer than what is left is not run (at N = 100, M = 300, 20 frames would have kept the take's
# result waiting 8 min).
BASELINES_ALL_PAIRS_S = 120.0
GHOST, DUPLICATE = -1, -2  # score_points' "assigned" of a point that is no true positive
PARTS = ("tree", "all_pairs", "oracle")
SCORE_KEYS = ("points", "true_positives", "ghosts", "duplicates", "missed", "rms_mm", "p95_mm",
              "ray_tests", "ms")


def frame_labels(overlaps: list[Any], offsets: np.ndarray) -> np.ndarray:
    """(B,) int64 im_overlap's marker id of each blob (−1: unassigned), cameras concatenated."""
    labels = np.full(int(offsets[-1]), -1, dtype=np.int64)
    for j, t in enumerate(overlaps):  # one assignment per camera
        labels[offsets[j] + np.asarray(t.blob, dtype=np.int64)] = t.ids
    return labels


# ----------------------------------------------------------------------------- baselines

def all_pairs_estimate_s(observed: np.ndarray) -> float:
    """Expected seconds of :func:`all_pairs` on a frame whose cameras truly see ``observed``
    (N, M) bool: its hypotheses are about the markers each camera pair shares (H = Σ_{i<j}
    |observed_i ∩ observed_j|), each checked in the N − 2 other cameras
    (:data:`ALL_PAIRS_ENTRY_S` each, above :data:`ALL_PAIRS_BASE_S`)."""
    ob = np.asarray(observed, dtype=np.float32)
    n = ob.shape[0]
    per_camera = ob.sum(axis=0)  # cameras seeing each marker: it gives c(c − 1)/2 pairs
    hypotheses = float((per_camera * (per_camera - 1) / 2).sum())
    return ALL_PAIRS_BASE_S + ALL_PAIRS_ENTRY_S * hypotheses * max(n - 2, 0)


def all_pairs(rays: Rays, r: int, mode: str = "geometry", labels: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The all-pairs baseline: (points (P, 3), rays per point (P,), ray + ray tests made,
    ray + point tests made).

    1. Every camera pair (i < j) tests all rays of i against all rays of j (geometry: the
       epipolar sweep; identity: rays of the same im_overlap label) with the ray + ray gate of
       :func:`coordinator.match_kernels.pair_test`, one to one per camera pair: each match is a
       hypothesis, its 2-ray least-squares point (:func:`_hypotheses`).
    2. Each hypothesis is projected into every other camera; the nearest blob within the gate
       (:func:`coordinator.match_kernels.ray_point_candidates`, same proposals as the tree's
       joins) supports it. A hypothesis stands when it has ≥ r rays and fewer cameras that see
       it with no blob near than max(``PRUNE_MISSING``, its rays), the tree's rule
       (:func:`_support`).
    3. Hypotheses are ranked by rays, then by the cost of their pair; each ray goes to the best
       hypothesis it supports, and a hypothesis left with ≥ r rays is a point, triangulated from
       them (:func:`camsel.rays.triangulate`). Of two points closer than a marker diameter, the
       one with fewer rays is dropped (as in the tree) (:func:`_resolve`).
    """
    ident = mode == "identity"
    a, b, cost, X, cov_tr, tests = _hypotheses(rays, labels if ident else None)
    if a.size == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), tests, 0
    he, ray, n_rays, stands, n_tests = _support(rays, r, a, b, X, cov_tr,
                                                labels if ident else None)
    pts, cnt = _resolve(rays, r, a, b, cost, he, ray, n_rays, stands)
    return pts, cnt, tests, n_tests


def _hypotheses(rays: Rays, labels: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Step 1 of :func:`all_pairs` (``labels`` given: identity proposals): the matched rays
    a, b (H,), their costs (H,), 2-ray points X (H, 3) m, covariance traces (H,) m² and the
    ray + ray tests made."""
    n, B = rays.n_cameras, rays.n_rays
    if labels is not None:
        fr = np.flatnonzero(np.asarray(labels) >= 0)
        order = np.argsort(labels[fr], kind="stable")
        i, j = equal_pairs(labels[fr], labels[fr][order])
        a, b = fr[i], fr[order[j]]
        keep = rays.camera[a] < rays.camera[b]
        a, b = a[keep], b[keep]
    else:
        ci, cj = np.triu_indices(n, 1)
        a, b = epipolar_candidates(rays, ci, cj, np.ones(B, dtype=bool))
    tests = int(a.size)
    ok, cost, s, t = pair_test(rays, a, b)
    a, b, cost, s, t = a[ok], b[ok], cost[ok], s[ok], t[ok]
    pair = rays.camera[a] * n + rays.camera[b]
    take = greedy_one_to_one(pair * B + a, pair * B + b, cost)
    a, b, cost, s, t = a[take], b[take], cost[take], s[take], t[take]
    Aa, ba = normal_terms(rays.origin[a], rays.direction[a], 1.0 / (rays.sigma[a] * s) ** 2)
    Ab, bb = normal_terms(rays.origin[b], rays.direction[b], 1.0 / (rays.sigma[b] * t) ** 2)
    X = solve_points(Aa + Ab, ba + bb)
    cov_tr = np.trace(inv_sym3(Aa + Ab), axis1=1, axis2=2)
    return a, b, cost, X, cov_tr, tests


# (hypothesis, other camera) entries of _support handled at once: each entry's arrays take ~0.1 kB,
# and H hypotheses make H · (N − 2) of them (at N = 200, M = 1,000 about 5 · 10⁸: 50 GB at once).
SUPPORT_ENTRIES = 1 << 21


def _support(rays: Rays, r: int, a: np.ndarray, b: np.ndarray, X: np.ndarray,
             cov_tr: np.ndarray, labels: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Step 2 of :func:`all_pairs`: every (hypothesis, other camera) entry; of the entries with a
    supporting blob, their hypothesis and that blob ``ray``; each hypothesis' rays (H,), whether
    it stands (H,) bool, and the ray + point tests made. The hypotheses are taken in chunks of
    at most :data:`SUPPORT_ENTRIES` entries (each hypothesis' support is its own: the same
    result as all at once, in bounded memory)."""
    n, H = rays.n_cameras, a.size
    index = BlobIndex(rays)
    step = max(1, SUPPORT_ENTRIES // max(n, 1))
    parts = [_support_of(rays, a, b, X, cov_tr, labels, index, h, min(h + step, H))
             for h in range(0, H, step)]
    he = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, dtype=np.int64)
    ray = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, dtype=np.int64)
    n_rays = 2 + np.bincount(he, minlength=H)
    missing = np.bincount(np.concatenate([p[2] for p in parts]) if parts else he[:0], minlength=H)
    stands = (n_rays >= max(r, 2)) & (missing < np.maximum(PRUNE_MISSING, n_rays))
    return he, ray, n_rays, stands, sum(p[3] for p in parts)


def _support_of(rays: Rays, a: np.ndarray, b: np.ndarray, X: np.ndarray, cov_tr: np.ndarray,
                labels: np.ndarray | None, index: BlobIndex, h0: int, h1: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Hypotheses h0..h1−1 of :func:`_support`: the hypothesis of each supporting blob, that
    blob, the hypothesis of each view in which no blob lies near, and the tests made."""
    n, B = rays.n_cameras, rays.n_rays
    hh = np.repeat(np.arange(h0, h1), n)
    cc = np.tile(np.arange(n), h1 - h0)
    other = (cc != rays.camera[a][hh]) & (cc != rays.camera[b][hh])
    hh, cc = hh[other], cc[other]
    uv, z, var, seen, reach = project_points(rays, X[hh], cov_tr[hh], cc)
    bare = seen & ~index.covered(cc, uv, z, var, seen)
    e, ray, ecost, n_tests = ray_point_candidates(
        rays, np.ones(B, dtype=bool), cc, uv, reach, var, labels,
        None if labels is None else labels[a][hh], index)
    order = np.lexsort((ecost, e))
    best = order[np.r_[True, e[order][1:] != e[order][:-1]]] if e.size else order
    return hh[e[best]], ray[best], hh[bare], n_tests


def _resolve(rays: Rays, r: int, a: np.ndarray, b: np.ndarray, cost: np.ndarray,
             he: np.ndarray, ray: np.ndarray, n_rays: np.ndarray, stands: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Step 3 of :func:`all_pairs`: hypotheses (pairs a, b, their costs; supporting blobs ``ray``
    of hypotheses ``he``) → the points (P, 3) and their ray counts (P,)."""
    H = a.size
    rank = np.empty(H, dtype=np.int64)
    rank[np.lexsort((cost, -n_rays))] = np.arange(H)
    mh = np.concatenate([np.arange(H), np.arange(H), he])
    mr = np.concatenate([a, b, ray])
    keep = stands[mh]
    mh, mr = mh[keep], mr[keep]
    order = np.lexsort((rank[mh], mr))
    first = order[np.r_[True, mr[order][1:] != mr[order][:-1]]] if mr.size else order
    mh, mr = mh[first], mr[first]
    cnt = np.bincount(mh, minlength=H)
    good = cnt >= max(r, 2)
    sel = good[mh]
    if not sel.any():
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    remap = np.cumsum(good) - 1
    pts = triangulate(rays.origin[mr[sel]], rays.direction[mr[sel]], rays.sigma[mr[sel]],
                      remap[mh[sel]], int(good.sum()))
    cnt = cnt[good]
    from scipy.spatial import cKDTree  # lazy: the sim and simulate import this module at start

    # As the tree: of two points closer than a marker diameter, the one with fewer rays goes.
    pairs = cKDTree(pts).query_pairs(2 * rays.marker_radius, output_type="ndarray")
    gone = np.where(cnt[pairs[:, 0]] >= cnt[pairs[:, 1]], pairs[:, 1], pairs[:, 0])
    keep = np.ones(pts.shape[0], dtype=bool)
    keep[gone] = False
    return pts[keep], cnt[keep]


def oracle(rays: Rays, truth: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Each marker from every ray whose blob truly is it (``truth`` (B,), −1 spurious), for the
    markers with ≥ r such rays: (points (P, 3), rays per point (P,))."""
    truth = np.asarray(truth, dtype=np.int64)
    real = np.flatnonzero(truth >= 0)
    ids, inv, cnt = np.unique(truth[real], return_inverse=True, return_counts=True)
    good = cnt >= max(r, 2)
    sel = good[inv]
    if not sel.any():
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    remap = np.cumsum(good) - 1
    ray = real[sel]
    X = triangulate(rays.origin[ray], rays.direction[ray], rays.sigma[ray], remap[inv[sel]],
                    int(good.sum()))
    return X, cnt[good]


# ---------------------------------------------------------------------------------- scores

def load_scoring() -> None:
    """Import what :func:`score_points` needs (scipy: ~0.7 s), for a process that scores points
    every frame to pay it while it starts rather than under its first frame."""
    import scipy.optimize  # noqa: F401
    import scipy.spatial  # noqa: F401


def score_points(points: np.ndarray, truth: np.ndarray, reconstructable: np.ndarray,
                 tol: float = TP_TOLERANCE) -> dict[str, Any]:
    """Scores of points (P, 3) against true markers ``truth`` (M, 3; NaN rows absent) (module
    docstring). ``reconstructable`` (M,) bool: the markers seen by ≥ r cameras.

    Returns {"points", "true_positives", "ghosts", "duplicates", "missed"} (ints), "errors"
    (TP,) m and "assigned" (P,) int64: the true marker each point was given as a true positive,
    :data:`GHOST` for a ghost, :data:`DUPLICATE` for a duplicate. The assignment maximises the
    true positives, then minimises their summed error.
    """
    P = np.asarray(points, float).reshape(-1, 3)
    present = np.flatnonzero(~np.isnan(truth).any(axis=1))
    matched = np.zeros(truth.shape[0], dtype=bool)
    assigned = np.full(P.shape[0], GHOST, dtype=np.int64)
    errors = np.zeros(0)
    ghosts = P.shape[0]
    tp = 0
    if P.shape[0] and present.size:
        from scipy.optimize import linear_sum_assignment  # lazy, as above: ~0.7 s of imports
        from scipy.spatial import cKDTree

        sdm = cKDTree(P).sparse_distance_matrix(cKDTree(truth[present]), tol,
                                                output_type="coo_matrix")
        pi, mi, d = sdm.row, sdm.col, sdm.data
        ghosts = P.shape[0] - np.unique(pi).size
        assigned[pi] = DUPLICATE
        if pi.size:
            rows, ri = np.unique(pi, return_inverse=True)
            cols, cj = np.unique(mi, return_inverse=True)
            big = 1e3 * (tol + 1.0) * (rows.size + cols.size)  # any real candidate beats it
            cost = np.full((rows.size, cols.size), big)
            cost[ri, cj] = d
            rr, cc = linear_sum_assignment(cost)
            real = cost[rr, cc] < big
            tp = int(real.sum())
            errors = cost[rr[real], cc[real]]
            matched[present[cols[cc[real]]]] = True
            assigned[rows[rr[real]]] = present[cols[cc[real]]]
    return {"points": int(P.shape[0]), "true_positives": tp, "ghosts": int(ghosts),
            "duplicates": int(P.shape[0] - tp - ghosts),
            "missed": int(np.count_nonzero(reconstructable & ~matched)), "errors": errors,
            "assigned": assigned}


def score_summary(sc: dict[str, Any], ray_tests: int, ns: int) -> dict[str, Any]:
    """One path's scores as they are reported: :func:`score_points`' counts ``sc`` (changed in
    place: its per-point ``assigned`` and ``errors`` give way to ``rms_mm`` and ``p95_mm``, None
    without a true positive), the ray tests made and ``ms`` (from ``ns``)."""
    sc.pop("assigned")
    e = sc.pop("errors") * 1e3
    sc["rms_mm"] = float(np.sqrt(np.mean(e * e))) if e.size else None
    sc["p95_mm"] = float(np.percentile(e, 95)) if e.size else None
    sc["ray_tests"] = int(ray_tests)
    sc["ms"] = ns / 1e6
    return sc


def reconstruct_frame(rig: Any, images: Any, truth: np.ndarray, tree: dict[str, Any], r: int,
                      pixel_noise: float, mode: str = "geometry",
                      overlaps: list[Any] | None = None,
                      marker_radius: float = MARKER_RADIUS, keep_points: bool = False,
                      all_pairs_max_s: float = ALL_PAIRS_MAX_S) -> dict[str, Any]:
    """One frame's {"tree", "all_pairs", "oracle"} scores (see :data:`SCORE_KEYS`); the tree's
    also has "by_level" (the points after each level, its tests and time) and the counts of
    each test kind. ``overlaps``: the cameras' im_overlap tables (identity mode's labels);
    ``marker_radius`` (m): the markers' (the matcher's spacing rule, and the true-positive
    tolerance). ``keep_points``: also "frame_points" = {"points" (P, 3) m, the tree's points;
    "assigned" (P,) :func:`score_points`' marker of each (GHOST, DUPLICATE); "residual_mm" (P,)
    :func:`point_residuals` in mm}. All pairs runs only when :func:`all_pairs_estimate_s` is
    within ``all_pairs_max_s``; else its scores are None, with "skipped" True and the estimate
    ("estimated_s").
    ``ms`` is the wall time of back-projection plus matching and triangulation."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    recon_able = images.observed.sum(axis=0) >= r
    labels = frame_labels(overlaps, images.offsets) if mode == "identity" else None
    t0 = time.perf_counter_ns()
    rays = back_project(rig, images.centroids, images.offsets, pixel_noise, marker_radius)
    t_rays = time.perf_counter_ns() - t0
    rec: Reconstruction = reconstruct_tree(rays, tree, r, mode, labels)
    t_tree = time.perf_counter_ns() - t0
    by_level = []
    for lv in rec.levels:
        s = score_summary(score_points(lv.points, truth, recon_able, marker_radius), lv.ray_tests, lv.ns)
        s.update(level=lv.level, ray_ray_tests=lv.ray_ray_tests,
                 ray_point_tests=lv.ray_point_tests, point_point_tests=lv.point_point_tests,
                 ray_pairs_considered=lv.considered)
        by_level.append(s)
    sc = score_points(rec.points, truth, recon_able, marker_radius)
    assigned = sc["assigned"]
    tree_out = score_summary(sc, sum(lv.ray_tests for lv in rec.levels), t_tree)
    for k in ("ray_ray_tests", "ray_point_tests", "point_point_tests"):
        tree_out[k] = sum(getattr(lv, k) for lv in rec.levels)
    tree_out["by_level"] = by_level
    out = {"mode": mode, "tree": tree_out,
           **baselines(rays, images, truth, recon_able, r, mode, labels, marker_radius, t_rays,
                       all_pairs_max_s)}
    if keep_points:
        # A corrected (merged) blob's own ray misses its point by the merge: left out.
        own = np.where(rec.corrected, -1, rec.ray_point)
        out["frame_points"] = {"points": rec.points, "assigned": assigned,
                               "residual_mm": 1e3 * point_residuals(rays, own, rec.points)}
    return out


def baselines(rays: Any, images: Any, truth: np.ndarray, recon_able: np.ndarray, r: int,
              mode: str, labels: np.ndarray | None, marker_radius: float, t_rays: int = 0,
              all_pairs_max_s: float = ALL_PAIRS_MAX_S) -> dict[str, Any]:
    """All pairs and the oracle on one frame's ``rays`` (of ``images``), scored as
    :func:`reconstruct_frame` scores them against ``truth`` (``recon_able`` (M,): the markers
    seen by ≥ r cameras): {"all_pairs", "oracle"}; all pairs only where
    :func:`all_pairs_estimate_s` is within ``all_pairs_max_s`` (else None scores, "skipped"
    True). ``t_rays``: ns of the back-projection, added to each one's ``ms``."""
    estimate = all_pairs_estimate_s(images.observed)
    if estimate <= all_pairs_max_s:
        t1 = time.perf_counter_ns()
        ap, _, ap_rr, ap_rp = all_pairs(rays, r, mode, labels)
        ap_ns = time.perf_counter_ns() - t1 + t_rays
        ap_out = score_summary(score_points(ap, truth, recon_able, marker_radius), ap_rr + ap_rp,
                               ap_ns)
        ap_out.update(ray_ray_tests=ap_rr, ray_point_tests=ap_rp, skipped=False)
    else:
        ap_out = {**dict.fromkeys(SCORE_KEYS), "skipped": True}
    ap_out["estimated_s"] = round(estimate, 3)
    t2 = time.perf_counter_ns()
    orc, _ = oracle(rays, images.truth, r)
    or_ns = time.perf_counter_ns() - t2 + t_rays
    return {"all_pairs": ap_out,
            "oracle": score_summary(score_points(orc, truth, recon_able, marker_radius), 0, or_ns)}


class ReconstructionMean:
    """Per-frame means of :func:`reconstruct_frame` results, accumulated one frame at a time in
    fixed memory. A ``None`` error (a frame without a true positive) is left out of its mean."""

    def __init__(self) -> None:
        self.n = 0
        self.mode: str | None = None
        self._sums: dict[tuple[str, int, str], list[float]] = {}  # (part, level|-1, key) → [Σ, n]

    def _add(self, part: str, level: int, row: dict[str, Any]) -> None:
        for k, v in row.items():
            if k in ("by_level", "level") or v is None:
                continue
            acc = self._sums.setdefault((part, level, k), [0.0, 0])
            acc[0] += float(v)
            acc[1] += 1

    def add(self, f: dict[str, Any]) -> None:
        """One frame's :func:`reconstruct_frame` result."""
        self.n += 1
        self.mode = f["mode"]
        for part in PARTS:
            self._add(part, -1, f[part])
        for lv in f["tree"]["by_level"]:
            self._add("tree", int(lv["level"]), lv)

    def mean(self) -> dict[str, Any]:
        """{"mode", "frames", "tree": {..., "by_level": [...]}, "all_pairs", "oracle"}: every
        score key of :data:`SCORE_KEYS` (and the test counts) as a per-frame mean."""
        if self.n == 0:
            raise ValueError("no reconstruction to average")
        out: dict[str, Any] = {"mode": self.mode, "frames": self.n}
        levels: dict[int, dict[str, Any]] = {}
        for (part, level, k), (total, cnt) in self._sums.items():
            row = out.setdefault(part, {}) if level < 0 else levels.setdefault(level, {})
            row[k] = total / cnt
        for part in PARTS:
            for k in SCORE_KEYS:
                out.setdefault(part, {}).setdefault(k, None)
        ap = out["all_pairs"]  # the frames it was not run on (all_pairs_max_s), not a mean
        ap["skipped_frames"] = int(self._sums.pop(("all_pairs", -1, "skipped"), [0.0, 0])[0])
        ap.pop("skipped", None)
        out["tree"]["by_level"] = [{"level": ell, **{k: levels[ell].get(k) for k in SCORE_KEYS},
                                    **{k: v for k, v in levels[ell].items() if k not in SCORE_KEYS}}
                                   for ell in sorted(levels)]
        return out


def _cell(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def format_reconstruction(rec: dict[str, Any], rays: int) -> str:
    """A short table for people of a :class:`ReconstructionMean` mean (per-frame means)."""
    head = ("", "points", "true pos.", "ghosts", "dupl.", "missed", "RMS mm", "p95 mm",
            "ray tests", "ms")
    rows = [head]

    def row(name: str, d: dict[str, Any]) -> None:
        rows.append((name, _cell(d["points"]), _cell(d["true_positives"]), _cell(d["ghosts"]),
                     _cell(d["duplicates"]), _cell(d["missed"]), _cell(d["rms_mm"], 2),
                     _cell(d["p95_mm"], 2), _cell(d["ray_tests"], 0), _cell(d["ms"], 2)))

    for lv in rec["tree"]["by_level"]:
        row(f"tree, after level {lv['level']}", lv)
    row("tree", rec["tree"])
    row("all pairs", rec["all_pairs"])
    row("oracle", rec["oracle"])
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = [f"reconstruction ({rec['mode']} matching, means over {rec['frames']} frame(s)):", ""]
    for i, r in enumerate(rows):
        lines.append("  ".join([r[0].ljust(widths[0])]
                               + [c.rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)]))
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    t, ap = rec["tree"], rec["all_pairs"]
    lines += ["",
              f"points: built from >= {rays} rays; true pos.: within {TP_TOLERANCE * 1e3:.0f} mm "
              f"of a true marker, one to one; ghosts: no true marker that near;",
              "dupl.: a second point of one marker; missed: markers seen by >= "
              f"{rays} cameras that no point found;",
              "ray tests: ray+ray and ray+point tests made; ms: back-projection, matching and "
              "triangulation per frame."]
    skipped, frames = ap.get("skipped_frames", 0), rec["frames"]
    if skipped:
        ran = f"run on {frames - skipped} of {frames} frame(s)" if skipped < frames else "not run"
        lines.append(f"all pairs: {ran}: expected to take ~{ap['estimated_s']:.0f} s a frame here "
                     f"(it runs where expected within {ALL_PAIRS_MAX_S:g} s a frame, and within "
                     f"what is left of a take's baselines' {BASELINES_ALL_PAIRS_S:g} s; it grows "
                     "as cameras³ × markers)")
    if ap["ray_tests"]:
        share = t["ray_tests"] / ap["ray_tests"]
        tp = t["true_positives"] / ap["true_positives"] if ap["true_positives"] else 1.0
        lines.append(f"tree vs all pairs: {100 * tp:.1f}% of the true positives for "
                     f"{100 * share:.1f}% of the ray tests")
    return "\n".join(lines)
