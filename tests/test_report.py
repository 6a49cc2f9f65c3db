"""The HTML report: built from a real tiny take of `camsel launch`, self-contained, consistent with
the run's own scores, and rendered by a real headless chromium (Debian's, driven by Selenium)."""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import pytest
from _procs import Procs
from conftest import finish_page, headless_chrome, page_counts

from camsel_cli.cli import main
from camsel_cli.report import build_html, camera_pairs, frame_view, load_run, plotly_js, tree_svg

ROOT = Path(__file__).resolve().parents[1]
N_CAMERAS, N_MARKERS, N_FRAMES, FRAME = 4, 30, 10, 3
# A page inlines the 3.6 MB plotly bundle and draws WebGL in software: on a busy 2-core machine
# its load takes a minute at times. A wait, not a measurement.
PAGE_LOAD_S = 180

pytestmark = pytest.mark.integration


def _camsel_into(out: Path, command: str, *args: str) -> Path:
    """`camsel COMMAND ARGS --out OUT` to its end (log: OUT's parent / COMMAND.log); OUT."""
    log = out.parent / f"{command}.log"
    procs = Procs()
    try:
        proc = procs.start([sys.executable, "-m", "camsel_cli.cli", command, *args, "--out", str(out)],
                           log=log, cwd=ROOT)
        rc = proc.wait(timeout=240)
    finally:
        left = procs.stop_all()
    assert not left, f"process groups left running: {left}"
    assert rc == 0, log.read_text()[-2000:]
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished lockstep take (trees saved); launch writes report.html at its end."""
    return _camsel_into(tmp_path_factory.mktemp("take") / "run", "launch", "--pace", "lockstep",
                        "--cameras", str(N_CAMERAS), "--markers", str(N_MARKERS),
                        "--frames", str(N_FRAMES), "--save-trees")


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

#: The page's visible text, its table cells and its latency table's rows, read in the browser.
READ_PAGE = """return {text: document.body.innerText,
  cells: Array.from(document.querySelectorAll('td, th')).map((c) => c.innerText.trim()),
  latency: Array.from(document.querySelectorAll('#latency-table tr')).slice(1).map(
    (r) => Array.from(r.cells).map((c) => c.innerText.trim()))}"""
REPRS = ("None", "True", "False", "null", "undefined", "NaN", "[]", "{}")


def assert_reads_well(page: dict) -> None:
    """What a person sees: no JSON or Python repr in the text, no None / True / False cell."""
    for raw in ('{"', "{'", '["', "['", "[{"):
        assert raw not in page["text"], (raw, page["text"][page["text"].find(raw) - 200:][:400])
    bad = [c for c in page["cells"] if c in REPRS or c.startswith(("[", "{"))]
    assert not bad, bad


def assert_latency_in_ms(rows: list[list[str]], lat: dict) -> None:
    """The latency table: every percentile cell in ms, and each equal (to its 3 significant
    digits) to results.json's µs over 1000."""
    want = {s.replace("_", " "): v for s, v in lat["stages"].items()}
    want["end to end"] = lat["end_to_end"]
    assert {r[0] for r in rows} >= set(want), rows
    for r in rows:
        if r[0] not in want:
            continue
        for cell, q in zip(r[1:5], ("p50_us", "p95_us", "p99_us", "max_us"), strict=True):
            assert cell.endswith(" ms"), r
            assert float(cell[:-3]) == pytest.approx(want[r[0]][q] / 1e3, rel=6e-3), (r, q)


def test_report_renders_in_headless_chromium(run_dir: Path, chromium: tuple[str, str],
                                             tmp_path: Path) -> None:
    driver = headless_chrome(chromium, "1400,2200", "--use-angle=swiftshader",
                             "--enable-unsafe-swiftshader")  # WebGL without a GPU
    try:
        driver.set_page_load_timeout(PAGE_LOAD_S)
        driver.get((run_dir / "report.html").as_uri())
        counts = page_counts(
            driver,
            "return {gl: document.querySelectorAll('#fig-scene canvas').length,"
            " plots: document.querySelectorAll('.js-plotly-plot').length,"
            " groups: document.querySelectorAll('#tree-svg g.group').length,"
            " leaves: document.querySelectorAll('#tree-svg g.camera').length}",
            lambda c: c["gl"] and c["plots"] >= 5)
        page = driver.execute_script(READ_PAGE)
        legends = driver.execute_script(
            "return Array.from(document.querySelectorAll('.js-plotly-plot'))"
            ".map((gd) => gd.querySelectorAll('.legend').length)")
        severe = finish_page(driver, tmp_path, "report")
    finally:
        driver.quit()
    assert not severe, severe
    assert_reads_well(page)
    results = load_run(run_dir)[0]
    assert_latency_in_ms(page["latency"], results["latency"])
    assert "per-frame mean" in page["text"]  # the level table says what its columns are
    assert legends == [1] * 5, legends  # a legend on every plot, one-trace plots too
    tree = results["trees"][0]
    assert counts["gl"] >= 1, counts  # the 3D scene's WebGL canvas
    assert counts["plots"] == 5, counts  # scene, two level plots, stage bars, CDF
    assert counts["leaves"] == N_CAMERAS and counts["groups"] == sum(len(lv) for lv in tree["levels"])


