"""`camsel profile` (issue 4): the helpers on a synthetic result, and one real floor + real run."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.commands import profile
from camsel import profiling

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
    lat.update(frames=profiling.frame_outcomes(due, rx, 8_333_333), pace="realtime", rate_hz=120.0,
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
    assert set(s) == {"params", "stages", "end_to_end", "frames", "cpu_s", "cpu_run_s", "floor"}
    assert list(s["stages"]) == list(profiling.STAGE_ORDER)
    assert all(set(p) == PCT_KEYS for p in s["stages"].values())
    assert set(s["end_to_end"]) == PCT_KEYS
    assert s["frames"] == {"total": 50, "on_time": s["frames"]["on_time"],
                           "late": s["frames"]["late"], "dropped": 1}
    assert sum(s["frames"][k] for k in ("on_time", "late", "dropped")) == 50
    assert set(s["floor"]) == {"end_to_end", "frames"}
    assert "floor" not in profile.summarise(real, None, args)

    split = profile.cpu_split(real, floor)
    assert split["method"] == "floor"
    # per frame from the run's own CPU (after ready), not the whole life with its start-up
    assert split["total_ms"] == pytest.approx(1e3 * 2.9 / 50)
    assert split["messaging_ms"] == pytest.approx(1e3 * 1.45 / 50)
    assert split["compute_ms"] == pytest.approx(split["total_ms"] - split["messaging_ms"])
    alone = profile.cpu_split(real, None)
    assert alone["method"] == "stages"
    assert alone["compute_ms"] + alone["messaging_ms"] == pytest.approx(alone["total_ms"])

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


# ---- one real profile ------------------------------------------------------------------------------------
@pytest.mark.integration
def test_profile_floor_json(tmp_path: Path) -> None:
    out = tmp_path / "prof"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "profile", "--cameras", "4", "--markers", "50",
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
    assert set(got) == {"params", "stages", "end_to_end", "frames", "cpu_s", "cpu_run_s", "floor"}
    assert list(got["stages"]) == list(profiling.STAGE_ORDER)
    for p in [*got["stages"].values(), got["end_to_end"], got["floor"]["end_to_end"]]:
        assert set(p) == PCT_KEYS
    assert got["end_to_end"]["p50_us"] > 0
    for fr in (got["frames"], got["floor"]["frames"]):
        assert set(fr) == FRAME_KEYS
        assert fr["total"] == 60 == fr["on_time"] + fr["late"] + fr["dropped"]
    assert set(got["cpu_s"]) == {"sim", "camnode", "coordinator", "router"}
    assert all(v > 0 for v in got["cpu_s"].values())
    assert set(got["cpu_run_s"]) == set(got["cpu_s"])
    assert all(0 < got["cpu_run_s"][r] < got["cpu_s"][r] for r in got["cpu_s"])  # start-up left out
    assert set(got["floor"]) == {"end_to_end", "frames"}
    assert got["params"]["cameras"] == 4 and got["params"]["floor"] is True

    doc = json.loads((out / "profile.json").read_text())
    for run in ("real", "floor"):
        samples = doc["raw"][run]["samples_ns"]
        assert set(profiling.STAGE_ORDER) | {"end_to_end"} <= set(samples)
        assert len(samples["end_to_end"]) > 0
        for values in samples.values():
            assert isinstance(values, list) and all(type(v) is int for v in values)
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
    assert sorted(got["table_exchange"]) == [90] * 4
    assert sorted(got["cost_row"]) == [20, 20, 20, 350]
    assert list(got["row_gather"]) == [1500 - 1470, 2500 - 2420]
    assert list(got["tree_build"]) == [100, 100]
    assert list(got["tree_publish"]) == [50, 50]
    assert sorted(got["tree_transport"]) == [250, 250, 300, 300]
    assert list(got["end_to_end"]) == [1950 - 1000, 2950 - 2000]


def test_overload_warning_only_when_realtime_misses() -> None:
    from app.commands.launch import overload_warning

    def lat(pace: str, late: int, dropped: int) -> dict:
        return {"pace": pace, "rate_hz": 120.0, "sustained_rate_hz": 40.0,
                "frames": {"total": 1000, "on_time": 1000 - late - dropped, "late": late,
                           "dropped": dropped}}

    assert overload_warning(lat("realtime", 5, 5)) is None      # 1 %: within tolerance
    assert overload_warning(lat("lockstep", 1000, 0)) is None   # late by design in lock-step
    w = overload_warning(lat("realtime", 300, 20))
    assert w is not None and "did not keep 120 Hz" in w and "300 of 1000" in w and "20 without" in w
    assert "--pace lockstep" in w and "\n" not in w
