"""`camsel simulate --out DIR` writes DIR/truth.c3d and DIR/markers.c3d (sim.c3d), read back here
with ezc3d's own reader and checked against the world made again from the run's seed."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from camsel_cli.cli import main
from sim.c3d import RunC3D, marker_labels
from sim.reconstruct import DUPLICATE, GHOST
from sim.simulate import RunParams, frame_source, make_rig

DATA = Path(__file__).parent / "data"
RADIUS_MM = 20.0  # the true-positive tolerance: the markers' radius (SPEC §5)


def standard_words(path: Path, frames: int, n_points: int) -> tuple[np.ndarray, float]:
    """Each point's fourth word (F, P) int and the header's scale factor, read from the bytes as
    the C3D standard lays out an Intel float file without analog data (header words 7-8: the
    scale; word 9: the data's first 512-byte block; 4 float32 per point per frame)."""
    raw = path.read_bytes()
    scale = struct.unpack_from("<f", raw, 12)[0]
    start = 512 * (struct.unpack_from("<H", raw, 16)[0] - 1)
    data = np.frombuffer(raw, "<f4", count=frames * n_points * 4, offset=start)
    return data.reshape(frames, n_points, 4)[:, :, 3].astype(np.int32), scale


def read(path: Path) -> dict:
    """points (F, P, 3) mm with NaN where invalid, labels, rate, units and the header's frame
    count from ezc3d; residuals (F, P) mm (−1 invalid) from the standard's low byte."""
    c = ezc3d.c3d(str(path))
    xyz = c["data"]["points"][:3].transpose(2, 1, 0).copy()
    point = c["parameters"]["POINT"]
    h = c["header"]["points"]
    F, P = xyz.shape[:2]
    word, scale = standard_words(path, F, P)
    assert np.isclose(scale, point["SCALE"]["value"][0]) and scale < 0  # float, header = param
    res = np.where(word < 0, -1.0, (word & 0xFF) * abs(scale))
    assert (np.isnan(xyz).any(axis=2) == (word < 0)).all()  # ezc3d's gaps are the invalid words
    return {"xyz": xyz, "res": res, "scale": abs(scale), "labels": list(point["LABELS"]["value"]),
            "rate": float(point["RATE"]["value"][0]), "units": point["UNITS"]["value"][0],
            "frames": h["last_frame"] - h["first_frame"] + 1}


def world_truth(out: Path) -> list[np.ndarray]:
    """Every frame's true markers (M, 3) m, made again from results.json's parameters."""
    results = json.loads((out / "results.json").read_text())
    params = RunParams(**results["params"])
    frames = frame_source(params, make_rig(params))
    return [next(frames) for _ in range(params.frames)]


def run(out: Path, *extra: str) -> dict:
    assert main(["simulate", "--cameras", "6", "--markers", "30", "--frames", "4", "--seed", "3",
                 "--out", str(out), "--no-progress", "--json", *extra]) == 0
    return json.loads((out / "results.json").read_text())


def test_truth_and_markers_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = run(tmp_path, "--rate", "60")
    capsys.readouterr()
    truth, rebuilt = read(tmp_path / "truth.c3d"), read(tmp_path / "markers.c3d")
    labels = [f"M{i:03d}" for i in range(30)]
    for f in (truth, rebuilt):
        assert f["frames"] == 4 and f["rate"] == 60.0 and f["units"] == "mm"
        assert f["xyz"].shape[0] == 4
    assert truth["labels"] == labels and rebuilt["labels"][:30] == labels
    extra = rebuilt["labels"][30:]
    ghosts = [lb for lb in extra if lb.startswith("GHOST_")]
    assert ghosts == [f"GHOST_{k + 1}" for k in range(len(ghosts))]
    assert all(lb.startswith(("GHOST_", "DUP_")) for lb in extra)
    frames = world_truth(tmp_path)
    tp, gh = [], []
    for t, frame in enumerate(frames):
        mm = frame.truth * 1e3
        assert np.allclose(truth["xyz"][t], mm, atol=1e-3, equal_nan=True)  # float32 in the file
        pts = rebuilt["xyz"][t]
        have = ~np.isnan(pts).any(axis=1)
        # A marker's slot holds a point within the tolerance of that true marker.
        d = np.linalg.norm(pts[:30][have[:30]] - mm[have[:30]], axis=1)
        assert d.size and (d <= RADIUS_MM).all()
        # A ghost has no true marker that near; a duplicate has one.
        present = mm[~np.isnan(mm).any(axis=1)]
        for k, lb in enumerate(extra):
            if have[30 + k]:
                near = np.linalg.norm(present - pts[30 + k], axis=1).min()
                assert (near > RADIUS_MM) == lb.startswith("GHOST_")
        tp.append(have[:30].sum())
        gh.append(sum(have[30 + k] for k, lb in enumerate(extra) if lb.startswith("GHOST_")))
    # The file's counts are the run's scores.
    tree = results["reconstruction"]["tree"]
    assert np.isclose(np.mean(tp), tree["true_positives"])
    assert np.isclose(np.mean(gh), tree["ghosts"])
    assert results["c3d"] == {"rate_hz": 60.0, "units": "mm", "files": ["truth.c3d", "markers.c3d"]}


def test_noise_free_markers_are_the_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """No pixel noise, dropout or spurious blob: every marker seen by >= 2 cameras comes back
    within 0.1 mm in its own slot, and no ghost slot holds a point."""
    run(tmp_path, "--pixel-noise", "0", "--dropout", "0", "--spurious", "0")
    capsys.readouterr()
    rebuilt = read(tmp_path / "markers.c3d")
    assert rebuilt["rate"] == 120.0  # the default rate
    for t, frame in enumerate(world_truth(tmp_path)):
        seen = frame.images.observed.sum(axis=0) >= 2
        pts = rebuilt["xyz"][t]
        assert not np.isnan(pts[:30][seen]).any()
        assert np.abs(pts[:30][seen] - frame.truth[seen] * 1e3).max() < 0.1
        ghost = [k for k, lb in enumerate(rebuilt["labels"]) if lb.startswith("GHOST_")]
        assert np.isnan(pts[ghost]).all()


def test_match_off_writes_only_the_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run(tmp_path)
    results = run(tmp_path, "--match", "off")
    capsys.readouterr()
    assert (tmp_path / "truth.c3d").is_file() and not (tmp_path / "markers.c3d").exists()
    # The earlier run's files went to previous/ with its results.
    assert (tmp_path / "previous" / "markers.c3d").is_file()
    assert results["c3d"]["files"] == ["truth.c3d"]


def test_a_take_keeps_its_labels_rate_and_gaps(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    rig = tmp_path / "mouse.json"
    assert main(["rig", "--import", str(DATA / "anipose-12cam-calibration.toml"), "--format",
                 "anipose", "--out", str(rig)]) == 0
    take = DATA / "vicon-nexus-51markers-100hz.c3d"
    out = tmp_path / "run"
    assert main(["simulate", "--rig", str(rig), "--markers-from", str(take), "--frames", "3",
                 "--out", str(out), "--no-progress", "--json"]) == 0
    capsys.readouterr()
    from sim.motion import read_take

    labels = list(read_take(str(take)).labels)
    truth = read(out / "truth.c3d")
    assert truth["labels"] == labels and truth["rate"] == 100.0 and truth["frames"] == 3
    assert read(out / "markers.c3d")["labels"][:len(labels)] == labels
    for t, frame in enumerate(world_truth(out)):
        assert np.allclose(truth["xyz"][t], frame.truth * 1e3, atol=1e-3, equal_nan=True)


def test_slots_of_a_hand_made_run(tmp_path: Path) -> None:
    """Two frames: frame 0 one true positive of marker 1, two ghosts and a duplicate; frame 1
    nothing rebuilt. Ghost slots are as many as the most ghosts of a frame."""
    acc = RunC3D(2, 3, marker_labels(3))
    truth = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [np.nan] * 3])
    points = np.array([[1.001, 0.0, 1.0], [3.0, 3.0, 1.0], [4.0, 3.0, 1.0], [1.01, 0.0, 1.0]])
    acc.add(truth, {"points": points, "assigned": np.array([1, GHOST, GHOST, DUPLICATE]),
                    "residual_mm": np.array([0.5, 1.0, 9.0, 0.25])})
    acc.add(truth, {"points": np.zeros((0, 3)), "assigned": np.zeros(0, np.int64),
                    "residual_mm": np.zeros(0)})
    acc.write(tmp_path, 100.0)
    f = read(tmp_path / "markers.c3d")
    assert f["labels"] == ["M000", "M001", "M002", "GHOST_1", "GHOST_2", "DUP_1"]
    want0 = np.array([[np.nan] * 3, [1001, 0, 1000], [np.nan] * 3, [3000, 3000, 1000],
                      [4000, 3000, 1000], [1010, 0, 1000]])
    assert np.allclose(f["xyz"][0], want0, equal_nan=True)
    assert np.isnan(f["xyz"][1]).all()
    # Residuals in steps of the scale (largest coordinate 4000 mm / 32000); invalid samples -1.
    assert np.isclose(f["scale"], 4000 / 32000)
    assert np.allclose(f["res"][0], [-1, 0.5, -1, 1.0, 9.0, 0.25], atol=0.07)
    assert (f["res"][1] == -1).all()
    t = read(tmp_path / "truth.c3d")
    assert np.allclose(t["xyz"][1], truth * 1e3, equal_nan=True)


