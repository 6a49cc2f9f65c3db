"""`camsel view`: a live page of a real take (a small real-time `camsel launch`), over HTTP and
server-sent events, in a real headless chromium (Debian's, driven by Selenium), and a take started
and stopped from its form; every process started is gone at the end. The sim's scene reply is
checked against the evaluation on hand-built and offline frames, and bad replies are counted
drops of the view."""

from __future__ import annotations

import json
import re
import signal
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from _procs import Procs, alive, first_line, group_alive, wait_until
from conftest import finish_page, headless_chrome
from hypothesis import given, settings
from hypothesis import strategies as st

from camsel import wire
from camsel.zconf import client_config, free_port
from camsel_cli.view import LiveState
from sim.evaluate import evaluate_tree, present_markers
from sim.node import scene_message

pytestmark = pytest.mark.integration

RUN, N_CAMERAS, HZ = "viewtest", 4, 4.0
CAMSEL = [sys.executable, "-m", "camsel_cli.cli"]


def _get(url: str, timeout: float = 10.0) -> tuple[int, str, str]:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, r.headers.get("Content-Type", ""), r.read().decode()


def _post(url: str, body: bytes, timeout: float = 90.0) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=body, method="POST",
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _state(url: str) -> dict:
    return json.loads(_get(url + "state")[2])


@pytest.fixture(scope="module")
def view(tmp_path_factory: pytest.TempPathFactory):
    """A running take and a view of it: yields (url, view process, take dir); stops both."""
    tmp = tmp_path_factory.mktemp("view")
    procs = Procs()
    take = tmp / "take"
    launch = procs.start([*CAMSEL, "launch", "--cameras", str(N_CAMERAS), "--markers", "30",
                          "--rate", "10", "--frames", "100000", "--run-id", RUN, "--out", str(take),
                          "--insecure"],
                         log=tmp / "launch.log")
    try:
        router = wait_until(lambda: (take / "router.json").is_file()
                       and json.loads((take / "router.json").read_text()), 30, "router.json")
        proc = procs.start([*CAMSEL, "view", "--json", "--connect", router["endpoint"], "--run", RUN,
                            "--port", str(free_port()), "--hz", str(HZ), "--out", str(tmp / "takes")],
                           log=tmp / "view.log", pipe=True)
        url = json.loads(first_line(proc, 30))["url"]
        wait_until(lambda: (_state(url)["live"] or {}).get("tree"), 60, "a first tree in the view")
        yield url, proc, tmp
        # The view stops on SIGTERM by itself, stopping any take it started.
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        assert launch.poll() is None  # the take it only watched is not its to stop
    finally:
        left = procs.stop_all()
        assert not left, f"process groups still alive: {left}"


def test_page_and_event_stream(view) -> None:
    url, _, _ = view
    status, ctype, page = _get(url)
    assert status == 200 and ctype.startswith("text/html")
    assert '<svg id="tree"' in page and 'id="frame"' in page
    assert "src=\"http" not in page and "href=\"http" not in page  # nothing fetched from the network
    frames: list[int] = []
    with urllib.request.urlopen(url + "events", timeout=10) as r:
        assert r.headers["Content-Type"].startswith("text/event-stream")
        t0 = time.monotonic()
        while len(frames) < 8 and time.monotonic() - t0 < 20:
            line = r.readline().decode()
            if line.startswith("data: "):
                snap = json.loads(line[6:])
                live = snap["live"]
                if live["tree"] is not None:
                    frames.append(live["tree"]["frame"])
        elapsed = time.monotonic() - t0
    assert len(frames) == 8 and frames == sorted(frames) and frames[-1] > frames[0], frames
    # At most HZ updates a second (generous), and at a 10 Hz take some frames are passed over:
    # the newest wins.
    assert len(frames) <= HZ * elapsed + 3, (len(frames), elapsed)
    assert max(b - a for a, b in zip(frames, frames[1:], strict=False)) >= 2, frames
    # The tree is the take's: a valid tree of its cameras, every node ready, nothing dropped.
    tree = live["tree"]
    wire.check_tree({k: tree[k] for k in ("n_cameras", "first_level", "cost", "levels")}, N_CAMERAS)
    assert live["run"] == RUN and live["nodes"] == {"camnodes": list(range(N_CAMERAS)),
                                                     "coordinator": True}
    assert live["drops"] == {} and live["trees"] >= frames[-1] - frames[0]
    stages = {s["stage"]: s for s in live["stages"]}
    whole = stages["frame → this view"]["p50_ms"]
    assert all(s["p50_ms"] is not None and s["p50_ms"] >= 0 for s in stages.values()), stages
    assert stages["frame → all rows in"]["p50_ms"] <= whole + 1e-6  # a part is within the whole


