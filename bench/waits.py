"""Partial trees against the waits: what becomes of the frames for each table wait and tree deadline.

  python bench/waits.py [--configs N:K:Hz,...] [--waits 0.3,0.5,0.7] [--deadlines 0.7,0.85,0.95]
                        [--frames F] [--out DIR]

A camera sends its cost row once every awaited neighbour table is in or its table wait ran out
(then the row is *partial*); the coordinator builds the tree once every row is in or its deadline
ran out (then cameras are *missing*). Both are counted from the frame's due time, as shares of the
frame's latency budget (defaults 0.5 and 0.85; launch's --table-wait-ms and --deadline-ms fix
them in ms). For each configuration (default 20:1:30, 20:10:120, M = 300) and each pair of
shares, one real-time `camsel launch` of --frames frames (default 600) gives the take: kept (a
whole tree within the budget), partial (in time, cameras missing or rows partial), late (past the
budget), skipped (never sent), and the round trip's p99. Runs side by side in one call, with the
machine (cores, CPU model) in the header; nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from latency import (
    _f,
    _why,
    cpu_model,
    git_state,
    machine_header,
    md_table,
    progress,
    run_launch,
    skipped,
    stats,
)

COLUMNS = ("N", "K", "Hz", "budget ms", "table wait", "deadline", "kept %", "partial",
           "(rows partial)", "late", "skipped", "round trip p99 ms")


def run(out: Path, n: int, k: int, hz: float, wait: float, deadline: float, frames: int,
        m: int, seed: int) -> dict:
    """One real-time take with the table wait and the deadline at these shares of its budget."""
    budget = 3e3 / hz
    return run_launch(out, n, m, k, frames, "realtime", seed, rate=hz,
                      extra=["--table-wait-ms", repr(wait * budget),
                             "--deadline-ms", repr(deadline * budget)])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="20:1:30,20:10:120", help="N:K:Hz list")
    ap.add_argument("--waits", default="0.3,0.5,0.7", help="table waits, shares of the budget")
    ap.add_argument("--deadlines", default="0.7,0.85,0.95", help="tree deadlines, shares of the budget")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--markers", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    out = Path(a.out or time.strftime("results/bench-waits-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    configs = [tuple(c.split(":")) for c in a.configs.split(",")]
    waits = [float(x) for x in a.waits.split(",")]
    deadlines = [float(x) for x in a.deadlines.split(",")]
    t0 = time.monotonic()
    rows = []
    for n, k, hz in configs:
        for w in waits:
            for d in deadlines:
                if d <= w:
                    continue  # rows must have a chance to come in before the tree is built
                head = [n, k, hz, _f(3e3 / float(hz), ".1f"), f"{w:g}", f"{d:g}"]
                progress(t0, f"N {n} K {k} {hz} Hz: table wait {w:g}, deadline {d:g}")
                try:
                    res = run(out / f"n{n}k{k}h{hz}w{w}d{d}", int(n), int(k), float(hz), w, d,
                              a.frames, a.markers, a.seed)
                except Exception as exc:  # noqa: BLE001 — a failed run is a row, the sweep goes on
                    rows.append([*head, f"failed: {_why(exc)}"] + [""] * (len(COLUMNS) - 7))
                    continue
                s = stats(res, int(n))
                take = s["take"]
                cause = take.get("partial_by_cause", {})
                rows.append([*head, _f(s["kept_pct"], ".1f"), str(take["partial"]),
                             str(cause.get("rows_partial", "-")), str(take["late"]),
                             skipped(take), _f(s["sim_rt_p99"], ".1f")])
    text = "\n".join([machine_header("waits"), "",
                      f"{time.strftime('%Y-%m-%d %H:%M')}, {git_state()}, {cpu_model()}; "
                      f"M = {a.markers}, {a.frames} frames each, seed {a.seed}; table wait and "
                      "deadline as shares of the budget (3 periods).", "",
                      md_table(COLUMNS, rows), ""])
    (out / "waits.md").write_text(text)
    print(text)
    print(f"written: {out / 'waits.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
