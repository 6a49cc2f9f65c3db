"""`camsel record`: a run as a Rerun recording, read back with Rerun's own reader."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from camsel_cli.cli import main

rr_chunk = pytest.importorskip("rerun.chunk")


def read_back(path: Path) -> dict[str, dict[int | None, list]]:
    """entity → frame (None for static rows) → the rows' component values, from the .rrd."""
    out: dict[str, dict[int | None, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in rr_chunk.RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        values = [n for n in names if ":" in n]
        frames = batch.column("frame").to_pylist() if "frame" in names else [None] * batch.num_rows
        for i, t in enumerate(frames):
            out[str(chunk.entity_path)][t].append({n: batch.column(n)[i].as_py() for n in values})
    return out


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    assert main(["simulate", "--cameras", "6", "--markers", "30", "--frames", "4", "--seed", "3",
                 "--out", str(out), "--no-progress"]) == 0
    return out


def test_the_recording_holds_the_run(sim_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from sim.simulate import RunParams, frame_source

    capsys.readouterr()
    assert main(["record", str(sim_run), "--json"]) == 0
    held = json.loads(capsys.readouterr().out)
    assert held == {"frames": 4, "cameras": 6, "path": str(sim_run / "take.rrd")}
    data = read_back(sim_run / "take.rrd")
    rig = json.loads((sim_run / "rig.json").read_text())
    results = json.loads((sim_run / "results.json").read_text())
    names = [f"cam{j}" for j in range(6)]  # a generated rig: cameras named by id
    for name in names:
        assert list(data[f"/world/cameras/{name}"]) == [None]  # static pose
        assert set(data[f"/world/cameras/{name}/image/blobs"]) == {0, 1, 2, 3}
    # Each camera's pose and pinhole are the rig file's.
    pose = data["/world/cameras/cam2"][None][0]
    assert np.allclose(pose["Transform3D:translation"], rig["cameras"][2]["T_wc"])
    pinhole = data["/world/cameras/cam2/image"][None][0]
    K = np.asarray(pinhole["Pinhole:image_from_camera"]).reshape(3, 3).T  # stored column-major
    assert np.allclose(K, rig["cameras"][2]["K"])
    # The markers and blobs are the run's world: the same seed's frames, made again here.
    world = frame_source(RunParams(**results["params"]), _load(sim_run))
    for t in range(4):
        frame = next(world)
        truth = np.asarray(data["/world/markers/truth"][t][0]["Points3D:positions"])
        assert truth.shape == (30, 3) and np.allclose(truth, frame.truth, atol=1e-6)
        blobs = np.asarray(data["/world/cameras/cam4/image/blobs"][t][0]["Points2D:positions"])
        assert np.allclose(blobs.reshape(-1, 2), frame.images.blobs(4), atol=1e-3)
        # The reconstructed points are the run's markers.c3d (read here with ezc3d itself):
        # its slots that hold a point, each labelled by its slot.
        c3d = ezc3d.c3d(str(sim_run / "markers.c3d"))
        xyz = c3d["data"]["points"][:3, :, t].T / 1e3
        have = c3d["data"]["meta_points"]["residuals"][0, :, t] >= 0
        rebuilt = data["/world/markers/reconstructed"][t][0]
        assert np.allclose(np.reshape(rebuilt["Points3D:positions"], (-1, 3)), xyz[have],
                           atol=1e-6)
        labels = c3d["parameters"]["POINT"]["LABELS"]["value"]
        assert rebuilt["Points3D:labels"] == [lb for lb, h in zip(labels, have, strict=True) if h]
        # The frame's scores, per frame: its true positives fill the true markers' slots of
        # markers.c3d (the first 30), its ghosts the GHOST_ slots.
        def score(key: str, t: int = t) -> float:
            return np.ravel(data[f"/metrics/points/{key}"][t][0]["Scalars:scalars"])[0]
        assert score("true_positives") == have[:30].sum() > 0
        assert score("ghosts") == sum(h for lb, h in zip(labels, have, strict=True)
                                      if lb.startswith("GHOST_"))
        assert score("missed") == results["frames"][t]["reconstruction"]["tree"]["missed"]
    # One line per merge of two groups: level 0's pairs join camera centres.
    tree0 = results["trees"][0]["levels"][0]
    pairs = [g["cameras"] for g in tree0 if len(g["children"]) == 2]
    strips = data["/world/tree/level_0"][0][0]["LineStrips3D:strips"]
    centres = np.asarray([c["T_wc"] for c in rig["cameras"]])
    assert len(strips) == len(pairs)
    for strip, (a, b) in zip(strips, pairs, strict=True):
        assert np.allclose(strip, [centres[a], centres[b]], atol=1e-6)
    # Offline every frame is kept; the per-level shares are results.json's.
    kept = [data["/metrics/kept"][t][0]["Scalars:scalars"] for t in range(4)]
    assert np.allclose(np.ravel(kept), [1, 2, 3, 4])
    share = results["frames"][3]["levels"][0]["cumulative_share"]
    assert np.isclose(np.ravel(data["/metrics/reconstructed/level_0"][3][0]["Scalars:scalars"])[0], share)


def _load(run: Path):
    from camsel.rigio import load_rig

    return load_rig(run / "rig.json")


def test_bad_inputs_are_one_line_errors(sim_run: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["record", str(tmp_path / "none")]) == 2
    assert main(["record", str(tmp_path)]) == 2  # a folder that is no run
    assert main(["record", str(sim_run), "--out", str(tmp_path / "x.txt")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 3 and all(line.startswith("camsel record: error:") for line in err)
    assert not (tmp_path / "x.txt").exists()


def _plain(data: dict) -> dict:
    """Every entity's rows but the recording's own properties (its start time)."""
    return {e: dict(rows) for e, rows in data.items() if e != "/__properties"}


def test_simulate_record_writes_camsel_records_recording(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["simulate", "--cameras", "5", "--markers", "20", "--frames", "3", "--seed", "7",
                 "--out", str(out), "--record", str(tmp_path / "rec" / "take.rrd"),
                 "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert f"recording of 3 frames and 5 cameras -> {tmp_path / 'rec' / 'take.rrd'}" in err
    data = read_back(tmp_path / "rec" / "take.rrd")
    assert {f"/world/cameras/cam{j}/image/blobs" for j in range(5)} <= set(data)
    assert set(data["/world/markers/truth"]) == {0, 1, 2}
    # the option is the command: camsel record over the same folder writes the same entities
    assert main(["record", str(out), "--out", str(tmp_path / "again.rrd")]) == 0
    assert _plain(data) == _plain(read_back(tmp_path / "again.rrd"))


def test_simulate_record_without_out_is_the_same_run_and_recording(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """No --out: the recording is made from a temporary folder, removed afterwards; the run
    printed and recorded is the one --out writes."""
    import tempfile

    run = ["simulate", "--cameras", "4", "--markers", "12", "--frames", "3", "--seed", "4",
           "--no-progress", "--json"]
    before = set(Path(tempfile.gettempdir()).glob("camsel-simulate-*"))
    assert main([*run, "--record", str(tmp_path / "alone.rrd")]) == 0
    alone = capsys.readouterr()
    assert set(Path(tempfile.gettempdir()).glob("camsel-simulate-*")) == before  # removed
    assert alone.err.splitlines() == [
        f"camsel simulate: recording of 3 frames and 4 cameras -> {tmp_path / 'alone.rrd'} "
        f"(open it with: rerun {tmp_path / 'alone.rrd'})"]
    assert main([*run]) == 0
    # the same run (but for its measured times), and no c3d files named: they are gone
    assert _untimed(json.loads(alone.out)) == _untimed(json.loads(capsys.readouterr().out))
    assert main([*run, "--out", str(tmp_path / "run"), "--record", str(tmp_path / "out.rrd")]) == 0
    assert _plain(read_back(tmp_path / "alone.rrd")) == _plain(read_back(tmp_path / "out.rrd"))


def _untimed(doc: object) -> object:
    """``doc`` without its wall-clock measurements (the ``ms`` keys)."""
    if isinstance(doc, dict):
        return {k: _untimed(v) for k, v in doc.items() if k != "ms"}
    return [_untimed(v) for v in doc] if isinstance(doc, list) else doc


def test_a_record_that_cannot_be_written_is_refused_before_the_take(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["simulate", "--cameras", "3", "--markers", "5", "--record",
                 str(tmp_path / "take.txt"), "--out", str(out)]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"camsel simulate: error: --record must name a .rrd file, got '{tmp_path / 'take.txt'}'"]
    assert not out.exists()  # nothing was run


def _as_cut_short(run: Path, dest: Path, played: int, status: str, reason: str) -> Path:
    """A copy of simulate run ``run`` as a take that ``status`` after ``played`` frames: its
    per-frame lines of those frames in frames.jsonl (as the sim streams them), results.json
    saying so."""
    import shutil

    shutil.copytree(run, dest)
    results = json.loads((dest / "results.json").read_text())
    with open(dest / "frames.jsonl", "w") as f:
        for e in results["frames"][:played]:
            f.write(json.dumps(e) + "\n")
    results.update(status=status, reason=reason)
    (dest / "results.json").write_text(json.dumps(results))
    return dest


def test_a_take_cut_short_records_the_frames_it_played(
        sim_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from camsel_cli.commands.record import record_take

    take = _as_cut_short(sim_run, tmp_path / "take", 2, "cut_short", "interrupted by SIGTERM")
    rec = tmp_path / "take.rrd"
    args = argparse.Namespace(record=str(rec), no_progress=True, json=False)
    held = record_take(args, take, "launch", complete=False)
    assert held == {"frames": 2, "cameras": 6, "path": str(rec), "status": "cut_short",
                    "take_frames": 4}
    assert capsys.readouterr().err.splitlines() == [
        f"camsel launch: recording of 2 frames of the 4 the take was to play (it was cut short) "
        f"and 6 cameras -> {rec} (open it with: rerun {rec})"]
    data = read_back(rec)
    assert set(data["/world/markers/truth"]) == {0, 1}  # frames 2 and 3 were not played
    assert set(data["/world/cameras/cam0/image/blobs"]) == {0, 1}
    assert main(["record", str(sim_run), "--out", str(tmp_path / "whole.rrd")]) == 0
    whole = read_back(tmp_path / "whole.rrd")  # the frames played are the whole run's first
    for t in (0, 1):
        assert data["/world/markers/truth"][t] == whole["/world/markers/truth"][t]


@pytest.mark.parametrize(("lines", "results", "message"), [
    (0, True, "the take played no frame before it ended (sim failed (exit 1))"),
    (None, False, "the take ended before it played a frame"),
])
def test_a_take_that_played_nothing_says_no_recording_was_written(
        sim_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], lines: int | None,
        results: bool, message: str) -> None:
    import argparse

    from camsel_cli.commands.record import record_take

    take = _as_cut_short(sim_run, tmp_path / "take", lines or 0, "failed", "sim failed (exit 1)")
    doc = json.loads((take / "results.json").read_text())
    doc.pop("frames")  # a failed take's results.json has no per-frame lines (launch)
    (take / "results.json").write_text(json.dumps(doc))
    if not results:  # start-up failed: no results.json at all
        (take / "results.json").unlink()
    rec = tmp_path / "take.rrd"
    args = argparse.Namespace(record=str(rec), no_progress=True, json=False)
    assert record_take(args, take, "launch", complete=False) is None
    assert capsys.readouterr().err.splitlines() == [f"camsel launch: no recording written: {message}"]
    assert not rec.exists()
    if results:  # camsel record over the same folder: the same words, as its one-line error
        assert main(["record", str(take), "--out", str(rec)]) == 2
        assert capsys.readouterr().err.splitlines() == [f"camsel record: error: {message}"]
        assert not rec.exists()


@pytest.mark.integration
def test_launch_cut_short_by_sigterm_records_what_it_played(tmp_path: Path) -> None:
    import signal

    from test_faults import Take

    rec = tmp_path / "take.rrd"
    take = Take(tmp_path / "take", "--cameras", "3", "--markers", "10", "--seed", "2", "--pace",
                "lockstep", "--frames", "100000", "--record", str(rec), "--no-progress")
    try:
        take.wait_trees(5)
        take.proc.send_signal(signal.SIGTERM)
        code, full = take.finish()
    finally:
        take.close()
    assert code == 128 + signal.SIGTERM and full["status"] == "cut_short"
    take_ = full["latency"]["take"]
    played = take_["total"] - take_["skipped_by_reason"]["stopped"]  # the sim's own count
    assert played >= 5
    err = "".join(take.err).splitlines()
    assert (f"camsel launch: recording of {played} frames of the 100000 the take was to play "
            f"(it was cut short) and 3 cameras -> {rec} (open it with: rerun {rec})") in err, err
    data = read_back(rec)
    assert set(data["/world/markers/truth"]) == set(range(played))
    assert {f"/world/cameras/cam{j}" for j in range(3)} <= set(data)


@pytest.mark.integration
def test_launch_record_holds_the_take(tmp_path: Path, procs) -> None:  # noqa: ANN001 (fixture)
    import sys

    out, rec = tmp_path / "take", tmp_path / "take.rrd"
    launch = procs.start([sys.executable, "-m", "camsel_cli.cli", "launch", "--cameras", "3",
                          "--markers", "20", "--rate", "10", "--frames", "6", "--pace", "lockstep",
                          "--out", str(out), "--record", str(rec), "--no-progress"],
                         log=tmp_path / "launch.log")
    assert launch.wait(timeout=180) == 0, (tmp_path / "launch.log").read_text()[-2000:]
    assert f"recording of 6 frames and 3 cameras -> {rec}" in (tmp_path / "launch.log").read_text()
    data = read_back(rec)
    results = json.loads((out / "results.json").read_text())
    assert set(data["/world/markers/truth"]) == set(range(6))
    assert {f"/world/cameras/cam{j}" for j in range(3)} <= set(data)
    # each frame's latency is its tree's arrival at the sim after its due time (results' raw stamps)
    raw = results["raw"]
    expect = {raw["first_frame"] + i: (rx - due) / 1e6
              for i, (due, rx) in enumerate(zip(raw["due_ns"], raw["tree_rx_ns"], strict=True)) if rx > 0}
    assert expect and set(data["/metrics/latency_ms"]) == set(expect)
    for t, rows in data["/metrics/latency_ms"].items():
        assert np.isclose(rows[0]["Scalars:scalars"][0], expect[t])
    kept = data["/metrics/kept"][5][0]["Scalars:scalars"][0]
    assert kept == results["latency"]["take"]["kept"]


def test_launch_refuses_a_record_it_could_not_write_before_the_take(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "take"
    assert main(["launch", "--cameras", "2", "--markers", "5", "--frames", "2", "--out", str(out),
                 "--record", str(tmp_path / "take.mp4")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"camsel launch: error: --record must name a .rrd file, got "
                   f"'{tmp_path / 'take.mp4'}'"]
    assert not out.exists()  # nothing started, nothing written


@pytest.mark.parametrize("started", [True, False])
def test_a_failed_launch_records_what_it_played_only_if_the_take_started(
        sim_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch, started: bool) -> None:
    """A take that fails after playing 3 frames records them, then its error; one refused
    before it started records nothing, though its --out holds an older run."""
    from camsel.errors import InputError
    from camsel_cli.commands import launch

    take = _as_cut_short(sim_run, tmp_path / "take", 3, "failed", "sim failed (exit 1)")
    rec = tmp_path / "take.rrd"

    def failing(args) -> int:  # noqa: ANN001 — what launch() does when the sim fails
        args.take_started = started
        raise InputError(f"sim failed (exit 1); see {take / 'logs'}")

    monkeypatch.setattr(launch, "_take", failing)
    assert main(["launch", "--out", str(take), "--record", str(rec), "--no-progress"]) == 2
    err = capsys.readouterr().err.splitlines()
    fail = f"camsel launch: error: sim failed (exit 1); see {take / 'logs'}"
    if started:
        assert err == [f"camsel launch: recording of 3 frames of the 4 the take was to play (it "
                       f"failed) and 6 cameras -> {rec} (open it with: rerun {rec})", fail]
        assert set(read_back(rec)["/world/markers/truth"]) == {0, 1, 2}
    else:
        assert err == [fail] and not rec.exists()
