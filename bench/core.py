"""Offline-core benchmarks (issue 2 speed targets): `python bench/core.py`.

Each module bench/core_*.py exports CASES: a list of (name, zero-argument callable, target_ms).
Prints one table with the machine's core count: median and best of repeated calls, and the target.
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


def main() -> int:
    here = pathlib.Path(__file__).parent
    rows = []
    for path in sorted(here.glob("core_*.py")):
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        for name, fn, target in mod.CASES:
            t = _time(fn)
            rows.append((name, float(np.median(t)), float(t.min()), target))
    print(f"# camsel offline core — {os.cpu_count()} cores, numpy {np.__version__}, "
          f"Python {sys.version.split()[0]}")
    print(f"| {'case':<52} | median ms | best ms | target ms | met |")
    print(f"|{'-' * 54}|-----------|---------|-----------|-----|")
    for name, med, best, target in rows:
        met = "yes" if med < target else "NO"
        print(f"| {name:<52} | {med:9.3f} | {best:7.3f} | {target:9.3f} | {met:>3} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