def _frame_scores(take: Path, frame: int, timeout: float = 30.0) -> dict:
    """Frame ``frame``'s line of the take's own per-frame scores (DIR/frames.jsonl, streamed by
    the sim as it scores), once it is written out."""
    def line() -> dict | None:
        text = (take / "frames.jsonl").read_text() if (take / "frames.jsonl").is_file() else ""
        for ln in text.splitlines(keepends=True):
            if ln.endswith("\n") and f'"frame": {frame},' in ln:
                return json.loads(ln)
        return None
    return wait_until(line, timeout, f"frame {frame} in frames.jsonl")


def test_scene_comes_from_the_sim_and_matches_its_scores(view) -> None:
    url, _, tmp = view
    scene = wait_until(lambda: _state(url)["live"]["scene"], 30, "a scene in the view")
    # What the sim wrote of that frame, independently of the reply: the same per-level numbers.
    scores = _frame_scores(tmp / "take", scene["frame"])
    keys = ("level", "new", "rate", "unmatched", "cumulative_share")
    assert scene["levels"] == [{k: e[k] for k in keys} for e in scores["levels"]]
    assert scene["reconstructable"] == scores["reconstructable"] and scene["markers"] == 30
    # Its figure is the report's: the rig's cameras and one marker trace per status, each level's
    # trace holding that level's new markers.
    data = {t["name"]: t for t in scene["fig"]["data"]}
    assert len(data["cameras"]["x"]) == N_CAMERAS
    for e in scores["levels"]:
        name = f"reconstructed at level {e['level']}"
        assert (len(data[name]["x"]) if name in data else 0) == e["new"], (name, e)
    assert scene["rates"][0]["data"][0]["y"] == [e["rate"] for e in scores["levels"]]


def test_bad_take_form_is_a_one_line_error(view) -> None:
    url, _, _ = view
    for body, word in ((b"not json", "JSON"), (b'{"cameras": 0}', "cameras"),
                       (b'{"cost": "nope"}', "cost"), (b'{"colour": 1}', "colour"),
                       (b"[1, 2]", "object")):
        status, reply = _post(url + "take", body)
        assert status == 400 and word in reply["error"] and "\n" not in reply["error"], reply
    assert _state(url)["take"] is None  # nothing was started
    # Options the form accepts but launch refuses: its own one-line error comes back.
    status, reply = _post(url + "take", b'{"cameras": 500, "markers": 5}')
    assert status == 500 and "camsel launch exited (2): camsel launch: error:" in reply["error"], reply


def test_bad_tree_payload_is_counted_not_shown(view) -> None:
    url, _, tmp = view
    endpoint = json.loads((tmp / "take" / "router.json").read_text())["endpoint"]
    before = _state(url)["live"]["drops"]
    assert before == {}
    with zenoh.open(client_config([endpoint])) as session:
        session.put(wire.tree_key(RUN), b"\xc1 not msgpack")
        session.put(wire.tree_key(RUN), wire.encode({"v": 2, "kind": "tree", "run": RUN}))
        live = wait_until(lambda: (lambda lv: sum(lv["drops"].values()) >= 2 and lv)(_state(url)["live"]),
                     10, "the two drops counted")
    assert live["drops"] == {"tree/decode": 1, "tree/field": 1}, live["drops"]
    assert live["tree"]["n_cameras"] == N_CAMERAS  # still the take's last good tree


