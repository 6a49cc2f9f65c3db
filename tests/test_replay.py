"""`camsel view RUN_DIR`: the replay of a finished take (a real `camsel launch`, a `camsel
simulate --out`), in a real headless chromium: the timeline moves frames and each frame's markers
are that frame's world made again independently from the run's seed; the take's outcome counts
are its frames.jsonl's; the page shows no raw JSON. A `launch --view` take's page still answers
once the take is over (its replay), until the process is stopped; the form's rig and C3D fields
are checked."""

from __future__ import annotations

import itertools
import json
import re
import signal
import sys
from collections import Counter
from pathlib import Path

import browsers
import numpy as np
import pytest
from _procs import Procs, first_line, wait_until
from conftest import finish_page, headless_chrome, page_counts
from test_view import _get, _state

from camsel.errors import InputError
from camsel.zconf import free_port
from camsel_cli.view import check_form, launch_argv

pytestmark = pytest.mark.integration

CAMSEL = [sys.executable, "-m", "camsel_cli.cli"]
FRAMES = 40


def _truth(run_dir: Path) -> list[np.ndarray]:
    """Every frame's true markers of the run, made again here from its results.json params and
    rig.json (a full iteration of the frame source, not the replay's checkpoints)."""
    from camsel.rigio import rig_from_dict
    from sim.simulate import RunParams, frame_source

    results = json.loads((run_dir / "results.json").read_text())
    fields = set(RunParams.__dataclass_fields__)
    params = RunParams(**{k: v for k, v in results["params"].items() if k in fields})
    rig = rig_from_dict(json.loads((run_dir / "rig.json").read_text()))
    return [f.truth for f in itertools.islice(frame_source(params, rig), params.frames)]


def _serve(procs: Procs, run_dir: Path, log: Path) -> str:
    proc = procs.start([*CAMSEL, "view", str(run_dir), "--json", "--port", str(free_port())],
                       log=log, pipe=True)
    return json.loads(first_line(proc, 30))["url"]


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory):
    """A finished launch take replayed by `camsel view RUN_DIR`: yields (url, run dir)."""
    tmp = tmp_path_factory.mktemp("replay")
    procs = Procs()
    try:
        out = tmp / "take"
        launch = procs.start([*CAMSEL, "launch", "--cameras", "3", "--markers", "20", "--rate", "10",
                              "--frames", str(FRAMES), "--run-id", "replaytest", "--out", str(out)],
                             log=tmp / "launch.log")
        assert launch.wait(timeout=120) == 0, (tmp / "launch.log").read_text()[-2000:]
        yield _serve(procs, out, tmp / "view.log"), out
    finally:
        assert not procs.stop_all()


MARKER_TRACES = "return document.getElementById('fig-scene').data.filter((t) => " \
    "t.name.startsWith('reconstructed at') || t.name === 'not reconstructed' || " \
    "t.name.startsWith('seen by')).flatMap((t) => t.x.map((x, i) => [x, t.y[i], t.z[i]]))"


def _same_points(shown: list, truth: np.ndarray) -> bool:
    want = truth[~np.isnan(truth).any(axis=1)]
    got = np.array(shown, float).reshape(-1, 3)
    if got.shape != want.shape:
        return False
    order = np.lexsort(want.T[::-1])
    return bool(np.allclose(got[np.lexsort(got.T[::-1])], want[order], atol=1e-4))


