"""im_overlap's global assignment (`--assign global`) against the report's row-greedy reading,
and the identification scores (precision / recall of blob → marker against the simulator's truth).
"""

from __future__ import annotations

import json
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import camnode.im_overlap as im_overlap_module
from camnode.im_overlap import OverlapTable, im_overlap
from camsel.geometry import Rig, project, square_intrinsics
from camsel.rigio import load_rig
from sim.evaluate import IdentificationMean, identification, identification_counts
from sim.render import Images
from sim.simulate import (
    RunParams,
    frame_overlaps,
    frame_source,
    make_rig,
    run_simulation,
    simulate_frames,
)

SIGMA = 0.05


def identity_rig() -> Rig:
    """One camera at the origin looking along world +z (camera frame = world frame)."""
    return Rig(np.full(3, 5.0), 0.2, square_intrinsics(1024, 1024)[None], np.eye(3)[None],
               np.zeros((1, 3)), np.array([1024]), np.array([1024]), np.array([1.0]),
               np.array([5.0]))


def circles(rig: Rig, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (k, 2) and radii (k,) of SPEC §6 for camera 0 of the identity rig."""
    return project(pos, rig.K[0]), rig.K[0][0, 0] * 3 * SIGMA / pos[:, 2]


def images_of(blobs: np.ndarray, truth: list[int], n_markers: int) -> Images:
    """A one-camera frame's images with the given blob truth (−1 spurious)."""
    t = np.asarray(truth, dtype=np.int64)
    observed = np.zeros((1, n_markers), dtype=bool)
    observed[0, t[t >= 0]] = True
    return Images(np.asarray(blobs, float).reshape(-1, 2), np.array([0, len(t)]), t, observed)


# ------------------------------------------------------------------------------ hand-worked

def _crossed_scene(rig: Rig):
    """Markers 3 and 7 at depth 2 m, 7 offset by 0.12 m = 0.8 r in u (du/r = x / 3σ).

    Blob 0 (truth 7) lies 0.35 r right of marker 3's centre: w = 0.35 (marker 3), 0.45 (7).
    Blob 1 (truth 3) lies 0.30 r left of marker 3's centre: w = 0.30 (3); 1.10 r from 7 (outside).
    """
    pos = np.array([[0.0, 0.0, 2.0], [0.12, 0.0, 2.0]])
    (c3, c7), (r, _) = circles(rig, pos)
    blobs = np.array([c3 + [0.35 * r, 0.0], c3 - [0.30 * r, 0.0]])
    assert np.hypot(*(blobs[1] - c7)) > r and np.hypot(*(blobs[0] - c7)) == pytest.approx(0.45 * r)
    return np.array([3, 7]), pos, blobs


def test_greedy_misassigns_crossed_blobs_and_global_gets_them_right():
    rig = identity_rig()
    ids, pos, blobs = _crossed_scene(rig)
    img = images_of(blobs, [7, 3], 8)
    # Greedy reads blob 0 first: normalised .35/.8 < .45/.8 → marker 3 (wrong), p = 1 − .4375;
    # blob 1 then has only marker 3, already taken → unassigned; marker 7 lost its only blob.
    g = im_overlap(rig, 0, ids, pos, SIGMA, blobs, assign="greedy")
    assert list(g.ids) == [3] and list(g.blob) == [0]
    assert g.p[0] == pytest.approx(1 - 0.35 / 0.8)
    assert list(g.probably_occluded) == [7] and g.certainly_occluded.size == 0
    # Global: two pairs beat one; blob 0 → 7 (p from its whole row: 1 − .45/.8), blob 1 → 3 alone.
    o = im_overlap(rig, 0, ids, pos, SIGMA, blobs, assign="global")
    assert list(o.ids) == [3, 7] and list(o.blob) == [1, 0]
    assert o.p[0] == 1.0 and o.p[1] == pytest.approx(1 - 0.45 / 0.8)
    assert o.probably_occluded.size == 0 and o.certainly_occluded.size == 0
    gi, oi = identification([g], img), identification([o], img)
    assert (gi["identified"], gi["correct"], gi["relevant"]) == (1, 0, 2)
    assert (gi["precision"], gi["recall"]) == (0.0, 0.0)
    assert (oi["identified"], oi["correct"], oi["relevant"]) == (2, 2, 2)
    assert (oi["precision"], oi["recall"]) == (1.0, 1.0)


def test_default_is_the_greedy_reading_hand_computed():
    """No ``assign``: the report's reading, checked against hand-computed values (not against
    the greedy code path)."""
    rig = identity_rig()
    ids, pos, blobs = _crossed_scene(rig)
    t = im_overlap(rig, 0, ids, pos, SIGMA, blobs)
    assert list(t.ids) == [3] and list(t.blob) == [0]
    assert t.p[0] == pytest.approx(0.5625, abs=1e-12)
    assert list(t.probably_occluded) == [7] and list(t.certainly_occluded) == []
    # Reversed blob order: blob 0 (left) reads only marker 3 (p = 1); then the right blob has
    # only marker 7 present: its single present entry gives p = 1 (SPEC §6).
    t = im_overlap(rig, 0, ids, pos, SIGMA, blobs[::-1])
    assert list(t.ids) == [3, 7] and list(t.blob) == [0, 1] and list(t.p) == [1.0, 1.0]


def test_global_ties_and_zero_sums_are_deterministic():
    rig = identity_rig()
    pos = np.zeros((3, 3)) + [0.0, 0.0, 3.0]  # three coincident markers, three blobs on them
    blobs = np.full((3, 2), 512.0)
    a = im_overlap(rig, 0, np.array([5, 3, 4]), pos, SIGMA, blobs, assign="global")
    b = im_overlap(rig, 0, np.array([5, 3, 4]), pos, SIGMA, blobs, assign="global")
    assert list(a.ids) == [3, 4, 5] and sorted(a.blob) == [0, 1, 2]
    assert list(a.p) == [1 - 1 / 3] * 3  # Σw = 0 over 3 entries: each 1/3
    assert list(a.blob) == list(b.blob)


def test_bad_assign_is_rejected():
    rig = identity_rig()
    with pytest.raises(ValueError, match="assign"):
        im_overlap(rig, 0, np.array([0]), np.array([[0.0, 0.0, 2.0]]), SIGMA,
                   np.empty((0, 2)), assign="best")


# ------------------------------------------------------------------------------ properties

def _weights(rig: Rig, pos: np.ndarray, blobs: np.ndarray) -> np.ndarray:
    """(B, k) w = d/r, inf outside the circle: an independent dense computation."""
    cen, rad = circles(rig, pos)
    d = np.hypot(blobs[:, None, 0] - cen[None, :, 0], blobs[:, None, 1] - cen[None, :, 1])
    return np.where(d <= rad[None, :], d / rad[None, :], np.inf)


def _key(t: OverlapTable, ids: np.ndarray, W: np.ndarray) -> tuple[int, float]:
    """(−pairs, Σw) of a table: the global objective, smaller is better."""
    col = {int(m): c for c, m in enumerate(ids)}
    ws = [W[b, col[int(m)]] for m, b in zip(t.ids, t.blob, strict=True)]
    assert np.isfinite(ws).all()  # only pairs inside the circle
    assert len(set(t.blob.tolist())) == t.blob.size  # one marker per blob
    return -len(ws), float(np.sum(ws))


def _brute(W: np.ndarray) -> tuple[int, float]:
    """The best (−pairs, Σw) over every one-to-one choice of finite entries."""
    B, k = W.shape
    best = [0, 0.0]

    def go(i: int, used: int, n: int, s: float) -> None:
        if i == B:
            if (-n, s) < (best[0], best[1]):
                best[:] = [-n, s]
            return
        go(i + 1, used, n, s)
        for c in range(k):
            if not used >> c & 1 and np.isfinite(W[i, c]):
                go(i + 1, used | 1 << c, n + 1, s + W[i, c])

    go(0, 0, 0, 0.0)
    return best[0], best[1]


@st.composite
def crowded_scenes(draw, max_markers: int, max_blobs: int):
    """Markers clustered so their circles overlap; blobs near centres, some random."""
    k = draw(st.integers(1, max_markers))
    xy = st.floats(-0.15, 0.15, allow_nan=False)
    pos = np.array([[draw(xy), draw(xy), draw(st.floats(1.5, 3.0))] for _ in range(k)])
    rig = identity_rig()
    cen, rad = circles(rig, pos)
    off = st.floats(-1.0, 1.0, allow_nan=False)
    blobs = []
    for _ in range(draw(st.integers(0, max_blobs))):
        m = draw(st.integers(0, k - 1))
        blobs.append(cen[m] + rad[m] * np.array([draw(off), draw(off)]))
    ids = np.array(draw(st.permutations(list(range(0, 2 * k, 2)))), dtype=np.int64)
    return rig, ids, pos, np.array(blobs).reshape(-1, 2)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowded_scenes(6, 6), st.booleans())
