"""The HTML report: built from a real tiny take of `camsel launch`, self-contained, consistent with
the run's own scores, and rendered by a real headless chromium (Debian's, driven by Selenium)."""

from __future__ import annotations

import json
import re
import shutil
import sys
import time
from pathlib import Path

import pytest
from _procs import Procs
from conftest import finish_page, headless_chrome

from app.cli import main
from app.report import build_html, camera_pairs, frame_view, load_run, plotly_js, tree_svg

ROOT = Path(__file__).resolve().parents[1]
N_CAMERAS, N_MARKERS, N_FRAMES, FRAME = 4, 30, 10, 3

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished lockstep take (trees saved); launch writes report.html at its end."""
    out = tmp_path_factory.mktemp("take") / "run"
    procs = Procs()
    try:
        proc = procs.start([sys.executable, "-m", "app.cli", "launch", "--pace", "lockstep",
                            "--cameras", str(N_CAMERAS), "--markers", str(N_MARKERS),
                            "--frames", str(N_FRAMES), "--save-trees", "--out", str(out)],
                           log=out.parent / "launch.log", cwd=ROOT)
        rc = proc.wait(timeout=240)
    finally:
        left = procs.stop_all()
    assert not left, f"process groups left running: {left}"
    assert rc == 0, (out.parent / "launch.log").read_text()[-2000:]
    return out


def _figures(page: str) -> dict:
    m = re.search(r'<script type="application/json" id="camsel-figures">(.*?)</script>', page, re.S)
    assert m, "no embedded figure data"
    return json.loads(m.group(1).replace("<\\/", "</"))


def _outside_scripts(page: str) -> str:
    return re.sub(r"<script\b[^>]*>.*?</script>", "<script></script>", page, flags=re.S)


def test_launch_writes_a_self_contained_report(run_dir: Path) -> None:
    page = (run_dir / "report.html").read_text()
    markup = _outside_scripts(page)
    # Nothing fetched: no element names an outside resource, no script has a src at all.
    assert not re.search(r"""<(script|link|img|iframe)\b[^>]*\b(src|href)\s*=\s*["']?(https?:)?//""",
                         page, re.I)
    assert not re.search(r"<script\b[^>]*\bsrc\s*=", markup, re.I)
    assert plotly_js() in page  # the vendored bundle, inlined
    rig = json.loads((run_dir / "rig.json").read_text())
    scene = _figures(page)["scene"]
    cams = next(t for t in scene["data"] if t["name"] == "cameras")
    assert [list(p) for p in zip(cams["x"], cams["y"], cams["z"], strict=True)] == \
        [c["T_wc"] for c in rig["cameras"]]
    params = json.loads((run_dir / "results.json").read_text())["params"]
    assert f"<td>{params['cost']}</td>" in markup and f"<td>{params['seed']}</td>" in markup


def test_marker_status_agrees_with_the_runs_scores(run_dir: Path) -> None:
    results, rig = load_run(run_dir)
    view = frame_view(results, run_dir / "rig.json", FRAME)
    assert view["tree_source"] == "run"
    scene = _figures(build_html(results, rig, view, js=""))["scene"]
    counts = {t["name"]: len(t["x"]) for t in scene["data"][4:]}
    # The sim node scored the frame (evaluate_tree over its own world); the report's status comes
    # from a world re-generated offline: they agree marker for marker in count.
    ev = next(e for e in results["frames"] if e["frame"] == FRAME)
    for lv in ev["levels"]:
        assert counts.get(f"reconstructed at level {lv['level']}", 0) == lv["new"]
    rays = results["params"]["rays"]
    assert counts.get(f"seen by < {rays} cameras", 0) == N_MARKERS - ev["reconstructable"]
    assert sum(counts.values()) == N_MARKERS


def test_cameras_coloured_by_level0_groups(run_dir: Path) -> None:
    results, rig = load_run(run_dir)
    tree = results["trees"][FRAME]
    page = build_html(results, rig, frame_view(results, run_dir / "rig.json", FRAME), js="")
    colours = next(t for t in _figures(page)["scene"]["data"] if t["name"] == "cameras")[
        "marker"]["color"]
    pairs = camera_pairs(tree, N_CAMERAS)
    for a in range(N_CAMERAS):
        for b in range(N_CAMERAS):
            assert (colours[a] == colours[b]) == (pairs[a] == pairs[b])


def test_offline_tree_equals_the_takes_tree(run_dir: Path) -> None:
    """Without saved trees the report builds the frame's tree offline; a lockstep take's trees
    equal `camsel simulate`'s."""
    results, _ = load_run(run_dir)
    saved = results.pop("trees")[FRAME]
    view = frame_view(results, run_dir / "rig.json", FRAME)
    assert view["tree_source"] == "offline"
    assert [[g["cameras"] for g in lv] for lv in view["tree"]["levels"]] == \
        [[g["cameras"] for g in lv] for lv in saved["levels"]]


def test_tree_svg_has_every_camera_and_group(run_dir: Path) -> None:
    tree = load_run(run_dir)[0]["trees"][FRAME]
    svg = tree_svg(tree)
    assert svg.count('class="camera"') == N_CAMERAS
    assert svg.count('class="group"') == sum(len(lv) for lv in tree["levels"])


