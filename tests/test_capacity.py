"""`camsel capacity` and `camsel launch --rate auto`: the bisection over rates against fake probes
with a known threshold (pure), a probe that fails, the probe length and ladder by hand, the one-line
refusals, and two short real searches: the rate capacity reports is kept by a take launched right
after it, and `launch --rate auto` plays at the rate its search found.
"""

from __future__ import annotations

import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _procs import alive

from camsel_cli.commands import capacity
from camsel_cli.commands.capacity import Probe, bisect_rates, ladder, probe_frames

CAMSEL = str(Path(sys.executable).with_name("camsel"))
RATES = [float(r) for r in capacity.LADDER]
SEARCH_TIMEOUT_S = 150.0


class Fake:
    """A machine that keeps every rate <= ``threshold`` (Hz); ``misses``: (rate, nth probe at it)
    pairs where it misses once all the same, a noisy moment."""

    def __init__(self, threshold: float, misses: tuple[tuple[float, int], ...] = (),
                 estimate: float | None = None) -> None:
        self.threshold, self.misses, self.estimate = threshold, set(misses), estimate
        self.calls: list[tuple[float, str]] = []

    def __call__(self, rate: float, kind: str) -> Probe:
        self.calls.append((rate, kind))
        nth = sum(1 for r, _ in self.calls if r == rate)
        ok = rate <= self.threshold and (rate, nth) not in self.misses
        return Probe(rate, kind, ok=ok, estimate_hz=self.estimate if len(self.calls) == 1 else None)


def _always(_rate: float) -> bool:
    return True


@pytest.mark.parametrize("threshold", [0.5, 1.0, 7.5, 29.0, 30.0, 31.0, 119.0, 240.0, 1000.0])
def test_bisection_finds_the_highest_kept_rate(threshold: float) -> None:
    fake = Fake(threshold)
    found = bisect_rates(RATES, fake, _always)
    kept = [r for r in RATES if r <= threshold]  # brute force: every rate of the ladder
    want = max(kept) if kept else None
    assert found.rate_hz == want
    above = [r for r in RATES if r > threshold]
    assert found.first_not_kept_hz == (min(above) if above else None)
    assert found.stopped == ("none" if want is None else "top" if not above else "converged")
    # Kept twice: the last probe confirms the rate reported; no rate above the threshold reported.
    assert found.confirmed == (want is not None)
    if want is not None:
        assert fake.calls[-1] == (want, "confirm")
        assert sum(1 for r, _ in fake.calls if r == want) == 2
    # Bisection: about log2 of the ladder's length, plus the confirmation.
    assert len(fake.calls) <= math.ceil(math.log2(len(RATES) + 1)) + 1


def test_a_missed_confirmation_goes_on_below() -> None:
    # 30 Hz is kept by the search, then missed once when confirmed: 27 Hz is what is proven.
    fake = Fake(30.0, misses=((30.0, 2),))
    found = bisect_rates(RATES, fake, _always)
    assert found.rate_hz == 27.0 and found.confirmed
    assert found.first_not_kept_hz == 30.0
    assert (30.0, "confirm") in fake.calls and fake.calls[-1] == (27.0, "confirm")


def test_the_first_probe_estimate_is_where_the_second_goes() -> None:
    fake = Fake(55.0, estimate=57.0)  # 120 Hz not kept, 57 Hz's worth of frames kept
    found = bisect_rates(RATES, fake, _always, first=120.0)
    assert fake.calls[0] == (120.0, "search")
    assert fake.calls[1] == (55.0, "search")  # the highest ladder rate at or below 57 Hz
    assert found.rate_hz == 55.0 and found.confirmed


def test_the_time_budget_stops_the_search_with_the_best_proven() -> None:
    fake = Fake(45.0)
    budget = [3]  # three probes fit

    def affordable(_rate: float) -> bool:
        budget[0] -= 1
        return budget[0] >= 0

    found = bisect_rates(RATES, fake, affordable)
    assert len(fake.calls) == 3 and found.stopped == "time"
    kept = [r for r, _ in fake.calls if r <= 45.0]
    assert found.rate_hz == (max(kept) if kept else None)
    assert not found.confirmed  # each rate probed once
    none = bisect_rates(RATES, Fake(45.0), lambda _r: False)
    assert (none.rate_hz, none.stopped, none.probes) == (None, "time", [])


