"""`camsel profile` (issue 4): the helpers on a synthetic result, and one real floor + real run."""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from camsel import profiling
from camsel_cli.commands import launch as launch_cmd
from camsel_cli.commands import profile

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PROFILE_TIMEOUT_S = 180.0
PCT_KEYS = {"p50_us", "p95_us", "p99_us", "max_us"}
FRAME_KEYS = {"total", "on_time", "late", "dropped"}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped) counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


# ---- helpers on a synthetic result -------------------------------------------------------------------
def synthetic_result(scale: float, frames: int = 50, cams: int = 3, seed: int = 0) -> dict:
    """A launch result of the shape sim.node builds, with made-up samples (ns)."""
    rng = np.random.default_rng(seed)
    raw = {}
    for s in profiling.STAGE_ORDER:
        n = frames if s in ("row_gather", "tree_build", "tree_publish") else frames * cams
        raw[s] = (rng.exponential(200_000 * scale, n) + 10_000).astype(np.int64)
    raw["end_to_end"] = (rng.exponential(3_000_000 * scale, frames) + 1_000_000).astype(np.int64)
    lat = profiling.summarise(raw)
    due = np.arange(frames, dtype=np.int64) * 8_333_333
    rx = due + raw["end_to_end"]
    rx[-1] = 0  # one frame without a tree
    lat.update(frames=profiling.frame_outcomes(due, rx, 8_333_333),
               take=profiling.take_outcomes(due + 1, due, rx, np.zeros(frames, bool), 25_000_000),
               budget_ms=25.0, pace="realtime", rate_hz=120.0,
               sustained_rate_hz=119.9, clock="monotonic",
               cpu_s={"sim": 0.5 * scale, "camnode": 2.0 * scale, "coordinator": 0.4 * scale},
               cpu_run_s={"sim": 0.25 * scale, "camnode": 1.0 * scale, "coordinator": 0.2 * scale})
    return {"params": {"cameras": cams, "markers": 40, "cost": "quantity", "frames": frames},
            "latency": lat, "drops": {"total": 0}, "processes": {},
            "raw": {"samples_ns": {k: v.tolist() for k, v in raw.items()},
                    "frame_pub_ns": due.tolist(), "tree_rx_ns": rx.tolist(), "due_ns": due.tolist()}}


def test_helpers_on_synthetic_result(tmp_path: Path) -> None:
    real, floor = synthetic_result(2.0), synthetic_result(1.0, seed=1)
    args = argparse.Namespace(per_process=1)
    s = profile.summarise(real, floor, args)
    assert set(s) == {"params", "stages", "end_to_end", "frames", "take", "budget_ms", "growth",
                      "cpu_s", "cpu_run_s", "cpu_ms_per_frame", "deliveries", "box", "floor"}
    # CPU per frame by role: the run's CPU over the 50 frames (no deliveries: all were sent).
    assert s["cpu_ms_per_frame"]["camnode"] == pytest.approx(1e3 * 2.0 / 50)
    assert list(s["stages"]) == list(profiling.STAGE_ORDER)
    assert all(set(p) == PCT_KEYS for p in s["stages"].values())
    assert set(s["end_to_end"]) == PCT_KEYS
    # Expected outcomes straight from the generated latencies: rx = due + e2e, the last rx is 0.
    e2e = np.asarray(real["raw"]["samples_ns"]["end_to_end"][:-1])
    assert s["frames"] == {"total": 50, "on_time": int((e2e <= 8_333_333).sum()),
                           "late": int((e2e > 8_333_333).sum()), "dropped": 1}
    assert 0 < s["frames"]["late"] < 49  # the seed gives both outcomes, so both branches count
    assert set(s["floor"]) == {"end_to_end", "frames"}
    assert "floor" not in profile.summarise(real, None, args)

    text = profile.format_profile(real, floor, 1)
    for name in (*profiling.STAGE_ORDER, "end_to_end", "floor p50", "p99 ×", "sustained", "compute"):
        assert name in text, name
    assert "ratio real/floor" in text
    alone_text = profile.format_profile(real, None, 1)
    assert "floor p50" not in alone_text and "frames floor" not in alone_text

    profile.write_profile_json(tmp_path / "profile.json", s, real, floor)
    doc = json.loads((tmp_path / "profile.json").read_text())
    assert doc["raw"]["floor"]["samples_ns"]["end_to_end"] == floor["raw"]["samples_ns"]["end_to_end"]
    for png, fl in (("both.png", floor), ("real.png", None)):
        profile.plot_profile(tmp_path / png, real, fl)
        assert (tmp_path / png).read_bytes()[:8] == PNG_SIGNATURE


