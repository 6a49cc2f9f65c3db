"""Level-0 cost and score of the first levels: `python bench/first_level.py [--frames F] [--quick]`.

The cost matrices are real ones from the offline world (sim.simulate: make_rig, make_world,
frame_tables, dynamic_cost) for generated rigs of N = 20, 100, 500 cameras and M markers, on
`--frames` frames each, with every overlap kept and with the neighbour cap K of `camsel --cap`
(which zeroes c for pairs outside the capped overlap graph, so the matching's graph of c > 0 pairs
is sparse). For each (N, K) it prints the share of camera pairs with c > 0, the ms per level-0
build of greedy, max and matching (each pass on the validated C, as the coordinator runs it:
median of repeated calls over the frames), networkx.max_weight_matching on the same c > 0 graph
as the kept pure-Python baseline (one call per frame, skipped above `--networkx-max` cameras),
and the level-0 total score of matching over greedy's and over max's (mean over frames).
Nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import networkx as nx
import numpy as np
import rustworkx

from coordinator.tree import _greedy_pass, _matching_pass, _max_pass
from sim.simulate import RunParams, dynamic_cost, frame_source, frame_tables, make_rig, make_world

BUDGET_120HZ_MS = 1e3 / 120


def _time_ms(fn, min_runs: int = 3, min_seconds: float = 0.3) -> list[float]:
    fn()  # warm-up (imports, caches)
    times: list[float] = []
    t_end = time.perf_counter() + min_seconds
    while len(times) < min_runs or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
        if len(times) >= 500:
            break
    return times


def _networkx_ms(C: np.ndarray) -> float:
    """One networkx.max_weight_matching on the c > 0 graph (float weights), graph build included."""
    t0 = time.perf_counter()
    rows, cols = np.nonzero(np.triu(C, 1) > 0)
    g = nx.Graph()
    g.add_nodes_from(range(C.shape[0]))
    g.add_weighted_edges_from(zip(rows.tolist(), cols.tolist(), C[rows, cols].tolist(), strict=True))
    nx.max_weight_matching(g)
    return (time.perf_counter() - t0) * 1e3


def _matrices(n: int, markers: int, cap: int | None, frames: int, seed: int) -> list[np.ndarray]:
    params = RunParams(cameras=n, markers=markers, seed=seed, cap=cap, frames=frames)
    rig = make_rig(params)
    world = make_world(rig, cap)
    out = []
    for _, frame in zip(range(frames), frame_source(params, rig), strict=False):
        out.append(dynamic_cost(params.cost, frame_tables(rig, frame, params.sigma), world))
    return out


def _total(pairing) -> float:
    return float(sum(s for _, _, s in pairing))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="20,100,500", help="camera counts (comma-separated)")
    ap.add_argument("--caps", default="none,10", help="neighbour caps K ('none' = every overlap)")
    ap.add_argument("--markers", type=int, default=500)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--networkx-max", type=int, default=500,
                    help="skip the networkx baseline above this many cameras (it is O(N³) Python)")
    ap.add_argument("--quick", action="store_true", help="1 frame, networkx only up to N = 100")
    a = ap.parse_args(argv)
    if a.quick:
        a.frames, a.networkx_max = 1, 100
    ns = [int(x) for x in a.n.split(",")]
    caps = [None if x == "none" else int(x) for x in a.caps.split(",")]

    print(f"# camsel first level — {os.cpu_count()} cores, numpy {np.__version__}, "
          f"rustworkx {rustworkx.__version__}, networkx {nx.__version__}, "
          f"Python {sys.version.split()[0]}")
    print(f"quantity cost, generated rigs (seed {a.seed}), M = {a.markers}, {a.frames} frame(s) "
          f"per row; ms = median per level-0 build; 120 Hz budget = {BUDGET_120HZ_MS:.1f} ms/frame")
    print()
    print("| N | cap K | pairs c > 0 | greedy ms | max ms | matching ms | networkx ms "
          "| matching / greedy | matching / max | matching ≤ 8.3 ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---:|")
    for n in ns:
        for cap in caps:
            if cap is not None and cap >= n - 1:
                continue  # the cap keeps every overlap: the same as no cap
            Cs = _matrices(n, a.markers, cap, a.frames, a.seed)
            iu = np.triu_indices(n, 1)
            density = float(np.mean([np.mean(C[iu] > 0) for C in Cs])) if n > 1 else 0.0
            ms = {}
            for name, fn in (("greedy", _greedy_pass), ("max", _max_pass),
                             ("matching", _matching_pass)):
                ms[name] = float(np.median([t for C in Cs for t in _time_ms(lambda C=C, f=fn: f(C))]))
            nx_ms = (f"{np.median([_networkx_ms(C) for C in Cs]):.1f}" if n <= a.networkx_max
                     else "skipped")
            tot = {name: [_total(fn(C)) for C in Cs]
                   for name, fn in (("greedy", _greedy_pass), ("max", _max_pass),
                                    ("matching", _matching_pass))}
            r_g = np.mean([m / g for m, g in zip(tot["matching"], tot["greedy"], strict=True) if g > 0])
            r_m = np.mean([m / x for m, x in zip(tot["matching"], tot["max"], strict=True) if x > 0])
            ok = "yes" if ms["matching"] <= BUDGET_120HZ_MS else "no"
            print(f"| {n} | {'all' if cap is None else cap} | {density:.1%} | {ms['greedy']:.3f} "
                  f"| {ms['max']:.3f} | {ms['matching']:.2f} | {nx_ms} | {r_g:.4f} | {r_m:.4f} "
                  f"| {ok} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
