"""Offline-core benchmarks (issue 2 speed targets): `python bench/core.py`.

Each module bench/core_*.py exports CASES: a list of (name, zero-argument callable, target_ms).
Prints one table with the machine's core count: median and best of repeated calls, and the target.
A module may also export PAIRS: (name, before, after) — a path and the one that replaced it; they
are timed side by side in CPU time of the calling thread (batches alternate, so a busy shared
machine slows both alike, and time spent waiting for a core is not counted) and printed as a
second table with both medians and the ratio before / after.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import sys
import time

import numpy as np


def _time(fn, min_runs: int = 5, min_seconds: float = 0.5) -> np.ndarray:
    fn()  # warm-up (imports, caches)
    times = []
    t_end = time.perf_counter() + min_seconds
    while len(times) < min_runs or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if len(times) >= 2000:
            break
    return np.array(times) * 1e3


def _time_pair(before, after, rounds: int = 41, min_seconds: float = 0.02) -> tuple[float, float]:
    """Medians (CPU ms per call) of ``before`` and ``after`` timed in alternating batches."""
    before(), after()  # warm-up
    n = max(1, int(min_seconds / max(1e-6, min(_time(before, 3, 0.0).min(),
                                               _time(after, 3, 0.0).min()) / 1e3)))
    tb, ta = [], []
    for _ in range(rounds):
        for fn, out in ((before, tb), (after, ta)):
            t0 = time.thread_time()
            for _ in range(n):
                fn()
            out.append((time.thread_time() - t0) / n * 1e3)
    return float(np.median(tb)), float(np.median(ta))


def main() -> int:
    here = pathlib.Path(__file__).parent
    rows, pairs = [], []
    for path in sorted(here.glob("core_*.py")):
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        for name, fn, target in mod.CASES:
            t = _time(fn)
            rows.append((name, float(np.median(t)), float(t.min()), target))
        for name, before, after in getattr(mod, "PAIRS", []):
            pairs.append((name, *_time_pair(before, after)))
    print(f"# camsel offline core — {os.cpu_count()} cores, numpy {np.__version__}, "
          f"Python {sys.version.split()[0]}")
    print(f"| {'case':<52} | median ms | best ms | target ms | met |")
    print(f"|{'-' * 54}|-----------|---------|-----------|-----|")
    for name, med, best, target in rows:
        met = "yes" if med < target else "NO"
        print(f"| {name:<52} | {med:9.3f} | {best:7.3f} | {target:9.3f} | {met:>3} |")
    if pairs:
        print()
        print("# side by side: the path replaced (before) and its replacement (after), "
              "median CPU ms per call")
        print(f"| {'pass':<52} | before ms | after ms | ratio |")
        print(f"|{'-' * 54}|-----------|----------|-------|")
        for name, b, a in pairs:
            print(f"| {name:<52} | {b:9.3f} | {a:8.3f} | {b / a:4.1f}× |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
