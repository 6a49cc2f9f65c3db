"""The simulated world: rig, rig files (SPEC §3), markers, images, frames (SPEC §5), CLI."""

from __future__ import annotations

import json
from itertools import islice

import numpy as np
import pytest

from camsel.config import WorldConfig
from camsel.errors import InputError
from camsel.geometry import (
    Rig,
    in_view,
    look_at,
    project,
    square_intrinsics,
    world_to_camera,
)
from camsel.rigio import RigError, load_rig, rig_to_dict, save_rig
from camsel_cli import cli
from sim.frames import FrameSource, rig_rng, stream_rng
from sim.markers import initial_markers, step
from sim.render import _merge, random_occluders, render_images
from sim.rig import SURFACES, camera_surfaces, generate_rig, voxel_set_sizes

NOISELESS = WorldConfig(pixel_noise=0.0)


def one_camera(centre=(2.5, 2.5, 5.0), target=(2.5, 2.5, 0.0)) -> Rig:
    K = square_intrinsics(1024, 1024)
    return Rig(volume=np.full(3, 5.0), voxel=0.2, K=K[None], R_wc=look_at(centre, target)[None],
               T_wc=np.array([centre], float), width=np.array([1024]), height=np.array([1024]),
               near=np.array([1.0]), far=np.array([5.0]))


@pytest.fixture(scope="module")
def rig100() -> Rig:
    return generate_rig(100, rig_rng(7))


@pytest.fixture(scope="module")
def truth500() -> np.ndarray:
    return initial_markers(500, stream_rng(7, 1))[1]


# --- rig ------------------------------------------------------------------------------------

def test_rig_deterministic_per_seed():
    a, b = generate_rig(50, rig_rng(3)), generate_rig(50, rig_rng(3))
    assert a.same_as(b)
    assert not a.same_as(generate_rig(50, rig_rng(4)))


@pytest.mark.parametrize("n", [1, 2, 3, 20, 100, 500])
def test_every_camera_sees_voxels(n):
    rig = generate_rig(n, rig_rng(n))
    assert rig.n_cameras == n
    sizes = voxel_set_sizes(rig)
    assert sizes.min() > 0
    if n >= 20:  # a good part of the volume is within [near, far] of a typical camera
        assert sizes.mean() > 0.15 * 15625


def test_cameras_on_ceiling_and_walls_aimed_inside():
    rig = generate_rig(23, rig_rng(1))
    names = camera_surfaces(rig)
    assert "other" not in names
    counts = [names.count(s) for s in SURFACES]
    assert counts == [5, 5, 5, 4, 4]  # round-robin: ids j % 5
    T, u = rig.T_wc, rig.optical_axes
    assert np.all((T >= 0) & (T <= 5.0))
    inside = T + 1.5 * u  # a point 1.5 m along the axis is inside the volume
    assert np.all((inside > 0) & (inside < 5.0))
    assert np.all(u[np.array(names) == "ceiling", 2] < 0)  # ceiling cameras look down
    R = rig.R_wc
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(R[:, 2, 0], 0.0, atol=1e-12)  # camera x axis horizontal


def test_cameras_spread_over_surfaces():
    rig = generate_rig(100, rig_rng(0))
    T = rig.T_wc[np.array(camera_surfaces(rig)) == "ceiling"]
    d = np.linalg.norm(T[:, None, :] - T[None, :, :], axis=-1) + np.eye(len(T)) * 99
    assert d.min() > 0.15  # no two ceiling cameras on top of each other


@pytest.mark.parametrize("n", [0, -1, 501])
def test_rig_bad_count(n):
    with pytest.raises(InputError, match="1..500"):
        generate_rig(n, rig_rng(0))


def test_rig_custom_config_and_impossible_volume():
    cfg = WorldConfig(volume=8.0, near=0.5, far=6.0, width=640, height=640)
    rig = generate_rig(10, rig_rng(0), cfg)
    assert np.all(rig.volume == 8.0) and np.all(rig.width == 640) and np.all(rig.near == 0.5)
    assert voxel_set_sizes(rig).min() > 0
    with pytest.raises(InputError):
        generate_rig(4, rig_rng(0), WorldConfig(volume=0.4, voxel=0.2, near=3.0, far=5.0))


