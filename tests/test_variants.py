"""`camsel experiment --grid variants`: each row is what `camsel simulate` gives for that
variant, the pooled table is the mean of the rows, the distributed part plays every variant."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from camsel_cli import cli
from camsel_cli import variants as app_variants

CAMSEL = [sys.executable, "-m", "camsel_cli.cli"]


def camsel(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([*CAMSEL, *args], capture_output=True, text=True, check=check,
                          timeout=600)


def simulate_json(*args: str) -> dict:
    """`camsel simulate ARGS --json`, run in this process: the same command and output, without
    an interpreter started per row."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli.main(["simulate", *args, "--json"]) == 0
    return json.loads(buf.getvalue())


def read_runs(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def small_grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("variants")
    camsel("experiment", "--grid", "variants", "--small", "--repeats", "2", "--frames", "6",
           "--latency-frames", "0", "--variants", "report,max,rebuild-5", "--jobs", "2",
           "--out", str(out), "--no-progress")
    return out


def test_each_row_is_what_simulate_gives(small_grid: Path) -> None:
    rows = read_runs(small_grid / "runs.csv")
    checked = 0
    for variant, extra in (("max", ["--first-level", "max"]),
                           ("rebuild-5", ["--rebuild-every", "5"]),
                           ("report", [])):
        for rays in ("2", "3"):
            got = [r for r in rows if r["variant"] == variant and r["world"] == "M40xN10"
                   and r["repeat"] == "1" and r["rays"] == rays]
            res = simulate_json("--cameras", "10", "--markers", "40", "--frames", "6",
                                "--seed", "1", "--rays", rays, *extra)
            assert len(got) == len(res["levels"]) > 1
            for row, lv in zip(got, res["levels"], strict=True):
                for k in ("new", "unmatched", "cumulative_share", "ray_comparisons"):
                    assert float(row[k]) == pytest.approx(lv[k], rel=1e-12), (variant, k)
            # levels with rate 0, recounted here from simulate's own per-frame scores
            zero = chances = 0
            for f in res["frames"]:
                left = f["reconstructable"]
                for lv in f["levels"]:
                    if lv["level"] >= 1 and left > 0:
                        chances += 1
                        zero += lv["new"] == 0
                    left -= lv["new"]
            assert int(got[0]["zero_rate_levels"]) == zero
            assert int(got[0]["zero_rate_chances"]) == chances
            checked += 1
    assert checked == 6


def test_table_is_the_pooled_mean_of_the_rows(small_grid: Path) -> None:
    rows = read_runs(small_grid / "runs.csv")
    table = {r["variant"]: r for r in json.loads((small_grid / "variants.json").read_text())
             ["table"]}
    assert list(table) == ["report", "max", "rebuild-5"]
    for v, t in table.items():
        # share after level 1 with 2 rays: one value per run (world, repeat), averaged
        per_run: dict[tuple[str, str], float] = {}
        for r in rows:
            if r["variant"] == v and r["rays"] == "2" and r["level"] == "1":
                per_run[(r["world"], r["repeat"])] = float(r["cumulative_share"])
        assert len(per_run) == 4  # 2 worlds × 2 repeats
        assert t["share2_L1"] == pytest.approx(sum(per_run.values()) / 4, rel=1e-12)
        assert t["e2e_p50_ms"] is None  # --latency-frames 0
    md = (small_grid / "variants.md").read_text()
    assert md.count("\n| report |") == 1 and "rebuild-5" in md


def test_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    for args, text in ((["--variants", "report,nope"], "unknown"),
                       (["--latency-frames", "-1"], "--latency-frames"),
                       (["--grid", "paper", "--rig", "x.json"], "--grid variants")):
        grid = [] if "--grid" in args else ["--grid", "variants"]
        p = camsel("experiment", *grid, *args, "--out", str(tmp_path / "o"), check=False)
        assert p.returncode == 2, p.stderr
        assert text in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_distributed_latency_plays_each_variant(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                ) -> None:
    monkeypatch.setitem(app_variants.LATENCY_RUN, "cameras", 4)
    monkeypatch.setitem(app_variants.LATENCY_RUN, "markers", 20)
    monkeypatch.setitem(app_variants.LATENCY_RUN, "rate", 30.0)
    lat = app_variants.distributed_latency(["report", "rebuild-5"], tmp_path, 20, None)
    for v in ("report", "rebuild-5"):
        assert lat[v]["status"] == "complete"
        assert lat[v]["n"] > 0 and lat[v]["p50_us"] > 0
        assert lat[v]["round_trip"]["n"] == 20 and lat[v]["take"]["skipped"] == 0  # lock-step
        res = json.loads((tmp_path / "launch" / v / "results.json").read_text())
        assert res["params"]["rebuild_every"] == (5 if v == "rebuild-5" else 1)
        assert res["params"]["cameras"] == 4 and res["params"]["markers"] == 20
    # with K = 5 the camnodes were woken on 4 of the 20 frames only: fewer messages per frame
    assert lat["rebuild-5"]["deliveries_per_frame"]["camnode"] < \
        lat["report"]["deliveries_per_frame"]["camnode"] / 2