def test_faults_drops_and_new_keys_read_as_tables(run_dir: Path, chromium: tuple[str, str],
                                                  tmp_path: Path) -> None:
    """Missing cameras as a camera × frame strip and a per-camera table, drops by process as a
    table, and keys this version has never seen (a ``reconstruction`` section, a per-frame
    ``outcome``) as tables too: never JSON."""
    results, rig = load_run(run_dir)
    results["faults"]["cameras_missing"] = [
        {"camera": 1, "first": 0, "last": 2, "frames": 3, "absent": 3},
        {"camera": 1, "first": 6, "last": 6, "frames": 1, "absent": 0},
        {"camera": 3, "first": 4, "last": 9, "frames": 6, "absent": 0}]
    results["drops"]["by_process"] = {"coordinator/0": {"rows/field": 2}, "camnode/2": {"tables/decode": 1}}
    results["reconstruction"] = {"matched": 12, "rmse_mm": 0.4, "ghost": False, "method": None,
                                 "per_level": [{"level": 0, "points": 10}, {"level": 1, "points": 2}]}
    for e in results["frames"]:
        e["outcome"] = "kept"
    page_file = tmp_path / "faults.html"
    page_file.write_text(build_html(results, rig, frame_view(results, run_dir / "rig.json", FRAME)))
    driver = headless_chrome(chromium, "1400,2200")
    try:
        driver.set_page_load_timeout(PAGE_LOAD_S)
        driver.get(page_file.as_uri())
        page = driver.execute_script(READ_PAGE)
        got = driver.execute_script("""
            const rows = (sel) => Array.from(document.querySelectorAll(sel + ' tr')).slice(1)
              .map((r) => Array.from(r.cells).map((c) => c.innerText.trim()));
            const bars = Array.from(document.querySelectorAll('#missing-strip rect.gap'));
            return {missing: rows('#missing-table'), drops: rows('#section-drops h3 + table'),
                    bars: bars.map((b) => [b.getAttribute('fill'), b.querySelector('title').textContent])}
            """)
    finally:
        driver.quit()
    assert_reads_well(page)
    # Worked by hand from the three runs above: camera 1 misses 3 + 1 frames in two runs, 3 of
    # them with its token down; camera 3 misses 6 frames, all by late rows.
    assert got["missing"] == [["camera 1", "4", "0–6", "2", "absent in 3, rows late in 1"],
                              ["camera 3", "6", "4–9", "1", "rows late"]], got["missing"]
    assert [b[1] for b in got["bars"]] == [
        "camera 1: frames 0–2, missing from 3 tree(s), absent in 3",
        "camera 1: frames 6–6, missing from 1 tree(s), absent in 0",
        "camera 3: frames 4–9, missing from 6 tree(s), absent in 0"]
    assert got["bars"][0][0] != got["bars"][1][0] == got["bars"][2][0]  # absent vs late rows
    assert ["camnode/2", "tables/decode", "1"] in got["drops"] and \
        ["coordinator/0", "rows/field", "2"] in got["drops"], got["drops"]
    text = page["text"]
    assert "rmse\t0.4 mm" in text and "ghost\tno" in text and "method\t—" in text, text[-1500:]
    assert "outcome\tkept" in text