# --- rig files ------------------------------------------------------------------------------

def test_rig_file_round_trip_bit_exact(tmp_path):
    rig = generate_rig(30, rig_rng(11))
    path = tmp_path / "rig.json"
    save_rig(rig, path)
    assert load_rig(path).same_as(rig)


def _bad_rig(tmp_path, mutate) -> str:
    data = rig_to_dict(generate_rig(3, rig_rng(0)))
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(RigError) as exc:
        load_rig(path)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_load_rig_rejects_non_orthonormal_R(tmp_path):
    def scale(d):
        d["cameras"][1]["R_wc"][0] = [2 * v for v in d["cameras"][1]["R_wc"][0]]
    msg = _bad_rig(tmp_path, scale)
    assert "camera 1" in msg and "orthonormal" in msg


def test_load_rig_rejects_bad_K(tmp_path):
    def bad_k(d):
        d["cameras"][0]["K"][2] = [0, 0, 2]
    assert "camera 0" in _bad_rig(tmp_path, bad_k)

    def neg_f(d):
        d["cameras"][2]["K"][0][0] = -5.0
    assert "camera 2" in _bad_rig(tmp_path, neg_f)


@pytest.mark.parametrize("field", ["K", "R_wc", "T_wc", "width", "near", "far", "id"])
def test_load_rig_rejects_missing_camera_field(tmp_path, field):
    msg = _bad_rig(tmp_path, lambda d: d["cameras"][1].pop(field))
    assert f"missing field '{field}'" in msg


@pytest.mark.parametrize("field", ["volume", "voxel", "cameras"])
def test_load_rig_rejects_missing_top_field(tmp_path, field):
    assert f"missing field '{field}'" in _bad_rig(tmp_path, lambda d: d.pop(field))


