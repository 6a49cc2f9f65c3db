"""Real reconstruction along the association tree: match rays, build and grow points (SPEC §9b).

Input: the frame's :class:`camsel.rays.Rays` (every blob back-projected), the SPEC §8 tree and r
(``rays``: 2 or 3). The tree is walked level by level; every merge of groups A and B of a level is
processed at once (vectorised over the merges, a Python loop only over levels), in three phases:

1. **track + track**: a track (a set of matched rays with its least-squares point) built below in
   A and one built in B are the same marker when their points agree within their covariances
   (squared Mahalanobis distance ≤ ``GATE_3D2``); they become one track. Two that disagree but
   lie within a marker diameter (no two markers are that close) are one marker seen through
   merged blobs or a wrong ray: the track with fewer rays is given up.
2. **ray + track**: first the tracks that too many of the merged group's cameras see with no blob
   near are given up (``PRUNE_MISSING``). Then a still-unmatched ray (or a ray of a 2-ray track,
   which is then given up) of a camera of the merged group joins a track lacking that camera when
   the track's point is within the camera's reach and projects within ``GATE_2D`` σ of its blob
   (σ² = σ_px² + the point's covariance seen from the camera). A ray joins at most one track, a
   track takes at most one ray per camera.
3. **ray + ray**: the still-unmatched rays of A against those of B. Two rays match when their
   closest approach is ≤ ``GATE_1D`` · √((σ_a s)² + (σ_b t)²) (s, t: distances along each ray),
   both in front of their cameras within their depth ranges (near ≤ s, t ≤ far, ± ``DEPTH_MARGIN``),
   the rays at least ``MIN_SIN`` apart and the closest point inside the volume (± ``MARGIN``).
   Each pair of rays becomes a new track. A ray of a 2-ray track takes part too, against unmatched
   rays only: a pair cheaper than its track's replaces that track.

Conflicts resolve one to one, greedily by normalised cost (:func:`greedy_one_to_one` of
:mod:`coordinator.match_kernels`, which holds every kernel named here; the same
result as taking candidates one by one in increasing cost): a candidate's cost is its distance over
its gate. Greedy rather than a minimum-cost assignment because the candidate graph is sparse and
the whole level resolves in a few vectorised rounds; an assignment would be one scipy call per
merge.

Candidates (the tests counted in ``ray_tests``) come from cheap sorted sweeps, not all pairs:
phase 3 sorts rays by the angle φ of their epipolar plane around each camera pair's baseline (two
rays of one point share φ; the window is the φ error the noise allows), phase 2 sorts blobs by u
and looks around each track's projection, phase 1 sorts points by x. ``mode="identity"``
replaces the sweeps by im_overlap's blob → marker labels: only rays (and tracks) of one label are
proposed, and the same gates confirm them (the diameter rule of phase 1 still goes by position).

After phase 3 the new tracks are checked against every track of their merge as in phase 1 (the
other new ones included) and go through phase 2 themselves; then, of each track of ≥ 3 rays that grew, the
ray that misses the point of the others by more than ``GATE_2D`` σ leaves it (a track left with
two rays is given up).

At the last level, **phase 4** deals with blobs merged with another marker's (SPEC §5: the
centroid is the mean of the members' projections, so the ray misses its marker): a 2-ray track
with a blob where it and another track's marker would have merged is given up (two rays cannot
tell the blob's error: such pairs were most of the tree's ghosts beyond all pairs'); then a free
blob within a merge's reach of a track's projection, in a camera the track has no ray of, is
corrected to 2 · blob − projection, and the corrected rays (σ twice the centroid's) are matched
to the free rays as in phase 3; a new track is kept where no track lies within a marker diameter,
with ≥ ``MERGED_MIN_RAYS`` rays (:func:`_unmerge`).

A point is reported once its track has ≥ r rays; with r = 3 a 2-ray track waits for a third ray
(or another track) at a higher level, and one that never gets it is dropped at the end.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from camsel.rays import (
    GATE_2D,
    GATE_3D2,
    Rays,
    back_project,
    dot3,
    inv_sym3,
    matvec3,
    normal_terms,
    projectors,
)
from coordinator.match_kernels import (
    MARGIN,
    BlobIndex,
    clip,
    epipolar_candidates,
    equal_pairs,
    greedy_one_to_one,
    nz,
    pair_test,
    project_points,
    ragged,
    ray_point_candidates,
    window_pairs,
)

MODES = ("geometry", "identity")
# A track is given up when at least max(PRUNE_MISSING, its rays) cameras of its group see its point
# (in view, SPEC §2) with no blob anywhere near it: a real marker is seen by most cameras that view
# it (where it is not, another marker's blob usually covers it: SPEC §5's merging), a point made of
# two wrongly matched rays by almost none.
PRUNE_MISSING = 2
MERGED_MIN_RAYS = 3  # rays a track of a corrected (merged) blob needs (phase 4)


@dataclass
class LevelWork:
    """What one level did: tests made by kind, SPEC §9's ray pairs considered, wall time."""

    level: int
    ray_ray_tests: int = 0        # closest-approach tests (phase 3)
    ray_point_tests: int = 0      # projection tests of a ray's blob against a track (phase 2)
    point_point_tests: int = 0    # covariance tests of two tracks (phase 1)
    considered: int = 0           # Σ over merges |unmatched rays of A| · |unmatched rays of B|
    ns: int = 0
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # snapshot, ≥ r rays
    n_rays: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def ray_tests(self) -> int:
        """Tests that involve a ray: ray + ray and ray + track."""
        return self.ray_ray_tests + self.ray_point_tests


