"""Real reconstruction (SPEC §9b): rays, triangulation, matching along the tree, baselines, scores.

Every check compares with something computed independently here: a DLT written from the
projection matrices, the closest approach by least squares, a sequential greedy, brute-force pair
tests, hand-placed points.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from camsel.geometry import Rig, look_at, project, square_intrinsics, world_to_camera
from camsel.rays import back_project, closest_approach, triangulate
from coordinator.match_kernels import epipolar_candidates, greedy_one_to_one, pair_test
from coordinator.reconstruct import reconstruct_tree
from sim.reconstruct import (
    DUPLICATE,
    GHOST,
    ReconstructionMean,
    all_pairs,
    format_reconstruction,
    frame_labels,
    oracle,
    point_residuals,
    reconstruct_frame,
    score_points,
)
from sim.simulate import RunParams, combo_frames, make_rig, make_world, run_simulation

# --------------------------------------------------------------------------- independent refs

def _dlt(Ps: list[np.ndarray], uvs: np.ndarray) -> np.ndarray:
    """Homogeneous DLT: X = the null vector of the stacked u·P₃ − P₁, v·P₃ − P₂ rows."""
    rows = []
    for P, (u, v) in zip(Ps, uvs, strict=True):
        rows += [u * P[2] - P[0], v * P[2] - P[1]]
    _, _, vt = np.linalg.svd(np.array(rows))
    x = vt[-1]
    return x[:3] / x[3]


def _proj_matrix(K: np.ndarray, R_wc: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """P = K [R_wcᵀ | −R_wcᵀ T_wc] (SPEC §2: P_c = R_wcᵀ (P_w − T_wc))."""
    return K @ np.hstack([R_wc.T, (-R_wc.T @ T_wc)[:, None]])


def _cams(n: int, rng: np.random.Generator):
    """n square cameras around (and above) the centre of a 5 m cube, looking at its middle."""
    K = np.stack([square_intrinsics(1024, 1024)] * n)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 0.3)
    T = np.stack([2.5 + 2.4 * np.cos(ang), 2.5 + 2.4 * np.sin(ang), rng.uniform(2.5, 4.9, n)], 1)
    R = np.stack([look_at(T[j], np.array([2.5, 2.5, 1.5]) + rng.normal(0, 0.2, 3))
                  for j in range(n)])
    return K, R, T


def _rays_of(K, R, T, X, noise=0.0):
    """Every camera's blob of the one point X, as rays."""
    uv = np.stack([project(world_to_camera(X[None], R[j], T[j]), K[j])[0] for j in range(len(K))])
    n = len(K)
    rig = Rig(np.full(3, 5.0), 0.2, K, R, T, np.full(n, 1024), np.full(n, 1024), np.full(n, 0.1),
              np.full(n, 50.0))
    return back_project(rig, uv, np.arange(n + 1), noise), uv


# --------------------------------------------------------------------------- geometry kernels

def test_back_projected_ray_passes_through_the_point():
    rng = np.random.default_rng(1)
    K, R, T = _cams(5, rng)
    X = np.array([2.3, 2.7, 1.2])
    rays, _ = _rays_of(K, R, T, X)
    v = X - rays.origin
    along = (v * rays.direction).sum(axis=1)
    perp = v - along[:, None] * rays.direction
    assert np.allclose(np.linalg.norm(rays.direction, axis=1), 1.0)
    assert np.abs(perp).max() < 1e-12 and (along > 0).all()


def test_closest_approach_matches_least_squares():
    rng = np.random.default_rng(2)
    o1, o2 = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    d1, d2 = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    d1 /= np.linalg.norm(d1, axis=1)[:, None]
    d2 /= np.linalg.norm(d2, axis=1)[:, None]
    s, t, dist, _ = closest_approach(o1, d1, o2, d2)
    for i in range(50):
        (si, ti), *_ = np.linalg.lstsq(np.stack([d1[i], -d2[i]], 1), o2[i] - o1[i], rcond=None)
        gap = o1[i] + si * d1[i] - o2[i] - ti * d2[i]
        assert np.allclose([s[i], t[i], dist[i]], [si, ti, np.linalg.norm(gap)], atol=1e-9)


