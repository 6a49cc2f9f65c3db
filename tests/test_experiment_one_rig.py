"""The experiment page of one rig (`camsel experiment --grid variants --rig R --markers-from T`):
one world, so figure 8 draws each variant in a hue of its own, and figure 9, which would repeat
it, says so instead of drawing the same lines again."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import finish_page, headless_chrome, page_counts
from test_report import PAGE_LOAD_S, _embedded

from camsel_cli.cli import main

pytestmark = pytest.mark.integration
DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture(scope="module")
def one_rig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("one-rig")
    rig = tmp / "mouse.json"
    assert main(["rig", "--import", str(DATA / "anipose-12cam-calibration.toml"), "--format",
                 "anipose", "--out", str(rig)]) == 0
    out = tmp / "exp"
    assert main(["experiment", "--grid", "variants", "--rig", str(rig), "--markers-from",
                 str(DATA / "vicon-nexus-51markers-100hz.c3d"), "--markers-transform", "0.5",
                 "--marker-radius", "0.0035", "--latency-frames", "0", "--repeats", "2",
                 "--frames", "5", "--out", str(out), "--no-progress", "--json"]) == 0
    return out


def test_one_rig_draws_what_varies(one_rig: Path, chromium: tuple[str, str], tmp_path: Path) -> None:
    data = _embedded((one_rig / "report.html").read_text(), "camsel-experiment")
    assert data["values"]["markers"] == [51] and data["values"]["cameras"] == [12]
    driver = headless_chrome(chromium, "1400,2400")
    try:
        driver.set_page_load_timeout(PAGE_LOAD_S)
        driver.get((one_rig / "report.html").as_uri())
        page_counts(driver, "return {n: document.querySelectorAll('#fig8 .scatterlayer .trace')"
                            ".length}", lambda c: c["n"] > 0)
        drawn = driver.execute_script("""
            const gd = document.querySelector('#fig8 .js-plotly-plot');
            return {title: gd.layout.title.text, metric: document.querySelector(
                      '#fig8 select[data-control="metric"]').value,
                    lines: gd.data.filter((t) => t.mode === 'lines+markers').map((t) => (
                      {name: t.name, x: t.xaxis, colour: t.line.color, dash: t.line.dash,
                       y: Array.from(t.y)})),
                    fig9: document.getElementById('fig9').innerText,
                    fig9plots: document.querySelectorAll('#fig9 .js-plotly-plot').length,
                    heads: Array.from(document.querySelectorAll('h2')).map((h) => h.innerText)};""")
        severe = finish_page(driver, tmp_path, "experiment-one-rig")
    finally:
        driver.quit()
    assert not severe, severe
    first = [t for t in drawn["lines"] if t["x"] == "x"]  # panel 1: 2 rays
    variants = data["values"]["variant"]
    assert sorted(t["name"] for t in first) == sorted(variants)  # a line a variant, named so
    assert len({t["colour"] for t in first}) == len(variants)  # each its own hue
    assert {t["dash"] for t in first} == {"solid"}
    assert drawn["metric"] == "cumulative_share" and "each variant" in drawn["title"]
    for t in first:  # the values are the cell's means, the variant's own
        cell = next(c for c in data["cells"] if c["key"]["variant"] == t["name"]
                    and c["key"]["rays"] == 2)
        assert t["y"] == pytest.approx(cell["levels"]["cumulative_share"]["mean"])
    assert len({tuple(t["y"]) for t in first}) > 1  # the variants differ on this rig
    assert drawn["fig9plots"] == 0 and "figure 8 draws each variant" in drawn["fig9"]
    assert "figure 8: per level, each variant (cameras = 12)" in drawn["heads"]