# ---- pure functions on hand-worked inputs -------------------------------------------------------------
def test_take_outcomes_by_hand() -> None:
    # budget 100; frame 0 skipped (never sent), 1 kept, 2 partial, 3 late (whole but past the
    # budget), 4 sent without a tree, 5 partial at exactly the budget.
    pub = np.array([0, 10, 210, 310, 410, 510])
    due = np.array([0, 100, 200, 300, 400, 500])
    rx = np.array([0, 150, 250, 401, 0, 600])
    partial = np.array([False, False, True, False, False, True])
    assert profiling.take_outcomes(pub, due, rx, partial, 100) == {
        "total": 6, "kept": 1, "partial": 2, "late": 1, "no_tree": 1, "skipped": 1}
    # A reconstructing take: points came for frames 1 (kept), 3 (late) and 4 (no tree: not a
    # frame with points, whatever came), not for 2 and 5.
    points = np.array([0, 170, 0, 420, 430, 0])
    out = profiling.take_outcomes(pub, due, rx, partial, 100, points)
    assert (out["points"], out["kept_with_points"]) == (2, 1)
    assert profiling.kept_count(out) == 1
    out = profiling.take_outcomes(pub, due, rx, partial, 100, np.zeros(6))
    assert (out["points"], out["kept_with_points"], profiling.kept_count(out)) == (0, 0, 0)
    assert profiling.kept_count({"kept": 4}) == 4  # a take without --reconstruct


def test_format_take_and_the_warning_name_the_frames_without_points() -> None:
    take = {"total": 600, "kept": 566, "partial": 0, "late": 0, "no_tree": 0, "skipped": 34,
            "points": 230, "kept_with_points": 222, "skipped_by_reason": {"behind": 34}}
    line = profiling.format_take(take, 50)
    assert line.startswith("take: 600 frames, 566 kept (94.3 %: whole tree")
    assert line.endswith("; with their 3D points: 222 of the kept frames (37.0 % of the take), "
                         "230 frames in all")
    # A take stopped after 14 of its 100,000 frames: its shares are of the frames it played.
    cut = {"total": 100_000, "kept": 13, "partial": 0, "late": 0, "no_tree": 1,
           "skipped": 99_986, "points": 12, "kept_with_points": 12,
           "skipped_by_reason": {"stopped": 99_986}}
    assert profiling.format_take(cut, 100) == (
        "take: 100000 frames, 13 kept (92.9 % of the 14 played: whole tree within the 100 ms "
        "budget), 0 partial, 0 late, 1 without a tree, 99986 skipped (stopped 99986); with their "
        "3D points: 12 of the kept frames (85.7 % of the 14 played), 12 frames in all")
    lat = {"take": take, "pace": "realtime", "rate_hz": 60, "budget_ms": 50}
    w = launch_cmd.overload_warning(lat, 41.8)
    assert "222 of 600 frames kept with their 3D points (37.0 %)" in w
    assert "34 skipped (5.7 %: behind 34)" in w
    # 566 kept − 222 with points = 344 shed: 57.3 % of 600; 16.7 ms = the period at 60 Hz
    assert "344 kept frames without their 3D points (57.3 %" in w and "41.8 ms a frame" in w
    assert "16.7 ms period" in w and "matches one frame at a time" in w
    assert "matches up to 2 frames at a time" in launch_cmd.overload_warning(lat, 41.8, 2)
    # Every frame kept with its points: no warning; the trees alone do not decide it.
    whole = {**take, "kept": 600, "skipped": 0, "points": 600, "kept_with_points": 600}
    assert launch_cmd.overload_warning({**lat, "take": whole}) is None
    no_points = {k: v for k, v in whole.items() if k not in profiling.POINTS_KEYS}
    assert launch_cmd.overload_warning({**lat, "take": no_points}) is None
    assert launch_cmd.overload_warning({**lat, "take": {**whole, "kept_with_points": 500}})