def test_bad_scene_reply_is_counted_not_shown(view) -> None:
    """Another client answering the scene key with garbage: its replies are judged one by one and
    dropped, the sim's still come through."""
    url, _, tmp = view
    endpoint = json.loads((tmp / "take" / "router.json").read_text())["endpoint"]
    # The sim's scenes before the garbage: at least one in (run alone, the view has just started).
    before = wait_until(lambda: (lambda lv: (lv or {}).get("scene") and lv)(_state(url)["live"]), 30,
                        "a scene in the view")
    bad = [b"\xc1 not msgpack", wire.encode({"v": 2, "kind": "scene", "run": RUN}),
           msgpack.packb({"v": 2, "kind": "scene", "run": RUN, "frame": 10**9, "cam": -1,
                          "stamps": {}, "truth": [[0, 0, 0]]})]

    def answer(query: zenoh.Query) -> None:
        for payload in bad:
            query.reply(wire.scene_key(RUN), payload)

    with zenoh.open(client_config([endpoint])) as session:
        q = session.declare_queryable(wire.scene_key(RUN), answer)
        live = wait_until(lambda: (lambda lv: sum(v for k, v in lv["drops"].items()
                                              if k.startswith("scene/")) >= 6 and lv)(
            _state(url)["live"]), 20, "bad scene replies counted")
        q.undeclare()
    assert {"scene/decode", "scene/field"} <= set(live["drops"]), live["drops"]
    assert not {k for k in live["drops"] if not k.startswith(("scene/", "tree/"))}, live["drops"]
    # The sim's scenes kept coming: newer frames than before, none of the garbage's frame 10**9.
    after = wait_until(lambda: (lambda lv: lv["scenes"] > live["scenes"] and lv)(_state(url)["live"]),
                  20, "a new scene after the garbage")
    assert before["scene"]["frame"] < after["scene"]["frame"] < 10**9


def _tree3() -> dict:
    """Cameras {0, 1} and lone {2} at level 0, then all three."""
    return {"n_cameras": 3, "first_level": "greedy", "cost": "quantity", "levels": [
        [{"children": [0, 1], "cameras": [0, 1], "score": 2.0},
         {"children": [2], "cameras": [2], "score": 0.0}],
        [{"children": [0, 1], "cameras": [0, 1, 2], "score": 1.0}]]}


def test_scene_reply_of_a_hand_built_frame() -> None:
    # marker 0 seen by cameras 0, 1 (level 0); 1 by 1, 2 (only together at level 1); 2 by camera
    # 2 alone; 3 absent from the frame; 4 by all three (level 0).
    observed = np.array([[1, 0, 0, 0, 1], [1, 1, 0, 0, 1], [0, 1, 1, 0, 1]], dtype=bool)
    truth = np.arange(15.0).reshape(5, 3)
    truth[3] = np.nan
    ev = evaluate_tree(_tree3(), observed, 2, present_markers(truth))
    msg = scene_message(RUN, (7, _tree3(), observed, truth, ev), 2)
    out = wire.decode_validated(wire.encode(msg), "scene", n_cameras=3, run=RUN)
    assert out["status"].tolist() == [0, 1, wire.SCENE_FEW_RAYS, wire.SCENE_ABSENT, 0]
    assert out["seen_by"].tolist() == [2, 2, 1, 0, 3] and out["frame"] == 7
    assert [e["new"] for e in out["levels"]] == [2, 1] and out["reconstructable"] == 3
    assert "rig_T" not in out  # the rig only when asked for


def test_scene_reply_statuses_are_the_evaluations_on_offline_frames() -> None:
    from camsel_cli.report import marker_levels
    from sim.simulate import RunParams, frame_source, make_rig, simulate_frames
    params = RunParams(cameras=10, markers=80, frames=4, rays=3, seed=3)
    rig = make_rig(params)
    source = frame_source(params, rig)
    for res in simulate_frames(params, rig):
        fr = next(source)
        msg = scene_message(RUN, (res.frame, res.tree, fr.images.observed, fr.truth,
                                  res.evaluation), params.rays, rig)
        out = wire.decode_validated(wire.encode(msg), "scene", n_cameras=10, n_markers=80, run=RUN)
        status = out["status"]
        # Level by level, the markers the reply puts there are the evaluation's new ones ...
        assert np.bincount(status[status >= 0], minlength=len(res.tree["levels"])).tolist() == \
            [e["new"] for e in res.evaluation["levels"]]
        # ... and each marker's status is the offline report's marker_levels.
        want = marker_levels(res.tree, fr.images.observed, params.rays)
        assert status.tolist() == [wire.SCENE_FEW_RAYS if v is None else v for v in want]
        assert np.array_equal(out["rig_T"], rig.T_wc) and out["rig_size"][0].tolist() == \
            [int(rig.width[0]), int(rig.height[0])]


