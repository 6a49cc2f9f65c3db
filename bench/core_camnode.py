"""Camera-side benchmarks (SPEC §4, §6, §7): space partition, im_overlap, one cost row.

Rigs are hand-built here (ceiling and wall cameras aimed near the centre) so the bench depends only
on the kernel; the scenes are realistic: markers uniform in the volume, blobs = projections of the
noisy truth + pixel noise, shuffled.
"""

from __future__ import annotations

import numpy as np

from camnode.cost import cost_row
from camnode.im_overlap import im_overlap, predicted_in_view
from camsel.geometry import Rig, axis_sines_row, look_at, project, square_intrinsics, world_to_camera


def make_rig(n: int, seed: int = 0, side: float = 5.0) -> Rig:
    """n cameras on the ceiling and the four walls of a side³ m volume, aimed near the centre."""
    rng = np.random.default_rng(seed)
    K, R, T = [], [], []
    for _ in range(n):
        wall = int(rng.integers(0, 5))
        t, h = rng.uniform(0.0, side), rng.uniform(0.5 * side, side)
        centre = [np.array([t, 0.0, h]), np.array([t, side, h]), np.array([0.0, t, h]),
                  np.array([side, t, h]), np.array([t, rng.uniform(0.0, side), side])][wall]
        target = side / 2 + rng.uniform(-0.5, 0.5, 3)
        K.append(square_intrinsics(1024, 1024))
        R.append(look_at(centre, target))
        T.append(centre)
    return Rig(np.full(3, side), 0.2, np.array(K), np.array(R), np.array(T),
               np.full(n, 1024, np.int64), np.full(n, 1024, np.int64), np.full(n, 1.0),
               np.full(n, 5.0))


def camera_scene(rig: Rig, j: int, m: int, rng: np.random.Generator, sigma: float = 0.05,
                 pixel_noise: float = 0.3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pred_ids (m,), pred_pos (m, 3), blobs (≤ m, 2)): m predictions in view of camera j,
    blobs of the truths (prediction + N(0, σ²)) still in view, with pixel noise, shuffled."""
    side = rig.volume
    pts = []
    while sum(len(p) for p in pts) < m:
        cand = rng.uniform(0.0, 1.0, (4 * m, 3)) * side
        pts.append(cand[predicted_in_view(rig, j, cand)])
    pred = np.concatenate(pts)[:m]
    truth = pred + rng.normal(0.0, sigma, pred.shape)
    Pc = world_to_camera(truth, rig.R_wc[j], rig.T_wc[j])
    vis = predicted_in_view(rig, j, truth)
    blobs = project(Pc[vis], rig.K[j]) + rng.normal(0.0, pixel_noise, (vis.size, 2))
    return np.arange(m, dtype=np.int64), pred, blobs[rng.permutation(vis.size)]


def _partition_case():
    from camnode.partition import space_partition
    rig = make_rig(100)
    return lambda: space_partition(rig)


def _im_overlap_case():
    rig = make_rig(4, seed=1)
    ids, pos, blobs = camera_scene(rig, 0, 500, np.random.default_rng(2))
    return lambda: im_overlap(rig, 0, ids, pos, 0.05, blobs)


def _cost_row_case():
    rng = np.random.default_rng(3)
    n, m = 101, 500
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    tables = []
    for _ in range(n):
        ids = np.flatnonzero(rng.random(m) < 0.5).astype(np.int64)
        tables.append((ids, rng.random(ids.size)))
    nb = {k: tables[k] for k in range(1, n)}
    sines = axis_sines_row(axes, 0)
    return lambda: cost_row("quantity", 0, tables[0], nb, sines)


def _im_overlap_small_case():
    # The typical camera of N = 20, M = 300: ~100 predictions in view, ~100 blobs.
    rig = make_rig(4, seed=1)
    ids, pos, blobs = camera_scene(rig, 0, 100, np.random.default_rng(4))
    return lambda: im_overlap(rig, 0, ids, pos, 0.05, blobs)


def _predicted_in_view_case():
    rig = make_rig(4, seed=1)
    pred = np.random.default_rng(5).uniform(0.0, 1.0, (300, 3)) * rig.volume
    return lambda: predicted_in_view(rig, 0, pred)


def _cost_row_small_case():
    # 19 neighbours with tables of ~90 of M = 300 markers (the typical camera of N = 20).
    rng = np.random.default_rng(6)
    n, m = 20, 300
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    tables = []
    for _ in range(n):
        ids = np.flatnonzero(rng.random(m) < 0.3).astype(np.int64)
        tables.append((ids, rng.random(ids.size)))
    nb = {k: tables[k] for k in range(1, n)}
    sines = axis_sines_row(axes, 0)
    return lambda: cost_row("quantity", 0, tables[0], nb, sines)


CASES = [
    ("space partition N=100, 15,625 voxels", _partition_case(), 50.0),
    ("im_overlap 500 markers × 500 blobs", _im_overlap_case(), 1.0),
    ("im_overlap 100 markers × 100 blobs", _im_overlap_small_case(), 0.15),
    ("predicted_in_view M=300", _predicted_in_view_case(), 0.03),
    ("cost row quantity N=100", _cost_row_case(), 1.0),
    ("cost row quantity 19 neighbours", _cost_row_small_case(), 0.04),
]
