"""Real reconstruction, tree vs all pairs: `python bench/reconstruct.py [--frames F] [--cameras N]
[--markers M] [--match geometry|identity]`.

The frames are the offline world's (sim.simulate, defaults N = 20, M = 300, 0.3 px noise); each
frame's tree is the run's (quantity, greedy). Per frame it times, in this one process, the tree
path (back-projection + coordinator.reconstruct.reconstruct_tree) and the all-pairs baseline
(back-projection + sim.reconstruct.all_pairs), each as the median of repeated calls, wall and CPU
(process time: what a loaded machine does not inflate as much), and counts their ray tests. It
prints one table row per path and the ratios, with the core count and CPU model. Nothing is
asserted; real-time numbers measured while other work runs on the machine are noise.

``--grid`` instead makes the cost–accuracy table of docs/results.md: on a sub-grid of the paper's
configurations (N ∈ {20, 50} × M ∈ {200, 300} × ``--seeds`` seeds × ``--frames`` frames, the
generated room) and on the imported real rig with the shipped C3D take (tests/data's aniposelib
calibration imported as `camsel rig --import ... --format anipose` does, and the Vicon take,
``--take-frames`` frames), every cost × first level (the report's) × rays, and the memory variant
of the per-frame costs, against all pairs and the oracle on the same rays (geometry matching).
Per variant, pooled over its frames: recall (true positives / the oracle's), ghosts per frame,
RMS error of the true positives (mm; also after level 0, where the points have two rays), ray
tests per frame and their share of all pairs', CPU ms per frame of the matching and
triangulation (process time, one call: noisy on a shared machine), and the first level whose
points reach 99 % of all pairs' true positives, with the share of all pairs' tests made by then.
It prints Markdown (``--out FILE`` also writes it there).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from camsel.config import COSTS, RAYS
from camsel.rays import back_project
from camsel_cli.commands.capacity import cpu_model
from coordinator.reconstruct import MODES, reconstruct_tree
from sim.experiment import COMBOS
from sim.reconstruct import all_pairs, frame_labels, oracle, score_points
from sim.simulate import RunParams, combo_frames, make_rig, make_world


def _time(fn, runs: int) -> tuple[float, float]:
    """Median wall and CPU ms of ``runs`` calls (after one warm-up)."""
    fn()
    wall, cpu = [], []
    for _ in range(runs):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - w0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", action="store_true", help="the cost-accuracy grid (module docstring)")
    ap.add_argument("--seeds", type=int, default=2, help="--grid: seeds per configuration")
    ap.add_argument("--take-frames", type=int, default=60, help="--grid: frames of the real take")
    ap.add_argument("--out", default=None, help="--grid: also write the Markdown here")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--cameras", type=int, default=20)
    ap.add_argument("--markers", type=int, default=300)
    ap.add_argument("--runs", type=int, default=7, help="timed calls per frame and path")
    ap.add_argument("--match", choices=MODES, default="geometry")
    args = ap.parse_args()
    if args.grid:
        text = grid_markdown(args.seeds, args.frames, args.take_frames)
        print(text)
        if args.out:
            Path(args.out).write_text(text + "\n")
        return
    p = RunParams(cameras=args.cameras, markers=args.markers, frames=args.frames)
    rig = make_rig(p)
    world = make_world(rig, None)
    key = (p.cost, p.first_level)
    scratch: dict = {}
    rows: dict[str, list[tuple[float, float, int, int]]] = {"tree": [], "all pairs": []}
    for frame, out in combo_frames(p, world, [key], None, scratch):
        tree, im = out[key][1], frame.images
        labels = frame_labels(scratch["overlaps"], im.offsets) if args.match == "identity" else None
        recon_able = im.observed.sum(axis=0) >= p.rays

        def tree_path(im=im, tree=tree, labels=labels):
            return reconstruct_tree(back_project(rig, im.centroids, im.offsets, p.pixel_noise),
                                    tree, p.rays, args.match, labels)

        def all_pairs_path(im=im, labels=labels):
            return all_pairs(back_project(rig, im.centroids, im.offsets, p.pixel_noise), p.rays,
                             args.match, labels)

        rec = tree_path()
        ap_pts, _, rr, rp = all_pairs_path()
        tp_t = score_points(rec.points, frame.truth, recon_able)["true_positives"]
        tp_a = score_points(ap_pts, frame.truth, recon_able)["true_positives"]
        rows["tree"].append((*_time(tree_path, args.runs), sum(lv.ray_tests for lv in rec.levels),
                             tp_t))
        rows["all pairs"].append((*_time(all_pairs_path, args.runs), rr + rp, tp_a))
    load = os.getloadavg()[0]
    print(f"# camsel reconstruction — {os.cpu_count()} cores, {cpu_model()}, numpy "
          f"{np.__version__}; N={p.cameras} M={p.markers} rays={p.rays} {args.match} matching, "
          f"{args.frames} frames × {args.runs} runs; load average {load:.1f} at the end")
    print(f"{'path':10s} {'wall ms':>8s} {'CPU ms':>7s} {'ray tests':>10s} {'true pos.':>10s}")
    med = {}
    for name, r in rows.items():
        a = np.array(r, dtype=float)
        med[name] = a.mean(axis=0)
        w, c, t, tp = med[name]
        print(f"{name:10s} {w:8.2f} {c:7.2f} {t:10.0f} {tp:10.1f}")
    t, ap_ = med["tree"], med["all pairs"]
    print(f"tree / all pairs: wall {t[0] / ap_[0]:.3f}, CPU {t[1] / ap_[1]:.3f}, ray tests "
          f"{t[2] / ap_[2]:.3f}, true positives {t[3] / ap_[3]:.3f}")


GRID_CAMERAS = (20, 50)
GRID_MARKERS = (200, 300)
DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
CALIBRATION = DATA / "anipose-12cam-calibration.toml"
TAKE = DATA / "vicon-nexus-51markers-100hz.c3d"
POOLED = "room, the 4 configurations pooled"
REACH = 0.99  # the tree "reaches" all pairs at the first level with this share of its TPs


@dataclass
class _Acc:
    """Pooled sums of one variant (or baseline) over frames; per level for the tree."""

    frames: int = 0
    tp: int = 0
    ghosts: int = 0
    oracle_tp: int = 0
    sq: float = 0.0
    tests: int = 0
    cpu_ms: float = 0.0
    lv_tp: list[int] = field(default_factory=list)
    lv_sq: list[float] = field(default_factory=list)
    lv_tests: list[int] = field(default_factory=list)   # cumulative up to the level

    def add(self, points: np.ndarray, truth: np.ndarray, able: np.ndarray, tests: int,
            cpu_ms: float, oracle_tp: int, radius: float, levels: list | None = None) -> None:
        sc = score_points(points, truth, able, radius)
        self.frames += 1
        self.tp += sc["true_positives"]
        self.ghosts += sc["ghosts"]
        self.sq += float(np.sum(sc["errors"] ** 2))
        self.tests += tests
        self.cpu_ms += cpu_ms
        self.oracle_tp += oracle_tp
        cum = 0
        for i, lv in enumerate(levels or []):
            s = score_points(lv.points, truth, able, radius)
            cum += lv.ray_tests
            if i == len(self.lv_tp):
                self.lv_tp.append(0)
                self.lv_sq.append(0.0)
                self.lv_tests.append(0)
            self.lv_tp[i] += s["true_positives"]
            self.lv_sq[i] += float(np.sum(s["errors"] ** 2))
            self.lv_tests[i] += cum


def _cpu_call(fn, *args):
    """(result, CPU ms) of one call fn(*args)."""
    c0 = time.process_time()
    out = fn(*args)
    return out, (time.process_time() - c0) * 1e3


def grid_world(p: RunParams, rig, accs: dict, labels: tuple[str, ...]) -> None:
    """Every variant of one world (``p``: its size and seed) into ``accs[(label, variant)]``
    for each of ``labels``; the baselines under variants ("all pairs", "", r, False) and
    ("oracle", "", r, False)."""

    def add(variant: tuple, *args, **kw) -> None:
        for label in labels:
            accs[(label, variant)].add(*args, **kw)

    radius = p.world_config().marker_radius
    world = make_world(rig, p.cap)
    dynamic = [(c, f) for c, f in COMBOS if c != "static"]
    passes = [(False, None, list(COMBOS))] + [(True, r, dynamic) for r in RAYS]
    for memory, r_mem, combos in passes:
        pp = replace(p, memory=memory, rays=r_mem or 2)
        for frame, out in combo_frames(pp, world, combos):
            im = frame.images
            rays = back_project(rig, im.centroids, im.offsets, p.pixel_noise, radius)
            for r in RAYS if r_mem is None else (r_mem,):
                able = im.observed.sum(axis=0) >= r
                orc, _ = oracle(rays, im.truth, r)
                orc_tp = score_points(orc, frame.truth, able, radius)["true_positives"]
                if not memory:
                    (ap_pts, _, rr, rp), ms = _cpu_call(all_pairs, rays, r)
                    add(("all pairs", "", r, False), ap_pts, frame.truth, able, rr + rp, ms,
                        orc_tp, radius)
                    add(("oracle", "", r, False), orc, frame.truth, able, 0, 0.0, orc_tp, radius)
                recs = {}
                for (c, f), (_, tree) in out.items():
                    rec, ms = _cpu_call(reconstruct_tree, rays, tree, r)
                    recs[(c, f)] = rec
                    add((c, f, r, memory), rec.points, frame.truth, able,
                        sum(lv.ray_tests for lv in rec.levels), ms, orc_tp, radius,
                        levels=rec.levels)
                for f in {f for _, f in recs}:
                    if ("quantity", f) in recs and ("quality", f) in recs:
                        for label in labels:
                            _pair(accs, (label, ("pair", f, r, memory)), recs[("quantity", f)],
                                  recs[("quality", f)], frame.truth, able, radius)


def _tp_errors(points: np.ndarray, truth: np.ndarray, able: np.ndarray, radius: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(markers, errors m) of the true positives among ``points``."""
    who = score_points(points, truth, able, radius)["assigned"]
    tp = who >= 0
    return who[tp], np.linalg.norm(points[tp] - truth[who[tp]], axis=1)