def test_values_read_for_people() -> None:
    from camsel_cli.report import cell_text, label

    assert [cell_text(v) for v in (None, True, False, 3, 2.0, 0.123456, 1234.56, 123456.7)] == \
        ["—", "yes", "no", "3", "2", "0.123", "1234.6", "123457"]
    assert cell_text(101071.7, "p99_us") == "101.1 ms" and cell_text(5_000_000, "x_ns") == "5 ms"
    assert cell_text(0.05, "sigma") == "0.05 m" and cell_text(60, "rate_hz") == "60 Hz"
    assert cell_text(float("nan")) == "—" and cell_text("greedy", "assign") == "greedy"
    assert label("p99_us") == "p99" and label("rx_bytes") == "rx bytes" and label("first_level") == \
        "first level"


def test_text_from_results_is_escaped(tmp_path: Path) -> None:
    """Autoescape: markup in a results.json string is text in the tables and stays inert in the
    embedded figure data (which still parses back to the same string)."""
    from camsel.rigio import save_rig
    from sim.simulate import RunParams, make_rig, run_simulation

    params = RunParams(cameras=3, markers=5, frames=1, seed=1)
    save_rig(make_rig(params), tmp_path / "rig.json")
    bad = "</script><script>alert(1)</script><b>x</b>"
    results = {**run_simulation(params), "run": {"id": bad}, "notes": {"who": bad}}
    (tmp_path / "results.json").write_text(json.dumps(results))
    results, rig = load_run(tmp_path)
    rig["cameras"][0]["name"] = bad
    page = build_html(results, rig, frame_view(results, tmp_path / "rig.json", 0), js="")
    assert bad not in page and "alert(1)" not in _outside_scripts(page).replace(
        "&lt;/script&gt;&lt;script&gt;alert(1)&lt;/script&gt;&lt;b&gt;x&lt;/b&gt;", "")
    assert page.count("<script") == 3  # the bundle, the figure data, the drawing script
    cams = next(t for t in _figures(page)["scene"]["data"] if t["name"] == "cameras")
    assert cams["text"][0].startswith(bad)  # JSON-escaped in the page, the same string back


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
    import camsel_cli.commands.report as report_cmd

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


# ---- an experiment folder ----------------------------------------------------------------------

EXP_LEVEL_KEYS = ("markers", "cameras", "rays", "cost", "first_level", "repeat")


@pytest.fixture(scope="module")
def experiment_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """`camsel experiment --grid small --repeats 1` (its --json summary beside it)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("exp") / "grid"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["experiment", "--grid", "small", "--repeats", "1", "--jobs", "1", "--json",
                     "--out", str(out)]) == 0
    return out, json.loads(buf.getvalue())


def _embedded(page: str, element_id: str) -> dict:
    m = re.search(rf'<script type="application/json" id="{element_id}">(.*?)</script>', page, re.S)
    assert m, f"no embedded {element_id}"
    return json.loads(m.group(1).replace("<\\/", "</"))


def _csv_runs(path: Path) -> dict[tuple, list[dict]]:
    """runs.csv read plainly: (markers, cameras, rays, cost, first_level, repeat) → level rows."""
    import csv

    runs: dict[tuple, list[dict]] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            runs.setdefault(tuple(row[k] for k in EXP_LEVEL_KEYS), []).append(row)
    return runs


def _assert_self_contained(page: str) -> None:
    assert not re.search(r"""<(script|link|img|iframe)\b[^>]*\b(src|href)\s*=\s*["']?(https?:)?//""",
                         page, re.I)
    assert not re.search(r"<script\b[^>]*\bsrc\s*=", _outside_scripts(page), re.I)
    assert plotly_js() in page


def test_experiment_writes_a_self_contained_report(experiment_dir: tuple[Path, dict]) -> None:
    out, summary = experiment_dir
    assert str(out / "report.html") in summary["outputs"]
    _assert_self_contained((out / "report.html").read_text())