def test_global_equals_brute_force_minimum_on_small_scenes(scene, sparse):
    rig, ids, pos, blobs = scene
    srt = np.argsort(ids)
    W = _weights(rig, pos[srt], blobs)
    with mock.patch.object(im_overlap_module, "_DENSE_CELLS", 0 if sparse else 1 << 16):
        t = im_overlap(rig, 0, ids, pos, SIGMA, blobs, assign="global")
    n, s = _key(t, ids[srt], W)
    bn, bs = _brute(W)
    assert n == bn and s == pytest.approx(bs, abs=1e-9)
    # p of each pair from its blob's whole row (the docstring's definition).
    col = {int(m): c for c, m in enumerate(ids[srt])}
    for m, b, p in zip(t.ids, t.blob, t.p, strict=True):
        row = W[b][np.isfinite(W[b])]
        want = 1.0 if row.size == 1 else (1 - 1 / row.size if row.sum() == 0
                                          else 1 - W[b, col[int(m)]] / row.sum())
        assert p == pytest.approx(want, abs=1e-12)
    # The occlusion split keeps its meaning: unassigned markers with a blob in their circle
    # have all such blobs taken.
    taken = set(t.blob.tolist())
    for m in t.probably_occluded:
        hits = np.isfinite(W[:, col[int(m)]]).nonzero()[0]
        assert hits.size and set(hits.tolist()) <= taken
    for m in t.certainly_occluded:
        assert not np.isfinite(W[:, col[int(m)]]).any()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowded_scenes(25, 30))