@pytest.mark.parametrize("n", [2, 3, 6])
def test_triangulation_at_zero_noise_equals_an_independent_dlt(n):
    rng = np.random.default_rng(n)
    K, R, T = _cams(n, rng)
    for _ in range(5):
        X = rng.uniform(1.5, 3.5, 3)
        rays, uv = _rays_of(K, R, T, X)
        got = triangulate(rays.origin, rays.direction, rays.sigma, np.zeros(n, np.int64), 1)[0]
        want = _dlt([_proj_matrix(K[j], R[j], T[j]) for j in range(n)], uv)
        assert np.abs(got - want).max() < 1e-6 and np.abs(got - X).max() < 1e-6


def test_two_equal_weight_rays_triangulate_to_their_closest_approach_midpoint():
    rng = np.random.default_rng(3)
    K, R, T = _cams(2, rng)
    rays, _ = _rays_of(K, R, T, np.array([2.0, 2.2, 1.0]))
    # Noisy directions: the two rays no longer meet. Equal weights: one pass of the LS = midpoint.
    o, d = rays.origin, rays.direction + rng.normal(0, 1e-3, (2, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    (s, t), *_ = np.linalg.lstsq(np.stack([d[0], -d[1]], 1), o[1] - o[0], rcond=None)
    mid = 0.5 * (o[0] + s * d[0] + o[1] + t * d[1])
    from camsel.rays import normal_terms, solve_points
    A, b = normal_terms(o, d, np.ones(2))
    got = solve_points(A.sum(0)[None], b.sum(0)[None])[0]
    assert np.abs(got - mid).max() < 1e-9


def _sequential_greedy(ka, kb, cost, shared=False):
    order = sorted(range(len(cost)), key=lambda i: (cost[i], ka[i], kb[i]))
    ua, ub, take = set(), set(), np.zeros(len(cost), bool)
    if shared:
        ub = ua
    for i in order:
        if ka[i] not in ua and kb[i] not in ub:
            take[i] = True
            ua.add(ka[i])
            ub.add(kb[i])
    return take


def test_greedy_one_to_one_equals_the_sequential_greedy():
    rng = np.random.default_rng(4)
    for _ in range(200):
        c = int(rng.integers(0, 40))
        ka, kb = rng.integers(0, 8, c), rng.integers(0, 8, c)
        cost = rng.integers(0, 5, c).astype(float)  # ties on purpose
        want = _sequential_greedy(ka, kb, cost)
        assert np.array_equal(greedy_one_to_one(ka, kb, cost), want)
        assert np.array_equal(greedy_one_to_one(ka, kb, cost, (8, 8)), want)
        assert np.array_equal(greedy_one_to_one(ka * 1000 + 7, kb - 50, cost), want)
        # One namespace for both ends (a ray taken as either end is taken).
        kb2 = np.where(kb == ka, (kb + 1) % 8, kb)
        assert np.array_equal(greedy_one_to_one(ka, kb2, cost, (8, 8), shared=True),
                              _sequential_greedy(ka, kb2, cost, shared=True))


# --------------------------------------------------------------------------- a simulated frame

def _frame(**kw):
    p = RunParams(**{"cameras": 12, "markers": 120, "frames": 1, **kw})
    rig = make_rig(p)
    world = make_world(rig, None)
    key = (p.cost, p.first_level)
    scratch: dict = {}
    frame, out = next(combo_frames(p, world, [key], None, scratch))
    return p, rig, frame, out[key][1], scratch["overlaps"]


@pytest.fixture(scope="module")
def noisy():
    return _frame(cameras=12, markers=150)


def test_the_epipolar_sweep_misses_no_pair_that_passes_the_gate(noisy):
    p, rig, frame, _, _ = noisy
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, p.pixel_noise)
    ci, cj = np.triu_indices(rig.n_cameras, 1)
    a, b = epipolar_candidates(rays, ci, cj, np.ones(rays.n_rays, bool))
    got = set(zip(a.tolist(), b.tolist(), strict=True))
    # Brute force: every ray of camera i against every ray of camera j.
    off = frame.images.offsets
    brute = set()
    for i, j in zip(ci, cj, strict=True):
        A, B = np.arange(off[i], off[i + 1]), np.arange(off[j], off[j + 1])
        aa, bb = np.repeat(A, B.size), np.tile(B, A.size)
        ok, *_ = pair_test(rays, aa, bb)
        brute |= set(zip(aa[ok].tolist(), bb[ok].tolist(), strict=True))
    assert brute and brute <= got
    assert len(got) < 0.05 * sum((off[i + 1] - off[i]) * (off[j + 1] - off[j])
                                 for i, j in zip(ci, cj, strict=True))


def test_zero_noise_tree_rebuilds_every_marker_with_two_clean_blobs_exactly():
    p, rig, frame, tree, ov = _frame(cameras=20, markers=300, pixel_noise=0.0)
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, 0.0)
    rec = reconstruct_tree(rays, tree, 2)
    truth, blob_truth = frame.truth, frame.images.truth
    recon_able = frame.images.observed.sum(axis=0) >= 2
    sc = score_points(rec.points, truth, recon_able)
    assert sc["ghosts"] == 0 and sc["duplicates"] == 0
    orc, _ = oracle(rays, blob_truth, 2)
    assert score_points(orc, truth, recon_able)["true_positives"] == recon_able.sum()
    # A clean blob is exactly its marker's projection; a merged one (SPEC §5) is not, and a marker
    # whose second view is merged is beyond any exact matching (the oracle is off there too).
    real = np.flatnonzero(blob_truth >= 0)
    want = np.stack([project(world_to_camera(truth[blob_truth[r]][None], rig.R_wc[c], rig.T_wc[c]),
                             rig.K[c])[0] for r, c in zip(real, rays.camera[real], strict=True)])
    clean = np.zeros(rays.n_rays, bool)
    clean[real] = np.abs(rays.uv[real] - want).max(axis=1) < 1e-6
    n_clean = np.bincount(blob_truth[clean], minlength=truth.shape[0])
    exact = np.flatnonzero(n_clean >= 2)
    assert exact.size > 0.8 * recon_able.sum()
    gap = np.linalg.norm(rec.points[None, :, :] - truth[exact][:, None, :], axis=2).min(axis=1)
    assert gap.max() < 1e-4  # every such marker within 0.1 mm
    # Each point of clean blobs against a DLT of its blobs, written here from projection matrices.
    Ps = [_proj_matrix(rig.K[j], rig.R_wc[j], rig.T_wc[j]) for j in range(rig.n_cameras)]
    checked = 0
    for q in range(rec.points.shape[0]):
        rr = np.flatnonzero(rec.ray_point == q)
        if clean[rr].all():
            dlt = _dlt([Ps[c] for c in rays.camera[rr]], rays.uv[rr])
            assert np.abs(rec.points[q] - dlt).max() < 1e-6
            checked += 1
    assert checked > 0.8 * rec.points.shape[0]