def _scene_payloads() -> tuple[bytes, bytes]:
    """(a scene reply with the rig, the next frame's without) of a hand-built 3-camera rig."""
    from camsel.rigio import rig_from_dict
    K = [[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]
    cams = [{"id": j, "K": K, "R_wc": np.eye(3).tolist(), "T_wc": [float(j), 0.0, -3.0],
             "width": 640, "height": 480, "near": 0.1, "far": 10.0} for j in range(3)]
    rig = rig_from_dict({"volume": [2.0, 2.0, 2.0], "voxel": 0.5, "cameras": cams})
    observed = np.array([[1, 0, 0, 0, 1], [1, 1, 0, 0, 1], [0, 1, 1, 0, 1]], dtype=bool)
    truth = np.arange(15.0).reshape(5, 3)
    ev = evaluate_tree(_tree3(), observed, 2)
    return (wire.encode(scene_message(RUN, (3, _tree3(), observed, truth, ev), 2, rig)),
            wire.encode(scene_message(RUN, (4, _tree3(), observed, truth, ev), 2)))


def test_live_state_draws_a_scene_and_drops_bad_ones() -> None:
    with_rig, plain = _scene_payloads()
    state = LiveState(RUN)
    state.on_scene(plain)  # before any rig: nothing to draw it in, not a drop
    assert state.snapshot()["scene"] is None and state.needs_rig()
    state.on_scene(with_rig)
    state.on_scene(plain)
    snap = state.snapshot()
    assert snap["scene"]["frame"] == 4 and snap["scenes"] == 2 and snap["drops"] == {}
    names = [t["name"] for t in snap["scene"]["fig"]["data"]]
    assert names[0] == "cameras" and len(snap["scene"]["fig"]["data"][0]["x"]) == 3
    base = state.base()  # the rig's own traces, once per rig
    assert base["rev"] == snap["scene"]["base_rev"]
    assert [t["name"] for t in base["data"]] == ["volume", "optical axes", "view pyramids"]
    assert "reconstructed at level 1" in names and "seen by < 2 cameras" in names
    msg = wire.decode(plain)
    for bad, reason in ((plain[:-3], "decode"), (wire.encode({**msg, "status": msg["status"][::-1]}),
                                                 "field"),
                        # a valid reply of another rig than the one drawn: asked for again
                        (wire.encode({**msg, "n_cameras": 4, "frame": 5}), "rig"),
                        (wire.encode({**msg, "frame": 9, "levels": []}), "field")):
        state.on_scene(bad)
        assert state.drops.count(f"scene/{reason}") >= 1, reason
    assert state.snapshot()["scene"]["frame"] == 4  # still the last good one
    assert state.needs_rig()


@settings(max_examples=200, deadline=None)
@given(flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1,
                      max_size=6), cut=st.integers(0, 10**6))
