"""The render's one projection of all cameras (sim.render), against the per-camera render it
replaced, bit for bit, with the same RNG draws: same Images and the same generator state after.

The reference below is the render's projection as it was: ``world_to_cameras`` then
``camsel.geometry.in_view`` camera by camera, then the visible entries projected again. What
follows the projection is the module's own ``_blobs`` (merge, noise, dropout, spurious, shuffle),
unchanged, so the check is on the projection and the view test, on random rigs, frames,
NaN-absent markers (``render_present``), occluders and cameras that see nothing.
"""

from __future__ import annotations

from itertools import islice

import numpy as np
import pytest

from camsel.config import WorldConfig
from camsel.geometry import Rig, in_view, world_to_cameras
from sim.motion import render_present
from sim.render import DEFAULT_WORLD, Images, _blobs, _occluded, random_occluders, render_images
from sim.simulate import RunParams, frame_source, make_rig


def reference_render(rig: Rig, truth: np.ndarray, rng: np.random.Generator,
                     config: WorldConfig = DEFAULT_WORLD,
                     occluders: np.ndarray | None = None) -> Images:
    """The per-camera render (one ``in_view`` per camera), as sim.render had it."""
    truth = np.asarray(truth, dtype=float).reshape(-1, 3)
    n_cam, n_mk = rig.n_cameras, truth.shape[0]
    P = world_to_cameras(truth, rig.R_wc, rig.T_wc)
    vis = np.empty((n_cam, n_mk), dtype=bool)
    for j in range(n_cam):
        vis[j] = in_view(P[j], rig.K[j], int(rig.width[j]), int(rig.height[j]),
                         rig.near[j], rig.far[j])
    cam, mk = np.nonzero(vis)
    if occluders is not None and len(occluders) and cam.size:
        spheres = np.asarray(occluders, dtype=float).reshape(-1, 4)
        keep = ~_occluded(rig.T_wc[cam], truth[mk], spheres)
        cam, mk = cam[keep], mk[keep]
    Pv = P[cam, mk]
    K = rig.K[cam]
    z = Pv[:, 2]
    xn, yn = Pv[:, 0] / z, Pv[:, 1] / z
    u = K[:, 0, 0] * xn + K[:, 0, 1] * yn + K[:, 0, 2]
    v = K[:, 1, 1] * yn + K[:, 1, 2]
    rho = K[:, 0, 0] * float(config.marker_radius) / z
    dist = np.sqrt(Pv[:, 0] ** 2 + Pv[:, 1] ** 2 + z ** 2)
    return _blobs(rig, n_mk, cam, mk, u, v, rho, dist, rng, config)


def assert_same_render(rig, truth, config, occluders, seed, render=render_images):
    a, b = np.random.default_rng(seed), np.random.default_rng(seed)
    got = render(rig, truth, a, config, occluders)
    want = reference_render(rig, truth, b, config, occluders)
    for f in ("centroids", "offsets", "truth", "observed"):
        x, y = getattr(got, f), getattr(want, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        assert np.array_equal(x.view(np.uint8), y.view(np.uint8)), f
    assert a.bit_generator.state == b.bit_generator.state  # the same draws, in the same order
    return got


@pytest.mark.parametrize("cameras, markers, world", [
    (20, 300, dict()),
    (20, 300, dict(dropout=0.2, spurious=4.0, occluders=4, pixel_noise=1.0)),
    (7, 40, dict(spurious=1.0)),
    (50, 500, dict(occluders=2)),
])
def test_render_equals_per_camera_render_on_simulated_frames(cameras, markers, world):
    params = RunParams(cameras=cameras, markers=markers, seed=cameras, **world)
    rig = make_rig(params)
    source = frame_source(params, rig)
    for t, fr in enumerate(islice(source, 3)):
        got = assert_same_render(rig, fr.truth, params.world_config(), source.occluders, t)
        assert got.offsets[-1] > 0


def test_render_edge_cases():
    params = RunParams(cameras=6, markers=50, seed=4)
    rig = make_rig(params)
    truth = next(frame_source(params, rig)).truth
    cfg = params.world_config()
    assert_same_render(rig, np.zeros((0, 3)), cfg, None, 0)              # no markers
    assert_same_render(rig, truth[:1], cfg, None, 1)                     # one marker
    far = truth.copy()
    far[:, 2] = -100.0                                                   # seen by no camera
    assert_same_render(rig, far, cfg, None, 2)
    on_plane = np.repeat(rig.T_wc[:1], 3, axis=0)                        # z = 0 for camera 0
    assert_same_render(rig, np.concatenate([truth, on_plane]), cfg, None, 3)
    occ = random_occluders(30, np.random.default_rng(5), WorldConfig(occluder_radius=0.8),
                           (rig.origin, rig.volume))
    assert_same_render(rig, truth, cfg, occ, 4)                          # most markers hidden
    assert_same_render(rig, truth, WorldConfig(marker_radius=0.3), None, 5)  # many merges


def test_render_present_with_absent_markers_equals_reference():
    """--markers-from a take: NaN rows are absent; render_present renders the others once."""
    params = RunParams(cameras=10, markers=120, seed=9)
    rig = make_rig(params)
    rng = np.random.default_rng(0)
    for t, fr in enumerate(islice(frame_source(params, rig), 3)):
        truth = fr.truth.copy()
        truth[rng.random(truth.shape[0]) < 0.3] = np.nan
        a, b = np.random.default_rng(t), np.random.default_rng(t)
        got = render_present(rig, truth, a, params.world_config())
        present = ~np.isnan(truth).any(axis=1)
        ref = reference_render(rig, truth[present], b, params.world_config())
        ids = np.flatnonzero(present)
        assert np.array_equal(got.centroids, ref.centroids)
        assert np.array_equal(got.offsets, ref.offsets)
        assert np.array_equal(got.truth, np.where(ref.truth >= 0, ids[np.maximum(ref.truth, 0)], -1))
        assert np.array_equal(got.observed[:, ids], ref.observed) and not got.observed[:, ~present].any()
        assert a.bit_generator.state == b.bit_generator.state
        # NaN rows given to render_images directly are in no view either: same blobs.
        assert_same_render(rig, truth, params.world_config(), None, t)