def _pair(accs: dict, key: tuple, a, b, truth: np.ndarray, able: np.ndarray, radius: float
          ) -> None:
    """Squared errors of two reconstructions on the markers both give as true positives, at the
    first level where both have points and at the end: accs[key] = {stage: [n, Σa², Σb²]}."""
    first = next((i for i, (la, lb) in enumerate(zip(a.levels, b.levels, strict=False))
                  if la.points.shape[0] and lb.points.shape[0]), None)
    stages = {"end": (a.points, b.points)}
    if first is not None:
        stages[f"level {first}"] = (a.levels[first].points, b.levels[first].points)
    acc = accs.setdefault(key, {})
    for stage, (pa, pb) in stages.items():
        ma, ea = _tp_errors(pa, truth, able, radius)
        mb, eb = _tp_errors(pb, truth, able, radius)
        _, ia, ib = np.intersect1d(ma, mb, return_indices=True)
        row = acc.setdefault(stage, [0, 0.0, 0.0])
        row[0] += ia.size
        row[1] += float(np.sum(ea[ia] ** 2))
        row[2] += float(np.sum(eb[ib] ** 2))


def _rms(sq: float, n: int) -> str:
    return f"{1e3 * math.sqrt(sq / n):.2f}" if n else "-"


def _reach(a: _Acc, ap: _Acc) -> str:
    """The first level with ≥ REACH of all pairs' TPs, and the share of its tests by then."""
    for i, tp in enumerate(a.lv_tp):
        if tp >= REACH * ap.tp:
            return f"{i} ({100 * a.lv_tests[i] / ap.tests:.1f} %)"
    return "never"