def test_experiment_report_data_equal_runs_csv(experiment_dir: tuple[Path, dict]) -> None:
    """The page's numbers against a plain re-reading of runs.csv, and against the experiment's
    own findings (computed by sim.experiment from its runs, not from the CSV)."""
    out, summary = experiment_dir
    data = _embedded((out / "report.html").read_text(), "camsel-experiment")
    runs = _csv_runs(out / "runs.csv")
    assert data["dims"] == ["markers", "cameras", "rays", "cost", "first_level"]
    assert data["variant_dims"] == ["rays", "cost", "first_level"] and data["runs"] == len(runs)
    table = {(v["key"]["rays"], v["key"]["cost"], v["key"]["first_level"]): v
             for v in data["variants"]}
    assert len(table) == 12
    for (rays, cost, first), v in table.items():
        rs = [lv for k, lv in runs.items() if k[2:5] == (str(rays), cost, first)]
        assert v["runs"] == len(rs) == 4  # 2 marker counts × 2 camera counts × 1 repeat
        share1 = sum(float(r[min(1, len(r) - 1)]["cumulative_share"]) for r in rs) / len(rs)
        area = sum(sum(float(x["unmatched"]) for x in r) for r in rs) / len(rs)
        assert v["share_L1"] == pytest.approx(share1, abs=1e-12)
        assert v["area"] == pytest.approx(area, abs=1e-9)
        mine = summary["findings"]["by_variant"][f"rays{rays}_{cost}_{first}"]
        assert round(v["share_L2"], 3) == pytest.approx(mine["share_L2"], abs=1e-3)
        assert round(v["area"], 1) == pytest.approx(mine["mean_area"], abs=0.05)
    # One frame per world: the zero-rate levels from runs.csv are the experiment's own count.
    zero = summary["findings"]["zero_rate_levels"]
    assert sum(v["zero_rate_levels"] for v in table.values()) == zero["count"]
    assert sum(v["zero_rate_chances"] for v in table.values()) == zero["of"]
    # Figures 8/9's cells: one repeat, so the mean per level is the CSV's value and sd is 0.
    for cell in data["cells"]:
        k = cell["key"]
        rows = runs[(str(k["markers"]), str(k["cameras"]), str(k["rays"]), k["cost"],
                     k["first_level"], "0")]
        assert cell["levels"]["unmatched"]["mean"] == [float(r["unmatched"]) for r in rows]
        assert cell["levels"]["rate"]["mean"] == pytest.approx([float(r["rate"]) for r in rows])
        assert cell["levels"]["unmatched"]["sd"] == [0.0] * len(rows)


def test_extra_runs_csv_columns_become_variants(experiment_dir: tuple[Path, dict],
                                                tmp_path: Path) -> None:
    """Columns the page has never heard of: an integer or text column set per run in every
    world is a variant dimension, a float per run a metric, a per-world text a label."""
    import csv

    from camsel_cli.report import experiment_data, read_runs_csv

    out, _ = experiment_dir
    with open(out / "runs.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    cols = list(rows[0])
    extended = []
    for memory in ("off", "on"):
        for r in rows:
            extended.append({**r, "world": f"M{r['markers']}xN{r['cameras']}", "memory": memory,
                             "rebuild_every": "1" if memory == "off" else "5",
                             "unmatched": str(float(r["unmatched"]) + (memory == "on")),
                             "precision": f"{0.5 + len(r['cost']) / 100:.3f}"})
    path = tmp_path / "runs.csv"
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, ["world", *cols[:5], "memory", "rebuild_every", *cols[5:],
                                "precision"])
        w.writeheader()
        w.writerows(extended)
    data = experiment_data(*read_runs_csv(path))
    assert data["variant_dims"] == ["rays", "cost", "first_level", "memory", "rebuild_every"]
    assert "world" not in data["dims"] and "precision" in data["run_metrics"]
    table = {tuple(v["key"].values()): v for v in data["variants"]}
    assert len(table) == 24
    for (rays, cost, first, memory, rebuild), v in table.items():
        assert (memory, rebuild) in (("off", 1), ("on", 5))
        if memory == "on":
            off = table[(rays, cost, first, "off", 1)]
            depth = sum(len(lv) for k, lv in _csv_runs(out / "runs.csv").items()
                        if k[2:5] == (str(rays), cost, first)) / off["runs"]
            assert v["area"] == pytest.approx(off["area"] + depth)  # one more unmatched a level
        assert v["precision"] == pytest.approx(0.5 + len(cost) / 100)


