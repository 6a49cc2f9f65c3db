"""Real motion (sim.motion): a recorded take (C3D or JSON) played as the world's truth, placed in
the rig's volume, resampled to the run's rate, gaps as absent markers, and x̂(t) = x(t − 1)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import subprocess
import sys
from itertools import islice
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from camsel.config import WorldConfig
from camsel.errors import InputError
from camsel_cli import cli
from sim.evaluate import evaluate_tree
from sim.frames import FrameSource, rig_rng
from sim.motion import (
    Motion,
    parse_transform,
    placement,
    read_take,
    render_present,
    resample,
    sigma_from_errors,
    take_sigma,
)
from sim.render import render_images
from sim.rig import generate_rig
from sim.simulate import RunParams, combo_frames, make_world

C3D = Path(__file__).resolve().parent / "data" / "vicon-nexus-51markers-100hz.c3d"


@pytest.fixture(scope="module")
def rig5():
    return generate_rig(20, rig_rng(0))  # the default 5 m rig


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(argv))
    return code, out.getvalue(), err.getvalue()


def _raw_gaps(path: Path) -> np.ndarray:
    """(T, M) gap mask straight from ezc3d's arrays: NaN, all-zero or residual < 0."""
    c = ezc3d.c3d(str(path))
    pts = c["data"]["points"][:3]                        # (3, M, T)
    res = c["data"]["meta_points"]["residuals"][0]       # (M, T)
    gap = np.isnan(pts).any(axis=0) | (pts == 0).all(axis=0) | (res < 0)
    return gap.T


# ---- reading -----------------------------------------------------------------------------------

def test_c3d_reader_counts_units_and_gaps():
    take = read_take(str(C3D))
    assert take.n_markers == 51 and take.n_frames == 580 and take.rate == 100.0
    assert take.units == 1e-3 and take.up == "+Z" and len(take.labels) == 51
    gap = _raw_gaps(C3D)
    assert take.gaps == int(gap.sum()) > 0 and take.dropped == 0
    np.testing.assert_array_equal(np.isnan(take.positions).any(axis=2), gap)
    # Millimetres → metres: the same numbers / 1000, a person-sized box standing on z = 0.
    raw = ezc3d.c3d(str(C3D))["data"]["points"][:3].transpose(2, 1, 0)
    ok = ~gap
    np.testing.assert_allclose(take.positions[ok], raw[ok] / 1000.0, rtol=0, atol=1e-12)
    p = take.positions[ok]
    extent = p.max(axis=0) - p.min(axis=0)
    assert np.all(extent > 0.3) and np.all(extent < 2.5), extent
    assert 0.0 <= p[:, 2].min() < 0.3 and 0.8 < p[:, 2].max() < 2.3


def test_json_reader_both_forms_and_bad_input(tmp_path: Path):
    doc = {"rate": 50, "labels": ["a", "b", "never"],
           "frames": [[[0, 0, 0], None, None], [[0.1, 0.2, 0.3], [1, 1, 1], None]]}
    (tmp_path / "t.json").write_text(json.dumps(doc))
    take = read_take(str(tmp_path / "t.json"))
    assert take.rate == 50.0 and take.n_markers == 2 and take.dropped == 1
    assert take.labels == ("a", "b") and take.gaps == 1 and take.units == 1.0
    np.testing.assert_array_equal(take.positions[0, 0], [0, 0, 0])   # a position, not a gap
    assert np.isnan(take.positions[0, 1]).all()
    np.testing.assert_array_equal(take.positions[1, 1], [1, 1, 1])
    (tmp_path / "plain.json").write_text(json.dumps(doc["frames"]))
    plain = read_take(str(tmp_path / "plain.json"))
    assert plain.rate is None and plain.n_markers == 2
    for bad, why in (([[[0, 0, 0]], [[0, 0, 0], None]], "frame 1 has 2 markers"),
                     ([[[0, 0, "x"]]], "frame 0 marker 0"),
                     ([[None]], "no marker is present"),
                     ({"rate": -1, "frames": [[[0, 0, 0]]]}, "rate"),
                     ([], "non-empty list")):
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(InputError, match=why):
            read_take(str(tmp_path / "bad.json"))
    with pytest.raises(InputError, match="No such file"):
        read_take(str(tmp_path / "missing.c3d"))
    (tmp_path / "junk.c3d").write_bytes(b"not a c3d file at all" * 10)
    with pytest.raises(InputError, match="not a readable C3D"):
        read_take(str(tmp_path / "junk.c3d"))