def test_corrupted_scene_replies_never_crash_the_view(flips: list[tuple[int, int]], cut: int) -> None:
    with_rig, plain = _scene_payloads()
    state = LiveState(RUN)
    state.on_scene(with_rig)
    payload = bytearray(plain)
    for at, byte in flips:
        payload[at % len(payload)] = byte
    state.on_scene(bytes(payload))
    state.on_scene(bytes(payload[: cut % len(payload)]))
    snap = state.snapshot()
    json.dumps(snap)  # what the page gets is still JSON
    assert snap["scene"] is not None and snap["drops"].keys() <= {
        f"scene/{r}" for r in ("decode", "field", "range", "shape", "dtype", "nonfinite", "rig",
                               "oversize", "version", "kind", "run")}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_view_exit_stops_the_take_it_started(sig: int, tmp_path: Path) -> None:
    """On SIGTERM the view stops its take; killed, its take gets SIGTERM from the kernel."""
    procs = Procs()
    try:
        proc = procs.start([*CAMSEL, "view", "--json", "--port", str(free_port()),
                            "--out", str(tmp_path / "takes")], log=tmp_path / "view.log", pipe=True)
        url = json.loads(first_line(proc, 30))["url"]
        assert _state(url)["live"] is None  # nothing watched until a take is started
        status, take = _post(url + "take", b'{"cameras": 2, "markers": 10, "rate": 5}')
        assert status == 200, take
        wait_until(lambda: (_state(url)["live"] or {}).get("tree"), 60, "a tree of the take")
        pids = json.loads((Path(take["out"]) / "pids.json").read_text())
        # 2 camnodes, the coordinator, the sim (and the spawner that forked them): all up once
        # trees come
        assert set(pids) - {"spawner"} == {"camnode-0", "camnode-1", "coordinator", "sim"}
        proc.send_signal(sig)
        proc.wait(timeout=40)
        wait_until(lambda: not alive(take["pid"]), 30, "the take's launch exiting")
        wait_until(lambda: not any(alive(p) for p in pids.values()), 10, "the take's nodes exiting")
    finally:
        assert not procs.stop_all()


def test_view_bad_arguments_are_one_line_errors(capsys: pytest.CaptureFixture) -> None:
    from camsel_cli.cli import main

    port = free_port()
    for argv in (["--connect", "tcp/127.0.0.1:7447"], ["--run", "x"], ["--hz", "0"],
                 ["--connect", "tcp/127.0.0.1:7447", "--run", "bad/run"], ["--port", "70000"],
                 ["--connect", f"tcp/127.0.0.1:{port}", "--run", "x"]):  # no router there
        assert main(["view", *argv]) == 2, argv
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 6 and all(e.startswith("camsel view: error:") for e in err), err