def test_probe_length_and_ladder_by_hand() -> None:
    # 2.5 s of frames, at least 150, at most 10 s of them.
    assert probe_frames(120.0, 2.5, 150) == 300
    assert probe_frames(30.0, 2.5, 150) == 150
    assert probe_frames(10.0, 2.5, 150) == 100
    assert probe_frames(1.0, 2.5, 150) == 10
    assert ladder(1.0, 120.0)[:4] == [1.0, 2.0, 3.0, 4.0] and ladder(1.0, 120.0)[-2:] == [110.0, 120.0]
    assert ladder(25.0, 35.0) == [25.0, 27.0, 30.0, 33.0, 35.0]
    assert capacity.next_guess(30.0, 0.9) == pytest.approx(27.0)
    assert capacity.next_guess(22.0, 0.11) is None  # far over: bisect instead


def test_a_failed_probe_is_a_probe_not_kept(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    def fail(*_a: object, **_k: object) -> dict:
        raise RuntimeError("coordinator exited (code 1) during start-up\nmore")

    monkeypatch.setattr(capacity.launch_cmd, "launch", fail)
    args = capacity.argparse.Namespace(run_id=None, markers_from=None)
    p = capacity.run_probe(args, 30.0, "search", 150, tmp_path / "p", 1, 10.0)
    assert not p.ok and p.kept is None and p.take is None
    assert p.error == "coordinator exited (code 1) during start-up"


def test_a_probe_is_the_take_at_its_rate_without_the_offline_baselines(tmp_path: Path) -> None:
    args = capacity.argparse.Namespace(run_id="r1", markers_from=None, rate="auto", frames=600,
                                       pace="lockstep", out="x", baseline_frames=20, view=True,
                                       reconstruct="geometry", points_workers=2)
    a = capacity._probe_args(args, 33.0, 160, tmp_path / "p", 4, 20.0)
    assert (a.rate, a.frames, a.pace, a.out, a.run_id) == (33.0, 160, "realtime",
                                                           str(tmp_path / "p"), "r1-p4")
    assert a.baseline_frames == 0 and not a.view and a.startup_timeout == 20.0
    assert (a.reconstruct, a.points_workers) == ("geometry", 2)  # the configuration probed
    assert args.baseline_frames == 20 and args.rate == "auto"  # the take's own: unchanged


def test_counted_take_leaves_the_warm_up_out() -> None:
    # 14 frames, budget 10 ms: warm-up 10, then frame 10 kept, 11 partial, 12 late, 13 skipped.
    ms = 1_000_000
    due = [t * 5 * ms for t in range(14)]
    pub = [d + 1 for d in due[:13]] + [0]
    rx = [0] * 10 + [due[10] + 9 * ms, due[11] + 2 * ms, due[12] + 11 * ms, 0]
    partial = [True] * 10 + [False, True, False, False]
    res = {"raw": {"frame_pub_ns": pub, "due_ns": due, "tree_rx_ns": rx, "partial": partial,
                   "first_frame": 0},
           "latency": {"budget_ms": 10.0, "take": {"total": 14}}}
    got = capacity.counted_take(res, 10)
    assert {k: got[k] for k in ("total", "kept", "partial", "late", "no_tree", "skipped")} == \
        {"total": 4, "kept": 1, "partial": 1, "late": 1, "no_tree": 0, "skipped": 1}
    assert capacity.counted_take({"latency": res["latency"]}, 10) == {"total": 14}  # no raw stamps
    # --reconstruct: the points of frame 10 (kept) and 12 (late) came, 11's did not: 1 frame is
    # kept with its points; a probe is judged by that count (profiling.kept_count).
    res["raw"]["points_rx_ns"] = [1] * 10 + [due[10] + 30 * ms, 0, due[12] + 40 * ms, 0]
    got = capacity.counted_take(res, 10)
    assert (got["kept"], got["points"], got["kept_with_points"]) == (1, 2, 1)
    res["raw"]["points_rx_ns"][10] = 0
    assert capacity.profiling.kept_count(capacity.counted_take(res, 10)) == 0


def test_suggestions_by_hand() -> None:
    doc = {"config": {"cameras": 20, "per_process": 1, "processes": 20, "cap": None},
           "cpu_ms_per_frame": {"sim": 3.0, "camnode": 10.0, "coordinator": 2.0, "router": 1.0},
           "rate_hz": 30.0, "stopped": "converged", "search": {"max_hz": 240.0}, "probes": []}
    got = capacity.suggestions(doc, degree=12.0)
    assert got[0].startswith("--per-process 10: the 20 camnode processes use 10.0 of 16.0 ms")
    assert "(2 process(es) instead of 20)" in got[0]
    assert got[1].startswith("--cap 4: a camera has 12.0 neighbours")
    # Half the cameras: 16 − 10 × 10/20 = 11 ms per frame; 30 Hz × 16 / 11 ≈ 44 Hz.
    assert "10 cameras would need about 11.0 ms per frame, about 44 Hz" in got[2]
    assert not any("--reconstruct" in g for g in got)
    # A reconstructing take whose coordinator has a quarter of the CPU or more (12 of 26 ms).
    doc["config"]["reconstruct"] = "geometry"
    doc["cpu_ms_per_frame"]["coordinator"] = 12.0
    got = capacity.suggestions(doc, degree=12.0)
    assert got[2].startswith("--reconstruct off: the coordinator uses 12.0 of 26.0 ms CPU per "
                             "frame, and with --reconstruct geometry it matches"), got
    assert not any("--points-workers" in g for g in got)  # 12 ms × 30 Hz: 0.36 of a core
    # The matching thread near a core of its own: 41.5 ms × 22 Hz = 0.91 of a core.
    one_core = {**doc, "rate_hz": 22.0, "machine": {"cores": 2},
                "cpu_ms_per_frame": {**doc["cpu_ms_per_frame"], "coordinator": 41.5}}
    got = capacity.suggestions(one_core, degree=12.0)
    assert any(g.startswith("--points-workers 2: the coordinator matches one frame at a time in "
                            "one thread, and used 0.91 of a core at 22 Hz (41.5 ms CPU a frame)")
               for g in got), got
    one_core["config"] = {**doc["config"], "points_workers": 2}  # already in processes
    assert not any("--points-workers" in g for g in capacity.suggestions(one_core, degree=12.0))
    doc["cpu_ms_per_frame"]["coordinator"] = 2.0  # 2 of 16: not where the time goes
    assert not any("--reconstruct" in g for g in capacity.suggestions(doc, degree=12.0))


def _doc(rate: float | None, stopped: str, above: float | None = None) -> dict:
    return {"rate_hz": rate, "run_at_hz": capacity.run_at(rate),
            "kept": None if rate is None else 0.995, "kept_frames": 300,
            "confirmed": rate is not None, "first_not_kept_hz": above, "stopped": stopped,
            "probes": [{}] * 5, "search": {"elapsed_s": 71.4}, "config": {"reconstruct": "off"}}


def test_rate_auto_chooses_the_rate_found_and_says_why(monkeypatch: pytest.MonkeyPatch,
                                                       tmp_path: Path, capsys) -> None:
    seen = {}

    def fake(args, out, lo, hi, budget, **_kw):  # noqa: ANN001, ANN202
        seen.update(out=out, lo=lo, hi=hi, budget=budget)
        return _doc(45.0, "converged", 50.0)

    monkeypatch.setattr(capacity, "find_capacity", fake)
    args = capacity.argparse.Namespace(pace="realtime", floor=False, capacity_s=60.0,
                                       out=str(tmp_path / "take"), rate="auto", json=False,
                                       no_progress=True)
    got = capacity.choose_rate(args, echo=True)
    # Played 15 % below the rate kept (45 Hz × 0.85 = 38.25 → 38.2 Hz).
    assert args.rate == 38.2 and got["rate_hz"] == 38.2 and got["first_not_kept_hz"] == 50.0
    assert seen == {"out": tmp_path / "take" / "capacity", "lo": 1.0, "hi": 120.0, "budget": 60.0}
    line = capsys.readouterr().err.strip()
    assert line.startswith("camsel launch: --rate auto chose 38.2 Hz, 15 % below 45 Hz: the highest "
                           "rate at which this machine kept >= 99 % of frames (99.5 % of 300; 50 Hz "
                           "not kept)")
    assert "5 probes in 71 s" in line
    assert "\n" not in line

    missed = {**_doc(45.0, "converged", 50.0), "confirmed": False,
              "probes": [{"rate_hz": 50.0, "take": {"total": 150}, "kept": 0.96}]}
    monkeypatch.setattr(capacity, "find_capacity", lambda *_a, **_k: missed)
    args.rate = "auto"
    capacity.choose_rate(args, echo=True)
    line = capsys.readouterr().err
    assert "(99.5 % of 300; 50 Hz kept 96.0 %); kept by one probe only" in line

    points = {**_doc(12.0, "converged", 20.0), "config": {"reconstruct": "geometry"}}
    monkeypatch.setattr(capacity, "find_capacity", lambda *_a, **_k: points)
    args.rate = "auto"
    capacity.choose_rate(args, echo=True)
    assert ("kept >= 99 % of frames with their 3D points (99.5 % of 300; 20 Hz not kept)"
            in capsys.readouterr().err)

    monkeypatch.setattr(capacity, "find_capacity", lambda *_a, **_k: _doc(120.0, "top"))
    args.rate = "auto"
    capacity.choose_rate(args, echo=True)
    assert args.rate == 102.0 and "--rate auto plays at most 120 Hz" in capsys.readouterr().err

    monkeypatch.setattr(capacity, "find_capacity", lambda *_a, **_k: _doc(None, "none", 1.0))
    args.rate = "auto"
    with pytest.raises(capacity.InputError, match="kept no rate of 1 to 120 Hz"):
        capacity.choose_rate(args, echo=True)


def test_rate_auto_searches_only_rates_at_which_the_take_lasts_its_frames(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from sim.motion import played_length, read_take

    take_file = str(Path(__file__).parent / "data" / "vicon-nexus-51markers-100hz.c3d")
    take = read_take(take_file)  # 580 frames at 100 Hz: 300 of them last from 51.6 Hz
    seen = {}

    def fake(args, out, lo, hi, budget, **_kw):  # noqa: ANN001, ANN202
        seen["lo"] = lo
        return _doc(lo, "converged", hi)  # the lowest rate searched is the one kept

    monkeypatch.setattr(capacity, "find_capacity", fake)
    args = capacity.argparse.Namespace(pace="realtime", floor=False, capacity_s=60.0,
                                       out=str(tmp_path / "take"), rate="auto", json=False,
                                       no_progress=True, markers_from=take_file,
                                       markers_loop=False, frames=300)
    capacity.choose_rate(args, echo=False)
    # Played at the rate chosen, one pass lasts the frames asked; 0.2 Hz lower it would not.
    assert played_length(take, args.rate) >= 300 > played_length(take, args.rate - 0.2)
    assert capacity.run_at(seen["lo"]) == args.rate

    monkeypatch.setattr(capacity, "find_capacity", lambda *_a, **_k: _doc(None, "none"))
    args.rate = "auto"
    with pytest.raises(capacity.InputError, match=r"only from 51\.6 Hz"):
        capacity.choose_rate(args, echo=False)

    args.rate, args.markers_loop = "auto", True  # a looped take lasts any length
    monkeypatch.setattr(capacity, "find_capacity", fake)
    capacity.choose_rate(args, echo=False)
    assert seen["lo"] == 1.0


def test_rate_auto_refuses_a_take_too_short_at_any_rate_before_any_probe(tmp_path: Path) -> None:
    take_file = Path(__file__).parent / "data" / "vicon-nexus-51markers-100hz.c3d"
    r = _camsel("launch", "--rate", "auto", "--cameras", "3", "--markers-from", str(take_file),
                "--frames", "1000", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.splitlines()
    # 580 frames at 100 Hz played at 102 Hz, --rate auto's highest: floor(579 × 1.02) + 1 = 591.
    assert len(lines) == 1 and "--frames 1000 is longer than the take" in lines[0], r.stderr
    assert "591 frames at 102 Hz" in lines[0] and "--markers-loop" in lines[0]
    assert list(tmp_path.iterdir()) == []  # no probe started or written


def test_help_texts() -> None:
    from camsel_cli.cli import build_parser

    parser = build_parser()
    assert "capacity" in parser.format_help()  # every subcommand's HELP line is %-formatted
    sub = parser._subparsers._group_actions[0].choices
    text = " ".join(sub["capacity"].format_help().split())
    assert "--capacity-s S seconds the whole search may take" in text
    assert "--frames FRAMES fewest frames a probe plays" in text
    assert "or auto: first find the highest rate" in " ".join(sub["launch"].format_help().split())


# ---- refusals -----------------------------------------------------------------------------------------
def _camsel(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([CAMSEL, *argv], cwd=cwd, capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL)


SMALL = ["--cameras", "3", "--markers", "5"]
BAD = [
    (["capacity", "--pace", "lockstep"], "--pace lockstep"),
    (["capacity", "--bogus"], "--bogus"),
    (["capacity", "--min-rate", "50", "--max-rate", "10"], "--min-rate"),
    (["capacity", "--capacity-s", "0"], "--capacity-s"),
    (["capacity", "--probe-s", "nan"], "--probe-s"),
    (["capacity", "--rate", "500"], "--rate"),
    (["capacity", "--view"], "--view"),
    (["capacity", "--prepare"], "--prepare"),
    (["profile", "--prepare"], "--prepare"),
    (["launch", "--rate", "auto", "--prepare"], "--prepare"),
    (["capacity", "--per-process", "0"], "--per-process"),
    (["launch", "--rate", "auto", "--pace", "lockstep"], "--pace lockstep"),
    (["launch", "--rate", "auto", "--floor"], "--floor"),
    (["launch", "--rate", "auto", "--per-process", "0"], "--per-process"),
    (["launch", "--rate", "fast"], "--rate"),
    (["simulate", "--rate", "auto"], "--rate"),
]


@pytest.mark.parametrize(("argv", "option"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_one_line_exit_2(tmp_path: Path, argv: list[str], option: str) -> None:
    r = _camsel(*argv, *SMALL, "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and "error:" in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert option in lines[0], lines[0]
    assert list(tmp_path.iterdir()) == []  # refused before any probe: nothing started or written


# ---- real searches ------------------------------------------------------------------------------------
def _run(argv: list[str], timeout: float) -> subprocess.CompletedProcess:
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, stdin=subprocess.DEVNULL)
    try:
        out, err = proc.communicate(timeout=timeout)
    except BaseException:
        proc.send_signal(signal.SIGTERM)  # a TERM unwinds the probe: its children stop
        proc.communicate(timeout=30)
        raise
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def _no_strays(root: Path) -> None:
    """Every process any launch under ``root`` started (its pids.json) is gone."""
    left = []
    for pids in root.rglob("pids.json"):
        for name, pid in json.loads(pids.read_text()).items():
            if alive(pid):
                left.append(f"{pids.parent.name}/{name}")
                os.killpg(pid, signal.SIGKILL)
    assert not left, f"processes left running: {left}"


CONFIG = ["--cameras", "4", "--markers", "60"]
IDLE_CORES = 0.25  # CPU in use (cores, all processes) below which the machine counts as idle
IDLE_WAIT_S = 60.0  # the longest wait for an idle CPU before a real-time claim is tested anyway


def _cpu_s() -> tuple[float, float]:
    """(busy, ours): CPU seconds every process of the machine spent since boot (/proc/stat's
    first line: all but idle and iowait; guest time is inside user), and those of this test's
    finished children (their whole process trees, each waited for)."""
    with open("/proc/stat") as f:
        ticks = [int(x) for x in f.readline().split()[1:9]]
    busy = (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")
    ours = resource.getrusage(resource.RUSAGE_CHILDREN)
    return busy, ours.ru_utime + ours.ru_stime


class CpuUse:
    """The machine's CPU use from when it was made to :meth:`measure`: cores busy on average, all
    processes and all but this test's finished children (what else a real-time claim shared
    the machine with)."""

    def __init__(self) -> None:
        self.wall, (self.busy, self.ours) = time.monotonic(), _cpu_s()
        self.every = self.others = 0.0

    def measure(self) -> CpuUse:
        busy, ours = _cpu_s()
        wall = max(1e-6, time.monotonic() - self.wall)
        self.every = (busy - self.busy) / wall
        self.others = max(0.0, busy - self.busy - (ours - self.ours)) / wall
        return self

    def __str__(self) -> str:
        return (f"{self.every:.2f} of {os.cpu_count()} cores busy, {self.others:.2f} of them "
                f"other processes' (1-minute load average {os.getloadavg()[0]:.1f})")


def _wait_until_idle() -> str:
    """Wait until the CPU is idle: under IDLE_CORES busy over a 0.5 s window of /proc/stat (the
    load average still remembers a minute ago when the CPU has been idle for seconds). At most
    IDLE_WAIT_S, then the test runs anyway. Returns what was measured, for failure messages."""
    t0 = time.monotonic()
    while True:
        window = CpuUse()
        time.sleep(0.5)  # the window over which the CPU's use is measured
        busy = window.measure().every
        waited = time.monotonic() - t0
        if busy < IDLE_CORES or waited >= IDLE_WAIT_S:
            state = "idle" if busy < IDLE_CORES else "still busy: run anyway"
            return f"{busy:.2f} cores busy after {waited:.0f} s of waiting ({state})"


def _check_search(got: dict, budget_s: float) -> None:
    """A search's answer agrees with its probes: the rate was kept by every probe played at it,
    the first rate above it not kept was missed, the share is recounted from the probes, and
    the search kept to its time budget (less than a probe over)."""
    probes = got["probes"]
    assert got["search"]["elapsed_s"] <= budget_s + 10.0
    at = [p for p in probes if p["rate_hz"] == got["rate_hz"]]
    assert at and all(p["ok"] and p["kept"] >= 0.99 for p in at)
    kept = sum(p["take"]["kept"] for p in at) / sum(p["take"]["total"] for p in at)
    assert got["kept"] == pytest.approx(kept, abs=1e-4)
    assert all(p["take"]["kept"] / p["take"]["total"] == pytest.approx(p["kept"])
               for p in probes if p["take"])
    if got["first_not_kept_hz"] is not None:
        assert not [p for p in probes if p["rate_hz"] == got["first_not_kept_hz"]][-1]["ok"]
    assert set(got["cpu_ms_per_frame"]) == {"sim", "camnode", "coordinator", "router"}
    assert all(v > 0 for v in got["cpu_ms_per_frame"].values())
    assert all(p["warmup"] == 10 for p in probes)
    # 15 % below, to the 0.1 Hz (half a step at most: 33 Hz → 28.05 → 28.1, 0.05 off in floats)
    assert abs(got["run_at_hz"] - 0.85 * got["rate_hz"]) <= 0.05 + 1e-9


@pytest.mark.integration
def test_capacity_json_is_the_search_and_its_probes(tmp_path: Path) -> None:
    """`camsel capacity --json` of a small search: the rate, its share, the probes and the rate to
    play at, consistent with each other (what the machine keeps now is the real-time test's)."""
    try:
        r = _run([CAMSEL, "capacity", "--cameras", "2", "--markers", "10", "--min-rate", "5",
                  "--max-rate", "10", "--capacity-s", "20", "--probe-s", "1", "--frames", "40",
                  "--json", "--out", str(tmp_path / "cap")], SEARCH_TIMEOUT_S)
        assert r.returncode == 0, r.stderr
        got = json.loads(r.stdout)
        assert {"rate_hz", "kept", "probes", "run_at_hz", "search"} <= set(got)
        assert got["probes"] and all({"rate_hz", "ok", "kept", "take"} <= set(p) for p in got["probes"])
        assert got == json.loads((tmp_path / "cap" / "capacity.json").read_text())
        if got["rate_hz"] is not None:
            _check_search(got, 20.0)
        else:  # nothing kept on a loaded machine: every probe says so
            assert not any(p["ok"] for p in got["probes"]) and got["run_at_hz"] is None
    finally:
        _no_strays(tmp_path)


@pytest.mark.integration
@pytest.mark.realtime
def test_launch_rate_auto_keeps_the_rate_it_found(tmp_path: Path) -> None:
    """Run on an idle CPU (awaited, at most IDLE_WAIT_S): `launch --rate auto` runs the capacity
    search, says on one line what it chose and why, and plays the take right after at the rate
    the search says to play at (15 % below the highest rate kept), which keeps >= 99 % of its
    600 frames (make demo's take; the first frames after frame 0 run about twice the steady
    round trip, and a transient stall on a 2-core box costs a few frames in any take). Never
    skipped: a miss says what the CPU did meanwhile."""
    out = tmp_path / "auto"
    try:
        idle = _wait_until_idle()
        use = CpuUse()
        # A 20 s search: a shorter one ends on a lower or equal rate (the highest kept so far),
        # which the take must keep all the same.
        r = _run([CAMSEL, "launch", *CONFIG, "--rate", "auto", "--capacity-s", "20", "--frames",
                  "600", "--no-progress", "--out", str(out)], SEARCH_TIMEOUT_S)
        cpu = f"before: {idle}; during the search and the take: {use.measure()}"
        assert r.returncode == 0, f"{r.stderr.strip()} ({cpu})"
        res = json.loads((out / "results.json").read_text())
        doc = json.loads((out / "capacity" / "capacity.json").read_text())
        assert doc["rate_hz"] is not None and doc["rate_hz"] <= 120.0, cpu
        _check_search(doc, 20.0)
        assert doc["search"]["max_hz"] == 120.0
        auto = res["run"]["rate_auto"]
        assert auto["rate_hz"] == doc["run_at_hz"] == res["latency"]["rate_hz"]
        chose = [line for line in r.stderr.splitlines() if "--rate auto chose" in line]
        assert len(chose) == 1 and f"chose {doc['run_at_hz']:g} Hz, 15 % below {doc['rate_hz']:g} Hz:" \
            in chose[0], r.stderr
        assert ("--rate auto plays at most 120 Hz" in chose[0]) == (doc["stopped"] == "top")
        take = res["latency"]["take"]
        assert take["kept"] >= 0.99 * take["total"], _take_missed(out, res, cpu, doc)
    finally:
        _no_strays(tmp_path)


def _take_missed(out: Path, res: dict, cpu: str, doc: dict) -> str:
    """Why a take kept too few of its frames, short enough for pytest's summary line: the misses by
    cause and where in the take they fell (a burst is a stall, misses spread out a rate too high),
    the take's CPU per frame by role, the machine's CPU use, and the search's probes."""
    from camsel.profiling import format_misses

    lat = res["latency"]
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    missed = [e["frame"] for e in lines if e["outcome"] != "kept"]
    runs: list[list[int]] = []
    for t in missed:
        if runs and t == runs[-1][1] + 1:
            runs[-1][1] = t
        else:
            runs.append([t, t])
    where = ", ".join(f"{a}" if a == b else f"{a}–{b}" for a, b in runs[:12])
    played = max(1, lat["take"]["total"] - lat["take"]["skipped"])
    per_frame = {k: round(1e3 * v / played, 2) for k, v in lat["cpu_run_s"].items()}
    return (f"kept {lat['take']['kept']} of {lat['take']['total']} at {lat['rate_hz']:g} Hz: "
            f"{format_misses(lat['take'])}; missed frames {where}"
            f"{' …' if len(runs) > 12 else ''}; CPU ms per frame played {per_frame}; {cpu}; "
            f"probes: {'; '.join(capacity.format_probe(p) for p in doc['probes'])}")