def test_a_corrected_merged_blob_is_two_true_markers_and_its_point_is_exact():
    # Seed 5: a frame where a marker is seen through a blob merged with another's (rare).
    p, rig, frame, tree, _ = _frame(cameras=20, markers=300, pixel_noise=0.0, dropout=0.0,
                                    spurious=0.0, seed=5)
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, 0.0)
    rec = reconstruct_tree(rays, tree, 2)
    fixed = np.flatnonzero(rec.corrected)
    assert fixed.size > 0 and (rec.ray_point[fixed] >= 0).all()
    truth = frame.truth
    for ray in fixed:  # from the truth: the blob is the mean of its point's marker and another's
        c = rays.camera[ray]
        q = rec.ray_point[ray]
        m = int(np.argmin(np.linalg.norm(truth - rec.points[q], axis=1)))
        assert np.linalg.norm(truth[m] - rec.points[q]) < 1e-4
        uv = project(world_to_camera(truth, rig.R_wc[c], rig.T_wc[c]), rig.K[c])
        mean = 0.5 * (uv[m] + uv)
        gap = np.linalg.norm(mean - rays.uv[ray], axis=1)
        gap[m] = np.inf
        assert gap.min() < 1e-3  # px
        assert np.linalg.norm(uv[m] - rays.uv[ray]) > 0.1  # the blob is not m's own projection