def test_global_objective_never_worse_than_greedy(scene):
    """At least as many pairs as greedy, and when as many, no larger Σw; the dense and the
    sparse solver reach the same objective."""
    rig, ids, pos, blobs = scene
    W = _weights(rig, pos[np.argsort(ids)], blobs)
    sid = np.sort(ids)
    gn, gs = _key(im_overlap(rig, 0, ids, pos, SIGMA, blobs, assign="greedy"), sid, W)
    on, os_ = _key(im_overlap(rig, 0, ids, pos, SIGMA, blobs, assign="global"), sid, W)
    assert on <= gn
    if on == gn:
        assert os_ <= gs + 1e-9
    with mock.patch.object(im_overlap_module, "_DENSE_CELLS", 0):
        sn, ss = _key(im_overlap(rig, 0, ids, pos, SIGMA, blobs, assign="global"), sid, W)
    assert sn == on and ss == pytest.approx(os_, abs=1e-9)


# ------------------------------------------------------------------------------ identification

def test_identification_on_a_hand_built_frame():
    """Markers 10, 11, 12 predicted apart; 12 dropped out (no blob) but a spurious blob lies in
    its circle; a second spurious blob is far from everything; one blob is of marker 13, not
    predicted in view. Camera 1 predicts marker 10 and has no blob."""
    rig = identity_rig()
    pos = np.array([[-0.5, 0.0, 2.0], [0.0, 0.0, 2.0], [0.5, 0.0, 2.0]])
    cen, rad = circles(rig, pos)
    blobs = np.array([cen[1] + [0.1 * rad[1], 0.0],   # truth 11
                      cen[2] + [0.0, 0.2 * rad[2]],   # spurious, in 12's circle
                      cen[0] - [0.3 * rad[0], 0.0],   # truth 10
                      [20.0, 20.0],                   # spurious, nowhere
                      [1000.0, 1000.0]])              # truth 13 (not predicted)
    truth = [11, -1, 10, -1, 13]
    t0 = im_overlap(rig, 0, np.array([10, 11, 12]), pos, SIGMA, blobs)
    t1 = im_overlap(rig, 0, np.array([10]), pos[:1], SIGMA, np.empty((0, 2)))
    img0 = images_of(blobs, truth, 14)
    img = Images(img0.centroids, np.array([0, 5, 5]), img0.truth,
                 np.vstack([img0.observed, np.zeros((1, 14), bool)]))
    counts = identification_counts([t0, t1], img)
    assert counts.tolist() == [[3, 2, 2], [0, 0, 0]]
    r = identification([t0, t1], img)
    assert (r["precision"], r["recall"]) == (2 / 3, 1.0)
    assert r["per_camera"][0]["precision"] == 2 / 3 and r["per_camera"][0]["recall"] == 1.0
    assert r["per_camera"][1] == {"camera": 1, "precision": 1.0, "recall": 1.0,
                                  "identified": 0, "correct": 0, "relevant": 0}
    # Two frames: counts are per-frame means, ratios the ratios of the sums.
    acc = IdentificationMean()
    acc.add([t0, t1], img)
    acc.add_counts(np.array([[1, 1, 4], [0, 0, 0]]))
    m = acc.mean()
    assert (m["identified"], m["correct"], m["relevant"]) == (2.0, 1.5, 3.0)
    assert (m["precision"], m["recall"]) == (3 / 4, 3 / 6)
    with pytest.raises(ValueError):
        identification_counts([t0], img)