def test_live_page_in_headless_chromium(view, chromium: tuple[str, str], tmp_path: Path) -> None:
    url, _, tmp = view
    driver = headless_chrome(chromium, "1400,1600", "--use-angle=swiftshader",
                             "--enable-unsafe-swiftshader")  # WebGL without a GPU
    try:
        driver.set_page_load_timeout(90)  # a wait on a busy machine, not a measurement
        driver.get(url)

        def frame() -> int | None:
            text = driver.execute_script("return document.getElementById('frame').textContent")
            return int(text) if text.isdigit() else None

        first = wait_until(frame, 20, "a frame number on the page")
        wait_until(lambda: (frame() or 0) > first, 20, "the page's frame counter advancing")

        def scene() -> dict | None:  # the scene drawn and its plots, read in one go
            got = driver.execute_script(
                "const r = document.getElementById('fig-rate'),"
                " u = document.getElementById('fig-unmatched'),"
                " s = document.getElementById('fig-scene');"
                "return {frame: document.getElementById('scene-frame').textContent,"
                " gl: s.querySelectorAll('canvas').length,"
                " rate: r.data ? r.data.map((t) => [t.x, t.y]) : null,"
                " unmatched: u.data ? u.data.map((t) => t.y) : null,"
                " traces: s.data ? s.data.map((t) => [t.name, (t.x || []).length]) : null}")
            return got if got["frame"].isdigit() and got["gl"] and got["rate"] else None

        first_scene = wait_until(scene, 30, "the 3D scene and the rate plots drawn")
        # A user shows the view pyramids (the page's button): the next frames keep them shown.
        driver.execute_script("Plotly.restyle('fig-scene', {visible: true}, [3])")
        shown = wait_until(lambda: (lambda s: s and int(s["frame"]) > int(first_scene["frame"]) and s)(
            scene()), 20, "the scene updating")
        pyramids = driver.execute_script(
            "const d = document.getElementById('fig-scene').data[3]; return [d.name, d.visible]")
        # What a person reads: the status lines, the level table and the latency bars' labels.
        shown_text = driver.execute_script(
            "return {text: document.body.innerText, latency: Array.from("
            "document.querySelectorAll('#latency text')).map((t) => t.textContent)}")
        counts = driver.execute_script(
            "return {svg: document.querySelectorAll('svg#tree').length,"
            " leaves: document.querySelectorAll('#tree rect[data-cam]').length,"
            " groups: document.querySelectorAll('#tree circle').length,"
            " bars: document.querySelectorAll('#latency rect').length}")
        # Put behind another tab, the page draws no scene (its WebGL redraws are most of a
        # browser's CPU without a GPU); shown again, it draws the newest one at once.
        # Each change of the frame counter and of the scene's frame is noted with whether the page
        # was hidden then (an observer runs with the change itself; a background tab's timers are
        # throttled to a second or more, and could miss the hidden spell altogether).
        driver.execute_script(
            "window.changes = [];"
            "for (const id of ['frame', 'scene-frame']) new MutationObserver(() => changes.push("
            "[id, document.getElementById(id).textContent, document.hidden])).observe("
            "document.getElementById(id), {childList: true, characterData: true, subtree: true})")
        page = driver.current_window_handle
        driver.switch_to.new_window("tab")
        behind = _state(url)["live"]["tree"]["frame"]
        # 2 s of the 10 Hz take behind: a background tab's renderer, deprioritised on a loaded
        # machine (four test workers on two cores), handled none of 3 frames' events once.
        wait_until(lambda: _state(url)["live"]["tree"]["frame"] >= behind + 20, 40,
                   "frames while hidden")
        newest = _state(url)["live"]["tree"]["frame"]
        driver.close()
        driver.switch_to.window(page)
        changes = driver.execute_script("return window.changes")
        back = wait_until(lambda: (lambda f: f.isdigit() and int(f) >= newest and int(f))(
            driver.execute_script("return document.getElementById('scene-frame').textContent")),
            10, "the newest scene once shown")
        severe = finish_page(driver, tmp_path, "view")
    finally:
        driver.quit()
    assert not severe, severe
    hidden = [(what, int(f)) for what, f, was_hidden in changes if was_hidden]
    assert any(what == "frame" for what, _ in hidden), changes  # updates did come in behind
    assert not any(what == "scene-frame" for what, _ in hidden), changes  # yet no scene was drawn
    assert newest <= back, (changes, newest)
    text = shown_text["text"]
    assert '{"' not in text and not re.search(r"\[\d", text), text  # no JSON, no list reprs
    assert not re.search(r"\b(None|True|False|null|undefined|NaN)\b", text), text
    values = [t for t in shown_text["latency"] if t.startswith("p50")]
    assert values and all(re.fullmatch(r"p50 \d+\.\d\d ms · now (\d+\.\d\d ms|—)", t)
                          for t in values), values
    tree = _state(url)["live"]["tree"]
    assert counts["svg"] == 1 and counts["leaves"] == N_CAMERAS, counts
    # One dot per group above the leaves (the tree of the frame drawn may be a newer one, but the
    # group count of a 4-camera tree only depends on its pairing: at least 2 + 1).
    assert counts["groups"] >= len(tree["levels"]) and counts["bars"] >= 1, counts
    # The plots show the take's own scores of the frame drawn (the sim's frames.jsonl), one
    # marker trace per level holding that level's new markers, and every camera.
    scores = _frame_scores(tmp / "take", int(shown["frame"]))
    assert shown["rate"] == [[[e["level"] for e in scores["levels"]],
                              [e["rate"] for e in scores["levels"]]]], shown["rate"]
    assert shown["unmatched"] == [[e["unmatched"] for e in scores["levels"]]]
    traces = dict(shown["traces"])
    assert traces["cameras"] == N_CAMERAS and shown["gl"] >= 1, shown
    assert pyramids == ["view pyramids", True] and traces["view pyramids"] > 0, pyramids
    assert [traces.get(f"reconstructed at level {e['level']}", 0) for e in scores["levels"]] == \
        [e["new"] for e in scores["levels"]]