def test_experiment_report_renders_in_headless_chromium(experiment_dir: tuple[Path, dict],
                                                        chromium: tuple[str, str],
                                                        tmp_path: Path) -> None:
    out, _ = experiment_dir
    data = _embedded((out / "report.html").read_text(), "camsel-experiment")
    driver = headless_chrome(chromium, "1400,2400")
    try:
        driver.set_page_load_timeout(PAGE_LOAD_S)
        driver.get((out / "report.html").as_uri())
        count_js = ("return {plots: document.querySelectorAll('.js-plotly-plot .main-svg').length,"
                    " traces: document.querySelectorAll('.js-plotly-plot .scatterlayer .trace').length,"
                    " rows: document.querySelectorAll('#variant-table tr.variant').length}")
        counts = page_counts(driver, count_js, lambda c: c["plots"] >= 4 and c["traces"])
        # The metric selector redraws figure 8 with the per-level rate of the chosen cells.
        drawn = driver.execute_script("""
            const s = document.querySelector('#fig8 select[data-control="metric"]');
            s.value = 'rate'; s.dispatchEvent(new Event('change'));
            const gd = document.querySelector('#fig8 .js-plotly-plot');
            return gd.data.filter((t) => t.mode === 'lines+markers')
                          .map((t) => ({name: t.name, x: t.xaxis, y: Array.from(t.y)}));""")
        sel = driver.execute_script("""
            const s = document.querySelector('#variants select[data-control="cost"]');
            s.value = 'static'; s.dispatchEvent(new Event('change'));
            return document.querySelectorAll('#variant-table tr.variant').length;""")
        page = driver.execute_script(READ_PAGE)
        severe = finish_page(driver, tmp_path, "experiment")
    finally:
        driver.quit()
    assert not severe, severe
    assert_reads_well(page)
    assert counts["plots"] >= 4 and counts["traces"] > 0, counts  # two figures' SVG layers
    assert counts["rows"] == 12 and sel == 4, (counts, sel)
    # Panel 1 of figure 8: 2 rays × first panel's cost, markers fixed, cameras varied.
    fixed = data["fixed"]["markers"]
    first = [t for t in drawn if t["x"] == "x"]
    assert {t["name"] for t in first} == {f"N={n} {f}" for n in data["values"]["cameras"]
                                          for f in data["values"]["first_level"]}
    for t in first:
        n, f = int(t["name"].split()[0][2:]), t["name"].split()[1]
        cell = next(c for c in data["cells"] if c["key"] == {
            "markers": fixed, "cameras": n, "rays": 2, "cost": data["values"]["cost"][0],
            "first_level": f})
        assert t["y"] == pytest.approx(cell["levels"]["rate"]["mean"])


def test_a_failing_experiment_report_does_not_fail_the_grid(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture) -> None:
    import camsel_cli.report

    def broken(*_a: object, **_k: object) -> Path:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(camsel_cli.report, "write_experiment_report", broken)
    assert main(["experiment", "--grid", "small", "--repeats", "1", "--jobs", "1",
                 "--out", str(tmp_path)]) == 0
    assert "warning: no report.html (disk on fire)" in capsys.readouterr().err
    assert (tmp_path / "runs.csv").is_file() and not (tmp_path / "report.html").exists()


# ---- a profile folder --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def profile_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short `camsel profile --floor` (floor and real run, 4 cameras, 20 frames)."""
    return _camsel_into(tmp_path_factory.mktemp("prof") / "p", "profile", "--cameras", "4",
                        "--markers", "30", "--frames", "20", "--rate", "60", "--floor")


def test_profile_writes_its_report(profile_dir: Path) -> None:
    page = (profile_dir / "report.html").read_text()
    assert "report.html" in (profile_dir.parent / "profile.log").read_text()  # printed
    _assert_self_contained(page)
    doc = json.loads((profile_dir / "profile.json").read_text())
    figs = _figures(page)
    for tag in ("real", "floor"):
        stages = doc["runs"][tag]["latency"]["stages"]
        e2e_us = doc["runs"][tag]["latency"]["end_to_end"]
        for q in ("p50", "p95", "p99"):
            # One bar trace per percentile and run, side by side: nothing stacked, nothing summed.
            bars = next(t for t in figs["stages"]["data"] if t["name"] == f"{q} {tag}")
            assert dict(zip(bars["x"], bars["y"], strict=True)) == {
                **{s: round(v[f"{q}_us"] / 1000, 3) for s, v in stages.items()},
                "end to end (measured)": round(e2e_us[f"{q}_us"] / 1000, 3)}
        e2e = doc["raw"][tag]["samples_ns"]["end_to_end"]
        cdf = next(t for t in figs["cdf"]["data"] if t["name"].startswith(tag))
        assert len(cdf["x"]) == len(e2e) and max(cdf["x"]) == pytest.approx(max(e2e) / 1e6)
        cpu = next(t for t in figs["cpu"]["data"] if t["name"] == tag)
        assert dict(zip(cpu["x"], cpu["y"], strict=True)) == doc["runs"][tag]["latency"]["cpu_run_s"]
    assert figs["stages"]["layout"]["barmode"] == "group"
    # The CDF marks the frame period and the budget that defines "kept", each a legend entry.
    period = next(t for t in figs["cdf"]["data"] if t["name"].startswith("frame period"))
    assert period["x"] == pytest.approx([1e3 / 60] * 2)  # the fixture's --rate 60
    budget = doc["runs"]["real"]["latency"]["budget_ms"]
    kept = next(t for t in figs["cdf"]["data"] if t["name"].startswith("budget"))
    assert kept["x"] == [budget] * 2 and f"{budget:.3g} ms" in kept["name"]
    assert 'href="real/report.html"' in page and (profile_dir / "real" / "report.html").is_file()