def test_growth_compares_the_first_and_last_tenth() -> None:
    # 22 trees: the first 2 (a tenth, at most 20) are warm-up at 9 ms and left out; then 18 at
    # 1 ms and 2 at 5 ms: the last tenth of the 20 (2 trees) is 5× the first tenth.
    pub = np.arange(1, 23) * 10_000_000
    rt = np.r_[np.full(2, 9_000_000), np.full(18, 1_000_000), np.full(2, 5_000_000)]
    g = profiling.growth(pub, pub + rt)
    assert g["window"] == 2 and g["first"]["p99_us"] == 1000.0 and g["last"]["p99_us"] == 5000.0
    assert g["p99_ratio"] == 5.0
    assert profiling.growth(np.zeros(3), np.zeros(3))["p99_ratio"] is None


def test_deliveries_sum_by_role_and_divide_by_frames() -> None:
    counters = {"sim/0": {"tx:input": 20, "txb:input": 2000, "rx:tree": 10, "rxb:tree": 500},
                "camnode/0": {"rx:input": 10, "tx:rows": 10, "frames": 10, "hosted": 2},
                "camnode/1": {"hosted": 0},  # a co-hosted camera's report: no counters of its own
                "camnode/2": {"rx:input": 10, "tx:rows": 10, "rxb:input": 1000}}
    d = profiling.deliveries(counters, 10)
    cam = d["by_role"]["camnode"]
    assert cam["processes"] == 2 and cam["rx"] == 20 and cam["tx"] == 20
    assert cam["rx_per_frame"] == 2.0 and cam["rx_bytes"] == 1000
    assert cam["by_kind"] == {"rx:input": 20, "tx:rows": 20}
    assert d["by_role"]["sim"]["tx_per_frame"] == 2.0 and d["by_role"]["sim"]["rx_bytes"] == 500
    assert d["total"]["rx"] == 30 and d["total"]["tx"] == 40
    assert d["total"]["bytes_per_frame"] == (2000 + 500 + 1000) / 10


