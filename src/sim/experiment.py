"""The report's experiment grid (SPEC §9, its appendix): many offline runs, CSV, summary, plots.

Grid ``paper``: markers {200, 300, 500} × cameras {20, 50, 100} × rays {2, 3} ×
cost {quantity, quality, static} × first level {greedy, max}, each repeated over R seeds
(repeat r uses seed = base seed + r). Grid ``small`` is a tiny version for tests.

Efficiency: one *world* = (markers, cameras, repeat). It is built once (rig, frames, im_overlap
tables, partition, overlap graph) and every cost × first level × rays variant is evaluated from it
(:func:`sim.simulate.combo_frames`). Worlds are independent and deterministic, so they run in a
process pool and their results are put back in grid order: the output is identical whatever the
number of jobs.
"""

from __future__ import annotations

import csv
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from camsel.config import COSTS, RAYS, REPORT_FIRST_LEVELS
from camsel.rays import back_project
from coordinator.reconstruct import reconstruct_tree
from sim.evaluate import evaluate_tree, present_markers
from sim.reconstruct import (
    PARTS,
    ReconstructionMean,
    baselines,
    frame_labels,
    score_points,
    score_summary,
)
from sim.simulate import RunParams, average_evaluations, combo_frames, make_rig, make_world

GRIDS: dict[str, dict[str, tuple[int, ...]]] = {
    "paper": {"markers": (200, 300, 500), "cameras": (20, 50, 100)},
    "small": {"markers": (40, 80), "cameras": (6, 10)},
}


def grid_cells(grid: str, motion: dict[str, Any] | None = None) -> dict[str, list[int]]:
    """The axes ``grid`` runs: its own, but for a take's (``motion``) marker count."""
    cells = {k: list(v) for k, v in GRIDS[grid].items()}
    if motion:
        cells["markers"] = [int(motion["markers"])]
    return cells


def describe_grid(grid: str, motion: dict[str, Any] | None = None) -> str:
    """``markers 40, 80 × cameras 6, 10 × rays 2, 3 × every cost and first level``, for people;
    with a take (``motion``) its markers, and the file they come from."""
    axes = [f"{k} {', '.join(map(str, v))}" for k, v in grid_cells(grid, motion).items()]
    if motion:
        axes[0] += f" (the take {motion['markers_from']})"
    return " × ".join([*axes, "rays " + ", ".join(map(str, RAYS)),
                       "every cost and first level of the report"])


COMBOS: tuple[tuple[str, str], ...] = tuple((c, f) for c in COSTS
                                                   for f in REPORT_FIRST_LEVELS)
CSV_FIELDS = ("markers", "cameras", "rays", "cost", "first_level", "repeat", "seed", "level",
              "groups", "merges", "new", "rate", "unmatched", "cumulative_share",
              "ray_comparisons", "reconstructable", "all_pairs_ray_comparisons")
# With --match: the run's real reconstruction (per-frame means of `reconstruction`), as columns
# part_score: the tree's points after its last level, all pairs', the oracle's. No times: runs.csv
# is the same whatever the machine and --jobs (summary.md gives the tree's ms).
RECON_SCORES = ("points", "true_positives", "ghosts", "missed", "rms_mm", "ray_tests")
RECON_FIELDS = tuple(f"{part}_{k}" for part in PARTS for k in RECON_SCORES)


@dataclass(frozen=True)
class WorldTask:
    """One world of the grid: its runs are every cost × first level × rays on it."""

    index: int
    markers: int
    cameras: int
    repeat: int
    seed: int
    frames: int
    sigma: float
    markers_from: str | None = None      # a take (sim.motion): markers is its M
    markers_transform: str | None = None
    markers_loop: bool = False
    markers_rate: float | None = None
    marker_radius: float = RunParams.marker_radius  # m
    match: str = "off"  # real reconstruction of every variant's tree (geometry | identity)


