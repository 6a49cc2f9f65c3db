"""Soak: does memory stay flat and latency steady over a long take?

  .venv/bin/python bench/soak.py [--cameras 20] [--frames 100000] [--rate 120] [--pace realtime]
                                 [--markers 300] [--per-process 1] [--sample-s 2] [--out DIR]

One `camsel launch` (a child process, so its own memory is not this script's), sampled from the
outside: every ``--sample-s`` seconds the VmRSS of every process launch started (read from the
launch's pids.json, then /proc/<pid>/status). Printed (and written to DIR/soak.md):

  memory   per process: VmRSS at ready and at the end of the take, as the process itself read
           them (``processes.rss_ready_mb`` / ``rss_end_mb`` of results.json), the peak (VmHWM,
           ``rss_mb``: it includes building the end report), the sampled minimum/maximum over
           the run, and the growth per 10,000 frames after the take's first tenth (at least 500
           frames: start-up's and the first frames' allocations left out), from each process's
           own VmRSS trace by frame (``processes.rss_growth``; per frame played, not per
           second). Camnode rows are summarised (min / median / max of the growth over the
           processes) when there are more than four.
  latency  per 10,000-frame window of the take (``latency.windows`` of results.json): frames
           kept / partial / late / no tree / skipped against the budget, and the sim's round trip
           (frame sent → tree in) p50 / p99 in ms.

Nothing is asserted (tests/test_soak.py is the CI check); not run in CI. The header names the
machine's cores: on a box with fewer cores than processes, a real-time take sheds frames (the
skipped column) and the latency is the machine's, not the design's.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))


def vmrss_mb(pid: int) -> float | None:
    """Current resident memory of ``pid`` in MiB (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


class Sampler:
    """VmRSS of every process a launch started (its pids.json), every ``period_s`` seconds."""

    def __init__(self, pids_json: Path, period_s: float) -> None:
        self.pids_json, self.period_s = pids_json, period_s
        self.samples: dict[str, list[tuple[float, float]]] = {}  # name → [(monotonic s, MiB)]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="rss-sampler", daemon=True)

    def __enter__(self) -> Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                pids = json.loads(self.pids_json.read_text())
            except (OSError, ValueError):
                continue
            now = time.monotonic()
            for name, pid in pids.items():
                rss = vmrss_mb(int(pid))
                if rss is not None:
                    self.samples.setdefault(name, []).append((now, rss))


def launch_argv(out: Path, cameras: int, frames: int, rate: float, pace: str, markers: int,
                per_process: int, extra: list[str] | None = None) -> list[str]:
    """The `camsel launch` command line of a soak."""
    return [sys.executable, "-m", "camsel_cli.cli", "launch", "--cameras", str(cameras),
            "--markers", str(markers), "--frames", str(frames), "--rate", repr(rate),
            "--pace", pace, "--per-process", str(per_process), "--out", str(out), "--json",
            *(extra or [])]


def run_soak(out: Path, argv: list[str], period_s: float, timeout_s: float) -> dict[str, Any]:
    """Run ``argv`` (a launch into ``out``) while sampling; stop exactly its process group on
    timeout. Returns {"code", "stderr", "samples", "result" (results.json or None), "wall_s"}."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "pids.json").unlink(missing_ok=True)
    t0 = time.monotonic()
    err: list[str] = []
    ready: list[float] = []  # when launch said every node is ready

    def read_stderr(stream: Any) -> None:
        for line in stream:
            err.append(line)
            if not ready and "ready in" in line:
                ready.append(time.monotonic())

    with Sampler(out / "pids.json", period_s) as sampler:
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL, start_new_session=True, text=True)
        reader = threading.Thread(target=read_stderr, args=(proc.stderr,), daemon=True)
        reader.start()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGTERM)  # launch stops its children on TERM
            proc.wait(timeout=60)
            err.append(f"\nsoak: launch stopped after the {timeout_s:.0f} s timeout")
        except BaseException:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(60)
            raise
        reader.join(5.0)
    res_path = out / "results.json"
    result = json.loads(res_path.read_text()) if proc.returncode == 0 and res_path.exists() else None
    return {"code": proc.returncode, "stderr": "".join(err), "samples": sampler.samples,
            "result": result, "ready_s": ready[0] if ready else None,
            "wall_s": time.monotonic() - t0}


def sampled_growth(samples: dict[str, list[tuple[float, float]]], ready_s: float | None
                   ) -> dict[str, tuple[float, float]]:
    """Per launched process: (first VmRSS sample after launch said ready, last sample), MiB —
    the outside view, for code whose reports do not carry their own RSS at ready and end."""
    out = {}
    for name, s in samples.items():
        after = [r for t, r in s if ready_s is None or t >= ready_s]
        if after:
            out[name] = (after[0], after[-1])
    return out


def memory_rows(result: dict[str, Any], samples: dict[str, list[tuple[float, float]]]
                ) -> list[dict[str, Any]]:
    """Per process: RSS at ready and end (its own report), peak, sampled min/max, growth per
    10,000 frames played."""
    procs = result["processes"]
    played = max(1, int(result["deliveries"]["frames"]))
    rows = []
    for name in sorted(procs["rss_mb"]):
        ready = procs.get("rss_ready_mb", {}).get(name)
        end = procs.get("rss_end_mb", {}).get(name)
        # pids.json names camnode processes by their first camera; reports by role/camera.
        launched = name.replace("/", "-") if name.startswith("camnode/") else name.split("/")[0]
        s = [r for _, r in samples.get(launched, [])]
        if ready is None and end is None and not s:
            continue  # a co-hosted camera's report: its process's memory is on the first camera
        g = procs.get("rss_growth", {}).get(name)
        if g is not None:  # after the take's first tenth, from the process's own trace
            growth = g["mb_per_10k_frames"]
        else:
            growth = None if ready is None or end is None else (end - ready) / played * 1e4
        rows.append({"process": name, "ready": ready, "end": end, "peak": procs["rss_mb"][name],
                     "min": min(s) if s else None, "max": max(s) if s else None,
                     "growth_per_10k": growth})
    return rows


def _f(x: float | None, fmt: str = ".1f") -> str:
    return "-" if x is None else format(x, fmt)


def _table(columns: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(columns) + " |", "|" + "|".join("---:" for _ in columns) + "|"]
                     + ["| " + " | ".join(r) + " |" for r in rows])


def memory_table(rows: list[dict[str, Any]]) -> str:
    cols = ["process", "RSS ready MiB", "RSS end MiB", "peak MiB", "sampled min–max MiB",
            "growth MiB / 10k frames"]
    cams = [r for r in rows if r["process"].startswith("camnode/")]
    shown = [r for r in rows if not r["process"].startswith("camnode/")]
    out = []
    if len(cams) > 4:
        g = np.array([r["growth_per_10k"] for r in cams if r["growth_per_10k"] is not None])
        for label, pick in (("min", np.argmin), ("median", None), ("max", np.argmax)):
            if g.size == 0:
                break
            if pick is None:
                r = sorted(cams, key=lambda r: r["growth_per_10k"] or 0.0)[len(cams) // 2]
            else:
                r = [c for c in cams if c["growth_per_10k"] is not None][int(pick(g))]
            out.append({**r, "process": f"{r['process']} ({label} of {len(cams)} camnodes)"})
    else:
        out = cams
    return _table(cols, [[r["process"], _f(r["ready"]), _f(r["end"]), _f(r["peak"]),
                          f"{_f(r['min'])}–{_f(r['max'])}", _f(r["growth_per_10k"], "+.2f")]
                         for r in out + shown])


def window_table(result: dict[str, Any]) -> str:
    cols = ["frames", "kept", "partial", "late", "no tree", "skipped", "round trip p50 ms",
            "p99 ms", "trees"]
    rows = []
    for w in result["latency"].get("windows", []):
        rt = w["round_trip"]
        rows.append([f"{w['first']}–{w['last']}", str(w["kept"]), str(w["partial"]),
                     str(w["late"]), str(w["no_tree"]), str(w["skipped"]),
                     _f(None if rt["p50_us"] is None else rt["p50_us"] / 1e3, ".2f"),
                     _f(None if rt["p99_us"] is None else rt["p99_us"] / 1e3, ".2f"),
                     str(rt["n"])])
    return _table(cols, rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cameras", type=int, default=20)
    p.add_argument("--frames", type=int, default=100_000)
    p.add_argument("--rate", type=float, default=120.0, help="Hz (default 120)")
    p.add_argument("--pace", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--markers", type=int, default=300)
    p.add_argument("--per-process", type=int, default=1)
    p.add_argument("--sample-s", type=float, default=2.0, help="seconds between RSS samples")
    p.add_argument("--timeout-s", type=float, default=6 * 3600.0)
    p.add_argument("--out", default=None, help="output directory (default results/soak-<time>)")
    a, extra = p.parse_known_args(argv)  # anything else goes to camsel launch as is
    from latency import git_state, machine_header  # bench/latency.py: same header

    out = Path(a.out or ROOT / "results" / f"soak-{time.strftime('%Y%m%d-%H%M%S')}")
    head = [machine_header("soak"), "",
            f"{git_state()}; {a.cameras} cameras ({a.per_process} per process), {a.markers} "
            f"markers, {a.frames} frames, {a.pace} at {a.rate:g} Hz, RSS sampled every "
            f"{a.sample_s:g} s"]
    print(f"soak: launching into {out} ...", file=sys.stderr, flush=True)
    soak = run_soak(out, launch_argv(out, a.cameras, a.frames, a.rate, a.pace, a.markers,
                                     a.per_process, extra), a.sample_s, a.timeout_s)
    if soak["result"] is None:
        print(f"soak: launch failed (exit {soak['code']}):\n{soak['stderr'][-2000:]}",
              file=sys.stderr)
        return 1
    res = soak["result"]
    take = res["latency"]["take"]
    lines = [*head, "", f"take: {take}; wall {soak['wall_s']:.0f} s; "
             f"latency window {res['latency'].get('window')}", "",
             "### memory", "", memory_table(memory_rows(res, soak["samples"])), "",
             "### latency per 10,000-frame window", "", window_table(res)]
    text = "\n".join(lines) + "\n"
    (out / "soak.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