def test_split_and_project_by_hand() -> None:
    """Two cameras, two frames, every stamp chosen by hand (µs → ns), the projection worked out."""
    us = 1000
    cam_stages = ["frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "tree_rx",
                  "input_cpu_ns", "row_cpu_ns", "table_wire_ns"]
    frames = np.array([0, 1])
    pub = np.array([1000, 2000]) * us
    # camera 0: frame 0 arrives 100 µs after pub, table out at +300 (CPU 150), tables in at +900,
    # row out at +1000 (CPU 80), tree at +2000; table wire 400 then 300.
    c0 = np.array([[1100, 1200, 1400, 2000, 2100, 3100, 150, 80, 400],
                   [2150, 2250, 2450, 2900, 3000, 4000, 200, 90, 300]]) * us
    c1 = np.array([[1300, 1400, 1500, 2000, 2050, 3200, 100, 60, 500],
                   [2100, 2200, 2300, 2900, 2950, 3900, 120, 70, 350]]) * us
    co_stages = ["frame_rx", "rows_in", "tree_built", "tree_pub", "assemble_ns", "tree_ns",
                 "encode_ns", "build_cpu_ns", "relay_cpu_ns", "bundle_pub"]
    co = np.array([[1050, 2300, 2500, 2600, 0, 0, 0, 250, 0, 0],
                   [2050, 3200, 3350, 3400, 0, 0, 0, 200, 0, 0]]) * us
    sp = profiling.split_and_project(frames, pub, [profiling.Report(cam_stages, frames, c0),
                                                   profiling.Report(cam_stages, frames, c1)],
                                     profiling.Report(co_stages, frames, co))
    assert sp["frames"] == 2
    parts = sp["parts"]
    # Fastest hops: frame 100 µs (cam 1 frame 1), tables 300, rows 2300 − 2100 = 200 and
    # 3200 − 3000 = 200, tree 3100 − 2600 = 500 and 3900 − 3400 = 500.
    assert (parts["wire_frame_us"], parts["wire_tables_us"], parts["wire_row_us"],
            parts["wire_tree_us"]) == (100.0, 300.0, 200.0, 500.0)
    # Frame 0: A = 100 + (150, 100) = (250, 200); tables at 250 + 300 = 550; rows (550 + 80,
    # 550 + 60) → 630; tree at the last camera 630 + 200 + 250 + 500 = 1580 µs.
    # Frame 1: A = (300, 220); tables 600; rows (690, 670); 690 + 200 + 200 + 500 = 1590 µs.
    proj = sp["projected_end_to_end"]
    assert proj["n"] == 2 and proj["max_us"] == 1590.0 and proj["p50_us"] == 1585.0
    # Measured end to end: last tree_rx − pub = 3200 − 1000 = 2200 and 4000 − 2000 = 2000 µs.
    assert sp["measured_end_to_end"]["max_us"] == 2200.0
    # The table handler's waiting is its wall time less its CPU: cam 0 frame 0 300 − 150 µs.
    th = sp["stages"]["table_handler"]
    assert th["computing_p50_us"] == np.percentile([150, 100, 200, 120], 50)
    assert th["waiting_p50_us"] == np.percentile([300 - 150, 200 - 100, 300 - 200, 200 - 120], 50)


def test_frame_outcomes_by_hand() -> None:
    # period 100: on time iff rx <= due + 100; rx 0 means the tree never came.
    due = np.array([0, 100, 200, 300, 400])
    rx = np.array([50, 200, 301, 0, 1000])  # on time, on time (at the bound), late, dropped, late
    assert profiling.frame_outcomes(due, rx, 100) == {"total": 5, "on_time": 2, "late": 2, "dropped": 1}
    assert profiling.frame_outcomes(np.zeros(0), np.zeros(0), 100) == {
        "total": 0, "on_time": 0, "late": 0, "dropped": 0}


def test_percentiles_us_by_hand() -> None:
    # 100..500 µs, shuffled; linear interpolation at rank q/100·(n−1): p95 at 3.8, p99 at 3.96.
    got = profiling.percentiles_us(np.array([500_000, 100_000, 400_000, 200_000, 300_000]))
    assert got == {"p50_us": 300.0, "p95_us": 480.0, "p99_us": 496.0, "max_us": 500.0, "n": 5}
    # one sample: every figure is it, rounded to 0.1 µs
    assert profiling.percentiles_us(np.array([1_234_567])) == {
        "p50_us": 1234.6, "p95_us": 1234.6, "p99_us": 1234.6, "max_us": 1234.6, "n": 1}
    assert profiling.percentiles_us(np.zeros(0)) == {
        "p50_us": None, "p95_us": None, "p99_us": None, "max_us": None, "n": 0}


def test_percentiles_us_are_order_statistics_for_101_samples() -> None:
    # With n = 101 the rank q/100·(n−1) is exactly q: each percentile is the q-th smallest sample.
    s = np.random.default_rng(3).integers(1_000, 10_000_000, 101)
    ranked = sorted(int(v) for v in s)
    got = profiling.percentiles_us(s)
    for key, q in (("p50_us", 50), ("p95_us", 95), ("p99_us", 99), ("max_us", 100)):
        assert got[key] == round(ranked[q] / 1e3, 1), key