def test_take_started_from_the_form(view) -> None:
    url, _, _ = view
    status, take = _post(url + "take", json.dumps(
        {"cameras": 3, "markers": 20, "rate": 10, "frames": 100000, "cost": "quality",
         "first_level": "max", "rays": 2}).encode())
    assert status == 200 and take["running"], take

    def frames_of_new_take() -> list[int] | None:
        live = _state(url)["live"]
        t = live["tree"] if live["run"] == take["run"] else None
        return t and (t["n_cameras"], t["cost"], t["first_level"], t["frame"])

    first = wait_until(frames_of_new_take, 60, "a tree of the new take")
    assert first[:3] == (3, "quality", "max")
    wait_until(lambda: (frames_of_new_take() or first)[3] > first[3], 20, "the new take's frames advancing")
    pids = json.loads((Path(take["out"]) / "pids.json").read_text())
    status, reply = _post(url + "take/stop", b"")
    assert status == 200 and not reply["take"]["running"], reply
    assert not alive(take["pid"]) and not group_alive(take["pid"])
    wait_until(lambda: not any(alive(p) for p in pids.values()), 10, "the take's nodes exiting")
    assert json.loads((Path(take["out"]) / "results.json").read_text())["status"] == "cut_short"


@pytest.mark.parametrize("secure", [False, True], ids=["open", "secure"])
def test_launch_serves_its_own_view(secure: bool, tmp_path: Path) -> None:
    # secured: the router refuses a client without credentials, so trees and scenes reaching
    # the view show it authenticated (as the operator) and the ACL let it read
    procs = Procs()
    port = free_port()
    try:
        launch = procs.start([*CAMSEL, "launch", "--cameras", "2", "--markers", "10", "--rate", "10",
                              "--frames", "100000", "--run-id", "withview", "--view", "--view-port",
                              str(port), "--out", str(tmp_path / "take"),
                              *(["--secure"] if secure else ["--insecure"])], log=tmp_path / "launch.log")
        url = f"http://127.0.0.1:{port}/"

        def frame() -> int | None:
            try:
                tree = (_state(url)["live"] or {}).get("tree")
            except OSError:
                return None  # not serving yet
            return tree and tree["frame"] + 1

        first = wait_until(frame, 60, "a tree in launch's own view")
        wait_until(lambda: (frame() or 0) > first, 20, "its frames advancing")
        assert _state(url)["live"]["run"] == "withview"
        wait_until(lambda: (_state(url)["live"] or {}).get("scene"), 20, "a scene from the sim")
        assert "camsel launch: live view " + url in (tmp_path / "launch.log").read_text()
        launch.send_signal(signal.SIGTERM)  # a clean stop: the view closes with the take
        assert launch.wait(timeout=40) == 128 + signal.SIGTERM
        with pytest.raises(OSError):
            _get(url, timeout=2)
    finally:
        assert not procs.stop_all()


def test_the_view_times_a_tree_by_the_takes_clock() -> None:
    """A take stamped with the wall clock (launch --clock wall, across hosts): the delay to the
    view is read on the same clock, not this process's monotonic one, decades apart."""
    import time as _time
    from types import SimpleNamespace

    from camsel.clock import Clock
    from coordinator.tree import association_tree
    tree = association_tree(np.ones((3, 3)) - np.eye(3))
    for clock, now in ((Clock("wall"), _time.time_ns), (Clock("monotonic"), _time.monotonic_ns)):
        built = now() - 5_000_000  # 5 ms ago on the take's clock
        msg = wire.make_tree(RUN, 1, tree, [], 0, built, 10**9, stamps={"tree_built": built})
        state = LiveState(RUN, clock=clock)
        state.on_tree(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda m=msg: wire.encode(m))))
        stage = {s["stage"]: s for s in state.snapshot()["stages"]}["tree built → this view"]
        assert 5.0 <= stage["now_ms"] < 1_000.0, (clock.name, stage)


def test_a_run_folder_watched_gives_the_view_its_takes_clock(tmp_path: Path) -> None:
    from camsel.runspec import FILE_NAME, RunParams, RunSpec
    from camsel_cli.view import take_clock
    RunSpec(run="r1", rig="rig.json", params=RunParams(), clock="wall").save(tmp_path / FILE_NAME)
    assert take_clock(tmp_path).name == "wall"
    assert take_clock(tmp_path / "none") is None and take_clock(None) is None