def test_frames_put_in_any_order_write_the_same_files(tmp_path: Path) -> None:
    """A take's frames come out of order (a frame's points after a later frame's tree): put in
    reverse order, the truth of one put before its points, they write the files that adding
    them in order writes; a frame never put is a gap, and ``frames`` cuts the files there."""
    rng = np.random.default_rng(4)
    frames = []
    for _ in range(4):
        truth = rng.uniform(-1, 1, (3, 3))
        pts = truth[[0, 2]] + 1e-4
        frames.append((truth, {"points": np.r_[pts, [[5.0, 5, 5]]],
                               "assigned": np.array([0, 2, GHOST]),
                               "residual_mm": np.array([0.1, 0.2, 3.0])}))
    ordered, shuffled = RunC3D(5, 3, marker_labels(3)), RunC3D(5, 3, marker_labels(3))
    for truth, fp in frames:
        ordered.add(truth, fp)
    for t in (3, 1, 2, 0):
        if t == 1:  # its tree's truth first, its points after
            shuffled.put(t, frames[t][0], None)
        shuffled.put(t, *frames[t])
        shuffled.put(t, frames[t][0], None)  # a truth put again keeps the points
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    ordered.write(tmp_path / "a", 100.0, frames=5)
    assert shuffled.n == 4  # the files' default length: up to the highest frame put
    shuffled.write(tmp_path / "b", 100.0, frames=5)
    for name in ("truth.c3d", "markers.c3d"):
        a, b = read(tmp_path / "a" / name), read(tmp_path / "b" / name)
        assert a["labels"] == b["labels"] and a["xyz"].shape == b["xyz"].shape == (
            5, len(a["labels"]), 3), name
        assert np.array_equal(a["xyz"], b["xyz"], equal_nan=True), name
        assert np.isnan(a["xyz"][4]).all()  # never put: a gap
    ordered.write(tmp_path, 100.0, frames=2)
    assert read(tmp_path / "truth.c3d")["xyz"].shape[0] == 2


def test_labels_past_255_are_read_from_the_continuation_groups() -> None:
    """C3D keeps at most 255 labels in POINT:LABELS and continues in LABELS2, LABELS3, …; a point
    left without one is named by its index."""
    from sim.c3d import point_labels

    first = [f"M{i:03d}" for i in range(255)]
    point = {"LABELS": {"value": [f"{x}  " for x in first]}, "LABELS2": {"value": ["GHOST_1"]}}
    got = point_labels(point, 258)
    assert got[:255] == first and got[255:] == ["GHOST_1", "point 256", "point 257"]