def test_load_rig_rejects_garbage(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{not json")
    with pytest.raises(RigError, match="not valid JSON"):
        load_rig(path)
    with pytest.raises(RigError, match="cannot read"):
        load_rig(tmp_path / "missing.json")


# --- markers --------------------------------------------------------------------------------

def test_initial_markers():
    pred, truth = initial_markers(20000, np.random.default_rng(0), WorldConfig())
    assert pred.shape == truth.shape == (20000, 3)
    assert pred.min() >= 0 and pred.max() < 5.0
    assert abs(pred.mean() - 2.5) < 0.05
    assert abs(np.std(truth - pred) - 0.05) < 0.002
    p2, t2 = initial_markers(20000, np.random.default_rng(0), WorldConfig())
    assert np.array_equal(pred, p2) and np.array_equal(truth, t2)


def test_random_walk_step():
    truth = np.random.default_rng(1).uniform(0, 5, (20000, 3))
    before = truth.copy()
    pred, nxt = step(truth, np.random.default_rng(2), 0.05)
    assert np.array_equal(pred, truth) and pred is not truth
    assert np.array_equal(truth, before)  # input untouched
    w = nxt - truth
    assert abs(w.mean()) < 0.002 and abs(w.std() - 0.05) < 0.002


def test_frames_follow_random_walk():
    rig = generate_rig(10, rig_rng(0))
    frames = list(islice(FrameSource(rig, 50, seed=5), 4))
    assert [f.frame for f in frames] == [0, 1, 2, 3]
    for prev, cur in zip(frames, frames[1:], strict=False):
        assert np.array_equal(cur.predictions, prev.truth)  # x̂(t|t−1) = x(t−1)
        assert not np.array_equal(cur.truth, prev.truth)
    assert frames[0].images.observed.shape == (10, 50)


# --- rendering ------------------------------------------------------------------------------

def test_merging_two_markers_on_one_ray():
    rig = one_camera()
    far_m = [2.51, 2.5, 2.0]   # 3 m from the camera, id 0
    near_m = [2.5, 2.5, 3.0]   # 2 m from the camera, id 1: the nearer one wins
    lone = [3.5, 3.0, 2.5]     # id 2: its own blob
    truth = np.array([far_m, near_m, lone])
    im = render_images(rig, truth, np.random.default_rng(0), NOISELESS)
    assert im.offsets.tolist() == [0, 2]
    uv = project(world_to_camera(truth, rig.R_wc[0], rig.T_wc[0]), rig.K[0])
    i = int(np.flatnonzero(im.truth == 1)[0])
    assert np.allclose(im.centroids[i], (uv[0] + uv[1]) / 2, atol=1e-9)
    assert sorted(im.truth.tolist()) == [1, 2]
    assert im.observed.tolist() == [[False, True, True]]


def test_merging_chain_of_three():
    rig = one_camera()
    # Discs at z ≈ 2.5 m have radius ≈ 7 px; 10 px apart: neighbours overlap, the ends do not.
    step_m = 10.0 * 2.5 / rig.focal[0]
    truth = np.array([[2.5 + k * step_m, 2.5, 2.5 + 0.01 * k] for k in range(3)])
    im = render_images(rig, truth, np.random.default_rng(0), NOISELESS)
    assert im.truth.tolist() == [2]  # one blob, the nearest (highest z, closest to the ceiling)
    uv = project(world_to_camera(truth, rig.R_wc[0], rig.T_wc[0]), rig.K[0])
    assert np.allclose(im.centroids[0], uv.mean(axis=0), atol=1e-9)


def test_merge_matches_brute_force():
    rng = np.random.default_rng(3)
    n = 3000
    cam = np.sort(rng.integers(0, 7, n))
    u, v = rng.uniform(0, 300, n), rng.uniform(0, 300, n)
    rho = rng.uniform(0.5, 6.0, n)
    lab = _merge(cam, u, v, rho, stride=300 + 12 + 1.0)
    # Brute force: all pairs + union-find by repeated min propagation.
    d2 = (u[:, None] - u[None]) ** 2 + (v[:, None] - v[None]) ** 2
    adj = (d2 < (rho[:, None] + rho[None]) ** 2) & (cam[:, None] == cam[None])
    ref = np.arange(n)
    while True:
        new = np.where(adj, ref[None, :], n).min(axis=1)
        new = np.minimum(new, ref)
        new = new[new]
        if np.array_equal(new, ref):
            break
        ref = new
    assert np.array_equal(lab, ref)
    assert len(np.unique(lab)) < n - 50  # the case really has merges, some of more than two
    assert np.bincount(lab).max() >= 3


def test_occluder_sphere_removes_blob():
    rig = one_camera()
    truth = np.array([[2.5, 2.5, 2.0], [1.5, 1.5, 2.0]])
    between = np.array([[2.5, 2.5, 3.5, 0.25]])
    aside = np.array([[4.0, 4.0, 3.5, 0.25]])
    seen = render_images(rig, truth, np.random.default_rng(0), NOISELESS, aside)
    hidden = render_images(rig, truth, np.random.default_rng(0), NOISELESS, between)
    assert seen.observed.tolist() == [[True, True]]
    assert hidden.observed.tolist() == [[False, True]] and hidden.truth.tolist() == [1]


def test_random_occluders_hide_markers(rig100, truth500):
    occ = random_occluders(30, np.random.default_rng(0), WorldConfig())
    assert occ.shape == (30, 4) and np.all(occ[:, 3] == 0.25)
    assert np.all((occ[:, :3] >= 0.25) & (occ[:, :3] <= 4.75))
    free = render_images(rig100, truth500, np.random.default_rng(1))
    hidden = render_images(rig100, truth500, np.random.default_rng(1), occluders=occ)
    assert hidden.observed.sum() < free.observed.sum()
    # Occluders only remove observations (apart from markers a removed disc had merged away).
    assert (hidden.observed & ~free.observed).sum() <= 0.01 * hidden.observed.sum()


def test_dropout_one_gives_no_blobs(rig100, truth500):
    im = render_images(rig100, truth500, np.random.default_rng(0), WorldConfig(dropout=1.0))
    assert im.centroids.shape == (0, 2) and im.truth.size == 0
    assert not im.observed.any() and np.all(im.offsets == 0)


def test_dropout_partial(rig100, truth500):
    full = render_images(rig100, truth500, np.random.default_rng(0))
    half = render_images(rig100, truth500, np.random.default_rng(0), WorldConfig(dropout=0.5))
    ratio = half.observed.sum() / full.observed.sum()
    assert 0.45 < ratio < 0.55
    assert not (half.observed & ~full.observed).any()


def test_spurious_blobs(rig100, truth500):
    cfg = WorldConfig(dropout=1.0, spurious=4.0)
    im = render_images(rig100, truth500, np.random.default_rng(0), cfg)
    assert np.all(im.truth == -1) and not im.observed.any()
    assert 3.0 < im.truth.size / rig100.n_cameras < 5.0
    assert np.all((im.centroids >= 0) & (im.centroids < 1024))
    mixed = render_images(rig100, truth500, np.random.default_rng(0), WorldConfig(spurious=2.0))
    assert (mixed.truth == -1).sum() > 0 and (mixed.truth >= 0).sum() == mixed.observed.sum()


def test_blob_order_shuffled(rig100, truth500):
    im = render_images(rig100, truth500, np.random.default_rng(0))
    unsorted = [j for j in range(im.n_cameras)
                if im.truth_of(j).size > 2 and np.any(np.diff(im.truth_of(j)) < 0)]
    assert len(unsorted) == im.n_cameras  # with ~100+ blobs per camera none stays sorted


def test_observed_matches_truth_and_view(rig100, truth500):
    im = render_images(rig100, truth500, np.random.default_rng(0),
                       WorldConfig(dropout=0.1, spurious=1.0))
    assert im.offsets[0] == 0 and im.offsets[-1] == im.truth.size == im.centroids.shape[0]
    assert np.all(np.diff(im.offsets) >= 0)
    for j in range(rig100.n_cameras):
        t = im.truth_of(j)
        real = t[t >= 0]
        assert len(np.unique(real)) == real.size  # a marker is one blob at most
        assert np.array_equal(np.sort(real), np.flatnonzero(im.observed[j]))
        P = world_to_camera(truth500[real], rig100.R_wc[j], rig100.T_wc[j])
        assert np.all(in_view(P, rig100.K[j], 1024, 1024, 1.0, 5.0))
        # Centroids are near the projection (noise 0.3 px, merges move by < one disc).
        uv = project(P, rig100.K[j])
        assert np.all(np.linalg.norm(im.blobs(j)[t >= 0] - uv, axis=1) < 30.0)


def test_noiseless_blobs_are_projections():
    rig = generate_rig(5, rig_rng(0))
    truth = initial_markers(30, np.random.default_rng(4))[1]  # sparse: no merges expected
    im = render_images(rig, truth, np.random.default_rng(0), NOISELESS)
    for j in range(rig.n_cameras):
        t = im.truth_of(j)
        uv = project(world_to_camera(truth[t], rig.R_wc[j], rig.T_wc[j]), rig.K[j])
        assert np.array_equal(im.blobs(j), uv)
        P = world_to_camera(truth, rig.R_wc[j], rig.T_wc[j])
        vis = in_view(P, rig.K[j], 1024, 1024, 1.0, 5.0)
        assert np.array_equal(np.sort(t), np.flatnonzero(vis))


def test_render_deterministic(rig100, truth500):
    cfg = WorldConfig(dropout=0.2, spurious=2.0)
    occ = random_occluders(5, np.random.default_rng(9), cfg)
    a = render_images(rig100, truth500, np.random.default_rng(5), cfg, occ)
    b = render_images(rig100, truth500, np.random.default_rng(5), cfg, occ)
    assert a.same_as(b)
    assert not a.same_as(render_images(rig100, truth500, np.random.default_rng(6), cfg, occ))


def test_render_no_markers_and_one_marker():
    rig = generate_rig(4, rig_rng(0))
    empty = render_images(rig, np.zeros((0, 3)), np.random.default_rng(0))
    assert empty.centroids.shape == (0, 2) and empty.observed.shape == (4, 0)
    one = render_images(rig, np.array([[2.5, 2.5, 2.5]]), np.random.default_rng(0))
    assert one.observed.shape == (4, 1) and one.truth.size == one.observed.sum()


# --- frames and seeds -----------------------------------------------------------------------

def test_frame_source_bit_identical_per_seed():
    rig = generate_rig(20, rig_rng(2))
    cfg = WorldConfig(dropout=0.1, spurious=1.0)
    a = list(islice(FrameSource(rig, 100, 2, cfg, occluders=3), 3))
    b = list(islice(FrameSource(rig, 100, 2, cfg, occluders=3), 3))
    for fa, fb in zip(a, b, strict=True):
        assert fa.frame == fb.frame
        assert np.array_equal(fa.predictions, fb.predictions)
        assert np.array_equal(fa.truth, fb.truth)
        assert fa.images.same_as(fb.images)
    c = next(FrameSource(rig, 100, 3, cfg))
    assert not np.array_equal(c.truth, a[0].truth)


def test_streams_independent():
    rig = generate_rig(20, rig_rng(2))
    plain = list(islice(FrameSource(rig, 100, 4), 3))
    noisy = list(islice(FrameSource(rig, 100, 4, WorldConfig(dropout=0.3, spurious=3.0),
                                    occluders=5), 3))
    for p, q in zip(plain, noisy, strict=True):  # the world's markers do not depend on rendering
        assert np.array_equal(p.truth, q.truth) and np.array_equal(p.predictions, q.predictions)
    assert not plain[0].images.same_as(noisy[0].images)


def test_seed_derivation():
    draws = [stream_rng(9, s).random(4) for s in range(4)]
    assert len({d.tobytes() for d in draws}) == 4
    assert np.array_equal(rig_rng(9).random(4), draws[0])
    ref = np.random.default_rng(np.random.SeedSequence(9).spawn(4)[0])
    assert np.array_equal(rig_rng(9).random(4), ref.random(4))
    with pytest.raises(InputError):
        rig_rng(-1)


# --- camsel rig -----------------------------------------------------------------------------

@pytest.fixture
def rig_cli(monkeypatch):
    # Only the rig subcommand: the other command modules belong to other parts of the tree.
    monkeypatch.setattr(cli, "COMMANDS", ("rig",))
    return cli.main


def test_cli_rig_writes_file(rig_cli, tmp_path, capsys):
    out = tmp_path / "rig.json"
    assert rig_cli(["rig", "--cameras", "12", "--out", str(out), "--seed", "4"]) == 0
    assert load_rig(out).same_as(generate_rig(12, rig_rng(4)))
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and "12 cameras" in line


def test_cli_rig_json_and_options(rig_cli, tmp_path, capsys):
    out = tmp_path / "r.json"
    argv = ["rig", "--cameras", "7", "--out", str(out), "--json", "--volume", "6",
            "--near", "0.5", "--far", "6", "--width", "640"]
    assert rig_cli(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_cameras"] == 7 and summary["out"] == str(out)
    assert sum(summary["surfaces"].values()) == 7 and summary["surfaces"]["ceiling"] == 2
    vs = summary["voxel_set"]
    assert 0 < vs["min"] <= vs["mean"] <= vs["max"]
    rig = load_rig(out)
    assert np.all(rig.volume == 6.0) and np.all(rig.width == 640) and np.all(rig.far == 6.0)


@pytest.mark.parametrize("bad", [["--cameras", "0"], ["--cameras", "501"],
                                 ["--cameras", "5", "--near", "6"],
                                 ["--cameras", "5", "--seed", "-2"]])
def test_cli_rig_bad_input_exit_2(rig_cli, tmp_path, capsys, bad):
    out = tmp_path / "r.json"
    assert rig_cli(["rig", *bad, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("camsel rig: error:") and "\n" not in err
    assert not out.exists()


def test_cli_rig_unwritable(rig_cli, tmp_path):
    assert rig_cli(["rig", "--cameras", "3", "--out", str(tmp_path / "no" / "r.json")]) == 2
