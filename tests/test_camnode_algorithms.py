"""Camera-side algorithms: space partition (SPEC §4), im_overlap (§6), cost rows (§7), `camsel costs`."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from camnode.cost import cost_matrix, cost_row, static_matrix, static_row
from camnode.im_overlap import OverlapTable, im_overlap, predicted_in_view
from camnode.partition import (
    cameras_per_voxel,
    neighbours,
    overlap_counts,
    overlap_graph,
    space_partition,
    voxel_set,
)
from camsel.geometry import (
    Rig,
    axis_sines,
    axis_sines_row,
    in_fov_angles,
    look_at,
    project,
    square_intrinsics,
    voxel_centroids,
    world_to_camera,
)

F = square_intrinsics(1024, 1024)[0, 0]  # 886.8 px


def make_rig(n: int, seed: int = 0, side: float = 5.0, voxel: float = 0.2) -> Rig:
    """Cameras on the ceiling and walls of a side³ volume, aimed near the centre."""
    rng = np.random.default_rng(seed)
    K, R, T = [], [], []
    for _ in range(n):
        wall = int(rng.integers(0, 5))
        t, h = rng.uniform(0.0, side), rng.uniform(0.5 * side, side)
        c = [np.array([t, 0.0, h]), np.array([t, side, h]), np.array([0.0, t, h]),
             np.array([side, t, h]), np.array([t, rng.uniform(0.0, side), side])][wall]
        K.append(square_intrinsics(1024, 1024))
        R.append(look_at(c, side / 2 + rng.uniform(-0.5, 0.5, 3)))
        T.append(c)
    return Rig(np.full(3, side), voxel, np.array(K), np.array(R), np.array(T),
               np.full(n, 1024, np.int64), np.full(n, 1024, np.int64), np.full(n, 1.0),
               np.full(n, 5.0))


def identity_rig() -> Rig:
    """One camera at the origin looking along world +z (camera frame = world frame)."""
    return Rig(np.full(3, 5.0), 0.2, square_intrinsics(1024, 1024)[None], np.eye(3)[None],
               np.zeros((1, 3)), np.array([1024]), np.array([1024]), np.array([1.0]),
               np.array([5.0]))


# ---------------------------------------------------------------- space partition (SPEC §4)

def test_space_partition_rows_equal_voxel_set_and_inverse_is_transpose():
    rig = make_rig(12, seed=1)
    part = space_partition(rig)
    assert part.shape == (12, 15625) and part.dtype == bool
    for j in range(12):
        assert np.array_equal(part[j], voxel_set(rig, j))
        assert part[j].any()
    inv = cameras_per_voxel(part)
    assert inv.shape == (15625, 12) and np.array_equal(inv, part.T)


def test_space_partition_chunked_equals_unchunked(monkeypatch):
    import camnode.partition as P
    rig = make_rig(5, seed=2, side=3.0, voxel=0.1)  # 27,000 voxels
    ref = np.stack([voxel_set(rig, j) for j in range(5)])
    for chunk in (1 << 10, 27000, 1 << 22):  # slabs of one camera, one camera, all cameras
        monkeypatch.setattr(P, "_CHUNK_POINTS", chunk)
        assert np.array_equal(space_partition(rig), ref)


def test_general_view_test_equals_angle_test_for_square_cameras():
    rig = make_rig(6, seed=3)
    cent = voxel_centroids(rig.volume, rig.voxel)
    for j in range(6):
        P = world_to_camera(cent, rig.R_wc[j], rig.T_wc[j])
        assert np.array_equal(voxel_set(rig, j), in_fov_angles(P, np.pi / 6, 1.0, 5.0))


def test_known_pose_sees_the_expected_voxels():
    # Camera at the centre of the floor looking straight up: the voxels in view are those with
    # |x − 2.5| ≤ tan30°·z and |y − 2.5| ≤ tan30°·z and 1 ≤ distance ≤ 5 (z = centroid height).
    c = np.array([2.5, 2.5, 0.0])
    rig = Rig(np.full(3, 5.0), 0.2, square_intrinsics(1024, 1024)[None],
              look_at(c, c + [0, 0, 1.0])[None], c[None], np.array([1024]), np.array([1024]),
              np.array([1.0]), np.array([5.0]))
    cent = voxel_centroids(rig.volume, rig.voxel)
    d = cent - c
    t = np.tan(np.pi / 6)
    dist = np.linalg.norm(d, axis=1)
    expect = ((np.abs(d[:, 0]) <= t * d[:, 2]) & (np.abs(d[:, 1]) <= t * d[:, 2])
              & (dist >= 1.0) & (dist <= 5.0))
    got = voxel_set(rig, 0)
    assert np.array_equal(got, expect)
    assert got.sum() > 1000


def test_overlap_counts_and_graph():
    rig = make_rig(10, seed=4)
    part = space_partition(rig)
    C = overlap_counts(part)
    assert C.dtype == np.int64 and np.array_equal(C, C.T)
    assert np.array_equal(np.diag(C), part.sum(axis=1))
    brute = np.array([[np.count_nonzero(part[a] & part[b]) for b in range(10)] for a in range(10)])
    assert np.array_equal(C, brute)
    G = overlap_graph(C)
    assert np.array_equal(G, G.T) and not G.diagonal().any()
    assert np.array_equal(G, (C > 0) & ~np.eye(10, dtype=bool))
    assert list(neighbours(G, 0)) == [k for k in range(10) if k != 0 and C[0, k] > 0]


def test_overlap_graph_cap_keeps_strongest_with_low_id_ties():
    C = np.array([[9, 5, 5, 1, 0],
                  [5, 9, 2, 2, 0],
                  [5, 2, 9, 0, 0],
                  [1, 2, 0, 9, 3],
                  [0, 0, 0, 3, 9]])
    G = overlap_graph(C, cap=1)
    # kept: 0→1 (5 tie with 2: lower id), 1→0, 2→0, 3→4, 4→3; union of kept edges:
    edges = {(a, b) for a in range(5) for b in range(5) if G[a, b] and a < b}
    assert edges == {(0, 1), (0, 2), (3, 4)}
    assert np.array_equal(G, G.T) and not G.diagonal().any()
    G2 = overlap_graph(C, cap=2)
    # 0 keeps 1,2; 1 keeps 0,2 (2 vs 3 tie → 2); 2 keeps 0,1; 3 keeps 4,1; 4 keeps 3 (0s dropped)
    edges2 = {(a, b) for a in range(5) for b in range(5) if G2[a, b] and a < b}
    assert edges2 == {(0, 1), (0, 2), (1, 2), (1, 3), (3, 4)}
    assert not overlap_graph(C, cap=0).any()
    assert np.array_equal(overlap_graph(C, cap=10), overlap_graph(C))


# ------------------------------------------------------------------ im_overlap (SPEC §6)

def reference_im_overlap(rig: Rig, j: int, pred_ids, pred_pos, sigma: float, blobs):
    """Literal SPEC §6: dense table, rows read one by one, columns removed."""
    order = np.argsort(pred_ids)
    ids = np.asarray(pred_ids, dtype=np.int64)[order]
    pos = np.asarray(pred_pos, float).reshape(-1, 3)[order]
    blobs = np.asarray(blobs, float).reshape(-1, 2)
    P = world_to_camera(pos, rig.R_wc[j], rig.T_wc[j])
    cen = project(P, rig.K[j])
    k, B = len(ids), len(blobs)
    W = [[math.inf] * k for _ in range(B)]
    for i in range(B):
        for m in range(k):
            z = P[m, 2]
            if not z > 0:
                continue
            r = rig.K[j, 0, 0] * (3.0 * sigma) / z
            du = blobs[i, 0] - cen[m, 0]
            dv = blobs[i, 1] - cen[m, 1]
            d = math.sqrt(du * du + dv * dv)
            if d <= r:
                W[i][m] = d / r
    present = [True] * k
    got = {}
    for i in range(B):
        cols = [m for m in range(k) if present[m] and W[i][m] != math.inf]  # ascending id
        if not cols:
            continue
        if len(cols) == 1:
            m, p = cols[0], 1.0
        else:
            s = 0.0
            for m in cols:
                s += W[i][m]
            q = [1.0 / len(cols) if s == 0.0 else W[i][m] / s for m in cols]
            t = min(range(len(cols)), key=lambda t: (q[t], cols[t]))
            m, p = cols[t], 1.0 - q[t]
        present[m] = False
        got[m] = (p, i)
    had = [any(W[i][m] != math.inf for i in range(B)) for m in range(k)]
    ms = sorted(got)
    return (ids[ms], np.array([got[m][0] for m in ms], dtype=float),
            np.array([got[m][1] for m in ms], dtype=np.int64),
            ids[[m for m in range(k) if not had[m]]],
            ids[[m for m in range(k) if had[m] and m not in got]])


def assert_same(table: OverlapTable, ref) -> None:
    ids, p, blob, cert, prob = ref
    assert table.ids.dtype == np.int64 and table.blob.dtype == np.int64
    assert np.array_equal(table.ids, ids)
    assert np.array_equal(table.p.view(np.int64), p.astype(float).view(np.int64))  # bit for bit
    assert np.array_equal(table.blob, blob)
    assert np.array_equal(table.certainly_occluded, cert)
    assert np.array_equal(table.probably_occluded, prob)


def test_hand_worked_two_markers_one_blob_between():
    rig = identity_rig()
    # Markers at depth 2 m: r = f·0.15/2 = 66.5 px. Centres at u = 512 and 512 + 40 px.
    dx = 40.0 * 2.0 / F
    pos = np.array([[0.0, 0.0, 2.0], [dx, 0.0, 2.0]])
    r = F * 0.15 / 2.0
    blobs = np.array([[522.0, 512.0],    # d = 10 and 30 → w = 10/r, 30/r → normalised .25, .75
                      [562.0, 512.0]])   # d = 50 and 10; column 0 is gone → only marker 1
    t = im_overlap(rig, 0, np.array([7, 9]), pos, 0.05, blobs)
    assert list(t.ids) == [7, 9]
    assert list(t.blob) == [0, 1]
    d1 = float(project(pos[1:], rig.K[0])[0, 0]) - 522.0
    assert t.p[0] == pytest.approx(1 - (10 / r) / (10 / r + d1 / r)) and t.p[0] == pytest.approx(0.75)
    assert t.p[1] == 1.0
    assert t.certainly_occluded.size == 0 and t.probably_occluded.size == 0


def test_hand_worked_occlusion_classes_and_zero_sum():
    rig = identity_rig()
    pos = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0], [1.0, 1.0, 4.0]])  # 0, 1 coincide
    blobs = np.array([[512.0, 512.0], [900.0, 100.0]])
    t = im_overlap(rig, 0, np.array([0, 1, 2]), pos, 0.05, blobs)
    # Blob 0 sits on both centres: Σw = 0 → 1/2 each, lowest id wins, p = 1 − 1/2.
    assert list(t.ids) == [0] and list(t.p) == [0.5] and list(t.blob) == [0]
    assert list(t.probably_occluded) == [1]   # its only blob was taken by marker 0
    assert list(t.certainly_occluded) == [2]  # nothing near (u, v) = (733.7, 733.7)


def test_hand_worked_one_blob_at_centre_of_three():
    rig = identity_rig()
    pos = np.zeros((3, 3)) + [0.0, 0.0, 3.0]
    t = im_overlap(rig, 0, np.array([5, 3, 4]), pos, 0.05, np.array([[512.0, 512.0]] * 3))
    # Three identical blobs on three coincident markers: 1/3, then 1/2, then the last one alone.
    assert list(t.ids) == [3, 4, 5]
    assert list(t.blob) == [0, 1, 2]
    assert list(t.p) == [1.0 - 1.0 / 3.0, 0.5, 1.0]


def test_empty_inputs():
    rig = identity_rig()
    pos = np.array([[0.0, 0.0, 2.0]])
    t = im_overlap(rig, 0, np.array([4]), pos, 0.05, np.empty((0, 2)))
    assert t.ids.size == 0 and list(t.certainly_occluded) == [4] and t.probably_occluded.size == 0
    t = im_overlap(rig, 0, np.empty(0, np.int64), np.empty((0, 3)), 0.05, np.array([[1.0, 2.0]]))
    assert t.ids.size == 0 and t.p.size == 0 and t.certainly_occluded.size == 0
    t = im_overlap(rig, 0, np.empty(0, np.int64), np.empty((0, 3)), 0.05, np.empty((0, 2)))
    assert t.ids.size == 0


def test_predicted_in_view_excludes_behind_and_out_of_range():
    rig = identity_rig()
    pred = np.array([[0.0, 0.0, 2.0],    # in view
                     [0.0, 0.0, -2.0],   # behind
                     [0.0, 0.0, 0.5],    # nearer than 1 m
                     [0.0, 0.0, 6.0],    # farther than 5 m
                     [3.0, 0.0, 2.0],    # outside the image
                     [0.5, -0.5, 3.0]])  # in view
    assert list(predicted_in_view(rig, 0, pred)) == [0, 5]


_coord = st.sampled_from([-0.3, -0.1, 0.0, 0.05, 0.1, 0.2])
_depth = st.sampled_from([1.5, 2.0, 3.0])


@st.composite
def scenes(draw):
    k = draw(st.integers(0, 10))
    pos = np.array([[draw(_coord), draw(_coord), draw(_depth)] for _ in range(k)]).reshape(-1, 3)
    ids = np.array(draw(st.permutations(list(range(0, 3 * k, 3)))), dtype=np.int64)
    rig = identity_rig()
    cen = project(pos, rig.K[0]) if k else np.empty((0, 2))
    rad = F * 0.15 / pos[:, 2] if k else np.empty(0)
    blobs = []
    for _ in range(draw(st.integers(0, 14))):
        kind = draw(st.integers(0, 4))
        if kind == 0 and k:  # exactly at a centre (w = 0; with coincident markers Σw = 0)
            blobs.append(cen[draw(st.integers(0, k - 1))])
        elif kind == 1 and k:  # on / just inside / just outside a circle, along an axis
            m = draw(st.integers(0, k - 1))
            f = draw(st.sampled_from([0.25, 0.5, 1.0, np.nextafter(1.0, 0), np.nextafter(1.0, 2)]))
            ax = draw(st.integers(0, 1))
            b = cen[m].copy()
            b[ax] += f * rad[m]
            blobs.append(b)
        elif kind == 2 and blobs:  # duplicate of an earlier blob
            blobs.append(blobs[draw(st.integers(0, len(blobs) - 1))].copy())
        else:  # a pixel on a coarse grid (ties between equidistant markers)
            blobs.append(np.array([draw(st.integers(8, 24)) * 32.0, draw(st.integers(8, 24)) * 32.0]))
    return rig, ids, pos, np.array(blobs).reshape(-1, 2)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_im_overlap_equals_literal_reference(scene):
    rig, ids, pos, blobs = scene
    assert_same(im_overlap(rig, 0, ids, pos, 0.05, blobs),
                reference_im_overlap(rig, 0, ids, pos, 0.05, blobs))


def test_im_overlap_with_markers_behind_the_camera():
    rig = identity_rig()
    pos = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]])  # the second projects onto the first
    blobs = np.array([[512.0, 512.0]])
    t = im_overlap(rig, 0, np.array([0, 1]), pos, 0.05, blobs)
    assert_same(t, reference_im_overlap(rig, 0, np.array([0, 1]), pos, 0.05, blobs))
    assert list(t.ids) == [0] and list(t.certainly_occluded) == [1]
    assert list(predicted_in_view(rig, 0, pos)) == [0]


def _realistic(rig: Rig, j: int, m: int, rng: np.random.Generator):
    pts = []
    while sum(len(p) for p in pts) < m:
        cand = rng.uniform(0.0, 5.0, (4 * m, 3))
        pts.append(cand[predicted_in_view(rig, j, cand)])
    pred = np.concatenate(pts)[:m]
    truth = pred + rng.normal(0.0, 0.05, pred.shape)
    vis = predicted_in_view(rig, j, truth)
    blobs = project(world_to_camera(truth[vis], rig.R_wc[j], rig.T_wc[j]), rig.K[j])
    blobs = blobs + rng.normal(0.0, 0.3, blobs.shape)
    return np.arange(m), pred, blobs[rng.permutation(len(blobs))], vis


@pytest.mark.parametrize("seed", [0, 1])
def test_im_overlap_realistic_scene_equals_reference(seed):
    rig = make_rig(3, seed=seed)
    rng = np.random.default_rng(seed)
    ids, pred, blobs, vis = _realistic(rig, 0, 120, rng)
    t = im_overlap(rig, 0, ids, pred, 0.05, blobs)
    assert_same(t, reference_im_overlap(rig, 0, ids, pred, 0.05, blobs))
    assert t.ids.size > 0.8 * vis.size and np.all((t.p >= 0) & (t.p <= 1))


# ------------------------------------------------------------------ cost rows (SPEC §7)

@st.composite
def tables_and_axes(draw):
    n = draw(st.integers(2, 7))
    m = draw(st.integers(1, 25))
    tables = []
    for _ in range(n):
        ids = sorted(draw(st.sets(st.integers(0, m - 1), max_size=m)))
        p = [draw(st.floats(0.0, 1.0, allow_subnormal=False)) for _ in ids]
        tables.append((np.array(ids, dtype=np.int64), np.array(p, dtype=np.float64)))
    seed = draw(st.integers(0, 2 ** 32 - 1))
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    adj = rng.random((n, n)) < 0.7
    adj = np.triu(adj, 1)
    return tables, axes, adj | adj.T


@settings(max_examples=200, deadline=None)
@given(tables_and_axes(), st.sampled_from(["quantity", "quality"]))
def test_cost_rows_are_exactly_symmetric_and_stack(data, cost):
    tables, axes, adj = data
    n = len(tables)
    C = cost_matrix(cost, tables, axes, adj)
    assert np.array_equal(C, C.T)  # c(j,k) from camera j == c(k,j) from camera k, bit for bit
    assert not C.diagonal().any() and not C[~adj].any()
    for j in range(n):
        nb = {int(k): tables[k] for k in neighbours(adj, j)}
        nb[j] = tables[j]  # an entry for the camera itself is ignored
        assert np.array_equal(cost_row(cost, j, tables[j], nb, axis_sines_row(axes, j)), C[j])
    # plain formula, per pair
    S = axis_sines(axes)
    for j in range(n):
        for k in range(n):
            if not adj[j, k]:
                continue
            common = sorted(set(tables[j][0].tolist()) & set(tables[k][0].tolist()))
            pj = dict(zip(tables[j][0].tolist(), tables[j][1].tolist(), strict=True))
            pk = dict(zip(tables[k][0].tolist(), tables[k][1].tolist(), strict=True))
            tot = 0.0
            for i in common:
                tot += pj[i] * pk[i]
            q = S[j, k] * tot
            want = q if cost == "quantity" else (q / len(common) if common else 0.0)
            assert C[j, k] == want


def test_cost_row_hand_worked():
    axes = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 0 ⟂ 1, 0 ∥ 2
    t0 = (np.array([1, 2, 5]), np.array([0.5, 1.0, 0.25]))
    t1 = (np.array([2, 5, 7]), np.array([0.5, 1.0, 1.0]))
    t2 = (np.array([1]), np.array([1.0]))
    s = axis_sines_row(axes, 0)
    row = cost_row("quantity", 0, t0, {1: t1, 2: t2}, s)
    assert row[0] == 0.0 and row[1] == pytest.approx(1.0 * 0.5 + 0.25 * 1.0) and row[2] == 0.0
    row = cost_row("quality", 0, t0, {1: t1}, s)
    assert row[1] == pytest.approx(0.75 / 2) and row[2] == 0.0  # 2 is not a neighbour here
    empty = (np.empty(0, np.int64), np.empty(0))
    assert not cost_row("quality", 0, t0, {1: empty}, s).any()
    with pytest.raises(ValueError):
        cost_row("static", 0, t0, {1: t1}, s)


def test_static_rows_equal_static_matrix():
    rig = make_rig(8, seed=5)
    part = space_partition(rig)
    axes = rig.optical_axes
    C = static_matrix(part, axes)
    assert np.array_equal(C, C.T) and not C.diagonal().any()
    S = axis_sines(axes)
    counts = overlap_counts(part)
    adj = overlap_graph(counts)
    for j in range(8):
        nb = {int(k): part[k] for k in neighbours(adj, j)}
        row = static_row(j, part[j], nb, axis_sines_row(axes, j))
        assert np.array_equal(row, C[j])
        for k in range(8):
            if k != j:
                assert C[j, k] == S[j, k] * np.count_nonzero(part[j] & part[k])
    capped = overlap_graph(counts, cap=2)
    Cc = static_matrix(part, axes, capped)
    assert np.array_equal(Cc, np.where(capped, C, 0.0))


# ------------------------------------------------------------------ camsel costs

def _run_costs(argv):
    from camsel_cli.commands import costs
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    costs.add_arguments(p)
    return costs.run(p.parse_args(argv))


def test_costs_command_writes_static_matrix(tmp_path, capsys):
    from camsel.rigio import save_rig
    rig = make_rig(6, seed=6)
    save_rig(rig, tmp_path / "rig.json")
    out = tmp_path / "C.json"
    assert _run_costs(["--rig", str(tmp_path / "rig.json"), "--out", str(out)]) == 0
    C = np.array(json.loads(out.read_text()))
    assert np.array_equal(C, static_matrix(space_partition(rig), rig.optical_axes))
    capsys.readouterr()
    assert _run_costs(["--rig", str(tmp_path / "rig.json"), "--cap", "1"]) == 0
    C1 = np.array(json.loads(capsys.readouterr().out))
    assert C1.shape == (6, 6) and np.array_equal(C1, C1.T) and np.count_nonzero(C1) <= np.count_nonzero(C)


def test_costs_command_rejects_bad_input(tmp_path):
    from camsel.errors import InputError
    with pytest.raises(SystemExit):
        _run_costs(["--rig", "x.json", "--cost", "quantity"])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError):
        _run_costs(["--rig", str(bad)])


_w = st.sampled_from([0.0, 0.25, 0.5, float(np.nextafter(0.5, 1)), float(np.nextafter(0.5, 0)),
                      1.0, float(np.nextafter(1.0, 0)), 1e-310, 0.3333333333333333])


@settings(max_examples=400, deadline=None)
@given(st.integers(1, 6), st.lists(st.tuples(st.integers(0, 6), st.integers(0, 5), _w), max_size=30))
def test_resolution_equals_literal_reading_on_near_ties(k, entries):
    """The sequential resolution on crafted candidate lists (ulp-close w, zeros, subnormals)."""
    from camnode.im_overlap import _resolve
    entries = {(b, m % k): w for b, m, w in entries}  # one entry per (blob, marker)
    keys = sorted(entries)
    bi = np.array([b for b, _ in keys], dtype=np.int64)
    mi = np.array([m for _, m in keys], dtype=np.int64)
    w = np.array([entries[x] for x in keys], dtype=np.float64)
    present, want = [True] * k, {}
    for b in range(7):
        cols = [m for m in range(k) if present[m] and (b, m) in entries]
        if not cols:
            continue
        s = 0.0
        for m in cols:
            s += entries[(b, m)]
        q = [1.0 / len(cols) if s == 0.0 else entries[(b, m)] / s for m in cols]
        t = min(range(len(cols)), key=lambda t: (q[t], cols[t]))
        present[cols[t]] = False
        want[cols[t]] = (b, 1.0 if len(cols) == 1 else 1.0 - q[t])
    rm, rb, rp = _resolve(bi, mi, w, k, 7)
    got = {int(m): (int(b), float(p)) for m, b, p in zip(rm, rb, rp, strict=True)}
    assert got == want


# ------------------------------------------- fast paths (small-size im_overlap, cost_row)

def _both_candidate_paths(rig: Rig, ids, pos, sigma, blobs):
    """(sweep, grid) candidate entries of one scene, on the circle/blob arrays im_overlap uses."""
    from camnode.im_overlap import _candidates, _sweep_candidates, camera_model
    cam = camera_model(rig, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        P = cam.to_camera(np.asarray(pos, float).reshape(-1, 3)[np.argsort(ids)])
        uv = cam.project(P)
        r = cam.f * (3.0 * sigma) / P[2]
    ok = (P[2] > 0) & np.isfinite(uv).all(axis=0) & np.isfinite(r)
    blobs = np.asarray(blobs, float).reshape(-1, 2)
    fb = blobs[np.isfinite(blobs).all(axis=1)]
    cu, cv, r = uv[0][ok], uv[1][ok], r[ok]
    if r.size == 0 or fb.shape[0] == 0:
        return None
    return (_sweep_candidates(cu, cv, r, fb[:, 0].copy(), fb[:, 1].copy()),
            _candidates(np.stack([cu, cv], axis=1), r, fb))


def _assert_entries_equal(a, b) -> None:
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype and np.array_equal(x.view(np.int64), y.view(np.int64))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_sweep_and_grid_candidates_agree_bit_for_bit(scene):
    rig, ids, pos, blobs = scene
    got = _both_candidate_paths(rig, ids, pos, 0.05, blobs)
    if got is not None:
        _assert_entries_equal(*got)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_im_overlap_grid_path_equals_literal_reference(scene):
    import camnode.im_overlap as I
    rig, ids, pos, blobs = scene
    old = I._SWEEP_CELLS
    I._SWEEP_CELLS = -1  # force the grid path
    try:
        t = im_overlap(rig, 0, ids, pos, 0.05, blobs)
    finally:
        I._SWEEP_CELLS = old
    assert_same(t, reference_im_overlap(rig, 0, ids, pos, 0.05, blobs))


def _old_predicted_in_view(rig: Rig, j: int, pred) -> np.ndarray:
    """The definition: camsel.geometry.in_view on world_to_camera."""
    from camsel.geometry import in_view
    P = world_to_camera(np.asarray(pred, float).reshape(-1, 3), rig.R_wc[j], rig.T_wc[j])
    return np.flatnonzero(in_view(P, rig.K[j], int(rig.width[j]), int(rig.height[j]),
                                  float(rig.near[j]), float(rig.far[j])))


def test_predicted_in_view_equals_geometry_view_test():
    rig = make_rig(6, seed=7)
    rng = np.random.default_rng(7)
    pts = rng.uniform(-1.0, 6.0, (4000, 3))
    pts[:10] = rig.T_wc[0]  # z = 0 at the camera centre
    pts[10] = np.nan
    for j in range(6):
        # points on the image border and the near/far spheres of camera j
        K, R, T = rig.K[j], rig.R_wc[j], rig.T_wc[j]
        edge = np.array([[0.0, 300.0], [1024.0, 300.0], [300.0, 0.0], [300.0, 1024.0],
                         [np.nextafter(1024.0, 0), 5.0]])
        rays = np.c_[(edge - K[:2, 2]) / K[0, 0], np.ones(len(edge))]
        border = T + (rays * 2.0) @ R.T
        sphere = T + np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 5.0]]) @ R.T
        P = np.concatenate([pts, border, sphere])
        got = predicted_in_view(rig, j, P)
        assert got.dtype == np.int64 and np.array_equal(got, _old_predicted_in_view(rig, j, P))


def test_camera_model_argument_and_cache_per_rig_object():
    from camnode.im_overlap import CameraModel, camera_model
    rig_a, rig_b = make_rig(3, seed=8), make_rig(3, seed=9)
    rng = np.random.default_rng(8)
    ids, pred, blobs, _ = _realistic(rig_a, 0, 60, rng)
    ref = reference_im_overlap(rig_a, 0, ids, pred, 0.05, blobs)
    assert_same(im_overlap(rig_a, 0, ids, pred, 0.05, blobs), ref)
    assert_same(im_overlap(rig_a, 0, ids, pred, 0.05, blobs, camera=CameraModel.of(rig_a, 0)), ref)
    assert camera_model(rig_a, 0) is camera_model(rig_a, 0)
    assert camera_model(rig_a, 0) is not camera_model(rig_b, 0)
    for j in range(3):
        pts = rng.uniform(0.0, 5.0, (500, 3))
        for r in (rig_a, rig_b):
            assert np.array_equal(predicted_in_view(r, j, pts), _old_predicted_in_view(r, j, pts))
            assert np.array_equal(predicted_in_view(r, j, pts, camera=CameraModel.of(r, j)),
                                  _old_predicted_in_view(r, j, pts))
    # A new rig object (possibly at a recycled id) never sees a dead rig's constants.
    del rig_a
    for seed in range(10, 14):
        r = make_rig(3, seed=seed)
        pts = rng.uniform(0.0, 5.0, (500, 3))
        assert np.array_equal(predicted_in_view(r, 1, pts), _old_predicted_in_view(r, 1, pts))


@pytest.mark.parametrize("cameras, frames, every", [(20, 3, 1), (100, 2, 9)])
def test_fast_paths_on_simulated_frames(cameras, frames, every):
    """Realistic frames (sim.simulate): both candidate paths, the literal reading, cost rows."""
    from itertools import islice

    from sim.simulate import RunParams, frame_source, make_world
    from sim.simulate import make_rig as sim_rig
    p = RunParams(cameras=cameras, markers=300, seed=cameras)
    rig = sim_rig(p)
    world = make_world(rig, None)
    for fr in islice(frame_source(p, rig), frames):
        tables = []
        for j in range(cameras):
            ids = predicted_in_view(rig, j, fr.predictions)
            assert np.array_equal(ids, _old_predicted_in_view(rig, j, fr.predictions))
            blobs = fr.images.blobs(j)
            t = im_overlap(rig, j, ids, fr.predictions[ids], p.sigma, blobs)
            tables.append((t.ids, t.p))
            if j % every == 0:
                got = _both_candidate_paths(rig.subset([j]), ids, fr.predictions[ids], p.sigma, blobs)
                if got is not None:
                    _assert_entries_equal(*got)
                assert_same(t, reference_im_overlap(rig, j, ids, fr.predictions[ids], p.sigma, blobs))
        S = axis_sines(rig.optical_axes)
        for cost in ("quantity", "quality"):
            C = cost_matrix(cost, tables, rig.optical_axes, world.adjacency)
            assert np.array_equal(C, C.T)
            for j in range(0, cameras, every):
                for k in np.flatnonzero(world.adjacency[j]).tolist():
                    common = np.intersect1d(tables[j][0], tables[k][0])
                    pj = tables[j][1][np.searchsorted(tables[j][0], common)]
                    pk = tables[k][1][np.searchsorted(tables[k][0], common)]
                    tot = 0.0
                    for a, b in zip(pj.tolist(), pk.tolist(), strict=True):
                        tot += a * b
                    q = S[j, k] * tot
                    assert C[j, k] == (q if cost == "quantity" else (q / common.size if common.size else 0.0))