def grid_tasks(grid: str, repeats: int, frames: int, base_seed: int,
               sigma: float = RunParams.sigma, motion: dict[str, Any] | None = None,
               marker_radius: float = RunParams.marker_radius,
               match: str = "off") -> list[WorldTask]:
    """The worlds of ``grid`` in output order (markers, cameras, repeat). ``motion``: the
    RunParams fields of a take (``markers`` and ``sigma`` included), replacing the grid's marker
    counts by the take's M."""
    cells = grid_cells(grid, motion)
    motion = dict(motion or {})
    motion.pop("markers", None)  # the take's M: cells["markers"]
    sigma = motion.pop("sigma", sigma)
    tasks = []
    for m in cells["markers"]:
        for n in cells["cameras"]:
            for r in range(repeats):
                tasks.append(WorldTask(len(tasks), m, n, r, base_seed + r, frames, sigma, **motion,
                                       marker_radius=marker_radius, match=match))
    return tasks


def run_world(task: WorldTask) -> list[dict[str, Any]]:
    """Every run of one world, in (rays, cost, first level) order, levels averaged over frames."""
    params = RunParams(cameras=task.cameras, markers=task.markers, frames=task.frames,
                       sigma=task.sigma, seed=task.seed, markers_from=task.markers_from,
                       markers_transform=task.markers_transform, markers_loop=task.markers_loop,
                       markers_rate=task.markers_rate, marker_radius=task.marker_radius)
    world = make_world(make_rig(params), params.cap)
    evals: dict[tuple[int, str, str], list[dict]] = {(r, c, f): [] for r in RAYS
                                                     for c, f in COMBOS}
    recon = {key: ReconstructionMean() for key in evals} if task.match != "off" else None
    scratch: dict[str, Any] = {}
    for frame, out in combo_frames(params, world, COMBOS, None, scratch):
        present = present_markers(frame.truth)
        for (c, f), (_, tree) in out.items():
            for r in RAYS:
                evals[(r, c, f)].append(evaluate_tree(tree, frame.images.observed, r, present))
        if recon is not None:
            _reconstruct_variants(params, world.rig, frame, out, scratch.get("overlaps"),
                                  task.match, recon)
    runs = []
    for (r, c, f), ev in evals.items():
        zero, chances = zero_rate_levels(ev)
        run = {"markers": task.markers, "cameras": task.cameras, "rays": r, "cost": c,
               "first_level": f, "repeat": task.repeat, "seed": task.seed,
               **average_evaluations(ev), "zero_rate_levels": zero, "zero_rate_chances": chances}
        if recon is not None:
            run["reconstruction"] = recon[(r, c, f)].mean()
        runs.append(run)
    return runs


def _reconstruct_variants(params: RunParams, rig: Any, frame: Any,
                          out: dict[tuple[str, str], tuple[np.ndarray, dict]], overlaps: Any,
                          mode: str, recon: dict[tuple[int, str, str], ReconstructionMean]) -> None:
    """One frame's real reconstruction (SPEC §9b) along every variant's tree, scored as `camsel
    simulate --match` scores its run's, with all pairs and the oracle of the frame beside each
    (run once per rays, on the same rays): added to ``recon`` by (rays, cost, first level)."""
    im = frame.images
    labels = frame_labels(overlaps, im.offsets) if mode == "identity" else None
    t0 = time.perf_counter_ns()
    rays = back_project(rig, im.centroids, im.offsets, params.pixel_noise, params.marker_radius)
    t_rays = time.perf_counter_ns() - t0
    for r in RAYS:
        able = im.observed.sum(axis=0) >= r
        base = baselines(rays, im, frame.truth, able, r, mode, labels, params.marker_radius, t_rays)
        for (c, f), (_, tree) in out.items():
            t1 = time.perf_counter_ns()
            rec = reconstruct_tree(rays, tree, r, mode, labels)
            ns = time.perf_counter_ns() - t1 + t_rays
            tree_scores = score_summary(score_points(rec.points, frame.truth, able,
                                                     params.marker_radius),
                                        sum(lv.ray_tests for lv in rec.levels), ns)
            recon[(r, c, f)].add({"mode": mode, "tree": {**tree_scores, "by_level": []}, **base})


