"""The reconstructed points over the truth: the report's points figure and its scores table
(camsel_cli.report), on a hand-made frame and on a real `camsel simulate --out` run."""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

import numpy as np
import pytest

from camsel_cli.cli import main
from camsel_cli.report import mark_points, point_traces, points_frame, reconstruction_table

RADIUS = 0.02  # m, the default marker radius


def _traces(traces: list[dict]) -> dict[str, dict]:
    """Traces by their legend name without its count ("ghosts (1)" → "ghosts"), and the count."""
    out = {}
    for t in traces:
        m = re.fullmatch(r"(.+) \((\d+)\)", t["name"])
        assert m, t["name"]
        out[m.group(1)] = {**t, "count": int(m.group(2))}
    return out


def _xyz(t: dict) -> np.ndarray:
    return np.c_[t["x"], t["y"], t["z"]].reshape(-1, 3)


def test_hand_made_frame_marks_ghost_duplicate_and_miss() -> None:
    truth = np.array([[0.0, 0.0, 0.0],       # 0: one point on it, a second 6 mm off
                      [1.0, 0.0, 0.0],       # 1: no point, seen by enough cameras → missed
                      [0.0, 1.0, 0.0],       # 2: one point 3 mm off
                      [2.0, 2.0, 2.0],       # 3: no point, seen by too few → not missed
                      [np.nan] * 3])         # 4: absent from the frame
    owed = np.array([True, True, True, False, False])
    points = np.array([[0.001, 0.0, 0.0],    # true positive of 0 (1 mm)
                       [0.0, 1.003, 0.0],    # true positive of 2 (3 mm)
                       [0.0, 0.0, 2.0],      # 2 m from marker 0, more from the rest: ghost
                       [0.006, 0.0, 0.0]])   # within 20 mm of marker 0, which point 0 took
    marks = mark_points(points, truth, owed, RADIUS)
    assert marks["true positives"].tolist() == [True, True, False, False]
    assert marks["ghosts"].tolist() == [False, False, True, False]
    assert marks["duplicates"].tolist() == [False, False, False, True]
    assert marks["missed"].tolist() == [False, True, False, False, False]

    tr = _traces(point_traces(points, truth, marks, ["A", "B", "C", "D", "E"]))
    assert {k: v["count"] for k, v in tr.items()} == {
        "true markers": 4, "true positives": 2, "ghosts": 1, "duplicates": 1, "missed": 1}
    assert np.allclose(_xyz(tr["true markers"]), truth[:4])
    assert np.allclose(_xyz(tr["true positives"]), points[:2])
    assert np.allclose(_xyz(tr["ghosts"]), [[0.0, 0.0, 2.0]])
    assert np.allclose(_xyz(tr["duplicates"]), [[0.006, 0.0, 0.0]])
    assert np.allclose(_xyz(tr["missed"]), [[1.0, 0.0, 0.0]])
    # hover data: the true positives' markers and errors, the ghost's nearest marker and distance
    assert tr["true positives"]["customdata"] == [["A", 1.0], ["C", 3.0]]
    assert tr["ghosts"]["customdata"] == [["A", 2000.0]]
    assert tr["duplicates"]["customdata"] == [["A", 6.0]]
    assert tr["missed"]["customdata"] == ["B"]
    assert tr["ghosts"]["marker"]["symbol"] == "x" and tr["missed"]["marker"]["symbol"] == "circle-open"


def test_frame_without_a_duplicate_has_no_duplicate_entry_and_keeps_the_rest() -> None:
    truth = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    marks = mark_points(np.zeros((0, 3)), truth, np.array([True, False]), RADIUS)
    tr = _traces(point_traces(np.zeros((0, 3)), truth, marks, with_truth=False))
    assert {k: v["count"] for k, v in tr.items()} == {"true positives": 0, "ghosts": 0, "missed": 1}


def test_scores_table_of_a_distributed_take_says_what_was_not_measured() -> None:
    tree = {"points": 17.0, "true_positives": 16.0, "ghosts": 1.0, "duplicates": 0.0,
            "missed": 0.5, "rms_mm": 2.25, "p95_mm": None, "ray_tests": 47.4, "ms": 6.5,
            "by_level": []}
    blank = dict.fromkeys(tree, None)
    rec = {"mode": "geometry", "frames": 20, "tree": tree, "all_pairs": blank, "oracle": {},
           "frames_without_points": 2}
    t = reconstruction_table(rec, 2, distributed=True)
    assert [c["name"] for c in t["columns"]] == ["", "points", "true positives", "ghosts",
                                                 "duplicates", "missed", "RMS", "p95",
                                                 "ray tests", "time"]
    assert t["rows"][0] == ["tree", "17", "16", "1", "0", "0.5", "2.25 mm", "—", "47.4", "6.5 ms"]
    assert t["rows"][1] == ["all pairs — not measured in a distributed take"] + ["—"] * 9
    assert t["rows"][2] == ["oracle — not measured in a distributed take"] + ["—"] * 9
    assert "over 20 frames" in t["note"] and "2 frames had a tree but no points" in t["note"]
    assert reconstruction_table(None, 2, distributed=True) is None


