"""Distributed-system latency benchmark (SPEC §11).

  python bench/latency.py [--quick] [--frames F] [--out DIR]

For every (N cameras, M markers) it runs the bus floor (same processes, keys and message sizes, no
compute) and the real system back to back (`camsel profile --floor`), with lockstep pacing so the
sustained rate is the most this machine can do, and — for N <= 20 — again at 120 Hz real time for the
share of frames on time. Prints one markdown table headed by the machine (cores, CPU, Python, zenoh)
and writes it to DIR/latency.md; each run's profile (JSON, PNG, logs) is kept under DIR.

Matrix: N in {10, 20, 50, 100} x M in {200, 500}; --quick: N in {10, 20}, M = 200, 100 frames.
Hosting: K = ceil(N / 10) cameras per camnode process, so no run has more than ~10 camnode processes.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import math
import os
import platform
import signal
import sys
import time
from pathlib import Path
from typing import Any

from app.cli import build_parser
from app.commands import profile
from camsel.errors import InputError

FULL = ([10, 20, 50, 100], [200, 500])
QUICK = ([10, 20], [200])
REALTIME_HZ = 120.0
REALTIME_MAX_N = 20
MAX_PROCS = 10


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_header(title: str = "latency") -> str:
    try:
        zv = importlib.metadata.version("eclipse-zenoh")
    except importlib.metadata.PackageNotFoundError:
        zv = "?"
    return (f"# camsel {title} — {os.cpu_count()} cores, {cpu_model()}, Python {sys.version.split()[0]}, "
            f"zenoh {zv}")


def per_process(n: int) -> int:
    return max(1, math.ceil(n / MAX_PROCS))


def run_pair(n: int, m: int, frames: int, pace: str, out: Path, seed: int) -> dict[str, Any]:
    """`camsel profile --floor` for one configuration; the floor and real launch results."""
    argv = ["profile", "--cameras", str(n), "--markers", str(m), "--frames", str(frames),
            "--pace", pace, "--rate", repr(REALTIME_HZ), "--per-process", str(per_process(n)),
            "--floor", "--seed", str(seed), "--out", str(out)]
    args = build_parser().parse_args(argv)
    return profile.run_profile(args)


def _ms(p: dict[str, Any], key: str) -> float | None:
    v = p.get(key)
    return None if v is None else v / 1e3


def _f(x: float | None, fmt: str = ".2f") -> str:
    return "-" if x is None else format(x, fmt)


def _ratio(a: float | None, b: float | None) -> str:
    return f"{a / b:.2f}" if a is not None and b else "-"


def _on_time(res: dict[str, Any] | None) -> str:
    if res is None:
        return "-"
    fr = res["latency"]["frames"]
    return f"{100.0 * fr['on_time'] / fr['total']:.0f} %" if fr["total"] else "-"


COLUMNS = ("N", "M", "K cams/proc", "camnode procs", "e2e p50 floor ms", "e2e p50 real ms", "p50 ×",
           "e2e p99 floor ms", "e2e p99 real ms", "p99 ×", "max rate floor Hz", "max rate real Hz",
           f"{REALTIME_HZ:g} Hz on time floor", f"{REALTIME_HZ:g} Hz on time real",
           "CPU ms/frame compute", "CPU ms/frame messaging")


def table_row(n: int, m: int, lock: dict[str, Any] | None, rt: dict[str, Any] | None,
              error: str | None = None) -> list[str]:
    k = per_process(n)
    head = [str(n), str(m), str(k), str(math.ceil(n / k))]
    if lock is None:
        return head + [f"failed: {error}"] + [""] * (len(COLUMNS) - len(head) - 1)
    real, floor = lock["real"]["latency"], lock["floor"]["latency"]
    fp50, rp50 = _ms(floor["end_to_end"], "p50_us"), _ms(real["end_to_end"], "p50_us")
    fp99, rp99 = _ms(floor["end_to_end"], "p99_us"), _ms(real["end_to_end"], "p99_us")
    split = profile.cpu_split(lock["real"], lock["floor"])
    return head + [_f(fp50), _f(rp50), _ratio(rp50, fp50), _f(fp99), _f(rp99), _ratio(rp99, fp99),
                   _f(floor.get("sustained_rate_hz"), ".1f"), _f(real.get("sustained_rate_hz"), ".1f"),
                   _on_time(rt["floor"]) if rt else "-", _on_time(rt["real"]) if rt else "-",
                   _f(split["compute_ms"], ".1f"), _f(split["messaging_ms"], ".1f")]


def format_table(rows: list[list[str]], frames: int, rt_frames: int, wall_s: float) -> str:
    lines = [machine_header(), "",
             f"Lockstep runs of {frames} frames (floor then real, same processes and message sizes); "
             f"real-time runs of {rt_frames} frames at {REALTIME_HZ:g} Hz for N <= {REALTIME_MAX_N}. "
             "e2e: frame published → tree at the last camnode. ×: real / floor of the same run. "
             "CPU per frame, all processes: compute = real − floor, messaging = floor "
             "(each process's CPU after it was ready: start-up left out). "
             f"Matrix took {wall_s / 60:.1f} min.",
             "",
             "| " + " | ".join(COLUMNS) + " |",
             "|" + "|".join("---:" for _ in COLUMNS) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="N in {10, 20}, M = 200, 100 frames")
    ap.add_argument("--frames", type=int, default=None,
                    help="frames per run (default 300; --quick 100)")
    ap.add_argument("--out", default=None, help="output directory (default results/bench-latency-<time>)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, profile._interrupt)  # a TERM unwinds launch: its children stop
    ns, ms = QUICK if a.quick else FULL
    frames = a.frames or (100 if a.quick else 300)
    rt_frames = frames
    out = Path(a.out or time.strftime("results/bench-latency-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    print(machine_header(), file=sys.stderr)
    rows: list[list[str]] = []
    t0 = time.monotonic()
    for n in ns:
        for m in ms:
            tag = f"N{n}-M{m}"
            lock = rt = None
            error = None
            try:
                print(f"[{time.monotonic() - t0:6.0f} s] {tag}: lockstep floor + real, {frames} frames",
                      file=sys.stderr, flush=True)
                lock = run_pair(n, m, frames, "lockstep", out / f"{tag}-lockstep", a.seed)
            except InputError as exc:
                error = str(exc)
                print(f"{tag}: lockstep failed: {exc}", file=sys.stderr)
            if n <= REALTIME_MAX_N:
                try:
                    print(f"[{time.monotonic() - t0:6.0f} s] {tag}: {REALTIME_HZ:g} Hz floor + real, "
                          f"{rt_frames} frames", file=sys.stderr, flush=True)
                    rt = run_pair(n, m, rt_frames, "realtime", out / f"{tag}-realtime", a.seed)
                except InputError as exc:
                    print(f"{tag}: realtime failed: {exc}", file=sys.stderr)
            rows.append(table_row(n, m, lock, rt, error))
            print("| " + " | ".join(rows[-1]) + " |", file=sys.stderr, flush=True)
    text = format_table(rows, frames, rt_frames, time.monotonic() - t0)
    (out / "latency.md").write_text(text + "\n")
    print(text)
    print(f"\nwritten: {out / 'latency.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