def test_replay_page_timeline(take, chromium, tmp_path: Path) -> None:
    url, run_dir = take
    truth = _truth(run_dir)
    lines = [json.loads(x) for x in (run_dir / "frames.jsonl").read_text().splitlines()]
    outcomes = Counter(e["outcome"] for e in lines)
    driver = headless_chrome(chromium, "1400,2200")
    try:
        driver.set_page_load_timeout(60)
        driver.get(url)
        shown = "document.getElementById('frame').textContent"
        page_counts(driver, f"return {{f: {shown}}}", lambda c: c["f"] == "0", 30)
        first = driver.execute_script(MARKER_TRACES)
        for step in ("1", "2", "3"):  # step ▶ three times, each once the last is drawn
            driver.execute_script("document.getElementById('next').click()")
            got = page_counts(driver, f"return {{f: {shown}}}", lambda c, want=step: c["f"] == want, 20)
        third = driver.execute_script(MARKER_TRACES)
        # scrubbing: the range input set to frame 31, as a drag would
        driver.execute_script("const s = document.getElementById('scrub'); s.value = 31;"
                              "s.dispatchEvent(new Event('input'))")
        scrubbed = page_counts(driver, f"return {{f: {shown}}}", lambda c: c["f"] == "31", 20)
        at31 = driver.execute_script(MARKER_TRACES)
        info = driver.execute_script(
            "return {table: Array.from(document.querySelectorAll('#frame-table tr')).map((r) =>"
            " r.innerText), text: document.body.innerText,"
            " tree: document.querySelectorAll('#tree-box svg circle').length,"
            " figs: ['outcomes', 'latency'].map((n) => (document.getElementById('fig-' + n).data"
            " || []).length)}")
        # play at the take's rate moves on by itself, pause stops it
        driver.execute_script("document.getElementById('play').click()")
        played = page_counts(driver, f"return {{f: {shown}}}", lambda c: int(c["f"]) > 31, 20)
        driver.execute_script("document.getElementById('play').click()")
        severe = finish_page(driver, tmp_path, "replay")
    finally:
        driver.quit()
    assert not severe, severe
    assert got["f"] == "3" and scrubbed["f"] == "31" and int(played["f"]) > 31, (got, scrubbed, played)
    # Each frame's markers are that frame's regenerated truth, and they move between frames.
    assert _same_points(first, truth[0]) and _same_points(third, truth[3]) and _same_points(at31, truth[31])
    assert not np.allclose(np.array(first), np.array(third))
    text = info["text"]
    for name in ("kept", "partial", "late", "no tree", "skipped"):
        row = re.search(rf"^{name}\t(\d+)", text, re.M)
        assert row and int(row.group(1)) == outcomes.get(name.replace(" ", "_"), 0), (name, text[:800])
    assert f"outcome\t{lines[31]['outcome'].replace('_', ' ')}" in info["table"], info["table"]
    assert re.search(r"latency\t(\d+\.\d\d ms|— \(not measured\))", "\n".join(info["table"]))
    assert info["tree"] >= 2 and info["figs"][0] >= 1 and info["figs"][1] >= 1, info
    assert '{"' not in text and not re.search(r"\[\d", text), text
    assert not re.search(r"\b(None|True|False|null|undefined|NaN)\b", text), text


def test_replay_of_a_simulate_run_shows_its_c3d_points(tmp_path: Path, procs: Procs) -> None:
    from sim.c3d import read_points

    out = tmp_path / "sim"
    sim = procs.start([*CAMSEL, "simulate", "--cameras", "4", "--markers", "20", "--frames", "12",
                       "--out", str(out)], log=tmp_path / "sim.log")
    assert sim.wait(timeout=120) == 0
    url = _serve(procs, out, tmp_path / "view.log")
    xyz, labels, _ = read_points(out / "markers.c3d")
    truth = _truth(out)
    results = json.loads((out / "results.json").read_text())
    # markers.c3d's own slots (sim.c3d): one per true marker (its true positive or a gap), then
    # GHOST_k and DUP_k: the page's split of each frame's points must be the same.
    kind = np.array([lb.split("_")[0] if lb.startswith(("GHOST_", "DUP_")) else "marker" for lb in labels])
    for t in (7, 2):  # back in time too
        frame = json.loads(_get(f"{url}replay/frame/{t}")[2])
        traces = {tr["uid"]: tr for tr in frame["fig"]["data"] if "uid" in tr}
        have = ~np.isnan(xyz[t]).any(axis=1)
        pts = frame["points"]
        assert np.allclose(pts["xyz"], xyz[t][have], atol=1e-4)
        slot = kind[have]  # the kind of each point, in the order the page has them
        assert pts["ghosts"] == np.flatnonzero(slot == "GHOST").tolist()
        assert pts["duplicates"] == np.flatnonzero(slot == "DUP").tolist()
        assert pts["counts"]["true_positives"] == int((slot == "marker").sum())
        tp = traces["points-true-positives"]
        assert np.allclose(np.c_[tp["x"], tp["y"], tp["z"]], xyz[t][have & (kind == "marker")], atol=1e-4)
        assert tp["name"] == f"true positives ({pts['counts']['true_positives']})"
        assert traces["points-ghosts"]["name"] == f"ghosts ({len(pts['ghosts'])})"
        # missed: markers with a gap in markers.c3d, present, among those the run counted as
        # reconstructable in that frame (its true positives need not all be).
        owed = results["frames"][t]["reconstructable"]
        assert owed - pts["counts"]["true_positives"] <= len(pts["missed"]) <= owed
        assert not have[pts["missed"]].any() and not np.isnan(truth[t][pts["missed"]]).any()
        miss = traces["points-missed"]
        assert np.allclose(np.c_[miss["x"], miss["y"], miss["z"]].reshape(-1, 3),
                           truth[t][pts["missed"]], atol=1e-4)
        pts = [p for name, tr in ((tr["name"], tr) for tr in frame["fig"]["data"])
               if name.startswith(("reconstructed at", "not rec", "seen by"))
               for p in zip(tr["x"], tr["y"], tr["z"], strict=True)]
        assert _same_points(pts, truth[t]) and frame["outcome"] == "offline"
    assert "an offline run" in _get(url)[2]


