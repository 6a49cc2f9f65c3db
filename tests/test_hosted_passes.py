"""One camnode process's per-frame passes over all its hosted cameras, against the per-camera path.

:func:`camnode.im_overlap.hosted_overlaps` must equal ``predicted_in_view`` + ``im_overlap`` called
camera by camera, and :func:`camnode.cost.cost_rows` must equal ``cost_row`` row by row, bit for bit
(values and dtypes), on simulated frames and on edge cases: no blobs, no markers, a camera that
sees nothing, absent (NaN) markers, non-finite and far-off blobs, big tables (the grid path)
mixed with small ones, near-ties, missing neighbour tables, empty own tables.
"""

from __future__ import annotations

from itertools import islice

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import camnode.im_overlap as overlap_module
from camnode.cost import cost_row, cost_rows
from camnode.im_overlap import OverlapTable, hosted_overlaps, im_overlap, predicted_in_view
from camnode.partition import neighbours
from camsel.geometry import Rig, axis_sines_row, project, world_to_camera
from sim.simulate import RunParams, frame_source, make_rig, make_world

FIELDS = ("ids", "p", "blob", "certainly_occluded", "probably_occluded")


def per_camera(rig: Rig, cams: list[int], pred: np.ndarray, sigma: float, xy: np.ndarray,
               offsets: np.ndarray, assign: str = "greedy") -> list[OverlapTable]:
    """The reference: what each camera computed alone before the pass."""
    out = []
    for i, j in enumerate(cams):
        ids = predicted_in_view(rig, j, pred)
        out.append(im_overlap(rig, j, ids, np.asarray(pred, float)[ids], sigma,
                              xy[offsets[i]:offsets[i + 1]], assign=assign))
    return out


def assert_same_tables(got: list[OverlapTable], want: list[OverlapTable]) -> None:
    assert len(got) == len(want)
    for j, (a, b) in enumerate(zip(got, want, strict=True)):
        for f in FIELDS:
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == y.dtype, (j, f, x.dtype, y.dtype)
            assert np.array_equal(x.view(np.uint8), y.view(np.uint8)), (j, f, x, y)


def check(rig: Rig, cams: list[int], pred: np.ndarray, sigma: float, xy: np.ndarray,
          offsets: np.ndarray, assign: str = "greedy") -> list[OverlapTable]:
    got = hosted_overlaps(rig, cams, pred, sigma, xy, offsets, assign=assign)
    assert_same_tables(got, per_camera(rig, cams, pred, sigma, xy, offsets, assign))
    return got


def frame_of(params: RunParams, frames: int, motion_nan: float = 0.0, seed: int = 0):
    rig = make_rig(params)
    out = []
    rng = np.random.default_rng(seed)
    for fr in islice(frame_source(params, rig), frames):
        pred = fr.predictions.copy()
        if motion_nan:  # absent markers, as a take's NaN rows (no prediction, no blob)
            pred[rng.random(pred.shape[0]) < motion_nan] = np.nan
        out.append((pred, fr.images))
    return rig, out