def test_a_dense_frame_outgrows_the_first_track_capacity(monkeypatch):
    import coordinator.reconstruct as rc
    grew = []
    reserve = rc._Tracks._reserve

    def spy(self, k):
        before = self.alive.size
        reserve(self, k)
        grew.append(self.alive.size > before)

    monkeypatch.setattr(rc._Tracks, "_reserve", spy)
    p, rig, frame, tree, _ = _frame(cameras=20, markers=1000)
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, p.pixel_noise)
    rec = reconstruct_tree(rays, tree, 2)
    assert any(grew)  # more tracks were made than there are ray pairs
    counts = np.bincount(rec.ray_point[rec.ray_point >= 0], minlength=rec.points.shape[0])
    assert np.array_equal(counts, rec.n_rays) and (rec.n_rays >= 2).all()
    sc = score_points(rec.points, frame.truth, frame.images.observed.sum(axis=0) >= 2)
    assert sc["true_positives"] >= 0.95 * (frame.images.observed.sum(axis=0) >= 2).sum()


def test_every_ray_of_a_point_is_counted_and_belongs_to_it(noisy):
    p, rig, frame, tree, _ = noisy
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, p.pixel_noise)
    rec = reconstruct_tree(rays, tree, 2)
    counts = np.bincount(rec.ray_point[rec.ray_point >= 0], minlength=rec.points.shape[0])
    assert np.array_equal(counts, rec.n_rays) and (rec.n_rays >= 2).all()
    for q in range(rec.points.shape[0]):  # one ray per camera
        cams = rays.camera[rec.ray_point == q]
        assert np.unique(cams).size == cams.size
    assert len(rec.levels) == len(tree["levels"])
    assert rec.levels[-1].points.shape == rec.points.shape


def test_three_rays_need_a_third_camera(noisy):
    p, rig, frame, tree, _ = noisy
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, p.pixel_noise)
    rec = reconstruct_tree(rays, tree, 3)
    assert rec.levels[0].points.shape[0] == 0  # level 0 groups are pairs
    assert (rec.n_rays >= 3).all() and rec.points.shape[0] > 0
    sc = score_points(rec.points, frame.truth, frame.images.observed.sum(axis=0) >= 3)
    assert sc["true_positives"] >= 0.95 * (frame.images.observed.sum(axis=0) >= 3).sum()


def test_identity_mode_proposes_only_pairs_of_one_label(noisy):
    p, rig, frame, tree, ov = noisy
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, p.pixel_noise)
    labels = frame_labels(ov, frame.images.offsets)
    for j, t in enumerate(ov):  # the label of blob t.blob[k] of camera j is t.ids[k]
        assert np.array_equal(labels[frame.images.offsets[j] + t.blob], t.ids)
    rec = reconstruct_tree(rays, tree, 2, "identity", labels)
    for q in range(rec.points.shape[0]):
        assert np.unique(labels[rec.ray_point == q]).size == 1
    none = reconstruct_tree(rays, tree, 2, "identity", np.full(rays.n_rays, -1))
    assert none.points.shape[0] == 0 and sum(lv.ray_tests for lv in none.levels) == 0
    with pytest.raises(ValueError, match="labels"):
        reconstruct_tree(rays, tree, 2, "identity")
    with pytest.raises(ValueError, match="mode"):
        reconstruct_tree(rays, tree, 2, "psychic")


def test_at_the_defaults_the_tree_keeps_all_pairs_recall_at_a_fraction_of_its_tests():
    p, rig, frame, tree, ov = _frame(cameras=20, markers=300)
    out = reconstruct_frame(rig, frame.images, frame.truth, tree, p.rays, p.pixel_noise,
                            "geometry", ov)
    t, ap = out["tree"], out["all_pairs"]
    assert t["true_positives"] >= 0.99 * ap["true_positives"]
    assert t["ray_tests"] <= 0.15 * ap["ray_tests"]
    assert t["ray_ray_tests"] <= 0.15 * ap["ray_ray_tests"]
    assert t["ghosts"] <= min(ap["ghosts"], 2) and t["duplicates"] <= 1
    assert t["rms_mm"] <= out["oracle"]["rms_mm"] * 1.1


def test_all_pairs_tests_every_camera_pair(noisy):
    p, rig, frame, _, _ = noisy
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, p.pixel_noise)
    pts, n_rays, rr, rp = all_pairs(rays, 2)
    ci, cj = np.triu_indices(rig.n_cameras, 1)
    a, _ = epipolar_candidates(rays, ci, cj, np.ones(rays.n_rays, bool))
    assert rr == a.size and rp > 0 and (n_rays >= 2).all()
    recon_able = frame.images.observed.sum(axis=0) >= 2
    assert score_points(pts, frame.truth, recon_able)["true_positives"] >= 0.95 * recon_able.sum()