def test_view_of_a_folder_that_is_no_run_is_a_one_line_error(tmp_path: Path, procs: Procs) -> None:
    failed = tmp_path / "failed"  # what launch leaves of a take that never played
    failed.mkdir()
    (failed / "results.json").write_text(json.dumps({"status": "failed", "reason": "no sim",
                                                     "params": {"cameras": 2}, "run": {"id": "x"}}))
    (failed / "rig.json").write_text(json.dumps({"cameras": []}))
    for target, words in ((tmp_path / "nowhere", "not a directory"), (tmp_path, "not a run folder"),
                          (failed, "no finished take (status failed)")):
        proc = procs.start([*CAMSEL, "view", str(target), "--port", "0"], log=tmp_path / "v.log")
        assert proc.wait(timeout=60) == 2
        err = (tmp_path / "v.log").read_text().strip().splitlines()
        assert len(err) == 1 and err[0].startswith("camsel view: error:") and words in err[0], err


@pytest.mark.browser_turns  # the browser's turn only to load the page and to read the replay
def test_launch_view_serves_the_replay_once_the_take_is_over(tmp_path: Path, procs: Procs,
                                                              chromium) -> None:
    out = tmp_path / "take"
    # The view binds a port of its own choosing (0): a port picked here could be taken by another
    # test before launch binds it; the address is read from launch's line. A 60 s take: under the
    # parallel step's load the page (plotly.js parsed and run in a chromium sharing two cores with
    # four test workers) took over 30 s to load, and the take must outlast it.
    launch = procs.start([*CAMSEL, "launch", "--cameras", "2", "--markers", "10", "--rate", "10",
                          "--frames", "600", "--run-id", "lingers", "--view", "--view-port", "0",
                          "--out", str(out)], log=tmp_path / "launch.log")
    log = tmp_path / "launch.log"
    wait_until(lambda: "camsel launch: live view http" in log.read_text(), 120, "the view's address")
    url = re.search(r"live view (http://127\.0\.0\.1:\d+/)", log.read_text()).group(1)
    driver = headless_chrome(chromium, "1200,900")
    try:
        def serving() -> bool:
            try:
                return _state(url)["replay"] is None
            except OSError:
                return False  # not serving yet
        # Opened as soon as the view serves (a loaded machine takes seconds to load the page:
        # waiting for the first tree first let the take end before the page was up).
        wait_until(serving, 60, "the live view serving")
        driver.set_page_load_timeout(60)
        with browsers.turn():
            driver.get(url)  # the live page, open while the take runs ...
            assert driver.title == "camsel view"
        assert "its replay stays at " not in log.read_text(), "the take ended before the page was up"
        # ... in a background tab (where it draws no scene: the take's minute costs the browser
        # little) ...
        page = driver.current_window_handle
        driver.switch_to.new_window("tab")
        wait_until(lambda: "its replay stays at " + url in log.read_text(), 90, "the take ending")
        driver.close()
        driver.switch_to.window(page)
        # ... turns into the take's replay by itself once the take is over
        with browsers.turn():
            title = page_counts(driver, "return {t: document.title, f: "
                                "document.getElementById('frame') && "
                                "document.getElementById('frame').textContent}",
                                lambda c: c["t"] == "camsel replay lingers" and c["f"] == "0", 30)
            severe = finish_page(driver, tmp_path, "replay-after-live")
    finally:
        driver.quit()
    assert title == {"t": "camsel replay lingers", "f": "0"} and not severe, (title, severe)
    results = json.loads((out / "results.json").read_text())
    assert results["status"] == "complete" and launch.poll() is None
    status, _, page = _get(url)
    assert status == 200 and "<title>camsel replay lingers</title>" in page
    frame = json.loads(_get(url + "replay/frame/99")[2])
    assert frame["frame"] == 99 and frame["outcome"] in ("kept", "partial", "late", "no_tree", "skipped")
    assert _state(url)["replay"] == "lingers"
    launch.send_signal(signal.SIGTERM)  # now the view stops, with the take's own exit code
    assert launch.wait(timeout=30) == 0
    with pytest.raises(OSError):
        _get(url, timeout=2)