def zero_rate_levels(evaluations: Sequence[dict[str, Any]]) -> tuple[int, int]:
    """(levels ≥ 1 that reconstructed nothing although reconstructable markers were left,
    levels ≥ 1 with reconstructable markers left), counted per frame before any averaging."""
    zero = chances = 0
    for e in evaluations:
        left = e["reconstructable"]
        for lv in e["levels"]:
            if lv["level"] >= 1 and left > 0:
                chances += 1
                zero += lv["new"] == 0
            left -= lv["new"]
    return zero, chances


class Progress:
    """A text progress bar on stderr; off when stderr is not a TTY (then one final line)."""

    def __init__(self, total: int, label: str, stream: Any = None) -> None:
        self.total, self.label = total, label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.done = 0

    def step(self) -> None:
        self.done += 1
        if self.tty:
            width = 30
            fill = int(width * self.done / max(self.total, 1))
            el = time.perf_counter() - self.t0
            eta = el / self.done * (self.total - self.done)
            self.stream.write(f"\r{self.label} [{'#' * fill}{'-' * (width - fill)}] "
                              f"{self.done}/{self.total}  {el:6.1f} s  eta {eta:6.1f} s")
            self.stream.flush()

    def close(self) -> float:
        el = time.perf_counter() - self.t0
        if self.tty:
            self.stream.write("\n")
        self.stream.write(f"{self.label}: {self.done}/{self.total} worlds in {el:.1f} s\n")
        self.stream.flush()
        return el


def run_grid(tasks: Sequence[WorldTask], jobs: int,
             on_done: Callable[[], None] | None = None) -> list[dict[str, Any]]:
    """All runs of ``tasks`` in task order; ``jobs`` > 1 uses a process pool."""
    return [run for rs in pool_map(_indexed, tasks, jobs, on_done) for run in rs]


def pool_map(worker: Callable[[Any], tuple[int, Any]], tasks: Sequence[Any], jobs: int,
             on_done: Callable[[], None] | None = None) -> list[Any]:
    """``worker(task)`` → ``(task.index, result)`` for every task, results in index order
    (tasks are indexed 0..len−1); ``jobs`` > 1 runs them in a spawn pool, ``on_done()`` after
    each. ``worker`` is a module-level function (it is pickled to the workers)."""
    results: list[Any] = [None] * len(tasks)
    if jobs <= 1 or len(tasks) <= 1:
        for t in tasks:
            i, res = worker(t)
            results[i] = res
            if on_done:
                on_done()
    else:
        # spawn: no fork of a parent holding BLAS threads; one BLAS thread per worker so that
        # J workers use J cores (the children read the environment when numpy loads).
        saved = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                  "MKL_NUM_THREADS")}
        os.environ.update({k: "1" for k in saved})
        try:
            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(min(jobs, len(tasks))) as pool:
                for i, res in pool.imap_unordered(worker, tasks):
                    results[i] = res
                    if on_done:
                        on_done()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    return results


def _indexed(task: WorldTask) -> tuple[int, list[dict[str, Any]]]:
    return task.index, run_world(task)


# --- outputs ----------------------------------------------------------------------------------

def write_csv(runs: Sequence[dict[str, Any]], path: Path,
              fields: Sequence[str] = CSV_FIELDS) -> int:
    """DIR/runs.csv: one row per run per level (the run's ``fields`` repeated, None as an empty
    cell); returns the number of rows."""
    n = 0
    if any("reconstruction" in run for run in runs):
        fields = (*fields, *RECON_FIELDS)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(fields)
        for run in runs:
            for lv in run["levels"]:
                row = {**run, **lv, **recon_columns(run.get("reconstruction"))}
                w.writerow(["" if row[k] is None else row[k] for k in fields])
                n += 1
    return n


def recon_columns(rec: dict[str, Any] | None) -> dict[str, Any]:
    """A run's ``reconstruction`` as its :data:`RECON_FIELDS` columns ({} without)."""
    if rec is None:
        return {}
    return {f"{part}_{k}": (rec.get(part) or {}).get(k) for part in PARTS for k in RECON_SCORES}


def _cell_key(run: dict[str, Any]) -> tuple:
    return (run["markers"], run["cameras"], run["rays"], run["cost"], run["first_level"])