def cams_blobs(images, cams: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The centroids and offsets of an input message for the (ascending) cameras ``cams``."""
    parts = [images.blobs(j) for j in cams]
    offsets = np.concatenate([[0], np.cumsum([len(b) for b in parts])]).astype(np.int64)
    return np.concatenate(parts).reshape(-1, 2), offsets


@pytest.mark.parametrize("assign", ["greedy", "global"])
@pytest.mark.parametrize("world", [
    dict(),
    dict(dropout=0.2, spurious=5.0, occluders=3),
    dict(markers=60, pixel_noise=3.0),
])
def test_hosted_overlaps_equal_per_camera_on_simulated_frames(world, assign):
    params = RunParams(cameras=20, markers=world.pop("markers", 300), seed=7, **world)
    rig, frames = frame_of(params, 3, motion_nan=0.1 if world else 0.0)
    rng = np.random.default_rng(1)
    for pred, images in frames:
        for cams in (list(range(20)), list(range(10)), list(range(10, 20)), [4],
                     sorted(rng.choice(20, 7, replace=False).tolist())):
            xy, off = cams_blobs(images, cams)
            check(rig, cams, pred, params.sigma, xy, off, assign)


def test_hosted_overlaps_edge_cases():
    params = RunParams(cameras=6, markers=80, seed=3)
    rig, [(pred, images)] = frame_of(params, 1)
    cams = list(range(6))
    xy, off = cams_blobs(images, cams)
    # No blobs at all; no markers; no cameras.
    got = check(rig, cams, pred, 0.05, np.zeros((0, 2)), np.zeros(7, np.int64))
    assert all(t.ids.size == 0 for t in got) and sum(t.certainly_occluded.size for t in got) > 0
    got = check(rig, cams, np.zeros((0, 3)), 0.05, xy, off)
    assert all(t.ids.size == 0 and t.certainly_occluded.size == 0 for t in got)
    assert hosted_overlaps(rig, [], pred, 0.05, np.zeros((0, 2)), [0]) == []
    # Every marker absent (NaN): nothing predicted anywhere.
    check(rig, cams, np.full_like(pred, np.nan), 0.05, xy, off)
    # One camera sees nothing (markers moved behind all cameras but camera 2's field),
    # some cameras get no blobs, others blobs that are NaN or far outside their image (which
    # lands in the next camera's sweep range and must not match there).
    far = pred.copy()
    far[:, 2] = -50.0
    check(rig, cams, far, 0.05, xy, off)
    bad = xy.copy()
    bad[::7] = np.nan
    bad[1::11, 0] += 1024.0 * 3
    bad[2::13, 0] = -1e6
    bad[3::17, 1] = np.inf
    check(rig, cams, pred, 0.05, bad, off)
    gaps = off.copy()
    gaps[2] = gaps[1]  # camera 1 receives no blobs
    check(rig, cams, pred, 0.05, xy, gaps)
    # Camera 0's blobs exactly on its circle centres, twice (ties, zero sums).
    ids = predicted_in_view(rig, 0, pred)
    centres = project(world_to_camera(pred[ids], rig.R_wc[0], rig.T_wc[0]), rig.K[0])
    n0 = 2 * len(centres)
    dup = np.concatenate([centres, centres[::-1], xy[off[1]:]])
    check(rig, cams, pred, 0.05, dup, np.concatenate([[0, n0], off[2:] - off[1] + n0]))
    # Tiny and large sigma (radii from sub-pixel to most of the image).
    check(rig, cams, pred, 1e-4, xy, off)
    check(rig, cams, pred, 0.8, xy, off)


def test_hosted_overlaps_mixes_grid_and_sweep_cameras(monkeypatch):
    """A camera whose table exceeds the sweep limit takes the grid, alone, among sweep cameras."""
    params = RunParams(cameras=8, markers=300, seed=5, spurious=20.0)
    rig, frames = frame_of(params, 2)
    for limit in (0, 5_000, 9_000):
        monkeypatch.setattr(overlap_module, "_SWEEP_CELLS", limit)
        for pred, images in frames:
            xy, off = cams_blobs(images, list(range(8)))
            check(rig, list(range(8)), pred, params.sigma, xy, off)
            check(rig, list(range(8)), pred, params.sigma, xy, off, "global")


def test_hosted_overlaps_rejects_bad_offsets():
    params = RunParams(cameras=3, markers=30, seed=1)
    rig, [(pred, images)] = frame_of(params, 1)
    xy, off = cams_blobs(images, [0, 1, 2])
    for bad in (off[:-1], off[::-1], np.r_[off[:-1], off[-1] + 1]):
        with pytest.raises(ValueError, match="offsets"):
            hosted_overlaps(rig, [0, 1, 2], pred, 0.05, xy, bad)
    with pytest.raises(ValueError, match="sigma"):
        hosted_overlaps(rig, [0, 1, 2], pred, 0.0, xy, off)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2 ** 32 - 1), st.integers(1, 6), st.integers(0, 40), st.integers(0, 40),
       st.sampled_from(["greedy", "global"]))
def test_hosted_overlaps_random_clusters(seed, n_cams, m, extra, assign):
    """Markers clustered so that circles overlap heavily, blobs near centres, spurious blobs."""
    rng = np.random.default_rng(seed)
    rig = make_rig(RunParams(cameras=6, markers=10, seed=seed % 1000))
    cams = sorted(rng.choice(6, n_cams, replace=False).tolist())
    centre = rig.volume / 2
    pred = centre + rng.normal(0.0, 0.15, (m, 3))
    pred[rng.random(m) < 0.1] = np.nan
    parts = []
    for j in cams:
        ids = predicted_in_view(rig, j, pred)
        uv = project(world_to_camera(pred[ids], rig.R_wc[j], rig.T_wc[j]), rig.K[j])
        keep = uv[rng.random(len(uv)) < 0.8]
        keep = keep + rng.normal(0.0, 6.0, keep.shape)
        spur = rng.uniform(0.0, 1024.0, (int(rng.integers(0, extra + 1)), 2))
        b = np.concatenate([keep, spur, keep[: len(keep) // 4]])  # some duplicates
        parts.append(b[rng.permutation(len(b))])
    off = np.concatenate([[0], np.cumsum([len(b) for b in parts])]).astype(np.int64)
    check(rig, cams, pred, 0.05, np.concatenate(parts).reshape(-1, 2), off, assign)


# ------------------------------------------------------------------ cost rows (SPEC §7)

def reference_rows(cost: str, cams: list[int], tables: dict, adj: np.ndarray, axes: np.ndarray
                   ) -> np.ndarray:
    """What each camera computed alone: ``cost_row`` with the neighbour tables that are in."""
    return np.stack([cost_row(cost, j, tables[j],
                              {int(k): tables[int(k)] for k in neighbours(adj, j) if int(k) in tables},
                              axis_sines_row(axes, j)) for j in cams])


def _rows(cost, cams, tables, adj, axes):
    sines = np.stack([axis_sines_row(axes, j) for j in cams])
    return cost_rows(cost, cams, tables, adj[cams], sines)


@pytest.mark.parametrize("cost", ["quantity", "quality"])
def test_cost_rows_equal_cost_row_on_simulated_frames(cost):
    params = RunParams(cameras=20, markers=300, seed=11, dropout=0.1)
    rig = make_rig(params)
    world = make_world(rig, 6)  # a capped graph: not every pair are neighbours
    rng = np.random.default_rng(2)
    for fr in islice(frame_source(params, rig), 3):
        res = hosted_overlaps(rig, list(range(20)), fr.predictions, params.sigma,
                              fr.images.centroids, fr.images.offsets)
        full = {j: (t.ids, t.p) for j, t in enumerate(res)}
        for cams in (list(range(20)), list(range(10)), [3], [0, 19]):
            tables = dict(full)
            for k in rng.choice(20, 4, replace=False).tolist():  # tables that did not come
                if k not in cams:
                    tables.pop(k)
            want = reference_rows(cost, cams, tables, world.adjacency, rig.optical_axes)
            got = _rows(cost, cams, tables, world.adjacency, rig.optical_axes)
            assert np.array_equal(got.view(np.int64), want.view(np.int64))


@st.composite
def table_sets(draw):
    n = draw(st.integers(1, 8))
    m = draw(st.integers(1, 30))
    tables = {}
    for j in range(n):
        ids = sorted(draw(st.sets(st.integers(0, m - 1), max_size=m)))
        p = [draw(st.floats(0.0, 1.0, allow_subnormal=True)) for _ in ids]
        tables[j] = (np.array(ids, dtype=np.int64), np.array(p, dtype=np.float64))
    cams = sorted(draw(st.sets(st.integers(0, n - 1), min_size=1)))
    missing = draw(st.sets(st.integers(0, n - 1)))
    for k in missing - set(cams):
        del tables[k]
    seed = draw(st.integers(0, 2 ** 32 - 1))
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    adj = np.triu(rng.random((n, n)) < 0.7, 1)
    return cams, tables, adj | adj.T, axes


@settings(max_examples=300, deadline=None)
@given(table_sets(), st.sampled_from(["quantity", "quality"]))
def test_cost_rows_equal_cost_row_on_random_tables(data, cost):
    cams, tables, adj, axes = data
    want = reference_rows(cost, cams, tables, adj, axes)
    got = _rows(cost, cams, tables, adj, axes)
    assert np.array_equal(got.view(np.int64), want.view(np.int64))


def test_cost_rows_chunked_equals_one_chunk(monkeypatch):
    import camnode.cost as cost_module
    rng = np.random.default_rng(4)
    n = 12
    tables = {j: (np.flatnonzero(rng.random(50) < 0.5).astype(np.int64), None) for j in range(n)}
    tables = {j: (ids, rng.random(ids.size)) for j, (ids, _) in tables.items()}
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    adj = ~np.eye(n, dtype=bool)
    want = _rows("quality", list(range(n)), tables, adj, axes)
    monkeypatch.setattr(cost_module, "_PAIR_CHUNK", 100)
    assert np.array_equal(_rows("quality", list(range(n)), tables, adj, axes), want)
    assert np.array_equal(want, reference_rows("quality", list(range(n)), tables, adj, axes))