def test_take_form_checks_rig_and_c3d_paths(tmp_path: Path) -> None:
    from camsel.rigio import rig_to_dict
    from sim.simulate import RunParams, make_rig

    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(rig_to_dict(make_rig(RunParams(cameras=3)))))
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"not a c3d file at all")
    for form, words in (({"rig": str(tmp_path / "none.json")}, "no such file"),
                        ({"rig": str(bad)}, "bad.c3d"), ({"markers_from": str(bad)}, "bad.c3d"),
                        ({"rig": 3}, "path")):
        with pytest.raises(InputError) as exc:
            check_form(form)
        assert words in str(exc.value) and "\n" not in str(exc.value), exc.value
    opts = check_form({"rig": str(rig), "markers_from": ""})
    assert opts["rig"] == str(rig.resolve()) and opts["markers_from"] == ""
    argv = launch_argv(opts, "r1", tmp_path / "o")
    assert argv[argv.index("--rig") + 1] == str(rig.resolve()) and "--markers" in argv
    take = Path(__file__).parent / "data"
    c3d = next(iter(sorted(take.glob("*.c3d"))), None)
    if c3d is not None:
        argv = launch_argv(check_form({"markers_from": str(c3d)}), "r1", tmp_path / "o")
        assert argv[argv.index("--markers-from") + 1] == str(c3d.resolve()) and "--markers" not in argv


def test_latency_over_a_long_take_is_binned(take, monkeypatch: pytest.MonkeyPatch) -> None:
    import camsel_cli.replay as replay_mod

    _, run_dir = take
    rp = replay_mod.Replay(run_dir)
    rp.latency[3] = np.nan  # a frame without a tree is left out of its bin
    monkeypatch.setattr(replay_mod, "MAX_POINTS", 7)
    top, mean = rp._latency_traces(~np.isnan(rp.latency))
    width = -(-FRAMES // 7)
    for i, x in enumerate(top["x"]):  # brute force, bin by bin
        vals = [v for v in rp.latency[i * width:(i + 1) * width] if not np.isnan(v)]
        assert x == i * width + (width - 1) / 2
        assert top["y"][i] == pytest.approx(max(vals), abs=1e-3)
        assert mean["y"][i] == pytest.approx(sum(vals) / len(vals), abs=1e-3)


def test_view_of_a_running_take_folder_replays_it_when_it_ends(tmp_path: Path, procs: Procs) -> None:
    out = tmp_path / "take"
    launch = procs.start([*CAMSEL, "launch", "--cameras", "2", "--markers", "10", "--rate", "10",
                          "--frames", "120", "--run-id", "watched", "--out", str(out)],
                         log=tmp_path / "launch.log")
    wait_until(lambda: (out / "router.json").is_file() and not (out / "results.json").is_file(), 60,
          "the take's router.json")
    url = _serve(procs, out, tmp_path / "view.log")
    live = wait_until(lambda: (_state(url)["live"] or {}).get("tree"), 30, "a live tree")
    assert _state(url)["replay"] is None and live["n_cameras"] == 2
    assert launch.wait(timeout=120) == 0
    wait_until(lambda: _state(url)["replay"] == "watched", 30, "the replay of the ended take")
    assert "<title>camsel replay watched</title>" in _get(url)[2]
    assert json.loads(_get(url + "replay/frame/119")[2])["frame"] == 119


def test_take_from_the_form_on_a_rig_and_a_c3d_take_is_replayed(tmp_path: Path, procs: Procs) -> None:
    """The form's rig file and C3D take reach the take (12 named cameras, the take's 51 markers),
    and once the take is over the page is its replay."""
    from test_view import _post

    data = Path(__file__).parent / "data"
    rig = tmp_path / "mouse.json"
    imp = procs.start([*CAMSEL, "rig", "--import", str(data / "anipose-12cam-calibration.toml"),
                       "--format", "anipose", "--out", str(rig)], log=tmp_path / "rig.log")
    assert imp.wait(timeout=60) == 0
    view = procs.start([*CAMSEL, "view", "--json", "--port", str(free_port()),
                        "--out", str(tmp_path / "takes")], log=tmp_path / "view.log", pipe=True)
    url = json.loads(first_line(view, 30))["url"]
    status, reply = _post(url + "take", json.dumps({"rig": str(tmp_path / "nope.json")}).encode())
    assert status == 400 and "no such file" in reply["error"], reply
    status, take = _post(url + "take", json.dumps(
        {"rig": str(rig), "markers_from": str(data / "vicon-nexus-51markers-100hz.c3d"),
         "rate": 10, "frames": 20}).encode())
    assert status == 200, take
    wait_until(lambda: _state(url)["replay"] == take["run"], 120, "the form's take replayed")
    results = json.loads((Path(take["out"]) / "results.json").read_text())
    assert results["params"]["cameras"] == 12 and results["params"]["markers"] == 51
    assert results["params"]["markers_from"].endswith("vicon-nexus-51markers-100hz.c3d")
    frame = json.loads(_get(url + "replay/frame/19")[2])
    names = json.loads(rig.read_text())["cameras"]
    cams = next(t for t in frame["fig"]["data"] if t["name"] == "cameras")
    assert [t.split("<br>")[0] for t in cams["text"]] == [f"{c['name']} (camera {c['id']})" for c in names]