def cells(runs: Sequence[dict[str, Any]]) -> dict[tuple, list[dict[str, Any]]]:
    """Runs grouped by (markers, cameras, rays, cost, first_level), repeats in order."""
    out: dict[tuple, list[dict[str, Any]]] = {}
    for run in runs:
        out.setdefault(_cell_key(run), []).append(run)
    return out


def _level_values(runs: Sequence[dict[str, Any]], key: str) -> np.ndarray:
    """(repeats, levels) array of ``key``; every run of a cell has the same number of levels."""
    return np.array([[lv[key] for lv in r["levels"]] for r in runs], dtype=float)


def _share_at(runs: Sequence[dict[str, Any]], level: int) -> np.ndarray:
    v = _level_values(runs, "cumulative_share")
    return v[:, min(level, v.shape[1] - 1)]


def _total_rays(runs: Sequence[dict[str, Any]]) -> np.ndarray:
    return _level_values(runs, "ray_comparisons").sum(axis=1)


def _msd(x: np.ndarray, fmt: str = ".3f") -> str:
    sd = float(np.std(x, ddof=1)) if len(x) > 1 else 0.0
    return f"{np.mean(x):{fmt}} ± {sd:{fmt}}"


def findings(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Numbers behind the report's qualitative findings (SPEC §9 last paragraph).

    The score of a run is its *area*: Σ over levels of unmatched markers (lower = reconstruction
    earlier in the tree), compared between variants on the same world (paired by repeat).
    """
    cs = cells(runs)

    def area(rs: Sequence[dict[str, Any]]) -> np.ndarray:
        return _level_values(rs, "unmatched").sum(axis=1)

    worlds = sorted({(k[0], k[1], k[2]) for k in cs})
    # 1. greedy vs max, per (world cell, rays, cost): paired over repeats, by rays.
    gm: dict[str, Any] = {}
    for r in RAYS:
        d_all = []
        cnt = {"greedy_better": 0, "equal": 0, "max_better": 0}
        for m, n, rr in worlds:
            if rr != r:
                continue
            for c in COSTS:
                d = float((area(cs[(m, n, r, c, "greedy")]) - area(cs[(m, n, r, c, "max")]))
                          .mean())
                d_all.append(d)
                cnt["greedy_better" if d < 0 else "max_better" if d > 0 else "equal"] += 1
        gm[f"rays{r}"] = {**cnt, "mean_area_greedy_minus_max": round(float(np.mean(d_all)), 2)}
    # 2. with 3 rays, share reconstructed by level 1.
    share3 = {f"{m}x{n}": float(_share_at(cs[(m, n, 3, "quantity", "greedy")], 1).mean())
              for m, n, r in worlds if r == 3}
    # 3/4. costs ranked by area, greedy first level.
    best = dict.fromkeys(COSTS, 0)
    rel: dict[str, list[float]] = {c: [] for c in COSTS}
    for m, n, r in worlds:
        a = {c: float(area(cs[(m, n, r, c, "greedy")]).mean()) for c in COSTS}
        best[min(COSTS, key=lambda c: a[c])] += 1
        for c in COSTS:
            rel[c].append(a[c] / a["quantity"] - 1.0 if a["quantity"] else 0.0)
    cost_rel = {c: float(np.mean(v)) for c, v in rel.items()}
    # 5. a level ≥ 1 with rate 0 while reconstructable markers were still unmatched (per frame).
    zero = sum(run["zero_rate_levels"] for run in runs)
    chances = sum(run["zero_rate_chances"] for run in runs)
    zero_by_n = {f"N{n}": int(sum(run["zero_rate_levels"] for run in runs
                                  if run["cameras"] == n)) for n in sorted({k[1] for k in cs})}
    # 6. ratio unmatched_ℓ / unmatched_{ℓ−1}, cameras 50 (or the middle count), greedy quantity.
    ns = sorted({k[1] for k in cs})
    ms = sorted({k[0] for k in cs})
    nmid = 50 if 50 in ns else ns[len(ns) // 2]
    ratios = {}
    for r in RAYS:
        for m in ms:
            u = _level_values(cs[(m, nmid, r, "quantity", "greedy")], "unmatched").mean(axis=0)
            prev = np.concatenate([[m], u[:-1]])
            ratios[f"rays{r}_M{m}"] = [round(float(x), 3) for x in u / prev]
    # 7. more cameras → more matched per level: share at level 0, 1, 2 vs N (M middle).
    mmid = 300 if 300 in ms else ms[len(ms) // 2]
    per_n = {}
    for r in RAYS:
        for n in ns:
            rs = cs[(mmid, n, r, "quantity", "greedy")]
            per_n[f"rays{r}_N{n}"] = {
                "unmatched": [round(float(x), 1) for x in _level_values(rs, "unmatched")
                              .mean(axis=0)],
                "reconstructable": float(np.mean([x["reconstructable"] for x in rs]))}
    # Compact: mean share after level 0, 1, 2 and area per (rays, cost, first) over all cells.
    compact = {}
    for r in RAYS:
        for c, f in COMBOS:
            rs = [x for k, v in cs.items() if k[2] == r and k[3] == c and k[4] == f for x in v]
            compact[f"rays{r}_{c}_{f}"] = {
                "share_L0": round(float(np.mean([_share_at([x], 0)[0] for x in rs])), 3),
                "share_L1": round(float(np.mean([_share_at([x], 1)[0] for x in rs])), 3),
                "share_L2": round(float(np.mean([_share_at([x], 2)[0] for x in rs])), 3),
                "mean_area": round(float(np.mean([area([x])[0] for x in rs])), 1)}
    return {"by_variant": compact, "greedy_vs_max": gm, "rays3_share_by_level1": share3,
            "best_cost_count": best,
            "cost_area_vs_quantity": cost_rel,
            "zero_rate_levels": {"count": int(zero), "of": int(chances), "by_cameras": zero_by_n},
            "ratio_contiguous_levels_N": nmid, "ratio_contiguous_levels": ratios,
            "per_cameras_M": mmid, "per_cameras": per_n}


def _rays_tables(cs: dict[tuple, list[dict[str, Any]]], heading: str, head: str, align: str,
                 row: Callable[..., str]) -> list[str]:
    """One Markdown table per rays: ``row(markers, cameras, cost, first level, runs)`` of
    each cell of ``cs`` with those rays."""
    lines: list[str] = []
    for r in RAYS:
        lines += [f"\n{heading} {r} rays\n", head, align]
        lines += [row(m, n, c, f, rs) for (m, n, rays, c, f), rs in cs.items() if rays == r]
    return lines


def write_summary(runs: Sequence[dict[str, Any]], path: Path, header: str) -> None:
    """DIR/summary.md: mean ± sd over repeats per cell, plus the findings numbers."""
    cs = cells(runs)
    lines = [f"# camsel experiment summary\n\n{header}\n",
             "Per cell, mean ± sd over repeats. *unmatched per level*: means, level 0 first. "
             "*share L1/L2*: cumulative share of the reconstructable markers after level 1 / 2. "
             "*tree rays*: Σ ray-pair comparisons of the tree; *all-pairs*: Σ_{j<k}|O_j||O_k|.\n"]
    def row(m: int, n: int, c: str, f: str, rs: list[dict[str, Any]]) -> str:
        unm = _level_values(rs, "unmatched").mean(axis=0)
        tot = _total_rays(rs)
        allp = np.array([x["all_pairs_ray_comparisons"] for x in rs], dtype=float)
        rec = np.array([x["reconstructable"] for x in rs], dtype=float)
        return (f"| {m} | {n} | {c} | {f} | {_msd(rec, '.1f')} | "
                f"{' / '.join(f'{u:.1f}' for u in unm)} | {_msd(_share_at(rs, 1))} | "
                f"{_msd(_share_at(rs, 2))} | {_msd(tot, '.0f')} | {allp.mean():.0f} | "
                f"{(tot / np.maximum(allp, 1)).mean():.3f} |")

    lines += _rays_tables(cs, "##", "| markers | cameras | cost | first | reconstr. | unmatched "
                          "per level | share L1 | share L2 | tree rays | all-pairs | tree/all |",
                          "|---:|---:|---|---|---:|---|---|---|---|---:|---:|", row)
    if any("reconstruction" in run for run in runs):
        lines += _reconstruction_summary(cs)
    lines += ["\n## Findings (numbers behind SPEC §9's last paragraph)\n",
              *findings_markdown(findings(runs)), ""]
    path.write_text("\n".join(lines))


def _reconstruction_summary(cs: dict[tuple, list[dict[str, Any]]]) -> list[str]:
    """summary.md's real-reconstruction tables (--match): per cell and rays, the tree's points
    after its last level against all pairs and the oracle on the same rays, means over repeats
    of the per-frame means."""
    def mean(rs: list[dict[str, Any]], part: str, key: str) -> float | None:
        vals = [x["reconstruction"][part].get(key) for x in rs]
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    def cell(x: float | None, fmt: str) -> str:
        return "—" if x is None else format(x, fmt)

    lines = ["\n## Real reconstruction (SPEC §9b)\n",
             "Per cell, means over repeats of the per-frame means. *recall*: the tree's true "
             "positives over the oracle's (each marker triangulated from every camera that truly "
             "sees it); *ghosts*: points with no true marker within the marker radius, per frame; "
             "*RMS*: the true positives' error; *tests*: the tree's ray tests over all pairs' on the "
             "same rays (all pairs: — where it was not run, too long a frame); *ms*: the tree's "
             "back-projection, matching and triangulation per frame.\n"]
    def row(m: int, n: int, c: str, f: str, rs: list[dict[str, Any]]) -> str:
        oracle = mean(rs, "oracle", "true_positives")
        tp, ap_tp = mean(rs, "tree", "true_positives"), mean(rs, "all_pairs", "true_positives")
        tests, ap_tests = mean(rs, "tree", "ray_tests"), mean(rs, "all_pairs", "ray_tests")
        return (f"| {m} | {n} | {c} | {f} | {cell(tp / oracle if oracle else None, '.3f')} | "
                f"{cell(mean(rs, 'tree', 'ghosts'), '.2f')} | "
                f"{cell(mean(rs, 'tree', 'rms_mm'), '.2f')} | "
                f"{cell(ap_tp / oracle if oracle and ap_tp is not None else None, '.3f')} | "
                f"{cell(mean(rs, 'all_pairs', 'ghosts'), '.2f')} | "
                f"{cell(mean(rs, 'all_pairs', 'rms_mm'), '.2f')} | "
                f"{cell(tests / ap_tests if ap_tests else None, '.3f')} | "
                f"{cell(mean(rs, 'tree', 'ms'), '.1f')} |")

    lines += _rays_tables(cs, "###", "| markers | cameras | cost | first | recall | ghosts | "
                          "RMS mm | all pairs recall | all pairs ghosts | all pairs RMS mm | "
                          "tests / all pairs | ms |",
                          "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|", row)
    return lines


def _table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
            *("| " + " | ".join(map(str, r)) + " |" for r in rows)]


def findings_markdown(fnd: dict[str, Any]) -> list[str]:
    """:func:`findings` as Markdown a person reads: each finding in a sentence or a table.

    *area* is Σ over levels of the markers still unmatched (lower: reconstructed earlier)."""
    out = ["Mean cumulative share of the reconstructable markers after levels 0, 1 and 2, and the "
           "mean area (Σ over levels of markers still unmatched; lower is earlier), over every cell:",
           "", *_table(["rays", "cost", "first level", "share L0", "share L1", "share L2", "area"],
                       [[*k.removeprefix("rays").split("_"), v["share_L0"], v["share_L1"],
                         v["share_L2"], v["mean_area"]] for k, v in fnd["by_variant"].items()]), ""]
    for r, g in fnd["greedy_vs_max"].items():
        out.append(f"- **greedy against max, {r.removeprefix('rays')} rays:** greedy has the lower "
                   f"area in {g['greedy_better']} cells (world × cost), the same in {g['equal']}, "
                   f"a higher one in {g['max_better']}; mean area greedy − max "
                   f"{g['mean_area_greedy_minus_max']:+g}.")
    share3 = fnd["rays3_share_by_level1"]
    out.append("- **3 rays, share reconstructed by level 1** (quantity, greedy): " + ", ".join(
        f"{k.replace('x', ' markers × ')} cameras {v:.3f}" for k, v in share3.items()) + ".")
    out.append("- **lowest area by cost** (greedy first level): " + ", ".join(
        f"{c} in {n} world(s)" for c, n in fnd["best_cost_count"].items()) + "; mean area against "
        "quantity: " + ", ".join(f"{c} {v:+.2%}" for c, v in fnd["cost_area_vs_quantity"].items()
                                 if c != "quantity") + ".")
    z = fnd["zero_rate_levels"]
    out.append(f"- **levels that reconstruct nothing:** {z['count']} of {z['of']} levels ≥ 1 that "
               "still had reconstructable markers unmatched had a rate of 0 (" + ", ".join(
                   f"{k.removeprefix('N')} cameras: {v}" for k, v in z["by_cameras"].items()) + ").")
    ratios = fnd["ratio_contiguous_levels"]
    width = max(len(v) for v in ratios.values())
    out += ["", f"Unmatched after level ℓ over unmatched before it, {fnd['ratio_contiguous_levels_N']} "
            "cameras (quantity, greedy):", "",
            *_table(["rays", "markers", *(f"ℓ = {i}" for i in range(width))],
                    [[*k.removeprefix("rays").split("_M"), *v, *[""] * (width - len(v))]
                     for k, v in ratios.items()])]
    per = fnd["per_cameras"]
    width = max(len(v["unmatched"]) for v in per.values())
    out += ["", f"Markers still unmatched after each level, {fnd['per_cameras_M']} markers "
            "(quantity, greedy), against the reconstructable ones:", "",
            *_table(["rays", "cameras", "reconstructable", *(f"after ℓ = {i}" for i in range(width))],
                    [[*k.removeprefix("rays").split("_N"), f"{v['reconstructable']:.1f}",
                      *v["unmatched"], *[""] * (width - len(v["unmatched"]))]
                     for k, v in per.items()])]
    return out


_STYLE = {"greedy": "-", "max": "--"}
_HUE = {"greedy": "tab:blue", "max": "tab:orange"}  # one value varied: the first levels' own hues
_SYMBOL = {"cameras": "N", "markers": "M"}
_COUNT = {"cameras": "camera count", "markers": "marker count"}


def _plot(runs: Sequence[dict[str, Any]], path: Path, vary: str, fixed: str, fixed_value: int,
          title: str) -> None:
    """Unmatched markers after each level: rows = rays, columns = cost, lines = ``vary`` values
    (colour) × first level (solid greedy, dashed max), mean over repeats with ±sd band. Where
    ``vary`` has one value (a take decides M) the first levels are what varies: a hue each."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    cs = cells(runs)
    values = sorted({k[0 if vary == "markers" else 1] for k in cs})
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.85, max(len(values), 2)))
    single = len(values) == 1
    fig, axes = plt.subplots(len(RAYS), len(COSTS), figsize=(4.2 * len(COSTS), 3.6 * len(RAYS)),
                             sharex=True, squeeze=False)
    for i, r in enumerate(RAYS):
        for j, c in enumerate(COSTS):
            ax = axes[i][j]
            for v, col in zip(values, colours, strict=False):
                m, n = (v, fixed_value) if vary == "markers" else (fixed_value, v)
                for f in REPORT_FIRST_LEVELS:
                    rs = cs.get((m, n, r, c, f))
                    if not rs:
                        continue
                    u = _level_values(rs, "unmatched")
                    x = np.arange(u.shape[1])
                    mu = u.mean(axis=0)
                    hue = _HUE.get(f, col) if single else col
                    ax.plot(x, mu, _STYLE[f], color=hue, marker="o", ms=3, lw=1.6,
                            label=f if single else f"{_SYMBOL[vary]}={v} {f}")
                    if (f == "greedy" or single) and u.shape[0] > 1:
                        sd = u.std(axis=0, ddof=1)
                        ax.fill_between(x, mu - sd, mu + sd, color=hue, alpha=0.15, lw=0)
            ax.set_title(f"{c}, {r} rays", fontsize=10)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # levels are whole
            ax.grid(alpha=0.3)
            if i == len(RAYS) - 1:
                ax.set_xlabel("tree level")
            if j == 0:
                ax.set_ylabel("unmatched markers after level")
            ax.set_ylim(bottom=0)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=9,
               frameon=False)
    what = (f"one {_COUNT[vary]}, {_SYMBOL[vary]} = {values[0]}: the lines are the first levels"
            if single else title)
    fig.suptitle(f"{what} ({fixed} = {fixed_value}; solid greedy, dashed max, band ±1 sd)",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 0.96))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_plots(runs: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """fig8_cameras.png (markers fixed, cameras varied) and fig9_markers.png (the converse)."""
    cs = cells(runs)
    ms = sorted({k[0] for k in cs})
    ns = sorted({k[1] for k in cs})
    mfix = 300 if 300 in ms else ms[len(ms) // 2]
    nfix = 50 if 50 in ns else ns[len(ns) // 2]
    p8, p9 = out / "fig8_cameras.png", out / "fig9_markers.png"
    _plot(runs, p8, "cameras", "markers", mfix, "Unmatched markers per level, cameras varied")
    _plot(runs, p9, "markers", "cameras", nfix, "Unmatched markers per level, markers varied")
    return [p8, p9]


def run_experiment(grid: str, repeats: int, out: str | Path, frames: int = 1,
                   jobs: int | None = None, base_seed: int = 0,
                   progress_stream: Any = None, motion: dict[str, Any] | None = None,
                   on_task: Callable[[], None] | None = None,
                   marker_radius: float = RunParams.marker_radius,
                   match: str = "off") -> dict[str, Any]:
    """Run ``grid`` and write DIR/runs.csv, DIR/summary.md and the two figures.

    ``match`` (``geometry`` | ``identity``): every variant's tree also reconstructs each frame's
    markers in 3D (SPEC §9b), beside all pairs and the oracle: each run's ``reconstruction``,
    :data:`RECON_FIELDS` in runs.csv and a table in summary.md.

    ``on_task()`` is called as each world finishes (in any order with jobs > 1); given, it
    replaces the built-in :class:`Progress` line on ``progress_stream``.

    Returns a JSON-able summary: the grid, counts, wall time, output paths and the findings.
    """
    if grid not in GRIDS:
        raise ValueError(f"unknown grid {grid!r}")
    jobs = jobs or os.cpu_count() or 1
    outp = Path(out)
    outp.mkdir(parents=True, exist_ok=True)
    tasks = grid_tasks(grid, repeats, frames, base_seed, motion=motion, marker_radius=marker_radius,
                       match=match)
    t0 = time.perf_counter()
    bar = None if on_task else Progress(len(tasks), f"camsel experiment {grid}", progress_stream)
    runs = run_grid(tasks, jobs, on_task or bar.step)  # type: ignore[union-attr]
    wall = bar.close() if bar else time.perf_counter() - t0
    rows = write_csv(runs, outp / "runs.csv")
    header = (f"Grid `{grid}` ({describe_grid(grid, motion)}), repeats {repeats} (seeds {base_seed}.."
              f"{base_seed + repeats - 1}), frames {frames}, jobs {jobs}, wall {wall:.1f} s"
              + (f", real reconstruction ({match} matching)." if match != "off" else "."))
    write_summary(runs, outp / "summary.md", header)
    plots = write_plots(runs, outp)
    return {"grid": grid, "cells": grid_cells(grid, motion), "repeats": repeats, "frames": frames,
            "match": match,
            **({"motion": motion} if motion else {}), "base_seed": base_seed, "jobs": jobs,
            "worlds": len(tasks), "runs": len(runs),
            "csv_rows": rows, "wall_seconds": round(wall, 3),
            "outputs": [str(outp / "runs.csv"), str(outp / "summary.md")] + [str(p) for p in plots],
            "findings": findings(runs)}