# --------------------------------------------------------------------------- scores

def test_scores_by_hand():
    truth = np.array([[1.0, 1, 1], [2, 2, 2], [3, 3, 3], [np.nan, np.nan, np.nan]])
    pts = np.array([[1.005, 1, 1],      # marker 0, 5 mm off
                    [1.0, 1.01, 1],     # marker 0 again, 10 mm: a duplicate
                    [2, 2, 2.003],      # marker 1, 3 mm
                    [4.0, 4, 4]])       # nothing near: a ghost
    sc = score_points(pts, truth, np.array([True, True, True, False]))
    assert {k: sc[k] for k in ("points", "true_positives", "ghosts", "duplicates", "missed")} == \
        {"points": 4, "true_positives": 2, "ghosts": 1, "duplicates": 1, "missed": 1}
    assert np.allclose(np.sort(sc["errors"]), [0.003, 0.005])
    assert sc["assigned"].tolist() == [0, DUPLICATE, 1, GHOST]  # the marker each point was given
    assert score_points(np.zeros((0, 3)), truth, np.ones(4, bool))["missed"] == 4


def test_point_residuals_by_hand():
    """Two rays along x and y through the origin's neighbourhood: a point 3 mm above both rays'
    plane misses each by 3 mm; a point on one ray and 4 mm from the other, RMS √(16 / 2) mm."""
    rig = Rig(np.full(3, 5.0), 0.2, np.stack([square_intrinsics(64, 64)] * 2),
              np.stack([np.eye(3)] * 2), np.zeros((2, 3)), np.full(2, 64), np.full(2, 64),
              np.full(2, 0.1), np.full(2, 9.0))
    rays = back_project(rig, np.zeros((2, 2)), np.arange(3), 0.0)
    rays = replace(rays, origin=np.array([[-1.0, 0, 0], [0, -1.0, 0]]),
                   direction=np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    pts = np.array([[0.0, 0, 0.003], [0.004, 0.0, 0.0]])
    assert np.allclose(point_residuals(rays, np.array([0, 0]), pts[:1]), [0.003])
    assert np.allclose(point_residuals(rays, np.array([1, 1]), pts), [0.0, np.sqrt(16e-6 / 2)])


def test_simulate_results_carry_the_reconstruction_means():
    p = RunParams(cameras=8, markers=60, frames=2)
    out = run_simulation(p, reconstruct="geometry")
    rec = out["reconstruction"]
    json.dumps(rec)
    for part in ("tree", "all_pairs", "oracle"):
        for k in ("points", "true_positives", "ghosts", "missed", "rms_mm", "p95_mm",
                  "ray_tests", "ms"):
            assert k in rec[part]
    assert len(rec["tree"]["by_level"]) == len(out["levels"])
    assert out["levels"] == run_simulation(p)["levels"]  # today's per-level rates unchanged
    again = run_simulation(p, reconstruct="geometry")["reconstruction"]
    for part in ("tree", "all_pairs", "oracle"):
        assert {k: v for k, v in again[part].items() if k not in ("ms", "by_level")} == \
            {k: v for k, v in rec[part].items() if k not in ("ms", "by_level")}
    assert "tree, after level 0" in format_reconstruction(rec, 2)


def test_simulate_frames_carry_their_own_reconstruction():
    """Each entry of ``frames`` has its frame's scores: the tree's count its points and their
    one-to-one assignment to true markers (the points a C3D writer is handed, frame by frame),
    all pairs and the oracle beside them."""
    p = RunParams(cameras=8, markers=60, frames=3)
    points = []
    out = run_simulation(p, reconstruct="geometry", on_points=points.append)
    assert len(out["frames"]) == len(points) == 3
    for entry, fp in zip(out["frames"], points, strict=True):
        rec = entry["reconstruction"]
        json.dumps(rec)
        assert set(rec) == {"tree", "all_pairs", "oracle"}
        got = fp["assigned"]
        assert rec["tree"]["points"] == got.size > 0
        assert rec["tree"]["true_positives"] == int((got >= 0).sum())
        assert len(rec["tree"]["by_level"]) == len(entry["levels"])
        assert rec["all_pairs"]["ray_tests"] > rec["tree"]["ray_tests"] > 0
        assert rec["oracle"]["true_positives"] >= rec["tree"]["true_positives"]


@pytest.mark.parametrize("mode", ["geometry", "identity"])
def test_an_experiment_cell_reconstructs_as_simulate_does(mode: str):
    """`camsel experiment --match`: each variant of a world scores its real reconstruction as
    `camsel simulate --match` scores that run (same world, cost, first level and rays): the
    tree's points, all pairs and the oracle, every score but the times."""
    from sim.experiment import WorldTask, run_world
    task = WorldTask(0, markers=40, cameras=6, repeat=0, seed=4, frames=2,
                     sigma=RunParams.sigma, match=mode)
    runs = {(r["rays"], r["cost"], r["first_level"]): r for r in run_world(task)}
    assert len(runs) == 12
    for rays, cost, first in ((2, "quantity", "greedy"), (3, "static", "max")):
        want = run_simulation(RunParams(cameras=6, markers=40, frames=2, seed=4, cost=cost,
                                        first_level=first, rays=rays),
                              reconstruct=mode)["reconstruction"]
        got = runs[(rays, cost, first)]["reconstruction"]
        assert got["mode"] == mode and got["frames"] == 2
        for part in ("tree", "all_pairs", "oracle"):
            keys = [k for k in ("points", "true_positives", "ghosts", "duplicates", "missed",
                                "rms_mm", "p95_mm", "ray_tests") if k in want[part]]
            assert {k: got[part][k] for k in keys} == {k: want[part][k] for k in keys}, part
        assert got["tree"]["true_positives"] > 0


def test_the_mean_of_frames_skips_frames_without_an_error():
    def f(tp, rms):
        row = {"points": tp, "true_positives": tp, "ghosts": 0, "duplicates": 0, "missed": 0,
               "rms_mm": rms, "p95_mm": rms, "ray_tests": 10, "ms": 1.0}
        return {"mode": "geometry", "tree": {**row, "by_level": [{"level": 0, **row}]},
                "all_pairs": dict(row), "oracle": dict(row)}
    acc = ReconstructionMean()
    acc.add(f(0, None))
    acc.add(f(4, 2.0))
    m = acc.mean()
    assert m["tree"]["true_positives"] == 2.0 and m["tree"]["rms_mm"] == 2.0
    assert m["tree"]["by_level"][0]["rms_mm"] == 2.0 and m["frames"] == 2


@pytest.mark.parametrize("kw", [dict(cameras=2, markers=10), dict(cameras=3, markers=1),
                                dict(cameras=5, markers=40, spurious=3.0, dropout=0.3)])
def test_small_and_degenerate_frames_do_not_crash(kw):
    p, rig, frame, tree, ov = _frame(**kw)
    out = reconstruct_frame(rig, frame.images, frame.truth, tree, p.rays, p.pixel_noise,
                            "geometry", ov)
    json.dumps(out)
    out = reconstruct_frame(rig, frame.images, frame.truth, tree, p.rays, p.pixel_noise,
                            "identity", ov)
    assert out["tree"]["points"] >= 0


# --------------------------------------------------------------------------- all pairs' cost

def test_all_pairs_estimate_counts_each_shared_marker_in_every_other_camera():
    """4 cameras; marker 0 seen by all (6 camera pairs), marker 1 by two (1 pair), marker 2 by
    one (none): 7 hypotheses, each checked in the 4 − 2 other cameras: 14 entries."""
    from sim.reconstruct import ALL_PAIRS_BASE_S, ALL_PAIRS_ENTRY_S, all_pairs_estimate_s

    observed = np.array([[1, 1, 0], [1, 1, 1], [1, 0, 0], [1, 0, 0]], dtype=bool)
    assert all_pairs_estimate_s(observed) == pytest.approx(ALL_PAIRS_BASE_S + 14 * ALL_PAIRS_ENTRY_S)
    assert all_pairs_estimate_s(np.zeros((2, 5), dtype=bool)) == ALL_PAIRS_BASE_S


def test_all_pairs_checks_its_hypotheses_in_chunks_with_the_same_result(noisy, monkeypatch):
    """Step 2 in chunks of a few hypotheses (bounded memory at any N) gives what it gives in one."""
    import sim.reconstruct as rec

    p, rig, frame, _, ov = noisy
    rays = back_project(rig, frame.images.centroids, frame.images.offsets, p.pixel_noise)
    labels = frame_labels(ov, frame.images.offsets)
    whole = [all_pairs(rays, r, mode, labels) for r in (2, 3) for mode in ("geometry", "identity")]
    monkeypatch.setattr(rec, "SUPPORT_ENTRIES", 7 * rig.n_cameras)  # 7 hypotheses a chunk
    chunked = [all_pairs(rays, r, mode, labels) for r in (2, 3) for mode in ("geometry", "identity")]
    for w, c in zip(whole, chunked, strict=True):
        assert np.array_equal(w[0], c[0]) and np.array_equal(w[1], c[1]) and w[2:] == c[2:]


def test_all_pairs_is_not_run_where_it_would_take_too_long(noisy):
    """A frame whose all-pairs estimate is over the bound has no all-pairs scores, says so with
    the estimate, and the tree and the oracle are scored as ever; the mean over a run and its
    table count the frames all pairs was not run on."""
    p, rig, frame, tree, ov = noisy
    ran = reconstruct_frame(rig, frame.images, frame.truth, tree, p.rays, p.pixel_noise)
    cut = reconstruct_frame(rig, frame.images, frame.truth, tree, p.rays, p.pixel_noise,
                            all_pairs_max_s=0.0)
    assert not ran["all_pairs"]["skipped"] and ran["all_pairs"]["true_positives"] > 0
    assert cut["all_pairs"]["skipped"] and cut["all_pairs"]["true_positives"] is None
    assert cut["all_pairs"]["estimated_s"] == ran["all_pairs"]["estimated_s"] > 0
    for part in ("tree", "oracle"):
        assert cut[part]["true_positives"] == ran[part]["true_positives"]
    acc = ReconstructionMean()
    acc.add(ran)
    acc.add(cut)
    m = acc.mean()
    assert m["frames"] == 2 and m["all_pairs"]["skipped_frames"] == 1
    assert m["all_pairs"]["true_positives"] == ran["all_pairs"]["true_positives"]  # its one frame
    assert "all pairs: run on 1 of 2 frame(s)" in format_reconstruction(m, p.rays)
    none = ReconstructionMean()
    none.add(cut)
    text = format_reconstruction(none.mean(), p.rays)
    assert "all pairs: not run" in text and "tree vs all pairs" not in text


def test_a_takes_baselines_run_all_pairs_within_their_time_in_all(monkeypatch):
    """After a take the sim runs all pairs on its baseline frames until their time in all
    (BASELINES_ALL_PAIRS_S) is spent: with none left, no frame's all pairs runs, and the tree's
    levels and the oracle are scored on every frame all the same."""
    from types import SimpleNamespace

    import sim.reconstruct as rec
    from sim.points import TakePoints

    p = RunParams(cameras=8, markers=60, frames=3)
    rig = make_rig(p)
    key = (p.cost, p.first_level)
    kept, trees = {}, {}
    for t, (frame, out) in enumerate(combo_frames(p, make_world(rig, None), [key], None, {})):
        kept[t], trees[t] = frame, out[key][1]
    sim = SimpleNamespace(params=p, rig=rig, points_mode="geometry")
    every, each = TakePoints._baselines(sim, kept, trees)
    assert every["frames"] == 3 and every["all_pairs"]["skipped_frames"] == 0
    assert [b["all_pairs"]["skipped"] for b in each] == [False] * 3
    monkeypatch.setattr(rec, "BASELINES_ALL_PAIRS_S", 0.0)
    none, each = TakePoints._baselines(sim, kept, trees)
    assert none["frames"] == 3 and none["all_pairs"]["skipped_frames"] == 3
    assert none["all_pairs"]["true_positives"] is None
    assert [b["frame"] for b in each] == [0, 1, 2]  # each frame says its all pairs was not run
    assert [(b["all_pairs"]["skipped"], b["all_pairs"]["true_positives"]) for b in each] == \
        [(True, None)] * 3
    def timeless(d):
        return {k: v for k, v in d.items() if k != "ms"}
    assert timeless(none["oracle"]) == timeless(every["oracle"])
    assert [lv["true_positives"] for lv in none["tree"]["by_level"]] == \
        [lv["true_positives"] for lv in every["tree"]["by_level"]]