@pytest.mark.integration
def test_simulate_report_draws_the_points_over_the_truth(tmp_path: Path) -> None:
    from sim.c3d import read_points

    out = tmp_path / "sim"
    assert main(["simulate", "--cameras", "6", "--markers", "30", "--frames", "5",
                 "--out", str(out)]) == 0
    page = (out / "report.html").read_text()
    m = re.search(r'<script type="application/json" id="camsel-figures">(.*?)</script>', page, re.S)
    figs = json.loads(m.group(1).replace("<\\/", "</"))
    assert 'id="fig-points"' in page and "points" in figs
    title = figs["points"]["layout"]["title"]["text"]
    t = int(re.search(r"frame (\d+)", title).group(1))
    # The C3D file's own slots (sim.c3d): one per true marker (its true positive or a gap), then
    # GHOST_k, DUP_k. The figure must find the same split, and the frame with the most points.
    xyz, labels, _ = read_points(out / "markers.c3d")
    valid = ~np.isnan(xyz).any(axis=2)
    assert valid[t].sum() == valid.sum(axis=1).max()
    kind = np.array([lb.split("_")[0] if lb.startswith(("GHOST_", "DUP_")) else "marker"
                     for lb in labels])
    tr = _traces(figs["points"]["data"])
    assert tr["true positives"]["count"] == (valid[t] & (kind == "marker")).sum()
    assert tr["ghosts"]["count"] == (valid[t] & (kind == "GHOST")).sum()
    assert tr.get("duplicates", {"count": 0})["count"] == (valid[t] & (kind == "DUP")).sum()
    truth, _, _ = read_points(out / "truth.c3d")
    assert tr["true markers"]["count"] == (~np.isnan(truth[t]).any(axis=1)).sum()
    # Missed: the run's reconstructable count of that frame, less the true positives it owed.
    results = json.loads((out / "results.json").read_text())
    owed = results["frames"][t]["reconstructable"]
    assert owed - tr["true positives"]["count"] <= tr["missed"]["count"] <= owed
    assert "markers seen by ≥ 2 cameras in this frame" in page
    # The scores table, for people: the run's tree / all pairs / oracle, no repr or JSON cell.
    table = re.search(r'<table id="reconstruction-table">(.*?)</table>', page, re.S).group(1)
    cells = [re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<t[dh][^>]*>(.*?)</t[dh]>",
                                                                   table, re.S)]
    assert {"tree", "all pairs", "oracle", "true positives", "ghosts", "missed"} <= set(cells)
    rec = results["reconstruction"]
    row = cells[cells.index("tree") + 1:cells.index("tree") + 10]
    assert float(row[1]) == pytest.approx(rec["tree"]["true_positives"], rel=5e-3)
    assert row[5].endswith(" mm") and row[8].endswith(" ms")
    assert not [c for c in cells if c in ("None", "True", "False", "null", "nan")
                or c.startswith(("{", "["))], cells
    assert "by_level" not in re.sub(r"<script\b[^>]*>.*?</script>", "", page, flags=re.S)
    # The chosen frame's own scores, in the same grid: its entry of results.json's frames.
    shown = int(re.search(r"<h3>frame (\d+)</h3>", page).group(1))
    table = re.search(r'<table id="frame-reconstruction-table">(.*?)</table>', page, re.S).group(1)
    cells = [re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<t[dh][^>]*>(.*?)</t[dh]>",
                                                                   table, re.S)]
    own = results["frames"][shown]["reconstruction"]
    for part, name in (("tree", "tree"), ("all_pairs", "all pairs"), ("oracle", "oracle")):
        row = cells[cells.index(name) + 1:cells.index(name) + 10]
        assert [int(row[i]) for i in range(5)] == [own[part][k] for k in (
            "points", "true_positives", "ghosts", "duplicates", "missed")], (part, row)
    assert f"Frame {shown}'s own reconstruction" in html.unescape(page)
    # A run whose frame cannot be made again (another seed) counts every present marker as owed.
    results["params"]["seed"] = 12345
    rig = json.loads((out / "rig.json").read_text())
    pf = points_frame(out, results, rig)
    assert pf["frame"] == t and not pf["seen"]
    assert pf["reconstructable"].tolist() == (~np.isnan(truth[t]).any(axis=1)).tolist()
    # An unreadable markers.c3d leaves the rest of the report, and says why the points are not there.
    from camsel_cli.commands.report import write_report

    (out / "markers.c3d").write_bytes(b"not a c3d file")
    page = write_report(out).read_text()
    assert "reconstructed points not shown" in page and 'id="fig-points"' not in page
    assert 'id="reconstruction-table"' in page


def test_scores_table_says_all_pairs_was_not_run_and_why() -> None:
    tree = {"points": 999.0, "true_positives": 988.0, "ghosts": 6.5, "duplicates": 4.4,
            "missed": 3.7, "rms_mm": 1.06, "p95_mm": 1.38, "ray_tests": 916591.0, "ms": 1950.0,
            "by_level": []}
    skipped = {**dict.fromkeys(tree, None), "skipped_frames": 10, "estimated_s": 640.0}
    del skipped["by_level"]
    rec = {"mode": "geometry", "frames": 10, "tree": tree, "all_pairs": skipped,
           "oracle": {**tree, "ray_tests": 0.0}}
    t = reconstruction_table(rec, 2, distributed=False)
    assert t["rows"][1] == ["all pairs — not run: expected to take ~640 s a frame"] + ["—"] * 9
    assert "All pairs was not run on 10 of the frames" in t["note"]
    assert not any("skipped_frames" in str(r) for r in t["rest"]), t["rest"]