@dataclass
class Reconstruction:
    """The result of :func:`reconstruct_tree` for one frame.

    points : (P, 3) m, the points with ≥ r rays; n_rays : (P,) their ray counts;
    ray_point : (B,) int64, the point each ray belongs to (−1: none); levels : one
    :class:`LevelWork` per tree level; corrected : (B,) bool, the rays that entered their point
    with a merged blob's corrected centroid (phase 4), not the blob's own.
    """

    points: np.ndarray
    n_rays: np.ndarray
    ray_point: np.ndarray
    levels: list[LevelWork]
    corrected: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))



# ---------------------------------------------------------------------------------- tracks

class _Tracks:
    """Growing tracks of one frame: normal equations, point, rays, cameras (capacity B/2)."""

    def __init__(self, rays: Rays, labels: np.ndarray | None) -> None:
        cap = rays.n_rays // 2 + 1
        n = rays.n_cameras
        self.rays = rays
        self.labels = labels
        self.A = np.zeros((cap, 3, 3))
        self.b = np.zeros((cap, 3))
        self.X = np.zeros((cap, 3))
        self.C = np.zeros((cap, 3, 3))   # covariance A⁻¹ of the point, m²
        self.var = np.zeros(cap)          # its trace
        self.n = np.zeros(cap, dtype=np.int64)
        self.cams = np.zeros((cap, n), dtype=bool)
        self.cam0 = np.zeros(cap, dtype=np.int64)
        self.label = np.full(cap, -1, dtype=np.int64)
        self.cost = np.full(cap, np.inf)  # a 2-ray track's pair cost (distance / gate)
        self.alive = np.zeros(cap, dtype=bool)
        self.count = 0
        self.ray_track = np.full(rays.n_rays, -1, dtype=np.int64)
        self.ray_w = np.zeros(rays.n_rays)  # the weight each ray entered its track with
        self.proj = projectors(rays.direction)  # (B, 3, 3) I − d dᵀ of each ray
        self.ray_A = np.zeros((rays.n_rays, 3, 3))  # each ray's normal terms with that weight
        self.ray_b = np.zeros((rays.n_rays, 3))
        self.corrected = np.zeros(rays.n_rays, dtype=bool)  # entered with a corrected centroid
        self.grown = np.zeros(cap, dtype=bool)  # took rays or a track since the last outlier pass
        self.blobs = BlobIndex(rays)

    _PER_TRACK = ("A", "b", "X", "C", "var", "n", "cams", "cam0", "label", "cost", "alive",
                  "grown")

    def _reserve(self, k: int) -> None:
        """Room for k more tracks (ids are never reused: a dissolved track keeps its slot)."""
        cap = self.alive.size
        if self.count + k <= cap:
            return
        grow = max(self.count + k, 2 * cap) - cap
        for name in self._PER_TRACK:
            arr = getattr(self, name)
            fill = -1 if name == "label" else (np.inf if name == "cost" else 0)
            pad = np.full((grow, *arr.shape[1:]), fill, dtype=arr.dtype)
            setattr(self, name, np.concatenate([arr, pad]))

    def _solve(self, t: np.ndarray) -> None:
        C = inv_sym3(self.A[t])
        self.C[t] = C
        self.var[t] = C[:, 0, 0] + C[:, 1, 1] + C[:, 2, 2]
        self.X[t] = matvec3(C, self.b[t])

    def _terms(self, ray: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`normal_terms` of the frame's rays ``ray`` with weights w (P,), kept per ray."""
        A = self.proj[ray] * w[:, None, None]
        b = np.einsum("pij,pj->pi", A, self.rays.origin[ray])
        self.ray_w[ray], self.ray_A[ray], self.ray_b[ray] = w, A, b
        return A, b

    def live(self) -> np.ndarray:
        return nz(self.alive[:self.count])

    def add_pairs(self, a: np.ndarray, b: np.ndarray, s: np.ndarray, t: np.ndarray,
                  cost: np.ndarray, via: tuple[Rays, np.ndarray] | None = None) -> np.ndarray:
        """New 2-ray tracks from matched rays a, b (weights from their distances s, t) with their
        pair costs; their ids. ``via`` = (rays, blob): a, b index these rays instead (the frame's
        rays with corrected centroids), ray i standing for the frame's ray blob[i]."""
        r = self.rays if via is None else via[0]
        wa, wb = 1.0 / (r.sigma[a] * s) ** 2, 1.0 / (r.sigma[b] * t) ** 2
        if via is None:
            Aa, ba = self._terms(a, wa)
            Ab, bb = self._terms(b, wb)
        else:
            Aa, ba = normal_terms(r.origin[a], r.direction[a], wa)
            Ab, bb = normal_terms(r.origin[b], r.direction[b], wb)
            fixed = r.uv != self.rays.uv[via[1]]
            self.corrected[via[1][a]] = fixed[a].any(axis=1)
            self.corrected[via[1][b]] = fixed[b].any(axis=1)
            a, b = via[1][a], via[1][b]
            self._terms(a, wa)  # the frame's own rays, as the outlier pass takes them out
            self._terms(b, wb)
        r = self.rays
        self._reserve(a.size)
        new = np.arange(self.count, self.count + a.size)
        self.count += a.size
        self.A[new] = Aa + Ab
        self.b[new] = ba + bb
        self._solve(new)
        self.n[new] = 2
        self.cost[new] = cost
        self.cams[new, r.camera[a]] = True
        self.cams[new, r.camera[b]] = True
        self.cam0[new] = r.camera[a]
        if self.labels is not None:
            self.label[new] = self.labels[a]
        self.alive[new] = True
        self.ray_track[a] = new
        self.ray_track[b] = new
        return new

    def add_rays(self, t: np.ndarray, ray: np.ndarray) -> None:
        """Rays joining tracks t (a track may take several rays of different cameras)."""
        if ray.size == 0:
            return
        r = self.rays
        g = self.X[t] - r.origin[ray]
        rho2 = dot3(g, g)
        A, b = self._terms(ray, 1.0 / (r.sigma[ray] ** 2 * rho2))
        np.add.at(self.A, t, A)
        np.add.at(self.b, t, b)
        np.add.at(self.n, t, 1)
        self.cams[t, r.camera[ray]] = True
        self.ray_track[ray] = t
        self.grown[t] = True
        self._solve(t)  # a track twice in t is solved twice, the same

    def merge(self, keep: np.ndarray, gone: np.ndarray) -> None:
        """Track gone[i] joins keep[i] (disjoint cameras, each track in one pair at most)."""
        if gone.size == 0:
            return
        self.A[keep] += self.A[gone]
        self.b[keep] += self.b[gone]
        self.n[keep] += self.n[gone]
        self.cams[keep] |= self.cams[gone]
        self.grown[keep] = True
        self.alive[gone] = False
        remap = np.arange(-1, self.count)  # shifted by one: a free ray's −1 maps to itself
        remap[gone + 1] = keep
        self.ray_track[:] = remap[self.ray_track + 1]
        self._solve(keep)

    def drop_outliers(self) -> None:
        """Of each track with ≥ 3 rays that grew since the last call, the ray worst off the
        point of the track's other rays leaves it when it misses that point by more than
        ``GATE_2D`` σ (its own σ·ρ and the point's spread across it): a wrong ray let in while
        the point was still loose."""
        t = nz(self.grown[:self.count] & self.alive[:self.count])
        self.grown[:] = False
        t = t[self.n[t] >= 3]
        if t.size == 0:
            return
        r = self.rays
        mine = np.zeros(self.count, dtype=bool)
        mine[t] = True
        ray = nz((self.ray_track >= 0) & mine[np.maximum(self.ray_track, 0)])
        tt = self.ray_track[ray]
        # Leave one out: each ray against the point of the track's other rays.
        Ai, bi = self.ray_A[ray], self.ray_b[ray]
        C = inv_sym3(self.A[tt] - Ai)
        X = matvec3(C, self.b[tt] - bi)
        v = X - r.origin[ray]
        d = r.direction[ray]
        along = dot3(v, d)
        perp2 = np.maximum(dot3(v, v) - along * along, 0.0)
        across = 0.5 * (C[:, 0, 0] + C[:, 1, 1] + C[:, 2, 2] - dot3(matvec3(C, d), d))
        res = perp2 / ((r.sigma[ray] * np.maximum(along, 1e-9)) ** 2 + across)
        # A track's worst ray leaves when it misses by more than the gate: only those can (ties:
        # the first ray).
        hi = nz(res > GATE_2D ** 2)
        if hi.size == 0:
            return
        worst = np.zeros(self.count)
        np.maximum.at(worst, tt[hi], res[hi])
        top = hi[res[hi] == worst[tt[hi]]]
        out = top[np.unique(tt[top], return_index=True)[1]]
        ray, tt = ray[out], tt[out]
        A, b = self.ray_A[ray], self.ray_b[ray]
        self.A[tt] -= A
        self.b[tt] -= b
        self.n[tt] -= 1
        self.cams[tt, r.camera[ray]] = False
        self.ray_track[ray] = -1
        self._solve(tt)
        self.dissolve(tt[self.n[tt] < 3])  # two rays left of three: neither is trusted

    def dissolve(self, t: np.ndarray) -> None:
        """Tracks t (repeats allowed) are given up: their rays are unmatched again."""
        if t.size == 0:
            return
        self.alive[t] = False
        dead = np.zeros(self.count + 1, dtype=bool)  # shifted by one: a free ray's −1 is index 0
        dead[t + 1] = True
        self.ray_track[dead[self.ray_track + 1]] = -1


# ------------------------------------------------------------------------------- the walk

@dataclass(frozen=True)
class _Layout:
    """One level of the tree, per camera: its group, the merge it is in (−1: its group passed up
    alone), its side (0: first child, 1: second); and each group's cameras (CSR)."""

    group: np.ndarray
    merge: np.ndarray
    side: np.ndarray
    cams: np.ndarray
    start: np.ndarray
    size: np.ndarray


def _level_layout(groups: list[dict[str, Any]], prev_of_cam: np.ndarray, n: int) -> _Layout:
    group = np.empty(n, dtype=np.int64)
    merge = np.full(n, -1, dtype=np.int64)
    second = np.full(len(groups), -1, dtype=np.int64)
    lists = []
    for g, grp in enumerate(groups):  # a loop over groups, not markers
        cams = np.asarray(grp["cameras"], dtype=np.int64)
        lists.append(cams)
        group[cams] = g
        if len(grp["children"]) == 2:
            merge[cams] = g
            second[g] = grp["children"][1]
    side = (prev_of_cam == second[group]).astype(np.int64)
    size = np.array([c.size for c in lists], dtype=np.int64)
    return _Layout(group, merge, side, np.concatenate(lists), np.cumsum(size) - size, size)


def reconstruct_tree(rays: Rays, tree: dict[str, Any], r: int, mode: str = "geometry",
                     labels: np.ndarray | None = None) -> Reconstruction:
    """Match, triangulate and grow points along ``tree`` (module docstring; SPEC §9b).

    rays : the frame's rays; tree : the SPEC §8 tree of the same N cameras; r : rays a point needs
    (2 or 3); mode : ``"geometry"`` or ``"identity"`` (then ``labels`` (B,) int64 is each ray's
    im_overlap marker id, −1 unlabelled). Returns a :class:`Reconstruction`.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "identity" and labels is None:
        raise ValueError("identity mode needs the rays' labels")
    n = rays.n_cameras
    if int(tree["n_cameras"]) != n:
        raise ValueError(f"tree has {tree['n_cameras']} cameras, the rays {n}")
    ident = mode == "identity"
    lab = np.asarray(labels, dtype=np.int64) if ident else None
    tr = _Tracks(rays, lab)
    prev_of_cam = np.arange(n)
    levels = []
    for ell, groups in enumerate(tree["levels"]):
        t0 = time.perf_counter_ns()
        work = LevelWork(ell)
        lay = _level_layout(groups, prev_of_cam, n)
        if (lay.merge >= 0).any():
            _merge_tracks(tr, lay, ident, work)
            _join_rays(tr, lay, ident, work)
            new = _pair_rays(tr, lay, ident, work)
            _merge_new(tr, lay, new, ident, work)
            new = new[tr.alive[new]]
            _join_rays(tr, lay, ident, work, new)  # the new tracks' own phase 2
            tr.drop_outliers()
            if ell == len(tree["levels"]) - 1:
                _unmerge(tr, lay, ident, work)
        prev_of_cam = lay.group
        t = tr.live()
        t = t[tr.n[t] >= r]
        work.points, work.n_rays = tr.X[t].copy(), tr.n[t].copy()
        work.ns = time.perf_counter_ns() - t0
        levels.append(work)
    t = tr.live()
    t = t[tr.n[t] >= r]
    point_of_track = np.full(max(tr.count, 1), -1, dtype=np.int64)
    point_of_track[t] = np.arange(t.size)
    ray_point = np.where(tr.ray_track >= 0, point_of_track[np.maximum(tr.ray_track, 0)], -1)
    return Reconstruction(tr.X[t].copy(), tr.n[t].copy(), ray_point, levels,
                          tr.corrected & (ray_point >= 0))


def _in_merges(tr: _Tracks, lay: _Layout) -> np.ndarray:
    t = tr.live()
    return t[lay.merge[tr.cam0[t]] >= 0]


def _merge_tracks(tr: _Tracks, lay: _Layout, ident: bool, work: LevelWork) -> None:
    """Phase 1: tracks of A + tracks of B of the same merge whose points agree."""
    t = _in_merges(tr, lay)
    k = lay.merge[tr.cam0[t]]
    sd = lay.side[tr.cam0[t]]
    _merge_pairs(tr, t[sd == 0], k[sd == 0], t[sd == 1], k[sd == 1], ident, work)


def _merge_new(tr: _Tracks, lay: _Layout, new: np.ndarray, ident: bool, work: LevelWork) -> None:
    """After phase 3: a new track that is a track of its merge already (its rays were given back
    by a wrong pair this level) joins it, if their cameras differ."""
    new = new[tr.alive[new]]
    if new.size == 0:
        return
    old = _in_merges(tr, lay)
    # Against every track of its merge, the other new ones included (each pair once).
    _merge_pairs(tr, new, lay.merge[tr.cam0[new]], old, lay.merge[tr.cam0[old]], ident, work,
                 disjoint=True, once=True)


def _merge_pairs(tr: _Tracks, ta: np.ndarray, ka: np.ndarray, tb: np.ndarray, kb: np.ndarray,
                 ident: bool, work: LevelWork, disjoint: bool = False, once: bool = False) -> None:
    """Tracks ta (merge ka) + tb (merge kb) of the same merge whose points agree within their
    covariances (squared Mahalanobis ≤ ``GATE_3D2``; identity: and labels) become one, one to
    one; of two that do not agree but lie within a marker diameter (2 · ``Rays.marker_radius``),
    the one with fewer rays is given up. ``disjoint``: pairs that share a camera do not merge
    (else guaranteed: A and B have no camera in common)."""
    if ta.size == 0 or tb.size == 0:
        return
    # Proposals by position (also in identity mode: two tracks closer than a marker diameter are
    # one marker whatever their labels; only label-equal ones may merge, below).
    sa, sb = np.sqrt(tr.var[ta]), np.sqrt(tr.var[tb])
    lo, hi = tr.rays.rig.bounds
    span = float((hi - lo)[0]) + 8.0 * MARGIN + 2.0
    xa = clip(tr.X[ta, 0] - lo[0], -MARGIN, span - MARGIN)
    xb = clip(tr.X[tb, 0] - lo[0], -MARGIN, span - MARGIN)
    sbmax = np.zeros(int(max(ka.max(), kb.max())) + 1)
    np.maximum.at(sbmax, kb, sb)
    key = kb * span + xb
    order = key.argsort(kind="stable")
    half = np.maximum(np.sqrt(GATE_3D2) * (sa + sbmax[ka]), 2 * tr.rays.marker_radius)
    i, j = window_pairs(ka * span + xa, half, key[order])
    j = order[j]
    keep = ka[i] == kb[j]
    if once:  # ta and tb overlap: a track is not its own duplicate, and (a, b) is (b, a)
        in_a = np.zeros(tr.count, dtype=bool)
        in_a[ta] = True
        keep &= (ta[i] < tb[j]) | ~in_a[tb[j]]
    i, j = i[keep], j[keep]
    work.point_point_tests += int(i.size)
    if i.size == 0:
        return
    a, b = ta[i], tb[j]
    dX = tr.X[a] - tr.X[b]
    Si = inv_sym3(tr.C[a] + tr.C[b])
    m2 = dot3(dX, matvec3(Si, dX))
    ok = m2 <= GATE_3D2
    if ident:
        ok &= tr.label[a] == tr.label[b]
    if disjoint:
        ok &= ~(tr.cams[a] & tr.cams[b]).any(axis=1)
    take = greedy_one_to_one(a[ok], b[ok], m2[ok], (tr.count, tr.count))
    tr.merge(a[ok][take], b[ok][take])
    # Two markers are never closer than their diameter: tracks that disagree but lie closer are
    # one marker, one of them built of biased (merged) blobs or of a wrong ray. The one with fewer
    # rays is given up, its rays unmatched again.
    close = dot3(dX, dX) < (2 * tr.rays.marker_radius) ** 2
    near = ~ok & close & tr.alive[a] & tr.alive[b]
    a, b = a[near], b[near]
    tr.dissolve(np.where(tr.n[a] >= tr.n[b], b, a))


@dataclass(frozen=True)
class _Views:
    """(track, camera) pairs: every camera of the track's group it has no ray of, with the
    track's point projected there (px), whether it is within the camera's reach
    (:func:`project_points`), the blob variance about it (px²) and
    ``bare``: in view with no blob near (:meth:`BlobIndex.covered`; searched only for the tracks
    that enough of their views could give up, False for the others)."""

    t: np.ndarray
    cam: np.ndarray
    uv: np.ndarray
    reach: np.ndarray
    var: np.ndarray
    bare: np.ndarray




def _unseen(tr: _Tracks, lay: _Layout, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Each of tracks ``t`` with each camera of its group it has no ray of, projected there:
    track, camera, then :func:`project_points`' projection (E, 2) px, depth m, blob variance
    px², inside the image, reach."""
    g = lay.group[tr.cam0[t]]
    owner, pos = ragged(lay.start[g], lay.size[g])
    tt, cam = t[owner], lay.cams[pos]
    keep = ~tr.cams[tt, cam]
    tt, cam = tt[keep], cam[keep]
    return (tt, cam, *project_points(tr.rays, tr.X[tt], tr.var[tt], cam))


def _views(tr: _Tracks, t: np.ndarray, lay: _Layout) -> _Views:
    tt, cam, uv, z, var, inside, reach = _unseen(tr, lay, t)
    # Only a track in view of at least max(PRUNE_MISSING, its rays) of these cameras can be
    # given up (:func:`_prune`): the blob search is skipped for the others' views.
    n_in = np.bincount(tt[inside], minlength=tr.count)
    may = inside & (n_in[tt] >= np.maximum(PRUNE_MISSING, tr.n[tt]))
    return _Views(tt, cam, uv, reach, var, may & ~tr.blobs.covered(cam, uv, z, var, may))


def _prune(tr: _Tracks, lay: _Layout, t: np.ndarray, v: _Views) -> None:
    """Give up the tracks ``t`` that too many cameras of their group see without a ray of them
    (``PRUNE_MISSING``); ``v``: their :func:`_views` (cameras that since joined are skipped)."""
    if t.size == 0:
        return
    lacking = v.bare & ~tr.cams[v.t, v.cam] & tr.alive[v.t]
    missing = np.bincount(v.t[lacking], minlength=tr.count)[t]
    tr.dissolve(t[missing >= np.maximum(PRUNE_MISSING, tr.n[t])])


def _join_rays(tr: _Tracks, lay: _Layout, ident: bool, work: LevelWork,
               t: np.ndarray | None = None) -> None:
    """Phase 2: the tracks that the merged group's cameras see with no blob near are given up
    (:func:`_prune`), then its cameras' unmatched rays join its tracks. ``t``: only these tracks
    (default: every track of the level's merges)."""
    rays = tr.rays
    t = _in_merges(tr, lay) if t is None else t
    if t.size == 0:
        return
    v = _views(tr, t, lay)
    _prune(tr, lay, t, v)
    k = nz(tr.alive[v.t])
    v = _Views(v.t[k], v.cam[k], v.uv[k], v.reach[k], v.var[k], v.bare[k])
    rt = tr.ray_track
    in_merge = lay.merge[rays.camera] >= 0
    # A ray of a 2-ray track may move to another track: a wrong pair made below (two rays of
    # different markers) gives its rays back to the markers' tracks and is dissolved.
    weak = (rt >= 0) & (tr.n[np.maximum(rt, 0)] == 2)
    i, ray, cost, tests = ray_point_candidates(
        rays, in_merge & ((rt < 0) | weak), v.cam, v.uv, v.reach, v.var,
        tr.labels if ident else None, tr.label[v.t] if ident else None, tr.blobs)
    work.ray_point_tests += tests
    src = rt[ray]
    ok = (src < 0) | (src != v.t[i])
    i, ray, cost, src = i[ok], ray[ok], cost[ok], src[ok]
    if ray.size:
        take = nz(greedy_one_to_one(ray, i, cost, (rays.n_rays, v.t.size)))
        lost = src[take][src[take] >= 0]
        losing = np.zeros(tr.count, dtype=bool)
        losing[lost] = True
        take = take[~losing[v.t[i[take]]]]  # a track giving up a ray takes none
        tr.dissolve(lost)
        tr.add_rays(v.t[i[take]], ray[take])


def _pair_rays(tr: _Tracks, lay: _Layout, ident: bool, work: LevelWork) -> np.ndarray:
    """Phase 3: unmatched rays of A against unmatched rays of B, per merge → the new tracks.

    A ray of a 2-ray track takes part too, paired with an unmatched ray only: when that pair is
    cheaper than its track's, the track is given up and the new pair made (a wrong pair made
    below gives its ray to the right partner)."""
    rays = tr.rays
    merge, side = lay.merge, lay.side
    rt = tr.ray_track
    in_merge = merge[rays.camera] >= 0
    free = (rt < 0) & in_merge
    weak = (rt >= 0) & (tr.n[np.maximum(rt, 0)] == 2) & in_merge
    fcam = rays.camera[free]
    n_side = np.zeros((int(merge.max()) + 1, 2), dtype=np.int64)
    np.add.at(n_side, (merge[fcam], side[fcam]), 1)
    work.considered += int((n_side[:, 0] * n_side[:, 1]).sum())
    elig = free | weak
    if ident:
        fr = nz(elig & (tr.labels >= 0))
        key = merge[rays.camera[fr]] * (1 << 32) + tr.labels[fr]
        s = side[rays.camera[fr]]
        f0, f1 = fr[s == 0], fr[s == 1]
        k1 = key[s == 1]
        order = k1.argsort(kind="stable")
        i, j = equal_pairs(key[s == 0], k1[order])
        a, b = f0[i], f1[order[j]]
    else:
        n_elig = np.bincount(rays.camera[elig], minlength=rays.n_cameras)
        cams = nz((merge >= 0) & (n_elig > 0))
        c0, c1 = cams[side[cams] == 0], cams[side[cams] == 1]
        # Every (camera of A, camera of B) of the same merge.
        ci, cj = np.repeat(c0, c1.size), np.tile(c1, c0.size)
        same = merge[ci] == merge[cj]
        a, b = epipolar_candidates(rays, ci[same], cj[same], elig)
    one_free = free[a] | free[b]
    a, b = a[one_free], b[one_free]
    work.ray_ray_tests += int(a.size)
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    ok, cost, s, t = pair_test(rays, a, b)
    src = np.where(free[a], rt[b], rt[a])  # the 2-ray track a weak ray would leave, or −1
    ok &= (src < 0) | (cost < tr.cost[np.maximum(src, 0)])
    a, b, s, t, cost, src = a[ok], b[ok], s[ok], t[ok], cost[ok], src[ok]
    take = greedy_one_to_one(a, b, cost, (rays.n_rays, rays.n_rays))
    tr.dissolve(src[take][src[take] >= 0])
    return tr.add_pairs(a[take], b[take], s[take], t[take], cost[take])


def _unmerge(tr: _Tracks, lay: _Layout, ident: bool, work: LevelWork) -> None:
    """Phase 4 (the last level): 2-ray tracks of a merged blob given up
    (:func:`_drop_merged_pairs`), then tracks of merged blobs (:func:`_merged_blobs`): one within a
    marker diameter of a track already there is given up (the phase adds markers, it does not
    replace them: on a rig whose blobs merge in clusters, corrected rays outvoted good tracks),
    the others checked against each other (:func:`_merge_new`) and grown (phase 2); one left
    with fewer than ``MERGED_MIN_RAYS`` rays is given up (a corrected ray is twice as noisy, and
    the rays still free at the end are mostly of markers no other camera sees: two of them meet
    by chance)."""
    seen = _in_view(tr, lay)
    _drop_merged_pairs(tr, seen, work)
    new = _merged_blobs(tr, lay, ident, work, seen)
    if new.size:  # the phase only adds: a new track within a marker diameter of a track is given up
        old = np.setdiff1d(tr.live(), new)
        x = tr.X[old, 0]
        order = x.argsort()
        i, j = window_pairs(tr.X[new, 0], np.full(new.size, 2 * tr.rays.marker_radius), x[order])
        gap = tr.X[new[i]] - tr.X[old[order[j]]]
        tr.dissolve(new[i[dot3(gap, gap) < (2 * tr.rays.marker_radius) ** 2]])
    _merge_new(tr, lay, new, ident, work)
    new = new[tr.alive[new]]
    _join_rays(tr, lay, ident, work, new)
    tr.dissolve(new[tr.alive[new] & (tr.n[new] < MERGED_MIN_RAYS)])


def _in_view(tr: _Tracks, lay: _Layout) -> tuple[np.ndarray, ...]:
    """(track, camera) entries of every track of the level's merges in view of a camera of its
    group that it has no ray of: track, camera, projection (E, 2) px, depth m, blob variance
    px² (:func:`project_points`)."""
    tt, cam, uv, z, var, inside, _ = _unseen(tr, lay, _in_merges(tr, lay))
    v = nz(inside)
    return tt[v], cam[v], uv[v], z[v], var[v]


def _drop_merged_pairs(tr: _Tracks, seen: tuple[np.ndarray, ...], work: LevelWork) -> None:
    """Phase 4, first: a 2-ray track one of whose blobs lies where it and another track's marker
    would have merged (SPEC §5: within half their disc radii f r / z of the other's projection,
    ± the gate) is given up: that blob's centroid is the mean of the two, and two rays cannot
    tell its error. ``seen``: :func:`_in_view` (the tracks' views of cameras they lack)."""
    rays = tr.rays
    rt = tr.ray_track
    mine = np.zeros(tr.count + 1, dtype=bool)
    live = nz(tr.alive[:tr.count])
    mine[live[tr.n[live] == 2] + 1] = True
    r2 = nz(mine[rt + 1])
    tt, cam, uv, z, var = seen
    if r2.size == 0 or tt.size == 0:
        return
    f = rays.rig.K[:, 0, 0]
    rho_t = f[cam] * rays.marker_radius / z
    c2 = rays.camera[r2]
    _, z2, _, _, _ = project_points(rays, tr.X[rt[r2]], tr.var[rt[r2]], c2)
    rho2 = f[c2] * rays.marker_radius / z2
    stride = tr.blobs.stride
    key = c2 * stride + rays.uv[r2, 0]
    order = key.argsort(kind="stable")
    gate = GATE_2D * np.sqrt(var)
    i, j = window_pairs(cam * stride + clip(uv[:, 0], -0.5e4, 0.5 * stride),
                        0.5 * (rho_t + rho2.max()) + gate, key[order])
    k = order[j]
    du = rays.uv[r2[k]] - uv[i]
    work.ray_point_tests += int(i.size)
    hit = (c2[k] == cam[i]) & (du[:, 0] ** 2 + du[:, 1] ** 2
                               < (0.5 * (rho_t[i] + rho2[k]) + gate[i]) ** 2)
    tr.dissolve(rt[r2[k[hit]]])


def _merged_blobs(tr: _Tracks, lay: _Layout, ident: bool, work: LevelWork,
                  seen: tuple[np.ndarray, ...]) -> np.ndarray:
    """Phase 4 (the last level): blobs merged with an occluded marker's (SPEC §5) → new tracks.

    A merged blob's centroid is the mean of its members' projections, so its ray misses its
    marker and no gate matches it. Where a track's point lies in view of a camera it has no ray
    of, with a free blob of that camera within 2 f r / z px (the reach of a merge,
    :meth:`BlobIndex.covered`) but not at the point's projection, the blob may be that marker's
    and another's: the other's projection is then 2 · blob − projection, a *corrected* ray with
    twice the centroid's σ (and the point's spread). The corrected rays are matched against the
    free rays and each other across the cameras of the merged groups (epipolar sweep, phase 3's
    gate, one to one by blob). Returns the new tracks' ids."""
    rays = tr.rays
    free = (tr.ray_track < 0) & (lay.merge[rays.camera] >= 0)
    none = np.zeros(0, dtype=np.int64)
    v = nz(tr.alive[seen[0]])  # the tracks :func:`_drop_merged_pairs` left
    _, cam, uv, z, var = (x[v] for x in seen)
    if cam.size == 0 or not free.any():
        return none
    radius = 2.0 * rays.rig.K[cam, 0, 0] * rays.marker_radius / z
    fr = nz(free)
    near, key = tr.blobs.subset(free)  # the free blobs by (camera, u)
    stride = tr.blobs.stride
    i, j = window_pairs(cam * stride + clip(uv[:, 0], -0.5e4, 0.5 * stride), radius, key)
    ray = near[j]
    du = rays.uv[ray] - uv[i]
    d2 = du[:, 0] ** 2 + du[:, 1] ** 2
    work.ray_point_tests += int(i.size)
    ok = (rays.camera[ray] == cam[i]) & (d2 <= radius[i] ** 2) & (d2 > GATE_2D ** 2 * var[i])
    i, ray = i[ok], ray[ok]
    if ray.size == 0:
        return none
    spx = rays.sigma_px
    # The pool: every free ray as it is, then the corrected ones; sorted by camera.
    pcam = np.concatenate([rays.camera[fr], cam[i]])
    order = pcam.argsort(kind="stable")
    pcam = pcam[order]
    puv = np.concatenate([rays.uv[fr], 2.0 * rays.uv[ray] - uv[i]])[order]
    blob = np.concatenate([fr, ray])[order]
    fixed = (np.arange(pcam.size) >= fr.size)[order]
    sig_px = np.concatenate([np.full(fr.size, spx), np.sqrt(var[i] + 3.0 * spx ** 2)])[order]
    cnt = np.bincount(pcam, minlength=rays.n_cameras)
    pool = back_project(rays.rig, puv, np.r_[0, cnt.cumsum()], spx, rays.marker_radius)
    pool = replace(pool, sigma=sig_px / rays.rig.K[pcam, 0, 0])
    # The other member's projection and disc radius (px), for the check of the merge below.
    other = np.concatenate([np.full((fr.size, 3), np.nan),
                            np.column_stack([uv[i], 0.5 * radius[i]])])[order]
    new, ends = _pair_corrected(tr, lay, ident, work, pool, blob, fixed)
    # Each corrected end's blob must be a merge: the new point's disc and the other member's
    # overlap there (SPEC §5's rule), else the corrected ray met another by chance.
    end_t, end_p = ends
    c = pool.camera[end_p]
    puv2, pz, pvar, _, _ = project_points(rays, tr.X[end_t], tr.var[end_t], c)
    gap = np.hypot(*(puv2 - other[end_p, :2]).T)
    rho = rays.rig.K[c, 0, 0] * rays.marker_radius / pz
    bad = ~(gap < rho + other[end_p, 2] + GATE_2D * np.sqrt(pvar))
    tr.dissolve(end_t[bad])
    return new


def _pair_corrected(tr: _Tracks, lay: _Layout, ident: bool, work: LevelWork, pool: Rays,
                    blob: np.ndarray, fixed: np.ndarray
                    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Phase 4's matching: pairs of ``pool`` rays (``blob``: the frame's ray each stands for;
    ``fixed``: a corrected one) of different cameras of one merge, at least one corrected, that
    pass phase 3's gate (identity: of one label), one to one by blob → the new tracks, and
    (track, pool ray) of each corrected end."""
    cams = np.unique(pool.camera)
    ci, cj = np.triu_indices(cams.size, 1)
    ci, cj = cams[ci], cams[cj]
    same = lay.merge[ci] == lay.merge[cj]
    a, b = epipolar_candidates(pool, ci[same], cj[same], np.ones(pool.n_rays, dtype=bool))
    keep = fixed[a] | fixed[b]
    if ident:
        la, lb = tr.labels[blob[a]], tr.labels[blob[b]]
        keep &= (la == lb) & (la >= 0)
    a, b = a[keep], b[keep]
    work.ray_ray_tests += int(a.size)
    ok, cost, s, t = pair_test(pool, a, b)
    a, b, s, t, cost = a[ok], b[ok], s[ok], t[ok], cost[ok]
    n = tr.rays.n_rays
    take = greedy_one_to_one(blob[a], blob[b], cost, (n, n), shared=True)
    a, b = a[take], b[take]
    new = tr.add_pairs(a, b, s[take], t[take], cost[take], via=(pool, blob))
    ends = np.concatenate([a[fixed[a]], b[fixed[b]]])
    return new, (np.concatenate([new[fixed[a]], new[fixed[b]]]), ends)

