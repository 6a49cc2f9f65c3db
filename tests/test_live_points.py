"""The live view's reconstructed points: a take that reconstructs (`camsel launch --reconstruct
geometry --view`) shows each frame's points over the truth of the scene drawn, marked as the
replay marks them, and the points the view showed are the take's own markers.c3d afterwards; a
bad points payload is a counted drop of the view."""

from __future__ import annotations

import json
import re
import signal
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from _procs import Procs, wait_until
from test_view import RUN, _scene_payloads, _state

from camsel import wire
from camsel_cli.view import POINTS_KEPT, LiveState

CAMSEL = [sys.executable, "-m", "camsel_cli.cli"]


def _sample(payload: bytes) -> SimpleNamespace:
    """What a Zenoh subscriber hands the view: a sample whose payload has to_bytes()."""
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload))


def _points(frame: int, xyz: np.ndarray) -> bytes:
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    p = xyz.shape[0]
    return wire.encode(wire.make("points", RUN, frame, n_cameras=3, mode="geometry", points=xyz,
                                 n_rays=np.full(p, 2), residual_mm=np.ones(p), ray_tests=p,
                                 reconstruct_ms=0.1, missing=[]))


def test_points_are_marked_on_their_scene_and_bad_ones_are_counted_drops() -> None:
    with_rig, plain = _scene_payloads()  # frames 3 then 4: truth rows 0..4 = arange(15), 3 cams
    state = LiveState(RUN, radius=0.02)
    state.on_scene(with_rig)
    # Frame 3's points before its scene is replaced: one on marker 0 (1 mm off), one far (ghost),
    # one 5 mm from marker 0 (a duplicate); marker 1 and 4, seen by 2+ cameras, are missed.
    state.on_points(_sample(_points(3, [[0.001, 1.0, 2.0], [50.0, 50.0, 50.0], [0.005, 1.0, 2.0]])))
    assert state.snapshot()["scene"]["points"] is None  # drawn by the scene poller, not Zenoh's thread
    state.attach_points()
    shown = state.snapshot()["scene"]
    assert shown["frame"] == 3
    p = shown["points"]
    assert p["ghosts"] == [1] and p["duplicates"] == [2] and p["missed"] == [1, 4], p
    assert p["counts"] == {"true_positives": 1, "ghosts": 1, "duplicates": 1, "missed": 2}
    names = {t.get("uid"): t["name"] for t in shown["fig"]["data"]}
    assert names["points-ghosts"] == "ghosts (1)" and names["points-missed"] == "missed (2)"
    # The next frame's scene comes before its points: drawn without, then with them.
    state.on_scene(plain)
    assert state.snapshot()["scene"]["frame"] == 4 and state.snapshot()["scene"]["points"] is None
    state.on_points(_sample(_points(4, [[3.0, 4.0, 5.0]])))
    state.attach_points()
    p = state.snapshot()["scene"]["points"]
    assert p["counts"]["true_positives"] == 1 and p["xyz"] == [[3.0, 4.0, 5.0]]

    msg = wire.decode(_points(5, [[0.0, 1.0, 2.0]]))
    for payload in (b"\xc1 not msgpack", _points(6, [[0.0, 1.0, 2.0]])[:-4],
                    wire.encode({**msg, "points": np.array([[np.nan, 0.0, 0.0]])}),
                    wire.encode({**msg, "n_rays": np.array([2, 2])})):
        state.on_points(_sample(payload))
    drops = state.snapshot()["drops"]
    assert drops == {"points/decode": 2, "points/nonfinite": 1, "points/shape": 1}, drops
    snap = state.snapshot()
    json.dumps(snap)  # still what the page gets
    assert snap["scene"]["frame"] == 4 and snap["points_in"] == 2
    # Bounded: a long take keeps only the last POINTS_KEPT frames' points.
    for t in range(10, 10 + 3 * POINTS_KEPT):
        state.on_points(_sample(_points(t, [[0.0, 1.0, 2.0]])))
    assert len(state._points) == POINTS_KEPT and min(state._points) == 10 + 2 * POINTS_KEPT


@pytest.mark.integration
def test_launch_view_shows_the_points_of_markers_c3d(tmp_path: Path) -> None:
    """A secured take (the view reads as the operator): the points the view showed for a frame
    are markers.c3d's points of that frame, and their marking its slots (true marker, GHOST_k,
    DUP_k)."""
    from sim.c3d import read_points

    procs = Procs()
    out, log = tmp_path / "take", tmp_path / "launch.log"
    try:
        # The view binds a free port of its own (0), read from launch's line.
        launch = procs.start([*CAMSEL, "launch", "--cameras", "4", "--markers", "20", "--frames",
                              "40", "--rate", "10", "--reconstruct", "geometry", "--run-id",
                              "livepoints", "--view", "--view-port", "0", "--out", str(out)], log=log)
        wait_until(lambda: "camsel launch: live view http" in log.read_text(), 120, "the view's address")
        url = re.search(r"live view (http://127\.0\.0\.1:\d+/)", log.read_text()).group(1)
        seen: dict[int, dict] = {}

        def poll() -> bool:
            try:
                snap = _state(url)
            except OSError:
                return False  # not serving yet
            sc = (snap["live"] or {}).get("scene")
            if sc and sc["points"] is not None:
                seen[sc["frame"]] = sc["points"]
            return (out / "results.json").is_file() and bool(seen)

        wait_until(poll, 120, "a frame's points in the view and the take's end")
        live = _state(url)["live"]
        assert live["drops"] == {} and live["points_in"] > 0, live["drops"]
        # The points follow the scene as it moves on (at 4 scenes a second of a 4 s take).
        assert len(seen) >= 2, sorted(seen)
        # Stopped once the take is over and its view lingers on the replay (a signal before that
        # would cut the take short).
        wait_until(lambda: "its replay stays at " + url in log.read_text(), 60, "the take ending")
        launch.send_signal(signal.SIGTERM)
        assert launch.wait(timeout=30) == 0
    finally:
        assert not procs.stop_all()

    xyz, labels, _ = read_points(out / "markers.c3d")  # metres (the file is in mm)
    kind = np.array(["ghost" if lb.startswith("GHOST_") else "duplicate" if lb.startswith("DUP_")
                     else "marker" for lb in labels])
    for t, p in seen.items():
        valid = ~np.isnan(xyz[t]).any(axis=1)
        want = xyz[t][valid]
        got = np.asarray(p["xyz"], float).reshape(-1, 3)
        assert got.shape == want.shape, (t, got.shape, want.shape)
        # One to one within the view's 0.1 mm rounding and the file's float32 mm.
        d = np.linalg.norm(got[:, None] - want[None], axis=2)
        match = d.argmin(axis=1)
        assert np.unique(match).size == got.shape[0] and (d.min(axis=1) < 2e-4).all(), (t, d.min(1))
        slot = kind[valid][match]
        assert np.flatnonzero(slot == "ghost").tolist() == p["ghosts"], (t, p)
        assert np.flatnonzero(slot == "duplicate").tolist() == p["duplicates"], (t, p)
        assert p["counts"]["true_positives"] == int((slot == "marker").sum())