def test_report_column_by_hand() -> None:
    rep = profiling.Report(("a", "b"), np.array([2, 5, 7]), [[21, 22], [51, 52], [71, 72]])
    # 1 lies before the first frame and 9 after the last: both absent, so 0
    assert rep.column("b", np.array([5, 1, 7, 9, 2])).tolist() == [52, 0, 72, 0, 22]
    assert rep.column("a", np.array([7, 2])).tolist() == [71, 21]
    assert rep.column("c", np.array([2, 5])).tolist() == [0, 0]  # stage not in the report
    empty = profiling.Report(("a",), np.zeros(0), np.zeros((0, 1)))
    assert empty.column("a", np.array([1, 2])).tolist() == [0, 0]


def test_profiling_summarise_by_hand() -> None:
    got = profiling.summarise({"tree_build": np.array([1_000, 3_000]), "frame_transport": np.array([2_000]),
                               "not_a_stage": np.array([5])})
    # stages in pipeline order (not the dict's), unknown names left out, no end_to_end → no figures
    assert list(got["stages"]) == ["frame_transport", "tree_build"]
    assert got["stages"]["tree_build"] == {"p50_us": 2.0, "p95_us": 2.9, "p99_us": 3.0, "max_us": 3.0,
                                           "n": 2}
    assert got["stages"]["frame_transport"]["p50_us"] == 2.0
    assert got["end_to_end"]["n"] == 0 and got["end_to_end"]["p50_us"] is None


def _hand_result(frames: dict, cpu_run_s: dict | None, cpu_s: dict, samples_ns: dict | None = None) -> dict:
    pct = {"p50_us": 1.0, "p95_us": 2.0, "p99_us": 3.0, "max_us": 4.0, "n": 10}
    lat = {"stages": {"tree_build": pct, "bogus": pct}, "end_to_end": pct, "frames": frames,
           "rate_hz": 120.0, "pace": "realtime", "cpu_s": cpu_s}
    if cpu_run_s is not None:
        lat["cpu_run_s"] = cpu_run_s
    return {"params": {"cameras": 2, "frames": 10}, "latency": lat,
            "raw": {"samples_ns": samples_ns or {}}}


def test_profile_summarise_by_hand() -> None:
    real = _hand_result({"total": 10, "on_time": 7, "late": 2, "dropped": 1}, {"sim": 0.5},
                        {"sim": 1.0, "camnode": 2.0})
    floor = _hand_result({"total": 10, "on_time": 10, "late": 0, "dropped": 0}, None, {})
    got = profile.summarise(real, floor, argparse.Namespace(per_process=3))
    pcts = {"p50_us": 1.0, "p95_us": 2.0, "p99_us": 3.0, "max_us": 4.0}  # "n" is not in the summary
    assert got == {
        "params": {"cameras": 2, "frames": 10, "rate_hz": 120.0, "pace": "realtime", "per_process": 3,
                   "floor": True},
        "stages": {"tree_build": pcts},  # "bogus" is no stage of the pipeline
        "end_to_end": pcts,
        "frames": {"total": 10, "on_time": 7, "late": 2, "dropped": 1},
        "take": None, "budget_ms": None, "growth": None,  # a result from before takes: none
        "cpu_s": {"sim": 1.0, "camnode": 2.0, "coordinator": 0.0, "router": 0.0},  # missing roles: 0
        "cpu_run_s": {"sim": 0.5, "camnode": 0.0, "coordinator": 0.0, "router": 0.0},
        # the run's CPU per frame over the 10 frames (cpu_run_s: sim's 0.5 s)
        "cpu_ms_per_frame": {"sim": 50.0, "camnode": 0.0, "coordinator": 0.0, "router": 0.0},
        "deliveries": None, "box": None,
        "floor": {"end_to_end": pcts, "frames": {"total": 10, "on_time": 10, "late": 0, "dropped": 0}},
    }
    assert real["params"] == {"cameras": 2, "frames": 10}  # the launch result is not modified
    assert "floor" not in profile.summarise(real, None)


