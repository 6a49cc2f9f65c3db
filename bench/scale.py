"""Scale of the distributed system (issue 3): one camera process each, memory, start-up, rate.

  python bench/scale.py [--quick] [--frames F] [--out DIR]

Runs `camsel launch --pace lockstep` (the next frame goes out when the tree is in, so the sustained
rate is the most this machine does) for each configuration below and prints one markdown table
headed by the machine: sustained rate, end-to-end p50/p99, start-up time (launch until every node
is ready), memory per camnode process and the first-level share, which shows what the neighbour cap
does to the tree. Memory is sampled here, from /proc, every 0.5 s while the run plays: RSS counts
the shared libraries (numpy, zenoh) in every process; PSS splits them among the processes sharing
them, so N × PSS is what N camera processes really take.

Configurations (N cameras, M markers, neighbour cap, cameras per process): (20, 300, -, 1),
(50, 500, -, 1), (50, 500, 8, 1), (50, 500, 4, 1), (100, 500, -, 1), (100, 500, 8, 1),
(100, 500, -, 10). --quick: (10, 200, -, 1), (10, 200, 4, 1), 50 frames.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from latency import _f, machine_header  # noqa: E402

FULL = [(20, 300, None, 1), (50, 500, None, 1), (50, 500, 8, 1), (50, 500, 4, 1),
        (100, 500, None, 1), (100, 500, 8, 1), (100, 500, None, 10)]
QUICK = [(10, 200, None, 1), (10, 200, 4, 1)]
CAMSEL = str(Path(sys.executable).with_name("camsel"))


def _children(pid: int) -> list[int]:
    """Every descendant of pid (read from /proc)."""
    parents: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        parents.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in parents.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _memory_kb(pid: int) -> tuple[int, int] | None:
    """(RSS, PSS) in KiB of a camnode process, None for any other process."""
    try:
        if b"camnode" not in Path(f"/proc/{pid}/cmdline").read_bytes():
            return None
        fields = dict(line.split(":", 1) for line in
                      Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:])
        return int(fields["Rss"].split()[0]), int(fields["Pss"].split()[0])
    except (OSError, KeyError, ValueError):
        return None


def run_one(n: int, m: int, cap: int | None, k: int, frames: int, out: Path,
            seed: int) -> dict[str, Any]:
    """One lockstep launch; its results.json plus the peak camnode RSS/PSS sampled from /proc."""
    argv = [CAMSEL, "launch", "--cameras", str(n), "--markers", str(m), "--pace", "lockstep",
            "--frames", str(frames), "--per-process", str(k), "--seed", str(seed), "--json",
            "--out", str(out)] + (["--cap", str(cap)] if cap else [])
    peak: dict[int, tuple[int, int]] = {}
    json_path = out.with_suffix(".json")
    # stdout to a file, not a pipe: the JSON is larger than a pipe's buffer, and this loop only
    # reads when the run is over.
    with open(out.with_suffix(".log"), "w") as log, open(json_path, "wb") as stdout:
        proc = subprocess.Popen(argv, stdout=stdout, stderr=log, start_new_session=True)
        try:
            # Polling is the measurement here (a memory sample every 0.5 s), not a wait for an event.
            while proc.poll() is None:
                for c in _children(proc.pid):
                    mem = _memory_kb(c)
                    if mem:
                        old = peak.get(c, (0, 0))
                        peak[c] = (max(old[0], mem[0]), max(old[1], mem[1]))
                time.sleep(0.5)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)  # launch stops its own children on TERM
                proc.wait(60)
    if proc.returncode != 0:
        raise RuntimeError(f"launch exited {proc.returncode}; see {out.with_suffix('.log')}")
    res = json.loads(json_path.read_text())
    rss = [v[0] for v in peak.values()]
    pss = [v[1] for v in peak.values()]
    res["sampled"] = {"camnode_procs": len(peak),
                      "rss_mb": max(rss) / 1024 if rss else None,
                      "pss_mb": sum(pss) / len(pss) / 1024 if pss else None}
    return res


COLUMNS = ("N", "M", "cap", "cams/proc", "camnode procs", "sustained Hz", "e2e p50 ms", "e2e p99 ms",
           "frames late", "start-up s", "camnode RSS MB", "camnode PSS MB", "share after L0")


def table_row(n: int, m: int, cap: int | None, k: int, res: dict[str, Any]) -> list[str]:
    lat, s = res["latency"], res["sampled"]
    e2e = lat["end_to_end"]
    fr = lat["frames"]
    return [str(n), str(m), str(cap or "-"), str(k), str(s["camnode_procs"]),
            _f(lat["sustained_rate_hz"], ".1f"), _f(e2e["p50_us"] / 1e3, ".1f"),
            _f(e2e["p99_us"] / 1e3, ".1f"), f"{fr['late']}/{fr['total']}",
            _f(lat["launch_startup_s"], ".1f"), _f(s["rss_mb"], ".0f"), _f(s["pss_mb"], ".0f"),
            _f(res["levels"][0]["cumulative_share"], ".4f")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="two small runs, 50 frames")
    ap.add_argument("--frames", type=int, default=None, help="frames per run (default 100; --quick 50)")
    ap.add_argument("--out", default=None, help="output directory (default results/bench-scale-<time>)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    configs = QUICK if a.quick else FULL
    frames = a.frames or (50 if a.quick else 100)
    out = Path(a.out or time.strftime("results/bench-scale-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    print(machine_header("scale"), file=sys.stderr)
    rows = []
    t0 = time.monotonic()
    for n, m, cap, k in configs:
        tag = f"N{n}-M{m}-cap{cap or 'all'}-K{k}"
        print(f"[{time.monotonic() - t0:6.0f} s] {tag}: {frames} frames lockstep", file=sys.stderr,
              flush=True)
        try:
            rows.append(table_row(n, m, cap, k, run_one(n, m, cap, k, frames, out / tag, a.seed)))
        except (RuntimeError, ValueError) as exc:
            head = [str(n), str(m), str(cap or "-"), str(k), f"failed: {exc}"]
            rows.append(head + [""] * (len(COLUMNS) - len(head)))
        print("| " + " | ".join(rows[-1]) + " |", file=sys.stderr, flush=True)
    text = "\n".join([machine_header("scale"), "",
                      f"Lockstep launches of {frames} frames, one seed ({a.seed}); frames late are against "
                      f"the nominal 120 Hz period. Took {(time.monotonic() - t0) / 60:.1f} min.", "",
                      "| " + " | ".join(COLUMNS) + " |", "|" + "|".join("---:" for _ in COLUMNS) + "|"]
                     + ["| " + " | ".join(r) + " |" for r in rows])
    (out / "scale.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