# ---- placement ---------------------------------------------------------------------------------

def test_default_placement_puts_the_take_on_the_volume_floor_centre(rig5):
    take = read_take(str(C3D))
    mo = Motion(take, rig5, take.rate)
    lo, hi = rig5.bounds
    pts = mo.truth[~np.isnan(mo.truth).any(axis=2)]
    assert mo.outside == 0 and np.all(pts >= lo) and np.all(pts <= hi)
    # Bounding-box centre on the volume's x, y centre; heights kept above the floor (z_min > 0).
    np.testing.assert_allclose((pts.min(0)[:2] + pts.max(0)[:2]) / 2, (lo[:2] + hi[:2]) / 2,
                               atol=1e-12)
    file_pts = take.positions[~np.isnan(take.positions).any(axis=2)]
    np.testing.assert_allclose(pts[:, 2].min(), lo[2] + file_pts[:, 2].min(), atol=1e-12)


def test_placement_lifts_a_take_below_its_floor_and_overrides_apply(tmp_path: Path, rig5):
    (tmp_path / "t.json").write_text(json.dumps([[[1, 2, -0.5], [3, 4, 0.5]]]))
    take = read_take(str(tmp_path / "t.json"))
    A, b = placement(take, rig5)
    w = take.positions[0] @ A.T + b
    lo, hi = rig5.bounds
    assert w[:, 2].min() == pytest.approx(lo[2])              # lowest sample on the floor
    np.testing.assert_allclose(w.mean(0)[:2], (lo[:2] + hi[:2]) / 2)
    A, b = placement(take, rig5, "0.5,0.25,1,2")
    np.testing.assert_allclose(take.positions[0] @ A.T + b, 2 * take.positions[0] + [0.5, 0.25, 1])
    M = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], float)
    A, b = placement(take, rig5, json.dumps(M.tolist()))
    np.testing.assert_allclose(take.positions[0] @ A.T + b,
                               (np.c_[take.positions[0], np.ones(2)] @ M.T)[:, :3])
    for bad in ("1,2", "a,b,c", "1,2,3,0", "0", "-2", "nan", "[[1, 2], [3, 4]]"):
        with pytest.raises(InputError, match="--markers-transform"):
            parse_transform(bad)


def test_a_y_up_take_is_turned_z_up(tmp_path: Path, rig5):
    (tmp_path / "t.json").write_text(json.dumps({"up": "+Y", "frames": [[[0, 0, 0], [0, 1, 0]]]}))
    take = read_take(str(tmp_path / "t.json"))
    A, b = placement(take, rig5)
    w = take.positions[0] @ A.T + b
    np.testing.assert_allclose(w[1] - w[0], [0, 0, 1], atol=1e-15)   # +Y became +z


def test_a_take_larger_than_a_small_rig_is_kept_and_warned(capsys):
    small = generate_rig(8, rig_rng(1), WorldConfig(volume=0.6, voxel=0.1, near=0.1, far=2.0))
    params = RunParams(markers=51, frames=5, markers_from=str(C3D), markers_rate=100.0)
    from sim.motion import motion_for
    mo = motion_for(params, small)
    assert 0 < mo.outside <= mo.samples
    err = capsys.readouterr().err
    assert f"{mo.outside} of {mo.samples} marker samples" in err and "outside" in err


def test_a_scale_alone_fits_a_human_take_into_a_small_rig():
    small = generate_rig(8, rig_rng(1), WorldConfig(volume=0.6, voxel=0.1, near=0.1, far=2.0))
    take = read_take(str(C3D))
    mo = Motion(take, small, 100.0, transform="0.4")
    lo, hi = small.bounds
    pts = mo.truth[~np.isnan(mo.truth).any(axis=2)]
    assert mo.outside == 0 and np.all(pts >= lo) and np.all(pts <= hi)
    # Scaled about nothing but placed by the default rule: extent 0.4 × the file's.
    file_pts = take.positions[~np.isnan(take.positions).any(axis=2)]
    np.testing.assert_allclose(np.ptp(pts, axis=0), 0.4 * np.ptp(file_pts, axis=0), rtol=1e-12)
    # The prediction error scales with the take: σ of the scaled take is 0.4 × the plain one's.
    assert take_sigma(str(C3D), 100.0, "0.4") == pytest.approx(0.4 * take_sigma(str(C3D), 100.0))


