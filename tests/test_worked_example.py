"""The README's own-rig walkthrough: the person's take, scaled with its markers by the documented
transform, belongs to the mouse rig; and --marker-radius reaches the world and the run file."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from camsel_cli.cli import main

DATA = Path(__file__).resolve().parent / "data"
# The walkthrough's step 3 (README.md "Your own rig and takes"): the take and its 7 mm markers at
# half size in the mouse rig.
WALK = ["--markers-transform", "0.5", "--marker-radius", "0.0035"]


@pytest.fixture(scope="module")
def mouse(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rig = tmp_path_factory.mktemp("mouse") / "mouse.json"
    assert main(["rig", "--import", str(DATA / "anipose-12cam-calibration.toml"), "--format",
                 "anipose", "--out", str(rig)]) == 0
    return rig


def _simulate(capsys: pytest.CaptureFixture[str], rig: Path, *extra: str) -> dict:
    capsys.readouterr()
    assert main(["simulate", "--rig", str(rig), "--markers-from",
                 str(DATA / "vicon-nexus-51markers-100hz.c3d"), "--frames", "60", "--match", "off",
                 "--json", "--no-progress", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_walkthrough_take_fits_its_rig(mouse: Path, capsys: pytest.CaptureFixture[str]) -> None:
    as_is = _simulate(capsys, mouse)
    walk = _simulate(capsys, mouse, *WALK)
    # as recorded, a person does not fit a mouse rig (and 20 mm markers merge in its close cameras)
    assert as_is["motion"]["samples_outside_volume"] > 0.2 * as_is["motion"]["samples"]
    assert walk["motion"]["samples_outside_volume"] == 0
    assert walk["reconstructable"] > 0.9 * 51 > 2 * as_is["reconstructable"]
    # every reconstructable marker is reconstructed by the tree's last level (SPEC §9)
    assert np.isclose(walk["levels"][-1]["cumulative_share"], 1.0)


def test_smaller_markers_merge_less(capsys: pytest.CaptureFixture[str]) -> None:
    # A merge joins the markers whose image discs overlap: smaller discs overlap a subset of
    # those pairs, so no camera has fewer blobs (and here some have more).
    from sim.simulate import RunParams, frame_source, make_rig

    big = RunParams(cameras=6, markers=300, seed=1)
    small = replace(big, marker_radius=0.002)
    assert small.world_config().marker_radius == 0.002
    rig = make_rig(big)
    a, b = next(frame_source(big, rig)).images, next(frame_source(small, rig)).images
    counts = [(a.blobs(j).shape[0], b.blobs(j).shape[0]) for j in range(6)]
    assert all(n_big <= n_small for n_big, n_small in counts)
    assert sum(n_small for _, n_small in counts) > sum(n_big for n_big, _ in counts)


def test_marker_radius_is_in_the_run_file_and_checked(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    from camsel.runspec import RunSpec

    args = ["launch", "--prepare", "--cameras", "4", "--markers", "10", "--run-id", "rr"]
    assert main([*args, "--marker-radius", "0.004", "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    spec = RunSpec.load(tmp_path / "a" / "run.json")
    assert spec.params.marker_radius == 0.004
    # a run at the default writes the file as before (no new key)
    assert "marker_radius" not in json.loads((tmp_path / "b" / "run.json").read_text())["params"]
    capsys.readouterr()
    assert main(["simulate", "--marker-radius", "0"]) == 2
    assert capsys.readouterr().err == "camsel simulate: error: --marker-radius must be > 0, got 0.0\n"