def test_global_beats_greedy_precision_under_noise():
    """Pixel noise 1 px and 5 spurious blobs a camera: global's precision is higher on average
    over seeds (measured gain ≈ 0.02–0.04 here; asserted ≥ 0.01, and no seed worse by > 0.01)."""
    gains = []
    for seed in range(6):
        p = RunParams(cameras=6, markers=150, seed=seed, pixel_noise=1.0, spurious=5, frames=2)
        rig = make_rig(p)
        acc = {a: IdentificationMean() for a in ("greedy", "global")}
        for _, fr in zip(range(p.frames), frame_source(p, rig), strict=False):
            for a, m in acc.items():
                m.add(frame_overlaps(rig, fr, p.sigma, a), fr.images)
        g, o = acc["greedy"].mean(), acc["global"].mean()
        assert o["identified"] >= g["identified"]  # a maximum assignment, per camera
        gains.append(o["precision"] - g["precision"])
    assert min(gains) > -0.01 and float(np.mean(gains)) >= 0.01, gains


def test_simulate_result_has_identification():
    r = run_simulation(RunParams(cameras=4, markers=60, frames=2, assign="global"))
    i = r["identification"]
    assert len(i["per_camera"]) == 4 and 0.0 <= i["precision"] <= 1.0
    assert i["correct"] == pytest.approx(sum(c["correct"] for c in i["per_camera"]))
    assert r["params"]["assign"] == "global"


# ------------------------------------------------------------------------------ distributed

@pytest.mark.integration
async def test_launch_global_equals_simulate_global(tmp_path: Path) -> None:
    from test_distributed import launch_lockstep_equals_simulate
    run_args = ["--cameras", "4", "--markers", "80", "--frames", "10", "--seed", "5",
                "--assign", "global", "--spurious", "3"]
    full = await launch_lockstep_equals_simulate(tmp_path, run_args, 10)
    assert full["params"]["assign"] == "global"
    # The variant changed something: the greedy trees are not all the same as the global ones.
    params = RunParams(**{**full["params"], "assign": "greedy"})
    greedy = [json.dumps(r.tree, sort_keys=True) for r in simulate_frames(params, load_rig(
        tmp_path / "rig.json"))]
    assert greedy != [json.dumps(t, sort_keys=True) for t in full["trees"]]


def test_load_solver_imports_both_solvers_before_any_frame() -> None:
    # a camnode with --assign global calls it at start-up: the first contested frame must not
    # pay the solvers' import (about a second here)
    code = ("import sys; from camnode.im_overlap import load_solver; "
            "assert 'scipy.optimize' not in sys.modules; load_solver(); "
            "assert {'scipy.optimize', 'scipy.sparse.csgraph'} <= set(sys.modules)")
    import subprocess
    import sys
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