# ---- timing ------------------------------------------------------------------------------------

def test_resampling_to_half_the_rate_picks_every_other_sample_exactly():
    take = read_take(str(C3D))
    half = resample(take.positions, 100.0, 50.0)
    assert half.shape[0] == 290
    np.testing.assert_array_equal(half, take.positions[::2])    # NaN where absent, bit for bit


def test_resampling_interpolates_linearly_and_gaps_spread():
    # Samples at 2 Hz, x = 0, 1, 3 (marker 0); marker 1 absent at sample 1. Run at 3 Hz:
    # frame k is at sample s = 2k/3: 0, 2/3, 4/3, 2.
    pos = np.zeros((3, 2, 3))
    pos[:, 0, 0] = [0.0, 1.0, 3.0]
    pos[:, 1, 0] = [5.0, np.nan, 7.0]
    out = resample(pos, 2.0, 3.0)
    assert out.shape == (4, 2, 3)
    np.testing.assert_allclose(out[:, 0, 0], [0.0, 2 / 3, 1 + 2 / 3, 3.0], rtol=0, atol=1e-12)
    assert out[0, 1, 0] == 5.0 and out[3, 1, 0] == 7.0
    assert np.isnan(out[1, 1]).all() and np.isnan(out[2, 1]).all()


def test_a_run_longer_than_the_take_is_refused_unless_it_loops(rig5):
    take = read_take(str(C3D))
    mo = Motion(take, rig5, 100.0)
    with pytest.raises(InputError, match="--frames 600 is longer than the take"):
        mo.check_frames(600)
    looped = Motion(take, rig5, 100.0, loop=True)
    looped.check_frames(10 ** 6)
    for t in (0, 1, 579):
        for a, b in zip(looped.frame(t + 580), looped.frame(t), strict=True):
            np.testing.assert_array_equal(a, b)
    # A loop restart is a new take: predicted like frame 0, not from the take's last frame.
    pred, truth = looped.frame(580)
    ok = ~np.isnan(truth).any(axis=1)
    np.testing.assert_array_equal(pred[ok], truth[ok])


# ---- prediction and σ --------------------------------------------------------------------------

def _independent_predictions(truth: np.ndarray) -> np.ndarray:
    """x̂(t) by loops: last present position before t, else the first present at or after t."""
    n, m, _ = truth.shape
    out = np.empty_like(truth)
    for j in range(m):
        present = [t for t in range(n) if not np.isnan(truth[t, j]).any()]
        for t in range(n):
            before = [s for s in present if s < t]
            after = [s for s in present if s >= t]
            out[t, j] = truth[before[-1] if before else (after[0] if after else present[0]), j]
    return out


def test_prediction_is_the_previous_frame_and_gaps_keep_the_last_known(rig5):
    take = read_take(str(C3D))
    mo = Motion(take, rig5, 100.0)
    truth, pred = mo.truth, mo.pred
    assert np.isfinite(pred).all()
    present = ~np.isnan(truth).any(axis=2)
    prev_ok = present[:-1]
    np.testing.assert_array_equal(pred[1:][prev_ok], truth[:-1][prev_ok])   # exactly x(t − 1)
    np.testing.assert_array_equal(pred[0][present[0]], truth[0][present[0]])
    np.testing.assert_array_equal(pred, _independent_predictions(truth))
    # There are recoveries after a gap (absent at t − 1, present at t): their x̂ is older.
    assert (present[1:] & ~present[:-1]).any()
    f = FrameSource(rig5, mo.n_markers, 0, motion=mo)
    for t, fr in enumerate(islice(f, 3)):
        np.testing.assert_array_equal(fr.predictions, pred[t])
        np.testing.assert_array_equal(fr.truth, truth[t])


