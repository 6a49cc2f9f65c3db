"""`camsel view`: a live page of a real take (a small real-time `camsel launch`), over HTTP and
server-sent events, in a real headless chromium (Debian's, driven by Selenium), and a take started
and stopped from its form; every process started is gone at the end."""

from __future__ import annotations

import json
import signal
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import zenoh
from _procs import Procs, alive, first_line, group_alive
from conftest import finish_page, headless_chrome

from camsel import wire
from camsel.zconf import client_config, free_port

pytestmark = pytest.mark.integration

RUN, N_CAMERAS, HZ = "viewtest", 4, 4.0
CAMSEL = [sys.executable, "-m", "app.cli"]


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


def _wait(cond, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.1)
    pytest.fail(f"{what} not within {timeout} s")


@pytest.fixture(scope="module")
def view(tmp_path_factory: pytest.TempPathFactory):
    """A running take and a view of it: yields (url, view process, take dir); stops both."""
    tmp = tmp_path_factory.mktemp("view")
    procs = Procs()
    take = tmp / "take"
    launch = procs.start([*CAMSEL, "launch", "--cameras", str(N_CAMERAS), "--markers", "30",
                          "--rate", "10", "--frames", "100000", "--run-id", RUN, "--out", str(take)],
                         log=tmp / "launch.log")
    try:
        router = _wait(lambda: (take / "router.json").is_file()
                       and json.loads((take / "router.json").read_text()), 30, "router.json")
        proc = procs.start([*CAMSEL, "view", "--json", "--connect", router["endpoint"], "--run", RUN,
                            "--port", str(free_port()), "--hz", str(HZ), "--out", str(tmp / "takes")],
                           log=tmp / "view.log", pipe=True)
        url = json.loads(first_line(proc, 30))["url"]
        _wait(lambda: (_state(url)["live"] or {}).get("tree"), 60, "a first tree in the view")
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
        live = _wait(lambda: (lambda lv: sum(lv["drops"].values()) >= 2 and lv)(_state(url)["live"]),
                     10, "the two drops counted")
    assert live["drops"] == {"tree/decode": 1, "tree/field": 1}, live["drops"]
    assert live["tree"]["n_cameras"] == N_CAMERAS  # still the take's last good tree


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
        _wait(lambda: (_state(url)["live"] or {}).get("tree"), 60, "a tree of the take")
        pids = json.loads((Path(take["out"]) / "pids.json").read_text())
        assert len(pids) == 4  # 2 camnodes, the coordinator, the sim: all up once trees come
        proc.send_signal(sig)
        proc.wait(timeout=40)
        _wait(lambda: not alive(take["pid"]), 30, "the take's launch exiting")
        _wait(lambda: not any(alive(p) for p in pids.values()), 10, "the take's nodes exiting")
    finally:
        assert not procs.stop_all()


def test_view_bad_arguments_are_one_line_errors(capsys: pytest.CaptureFixture) -> None:
    from app.cli import main

    port = free_port()
    for argv in (["--connect", "tcp/127.0.0.1:7447"], ["--run", "x"], ["--hz", "0"],
                 ["--connect", "tcp/127.0.0.1:7447", "--run", "bad/run"], ["--port", "70000"],
                 ["--connect", f"tcp/127.0.0.1:{port}", "--run", "x"]):  # no router there
        assert main(["view", *argv]) == 2, argv
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 6 and all(e.startswith("camsel view: error:") for e in err), err


def test_live_page_in_headless_chromium(view, chromium: tuple[str, str], tmp_path: Path) -> None:
    url, _, _ = view
    driver = headless_chrome(chromium, "1200,950")
    try:
        driver.set_page_load_timeout(30)
        driver.get(url)

        def frame() -> int | None:
            text = driver.execute_script("return document.getElementById('frame').textContent")
            return int(text) if text.isdigit() else None

        first = _wait(frame, 20, "a frame number on the page")
        _wait(lambda: (frame() or 0) > first, 20, "the page's frame counter advancing")
        counts = driver.execute_script(
            "return {svg: document.querySelectorAll('svg#tree').length,"
            " leaves: document.querySelectorAll('#tree rect[data-cam]').length,"
            " groups: document.querySelectorAll('#tree circle').length,"
            " bars: document.querySelectorAll('#latency rect').length}")
        severe = finish_page(driver, tmp_path, "view")
    finally:
        driver.quit()
    assert not severe, severe
    tree = _state(url)["live"]["tree"]
    assert counts["svg"] == 1 and counts["leaves"] == N_CAMERAS, counts
    # One dot per group above the leaves (the tree of the frame drawn may be a newer one, but the
    # group count of a 4-camera tree only depends on its pairing: at least 2 + 1).
    assert counts["groups"] >= len(tree["levels"]) and counts["bars"] >= 1, counts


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

    first = _wait(frames_of_new_take, 60, "a tree of the new take")
    assert first[:3] == (3, "quality", "max")
    _wait(lambda: (frames_of_new_take() or first)[3] > first[3], 20, "the new take's frames advancing")
    pids = json.loads((Path(take["out"]) / "pids.json").read_text())
    status, reply = _post(url + "take/stop", b"")
    assert status == 200 and not reply["take"]["running"], reply
    assert not alive(take["pid"]) and not group_alive(take["pid"])
    _wait(lambda: not any(alive(p) for p in pids.values()), 10, "the take's nodes exiting")
    assert json.loads((Path(take["out"]) / "results.json").read_text())["status"] == "cut_short"


def test_launch_serves_its_own_view(tmp_path: Path) -> None:
    procs = Procs()
    port = free_port()
    try:
        launch = procs.start([*CAMSEL, "launch", "--cameras", "2", "--markers", "10", "--rate", "10",
                              "--frames", "100000", "--run-id", "withview", "--view", "--view-port",
                              str(port), "--out", str(tmp_path / "take")], log=tmp_path / "launch.log")
        url = f"http://127.0.0.1:{port}/"

        def frame() -> int | None:
            try:
                tree = (_state(url)["live"] or {}).get("tree")
            except OSError:
                return None  # not serving yet
            return tree and tree["frame"] + 1

        first = _wait(frame, 60, "a tree in launch's own view")
        _wait(lambda: (frame() or 0) > first, 20, "its frames advancing")
        assert _state(url)["live"]["run"] == "withview"
        assert "camsel launch: live view " + url in (tmp_path / "launch.log").read_text()
        launch.send_signal(signal.SIGTERM)  # a clean stop: the view closes with the take
        assert launch.wait(timeout=40) == 128 + signal.SIGTERM
        with pytest.raises(OSError):
            _get(url, timeout=2)
    finally:
        assert not procs.stop_all()