def test_report_command(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "r.html"
    assert main(["report", str(run_dir), "--frame", str(FRAME), "--out", str(out)]) == 0
    assert "frame 3" in out.read_text()
    capsys.readouterr()
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert main(["report", str(tmp_path)]) == 2  # no results.json
    assert main(["report", str(run_dir), "--frame", str(N_FRAMES)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("camsel report: error:") for e in err)


# ---- a real browser ----------------------------------------------------------------------------

def test_report_renders_in_headless_chromium(run_dir: Path, chromium: tuple[str, str],
                                             tmp_path: Path) -> None:
    driver = headless_chrome(chromium, "1400,2200", "--use-angle=swiftshader",
                             "--enable-unsafe-swiftshader")  # WebGL without a GPU
    try:
        driver.set_page_load_timeout(60)
        driver.get((run_dir / "report.html").as_uri())
        deadline = time.monotonic() + 30
        counts: dict = {}
        while time.monotonic() < deadline:
            counts = driver.execute_script(
                "return {gl: document.querySelectorAll('#fig-scene canvas').length,"
                " plots: document.querySelectorAll('.js-plotly-plot').length,"
                " groups: document.querySelectorAll('#tree-svg g.group').length,"
                " leaves: document.querySelectorAll('#tree-svg g.camera').length}")
            if counts["gl"] and counts["plots"] >= 5:
                break
            time.sleep(0.2)
        severe = finish_page(driver, tmp_path, "report")
    finally:
        driver.quit()
    assert not severe, severe
    tree = load_run(run_dir)[0]["trees"][0]
    assert counts["gl"] >= 1, counts  # the 3D scene's WebGL canvas
    assert counts["plots"] == 5, counts  # scene, two level plots, stage bars, CDF
    assert counts["leaves"] == N_CAMERAS and counts["groups"] == sum(len(lv) for lv in tree["levels"])


def test_large_rig_scene_stays_few_traces(tmp_path: Path) -> None:
    """500 cameras and 500 markers (a `camsel simulate` result beside its rig.json): every
    pyramid is in one line trace, so the scene has a handful of traces whatever N is."""
    from camsel.rigio import save_rig
    from sim.simulate import RunParams, make_rig, run_simulation

    params = RunParams(cameras=500, markers=500, frames=1, seed=1)
    save_rig(make_rig(params), tmp_path / "rig.json")
    (tmp_path / "results.json").write_text(json.dumps(run_simulation(params)))
    results, rig = load_run(tmp_path)
    view = frame_view(results, tmp_path / "rig.json", 0)
    assert view["tree_source"] == "offline"
    data = _figures(build_html(results, rig, view, js=""))["scene"]["data"]
    assert len(data) <= 4 + 2 + len(view["tree"]["levels"])  # box, cameras, axes, pyramids, markers
    pyr = next(t for t in data if t["name"] == "view pyramids")
    assert pyr["x"].count(None) == 500 and pyr["visible"] is False
    assert sum(len(t["x"]) for t in data[4:]) == 500


def test_a_failing_report_does_not_fail_the_take(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture) -> None:
    import app.commands.report as report_cmd

    def broken(*_a: object, **_k: object) -> Path:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(report_cmd, "write_report", broken)
    out = tmp_path / "run"
    assert main(["launch", "--pace", "lockstep", "--cameras", "3", "--markers", "10", "--frames",
                 "2", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "warning: no report.html (disk on fire)" in err
    assert json.loads((out / "results.json").read_text())["status"] == "complete"
    assert not (out / "report.html").exists()


@pytest.mark.parametrize("text", ["[", "[]", '{"params": 5}', '{"params": {"frames": "x"}}',
                                  '{"params": {"frames": 2}, "latency": {"stages": {"a": 7}}}',
                                  '{"params": {"frames": 2}, "trees": [{"levels": [[{"cameras": ["a"]}]]}]}'])
def test_bad_results_give_one_line_errors(run_dir: Path, tmp_path: Path, text: str,
                                          capsys: pytest.CaptureFixture) -> None:
    shutil.copy(run_dir / "rig.json", tmp_path / "rig.json")
    (tmp_path / "results.json").write_text(text)
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("camsel report: error:"), err


def test_simulate_out_writes_a_run_with_its_report(tmp_path: Path) -> None:
    from camsel import wire

    out = tmp_path / "sim"
    args = ["simulate", "--cameras", "5", "--markers", "40", "--frames", "4", "--seed", "2"]
    assert main([*args, "--out", str(out)]) == 0
    results, rig = load_run(out)
    assert len(results["trees"]) == 4 and len(rig["cameras"]) == 5
    for tree in results["trees"]:
        wire.check_tree(tree, 5)
    page = (out / "report.html").read_text()
    assert not re.search(r"""<(script|link|img|iframe)\b[^>]*\b(src|href)\s*=\s*["']?(https?:)?//""",
                         page)  # nothing fetched when the page opens
    # A second run into the same folder moves the first one's outputs aside, report included.
    assert main([*args, "--out", str(out)]) == 0
    assert {p.name for p in (out / "previous").iterdir()} >= {"results.json", "rig.json",
                                                              "report.html"}
