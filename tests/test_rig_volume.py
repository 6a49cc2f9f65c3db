"""The world lives in the rig's own volume: markers, the walk, occluders and the partition follow
the rig's ``volume`` (any box, not the default 5 m cube) and its ``origin`` (the min corner)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
from itertools import islice
from pathlib import Path

import numpy as np

from camnode.partition import space_partition
from camsel.config import WorldConfig
from camsel.rigio import load_rig, rig_to_dict, save_rig
from camsel_cli import cli
from sim.frames import FrameSource, rig_rng
from sim.rig import generate_rig

SHIFT = np.array([12.5, -3.25, 0.75])  # exactly representable: shifted coordinates stay exact


def _inside(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool(np.all(points >= lo) and np.all(points <= hi))


def _shifted(rig, o: np.ndarray):
    return dataclasses.replace(rig, T_wc=rig.T_wc + o, origin=np.asarray(o, float))


def _simulate(*args: str) -> dict:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli.main(["simulate", "--json", *args]) == 0
    return json.loads(buf.getvalue())


def test_markers_walk_and_occluders_stay_in_a_small_rigs_volume():
    # A 2 m rig: with the 5 m default cube most markers used to fall outside it.
    rig = generate_rig(20, rig_rng(0), WorldConfig(volume=2.0, near=0.3, far=3.0))
    lo, hi = rig.bounds
    src = FrameSource(rig, 300, seed=1, config=WorldConfig(sigma=0.05), occluders=5)
    frames = list(islice(src, 400))
    assert all(_inside(f.truth, lo, hi) and _inside(f.predictions, lo, hi) for f in frames)
    r = src.occluders[:, 3]
    assert _inside(src.occluders[:, :3], lo + r[:, None], hi - r[:, None])
    # The walk really moves (inside is not trivially true of markers that stay put).
    assert np.abs(frames[-1].truth - frames[0].truth).max() > 0.3


def test_an_off_origin_rig_is_the_same_world_translated(tmp_path: Path):
    rig = generate_rig(12, rig_rng(3), WorldConfig(volume=3.0, voxel=0.25, near=0.5, far=4.0))
    moved = _shifted(rig, SHIFT)
    lo, hi = moved.bounds
    np.testing.assert_array_equal(lo, SHIFT)
    # Visibility does not depend on where the world frame is: the same voxel sets.
    np.testing.assert_array_equal(space_partition(moved), space_partition(rig))
    a = list(islice(FrameSource(rig, 200, seed=4), 60))
    b = list(islice(FrameSource(moved, 200, seed=4), 60))
    for fa, fb in zip(a, b, strict=True):
        assert _inside(fb.truth, lo, hi)
        np.testing.assert_allclose(fb.truth, fa.truth + SHIFT, rtol=0, atol=1e-9)
    # The file keeps the origin; a rig at the world origin writes none (old files unchanged).
    assert "origin" not in rig_to_dict(rig)
    save_rig(moved, tmp_path / "moved.json")
    assert load_rig(tmp_path / "moved.json").same_as(moved)
    # `camsel simulate` on the off-origin rig file reconstructs what it does on the original.
    save_rig(rig, tmp_path / "rig.json")
    run = ["--markers", "150", "--frames", "20", "--seed", "4"]
    want = _simulate("--rig", str(tmp_path / "rig.json"), *run)
    got = _simulate("--rig", str(tmp_path / "moved.json"), *run)
    assert got["reconstructable"] == want["reconstructable"]
    for lg, lw in zip(got["levels"], want["levels"], strict=True):
        assert abs(lg["rate"] - lw["rate"]) <= 0.02, (lg, lw)


def test_an_old_rig_file_without_origin_loads_at_the_world_origin(tmp_path: Path):
    rig = generate_rig(6, rig_rng(0))
    data = rig_to_dict(rig)
    (tmp_path / "old.json").write_text(json.dumps(data))
    np.testing.assert_array_equal(load_rig(tmp_path / "old.json").origin, np.zeros(3))


def _run(*args: str) -> tuple[int, str]:
    """`camsel ARGS` in-process: (exit code, stderr)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(list(args))
    return code, err.getvalue()


def test_a_rig_left_in_centimetres_or_with_transposed_rotations_is_warned(tmp_path: Path):
    rig = generate_rig(8, rig_rng(2))
    cm = dataclasses.replace(rig, T_wc=rig.T_wc * 100.0)  # translations in cm, the rest in m
    tr = dataclasses.replace(rig, R_wc=np.ascontiguousarray(np.transpose(rig.R_wc, (0, 2, 1))))
    seen_tr = space_partition(tr).any(axis=1)  # the independent count of blind cameras
    assert not seen_tr.all()
    for name, bad, blind in (("cm", cm, 8), ("transposed", tr, int((~seen_tr).sum()))):
        path = tmp_path / f"{name}.json"
        save_rig(bad, path)
        run = ["--rig", str(path), "--markers", "20", "--frames", "2"]
        code, err = _run("simulate", *run)
        assert code == 0
        assert f"{blind} of 8 camera(s) see no voxel" in err, err
        code, err = _run("simulate", *run, "--strict")
        assert code == 2 and len(err.strip().splitlines()) == 1 and "(--strict)" in err, err
        code, err = _run("costs", "--rig", str(path), "--strict")
        assert code == 2, err
    # A good rig prints nothing and passes --strict.
    save_rig(rig, tmp_path / "good.json")
    assert _run("simulate", "--rig", str(tmp_path / "good.json"), "--markers", "20", "--frames",
                "2", "--strict") == (0, "")


def test_a_volume_no_camera_pair_overlaps_is_warned(tmp_path: Path):
    # One camera twice, one seeing only the near half of its depth range, the other only the far.
    pair = generate_rig(4, rig_rng(0)).subset([0, 0])
    pair = dataclasses.replace(pair, near=np.array([0.5, 2.6]), far=np.array([2.4, 6.0]))
    part = space_partition(pair)
    assert part.any(axis=1).all() and not (part[0] & part[1]).any()
    save_rig(pair, tmp_path / "pair.json")
    code, err = _run("simulate", "--rig", str(tmp_path / "pair.json"), "--markers", "20",
                     "--frames", "2")
    assert code == 0 and "no voxel of the volume is seen by two cameras" in err, err