def test_profile_report_renders_in_headless_chromium(profile_dir: Path, chromium: tuple[str, str],
                                                     tmp_path: Path) -> None:
    driver = headless_chrome(chromium, "1400,1500")
    try:
        driver.set_page_load_timeout(PAGE_LOAD_S)
        driver.get((profile_dir / "report.html").as_uri())
        counts = page_counts(
            driver,
            "return {plots: document.querySelectorAll('.js-plotly-plot').length,"
            " bars: document.querySelectorAll('.js-plotly-plot .barlayer .trace').length,"
            " lines: document.querySelectorAll('#fig-cdf .scatterlayer .trace').length}",
            lambda c: c["plots"] == 3 and c["bars"] and c["lines"] >= 2)
        page = driver.execute_script(READ_PAGE)
        e2e = driver.execute_script(
            "return Array.from(document.querySelectorAll('#e2e-table tr')).slice(1)"
            ".map((r) => Array.from(r.cells).map((c) => c.innerText.trim()))")
        severe = finish_page(driver, tmp_path, "profile")
    finally:
        driver.quit()
    assert not severe, severe
    assert_reads_well(page)
    doc = json.loads((profile_dir / "profile.json").read_text())
    assert [r[0] for r in e2e] == ["real", "floor"]
    for r in e2e:
        lat = doc["runs"][r[0]]["latency"]["end_to_end"]
        for cell, q in zip(r[1:5], ("p50_us", "p95_us", "p99_us", "max_us"), strict=True):
            assert cell.endswith(" ms") and float(cell[:-3]) == pytest.approx(lat[q] / 1e3, rel=6e-3)
    assert counts["plots"] == 3 and counts["bars"] > 0 and counts["lines"] >= 2, counts


# ---- camsel report DIR on each kind of folder --------------------------------------------------

def test_report_command_tells_the_folder_kind(experiment_dir: tuple[Path, dict], profile_dir: Path,
                                              tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for folder, kind in ((experiment_dir[0], "experiment"), (profile_dir, "profile")):
        out = tmp_path / f"{kind}.html"
        assert main(["report", str(folder), "--out", str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out) == {"report": str(out), "kind": kind}
        assert f"camsel {kind} report" in out.read_text()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "notes.txt").write_text("hello")
    assert main(["report", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"camsel report: error: {bad} is not a run, experiment or profile folder "
                   "(no results.json, runs.csv or profile.json)"]


@pytest.mark.parametrize("name,text", [
    ("runs.csv", ""),
    ("runs.csv", "markers,cameras,level\n40,6,0\n"),
    ("runs.csv", "markers,cameras,level,unmatched,cumulative_share\n40,6,0,3,0.5\n40,6,2,3,0.5\n"),
    ("runs.csv", "markers,cameras,level,unmatched,cumulative_share\n40,6,x,3,0.5\n"),
    ("runs.csv", "markers,cameras,level,unmatched,cumulative_share\n40,6,0,3\n"),
    ("runs.csv", "markers,cameras,level,unmatched,cumulative_share\n"),
    ("runs.csv", b"\xff\xfe\x00"),
    ("profile.json", "{"),
    ("profile.json", "[]"),
    ("profile.json", '{"runs": {"real": {"latency": {"stages": {"a": 5}}}}}'),
    ("profile.json", '{"runs": {"real": {"latency": {"stages": {}}}, "floor": 3}}'),
])
def test_bad_experiment_or_profile_folders_give_one_line_errors(
        tmp_path: Path, name: str, text: str | bytes, capsys: pytest.CaptureFixture) -> None:
    f = tmp_path / name
    f.write_bytes(text) if isinstance(text, bytes) else f.write_text(text)
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("camsel report: error:"), err