def test_cpu_split_by_hand() -> None:
    frames = {"total": 10, "on_time": 10, "late": 0, "dropped": 0}
    # run CPU 0.5 s over 10 frames = 50 ms/frame; the whole-life cpu_s (start-up) must not be used
    run = {"sim": 0.1, "camnode": 0.3, "coordinator": 0.05, "router": 0.05}
    # compute stages 2 + 3 + 1 + 4 = 10 ms over 10 frames = 1 ms/frame; frame_transport is messaging
    samples = {"im_overlap": [2_000_000, 3_000_000], "cost_row": [1_000_000], "tree_build": [4_000_000],
               "frame_transport": [50_000_000]}
    real = _hand_result(frames, run, {"sim": 9.0, "camnode": 9.0}, samples)
    assert profile.cpu_split(real, None) == pytest.approx(
        {"method": "stages", "total_ms": 50.0, "compute_stages_ms": 1.0, "compute_ms": 1.0,
         "messaging_ms": 49.0})
    # floor: 0.1 s over its own 5 frames = 20 ms/frame of messaging; compute = 50 − 20
    floor = _hand_result({"total": 5, "on_time": 5, "late": 0, "dropped": 0}, {"camnode": 0.1}, {})
    assert profile.cpu_split(real, floor) == pytest.approx(
        {"method": "floor", "total_ms": 50.0, "compute_stages_ms": 1.0, "floor_total_ms": 20.0,
         "compute_ms": 30.0, "messaging_ms": 20.0})
    # stages' time beyond the CPU (waiting inside a stage): compute capped at the total
    busy = _hand_result(frames, run, {}, {"tree_build": [600_000_000]})
    assert profile.cpu_split(busy, None) == pytest.approx(
        {"method": "stages", "total_ms": 50.0, "compute_stages_ms": 60.0, "compute_ms": 50.0,
         "messaging_ms": 0.0})
    # a result without cpu_run_s falls back to the whole life: 1.5 s / 10 frames
    old = _hand_result(frames, None, {"sim": 0.5, "camnode": 1.0})
    assert profile.cpu_split(old, None)["total_ms"] == pytest.approx(150.0)