def _levels_table(label: str, accs: dict) -> list[str]:
    """quantity × greedy, no memory, level by level: true positives and tests so far, as shares
    of all pairs'."""
    rows = ["| rays | level | true positives / all pairs' | ray tests so far / all pairs' |",
            "|---:|---:|---:|---:|"]
    for r in RAYS:
        a = accs[(label, ("quantity", "greedy", r, False))]
        ap = accs[(label, ("all pairs", "", r, False))]
        for i, (tp, tests) in enumerate(zip(a.lv_tp, a.lv_tests, strict=True)):
            rows.append(f"| {r} | {i} | {tp / ap.tp:.3f} | {100 * tests / ap.tests:.2f} % |")
    return rows


def _table(label: str, accs: dict, reach: bool = True) -> list[str]:
    rows = ["| cost | first level | rays | memory | recall | ghosts / frame | RMS mm | RMS mm "
            "after level 0 | ray tests / frame | share of all pairs' tests | CPU ms / frame | "
            f"{100 * REACH:.0f} % of all pairs' TPs at level (tests by then) |",
            "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    mine = {v: a for (lb, v), a in accs.items() if lb == label and v[0] != "pair"}
    for r in RAYS:
        ap = mine[("all pairs", "", r, False)]
        order = sorted((v for v in mine if v[2] == r),
                       key=lambda v: (v[0] in ("all pairs", "oracle"), v[0] == "oracle", v[3],
                                      COSTS.index(v[0]) if v[0] in COSTS else 0, v[1]))
        for v in order:
            a = mine[v]
            base = v[0] in ("all pairs", "oracle")
            lv0 = _rms(a.lv_sq[0], a.lv_tp[0]) if a.lv_tp else "-"
            rows.append(
                f"| {'**' + v[0] + '**' if base else v[0]} | {v[1] or '-'} | {r} | "
                f"{'-' if base else ('yes' if v[3] else 'no')} | "
                f"{a.tp / a.oracle_tp:.3f} | {a.ghosts / a.frames:.2f} | {_rms(a.sq, a.tp)} | "
                f"{lv0} | {a.tests / a.frames:,.0f} | "
                f"{'-' if v[0] == 'oracle' else f'{100 * a.tests / ap.tests:.1f} %'} | "
                f"{'-' if v[0] == 'oracle' else f'{a.cpu_ms / a.frames:.1f}'} | "
                f"{'-' if base or not reach else _reach(a, ap)} |")
    return rows


def _pair_table(label: str, accs: dict) -> list[str]:
    rows = ["| first level | rays | memory | points compared at | markers both rebuild (all frames) | "
            "RMS mm, quantity | RMS mm, quality |", "|---|---:|---|---|---:|---:|---:|"]
    for (lb, v), acc in sorted(accs.items(), key=lambda kv: (str(kv[0][1][2:]), kv[0][1][1])):
        if lb != label or v[0] != "pair":
            continue
        for stage in sorted(acc, key=lambda s: s == "end"):
            n, sa, sb = acc[stage]
            rows.append(f"| {v[1]} | {v[2]} | {'yes' if v[3] else 'no'} | {stage} | {n:,} | "
                        f"{_rms(sa, n)} | {_rms(sb, n)} |")
    return rows


def grid_markdown(seeds: int, frames: int, take_frames: int) -> str:
    """The cost–accuracy tables (module docstring) as Markdown."""
    from contextlib import redirect_stdout
    from io import StringIO
    from tempfile import TemporaryDirectory

    from camsel_cli.cli import main as cli

    t0 = time.perf_counter()
    accs: dict = defaultdict(_Acc)
    labels = []
    for n in GRID_CAMERAS:
        for m in GRID_MARKERS:
            label = f"room N={n} M={m}"
            labels.append(label)
            for seed in range(seeds):
                p = RunParams(cameras=n, markers=m, frames=frames, seed=seed)
                grid_world(p, make_rig(p), accs, (label, POOLED))
    with TemporaryDirectory() as tmp:
        rig_path = str(Path(tmp) / "mouse.json")
        with redirect_stdout(StringIO()):
            if cli(["rig", "--import", str(CALIBRATION), "--format", "anipose", "--out", rig_path]):
                raise SystemExit(f"cannot import {CALIBRATION}")
        from sim.motion import read_take, take_sigma
        rate = read_take(str(TAKE)).rate
        p = RunParams(rig=rig_path, markers=read_take(str(TAKE)).n_markers, frames=take_frames,
                      markers_from=str(TAKE), markers_rate=rate,
                      sigma=take_sigma(str(TAKE), rate, None) or RunParams.sigma)
        real = "real rig (anipose 12 cameras) + Vicon take"
        grid_world(p, make_rig(p), accs, (real,))
    lines = [f"Machine: {os.cpu_count()} cores, {cpu_model()}; numpy {np.__version__}; "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average "
             f"{os.getloadavg()[0]:.1f} at the end; {time.perf_counter() - t0:.0f} s wall. "
             f"Room: {seeds} seed(s) × {frames} frames per configuration; real take: "
             f"{take_frames} frames.", ""]
    for label in [POOLED, *labels, real]:
        pooled = label == POOLED  # levels of N = 20 and 50 trees do not line up: no per level
        lines += [f"### {label}", "", *_table(label, accs, not pooled), "",
                  "Quality against quantity on the same markers (each frame, the markers that "
                  "both rebuild as true positives):", "", *_pair_table(label, accs), ""]
        if not pooled:
            lines += ["Level by level (quantity, greedy, no memory):", "",
                      *_levels_table(label, accs), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