def test_prediction_error_statistics_match_numpy(rig5):
    take = read_take(str(C3D))
    mo = Motion(take, rig5, 100.0)
    # Direct: ‖x(t) − x̂(t)‖ over frames 1.., markers present at t, with x̂ from the loops above.
    truth = mo.truth
    pred = _independent_predictions(truth)
    err = np.linalg.norm(truth - pred, axis=2)[1:]
    e = err[np.isfinite(err)]
    s = mo.summary(50, 0.01)
    assert s["prediction_error_p50_m"] == round(float(np.percentile(e, 50)), 6)
    assert s["prediction_error_p99_m"] == round(float(np.percentile(e, 99)), 6)
    assert s["sigma_from_take_m"] == round(float(np.percentile(e, 99)) / 3, 6)
    assert take_sigma(str(C3D), 100.0) == pytest.approx(np.percentile(e, 99) / 3, rel=1e-12)
    assert s["gaps"] == take.gaps and s["markers"] == 51 and s["sigma_used"] == 0.01
    for t in (1, 17, 49):
        row = err[t - 1][np.isfinite(err[t - 1])]
        assert s["per_frame"]["p50_m"][t] == round(float(np.percentile(row, 50)), 6)
        assert s["per_frame"]["p99_m"][t] == round(float(np.percentile(row, 99)), 6)
    assert len(s["per_frame"]["p50_m"]) == 50 and s["per_frame"]["p50_m"][0] is None
    # Gaussian errors of σ: the estimator p99/3 lands within a few % of 1.12 σ.
    rng = np.random.default_rng(0)
    g = np.linalg.norm(rng.normal(0, 0.05, (200_000, 3)), axis=1)[None]
    assert sigma_from_errors(g) == pytest.approx(1.123 * 0.05, rel=0.02)


# ---- gaps in the world -------------------------------------------------------------------------

def test_absent_markers_are_seen_by_no_camera_and_not_reconstructable(rig5):
    params = RunParams(cameras=20, markers=51, frames=580, sigma=0.01, markers_from=str(C3D),
                       markers_rate=100.0)
    mo = Motion(read_take(str(C3D)), rig5, 100.0)
    present = ~np.isnan(mo.truth).any(axis=2)
    world = make_world(rig5, None)
    # A frame where some marker is absent although it was reconstructable the frame before.
    target = None
    for frame, out in combo_frames(params, world, [("quantity", "greedy")]):
        t, obs = frame.frame, frame.images.observed
        if target is not None and t == target[0]:
            m = target[1]
            assert not present[t, m]
            assert not obs[:, m].any() and m not in set(frame.images.truth.tolist())
            ev = evaluate_tree(out[("quantity", "greedy")][1], obs, 2)
            seen = obs.sum(axis=0) >= 2
            assert ev["reconstructable"] == int(seen[present[t]].sum()) == int(seen.sum())
            break
        if t + 1 < present.shape[0]:
            gone = np.flatnonzero(~present[t + 1] & (obs.sum(axis=0) >= 2))
            if gone.size and target is None:
                target = (t + 1, int(gone[0]))
    assert target is not None, "the take has no gap in a reconstructable marker"


def test_render_present_is_the_subset_rendered_with_the_takes_ids(rig5):
    mo = Motion(read_take(str(C3D)), rig5, 100.0)
    t = int(np.flatnonzero(np.isnan(mo.truth).any(axis=2).any(axis=1))[0])
    truth = mo.truth[t]
    ok = np.flatnonzero(~np.isnan(truth).any(axis=1))
    cfg = WorldConfig(dropout=0.1, spurious=1.0)
    a = render_present(rig5, truth, np.random.default_rng(5), cfg)
    b = render_images(rig5, truth[ok], np.random.default_rng(5), cfg)
    np.testing.assert_array_equal(a.centroids, b.centroids)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.truth, np.where(b.truth >= 0, ok[np.maximum(b.truth, 0)], -1))
    np.testing.assert_array_equal(a.observed[:, ok], b.observed)
    assert not a.observed[:, np.setdiff1d(np.arange(truth.shape[0]), ok)].any()


def test_a_json_take_runs_through_the_tree(tmp_path: Path, rig5):
    rng = np.random.default_rng(2)
    lo, hi = rig5.bounds
    x = rng.uniform(lo + 1.5, hi - 1.5, (6, 3))
    frames = [[(x[i] + 0.01 * t).tolist() if (t, i) != (2, 3) else None for i in range(6)]
              for t in range(5)]
    (tmp_path / "t.json").write_text(json.dumps(frames))
    params = RunParams(markers=6, frames=5, markers_from=str(tmp_path / "t.json"),
                       markers_transform="0,0,0", markers_rate=120.0)
    for frame, out in combo_frames(params, make_world(rig5, None), [("quantity", "greedy")]):
        assert frame.predictions.shape == (6, 3)
        C, tree = out[("quantity", "greedy")]
        assert tree["n_cameras"] == 20
        if frame.frame == 2:
            assert not frame.images.observed[:, 3].any()
        if frame.frame == 3:  # x̂ after the gap: the last known position, frame 1's
            np.testing.assert_array_equal(frame.predictions[3], frames[1][3])