# ---- one real profile ------------------------------------------------------------------------------------
@pytest.mark.integration
def test_profile_floor_json(tmp_path: Path) -> None:
    out = tmp_path / "prof"
    proc = subprocess.Popen(
        [sys.executable, "-m", "camsel_cli.cli", "profile", "--cameras", "4", "--markers", "50",
         "--frames", "60", "--rate", "60", "--floor", "--json", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=PROFILE_TIMEOUT_S)
    except BaseException:
        proc.send_signal(signal.SIGTERM)  # profile unwinds launch: its children stop
        proc.communicate(timeout=30)
        raise
    finally:
        left = []
        for run in ("floor", "real"):
            pids = out / run / "pids.json"
            if pids.exists():
                for name, pid in json.loads(pids.read_text()).items():
                    if _alive(pid):
                        left.append(f"{run}/{name}")
                        os.killpg(pid, signal.SIGKILL)
        assert not left, f"processes left running after profile: {left}"
    assert proc.returncode == 0, stderr.decode()

    got = json.loads(stdout)
    assert set(got) == {"params", "stages", "end_to_end", "frames", "take", "budget_ms", "growth",
                        "cpu_s", "cpu_run_s", "cpu_ms_per_frame", "deliveries", "box", "floor"}
    # Deliveries by role: 4 camera processes; the sim sends each an input and the coordinator a
    # frame message per frame sent (at least one), and hears one tree per frame at most.
    dv = got["deliveries"]
    assert dv["by_role"]["camnode"]["processes"] == 4
    assert dv["by_role"]["sim"]["tx_per_frame"] >= 5.0
    assert 0 < dv["by_role"]["sim"]["rx_per_frame"] <= 1.0 + 1.0 / dv["frames"] + 1e-3  # + its stop
    # The projection is built from the take's own parts: never slower than what was measured.
    box = got["box"]
    assert box["frames"] > 0
    assert box["projected_end_to_end"]["p50_us"] <= box["measured_end_to_end"]["p50_us"]
    assert list(got["stages"]) == list(profiling.STAGE_ORDER)
    assert got["params"]["cameras"] == 4 and got["params"]["frames"] == 60
    assert got["params"]["floor"] is True
    for p in [*got["stages"].values(), got["end_to_end"], got["floor"]["end_to_end"]]:
        assert set(p) == PCT_KEYS
        assert 0 < p["p50_us"] <= p["p95_us"] <= p["p99_us"] <= p["max_us"], p
    assert set(got["cpu_s"]) == {"sim", "camnode", "coordinator", "router"}
    assert all(v > 0 for v in got["cpu_s"].values())
    assert set(got["cpu_run_s"]) == set(got["cpu_s"])
    assert all(0 < got["cpu_run_s"][r] < got["cpu_s"][r] for r in got["cpu_s"])  # start-up left out

    doc = json.loads((out / "profile.json").read_text())
    period_ns = int(1e9 / 60)
    for run, summary in (("real", got), ("floor", got["floor"])):
        raw = doc["raw"][run]
        samples = raw["samples_ns"]
        for values in samples.values():
            assert isinstance(values, list) and all(type(v) is int for v in values)
        # Every stage measured, the floor's compute stages included (they run, with no compute).
        stages = doc["runs"][run]["latency"]["stages"]
        assert list(stages) == list(profiling.STAGE_ORDER)
        assert all(stages[s]["n"] == len(samples[s]) > 0 for s in profiling.STAGE_ORDER), run
        # The end-to-end figures agree with the raw samples, recomputed here.
        e2e = sorted(samples["end_to_end"])
        assert 0 < len(e2e) <= 60
        assert summary["end_to_end"]["max_us"] == round(e2e[-1] / 1e3, 1)
        assert summary["end_to_end"]["p50_us"] == pytest.approx(statistics.median(e2e) / 1e3, abs=0.051)
        # Frame outcomes recounted from the raw due / tree-received stamps, 60 frames requested.
        due, rx = raw["due_ns"], raw["tree_rx_ns"]
        assert len(due) == len(rx) == 60
        on_time = sum(1 for d, r in zip(due, rx, strict=True) if 0 < r <= d + period_ns)
        late = sum(1 for d, r in zip(due, rx, strict=True) if r > d + period_ns)
        dropped = sum(1 for r in rx if r == 0)
        assert summary["frames"] == {"total": 60, "on_time": on_time, "late": late, "dropped": dropped}
    assert (out / "profile.png").read_bytes()[:8] == PNG_SIGNATURE


def test_stage_samples_by_hand() -> None:
    """Two cameras, two frames, stamps chosen by hand (ns); frame 1's camera-1 row came after the
    coordinator's deadline (rows_in), so row_gather measures to camera 0's row only."""
    cam_stages = ("frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "tree_rx")
    frames = np.array([0, 1])
    pub = np.array([1000, 2000])
    cam0 = profiling.Report(cam_stages, frames, [[1100, 1300, 1310, 1400, 1420, 1900],
                                                 [2100, 2300, 2310, 2400, 2420, 2900]])
    cam1 = profiling.Report(cam_stages, frames, [[1150, 1350, 1360, 1450, 1470, 1950],
                                                 [2150, 2350, 2360, 2450, 2800, 2950]])
    coord = profiling.Report(("rows_in", "tree_built", "tree_pub"), frames,
                             [[1500, 1600, 1650], [2500, 2600, 2650]])
    got = profiling.stage_samples(frames, pub, [cam0, cam1], coord)
    assert sorted(got["frame_transport"]) == [100, 100, 150, 150]
    assert sorted(got["im_overlap"]) == [200] * 4
    assert sorted(got["table_publish"]) == [10] * 4
    assert sorted(got["table_exchange"]) == [90] * 4
    assert sorted(got["cost_row"]) == [20, 20, 20, 350]
    assert list(got["row_gather"]) == [1500 - 1470, 2500 - 2420]
    assert list(got["tree_build"]) == [100, 100]
    assert list(got["tree_publish"]) == [50, 50]
    assert sorted(got["tree_transport"]) == [250, 250, 300, 300]
    assert list(got["end_to_end"]) == [1950 - 1000, 2950 - 2000]


def test_stage_samples_with_missing_stamps() -> None:
    """Camera 1 never reported frame 1 and camera 0 got no tree for it: absent stamps (0) give no
    sample, and frame 1 has no end to end (not every camnode got its tree)."""
    cam_stages = ("frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "tree_rx")
    frames = np.array([0, 1])
    pub = np.array([1000, 2000])
    cam0 = profiling.Report(cam_stages, frames, [[1100, 1300, 1310, 1400, 1420, 1900],
                                                 [2100, 2300, 2310, 2400, 2420, 0]])
    cam1 = profiling.Report(cam_stages, np.array([0]), [[1120, 1330, 1345, 1450, 1480, 1960]])
    coord = profiling.Report(("rows_in", "tree_built", "tree_pub"), frames,
                             [[1500, 1600, 1650], [2500, 2600, 2650]])
    got = profiling.stage_samples(frames, pub, [cam0, cam1], coord)
    assert sorted(got["frame_transport"]) == [100, 100, 120]
    assert sorted(got["im_overlap"]) == [200, 200, 210]
    assert sorted(got["table_publish"]) == [10, 10, 15]
    assert sorted(got["table_exchange"]) == [90, 90, 105]
    assert sorted(got["cost_row"]) == [20, 20, 30]
    assert list(got["row_gather"]) == [1500 - 1480, 2500 - 2420]  # frame 1: camera 0's row only
    assert sorted(got["tree_transport"]) == [1900 - 1650, 1960 - 1650]
    assert list(got["end_to_end"]) == [1960 - 1000]

    # Without a coordinator report the coordinator's stages (and the tree's transport) are empty.
    alone = profiling.stage_samples(frames, pub, [cam0, cam1], None)
    assert sorted(alone["im_overlap"]) == [200, 200, 210]
    for s in ("row_gather", "tree_build", "tree_publish", "tree_transport"):
        assert alone[s].size == 0, s


def test_overload_warning_only_when_realtime_misses() -> None:
    from camsel_cli.commands.launch import overload_warning

    def lat(pace: str, kept: int, skipped: int, partial: int, late: int) -> dict:
        take = {"total": 1000, "kept": kept, "skipped": skipped, "partial": partial, "late": late,
                "no_tree": 1000 - kept - skipped - partial - late}
        return {"pace": pace, "rate_hz": 120.0, "budget_ms": 25.0, "take": take}

    assert overload_warning(lat("realtime", 990, 5, 5, 0)) is None   # 1 % missed: tolerated
    assert overload_warning(lat("lockstep", 0, 0, 0, 1000)) is None  # lock-step has no rate to keep
    w = overload_warning(lat("realtime", 600, 300, 50, 30))
    assert w is not None and "did not keep 120 Hz within 25 ms" in w and "600 of 1000" in w
    assert "300 skipped" in w and "20 without a tree" in w
    assert "--pace lockstep" in w and "\n" not in w
    # A take stopped by its user: the frames it did not play are not the machine's misses.
    stopped = lat("realtime", 224, 776, 0, 0)
    stopped["take"]["skipped_by_reason"] = {"stopped": 775, "in_flight": 1}
    assert overload_warning(stopped) is None  # 224 of the 225 played: 0.4 % missed
    stopped["take"].update(kept=200, partial=24)  # 200 of 225 played, 11.1 % missed
    w = overload_warning(stopped)
    assert "200 of 225 frames played kept (88.9 %)" in w, w
    assert "24 partial (10.7 %" in w and "1 skipped (0.4 %: in_flight 1)" in w, w
    assert "stopped" not in w