# ---- the CLI -----------------------------------------------------------------------------------

def test_simulate_markers_from_reports_the_motion_block():
    code, out, err = _cli("simulate", "--cameras", "8", "--markers-from", str(C3D), "--frames",
                          "50", "--json")
    assert code == 0, err
    r = json.loads(out)
    m = r["motion"]
    assert r["params"]["markers"] == 51 and r["params"]["markers_rate"] == 100.0
    assert m["markers"] == 51 and m["frames_per_pass"] == 580 and m["gaps"] == read_take(str(C3D)).gaps
    assert m["sigma_used"] == r["params"]["sigma"] == pytest.approx(m["sigma_from_take_m"], abs=1e-6)
    assert 0 < m["prediction_error_p50_m"] < m["prediction_error_p99_m"] < 0.1
    assert r["reconstructable"] <= 51 and len(r["frames"]) == 50
    # --sigma given: used as is; --rate 50: the take at half rate (290 frames a pass).
    code, out, err = _cli("simulate", "--cameras", "8", "--markers-from", str(C3D), "--frames",
                          "5", "--sigma", "0.05", "--rate", "50", "--json")
    assert code == 0, err
    m = json.loads(out)["motion"]
    assert m["sigma_used"] == 0.05 and m["frames_per_pass"] == 290 and m["rate_hz"] == 50.0


@pytest.mark.parametrize("argv,why", [
    (["--frames", "600"], "--frames 600 is longer than the take (580 frames at 100 Hz"),
    (["--markers", "10"], "--markers 10 conflicts with --markers-from"),
    (["--markers-transform", "1,2"], "--markers-transform"),
    (["--rate", "-5"], "--rate must be"),
])
def test_simulate_markers_from_bad_input_is_one_line_exit_2(argv, why):
    r = subprocess.run([sys.executable, "-m", "camsel_cli.cli", "simulate", "--markers-from", str(C3D),
                        *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and why in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_experiment_plays_the_take_in_every_world(tmp_path: Path):
    code, out, err = _cli("experiment", "--grid", "small", "--repeats", "1", "--frames", "2",
                          "--jobs", "1", "--markers-from", str(C3D), "--out", str(tmp_path),
                          "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["motion"]["markers"] == 51 and summary["worlds"] == 2   # cameras {6, 10}
    rows = (tmp_path / "runs.csv").read_text().splitlines()
    col = rows[0].split(",").index("markers")
    assert {r.split(",")[col] for r in rows[1:]} == {"51"}
    # What ran is what the summary says: the take's 51 markers, not the grid's 40 and 80.
    assert summary["cells"] == {"markers": [51], "cameras": [6, 10]}
    header = (tmp_path / "summary.md").read_text().splitlines()[2]
    assert header.startswith(f"Grid `small` (markers 51 (the take {C3D}) × cameras 6, 10 × "), header
    code, out, err = _cli("experiment", "--markers-loop", "--out", str(tmp_path / "x"))
    assert code == 2 and "need --markers-from" in err


def test_markers_options_without_a_take_are_refused():
    code, out, err = _cli("simulate", "--markers-loop")
    assert code == 2 and "--markers-loop needs --markers-from" in err


def test_synthetic_params_are_unchanged():
    d = RunParams().as_dict()
    assert not any(k.startswith("markers_") for k in d)
    assert RunParams(**d) == RunParams()
    assert dataclasses.replace(RunParams(), markers_from="x").as_dict()["markers_from"] == "x"


@pytest.mark.integration
async def test_launch_markers_from_equals_simulate(tmp_path: Path):
    from test_distributed import launch_lockstep_equals_simulate
    run_args = ["--cameras", "6", "--markers-from", str(C3D), "--frames", "20", "--seed", "1"]
    full = await launch_lockstep_equals_simulate(tmp_path, run_args, 20, timeout=120)
    assert full["motion"]["markers"] == 51 and full["params"]["markers_from"] == str(C3D)
