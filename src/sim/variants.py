"""The variants beyond the report, against the report's algorithm on the same worlds.

A *variant* is a set of :class:`sim.simulate.RunParams` overrides (first level, memory of
matches, rebuild every K frames, im_overlap assignment); ``report`` has none. Every variant of a
world runs :func:`sim.simulate.run_simulation` itself, so each row is exactly what
``camsel simulate`` with the variant's options gives on that seed. Worlds are the report's grid
cells (markers × cameras) × repeats, or one real rig with a real take; each is scored with 2 and
3 rays (the rays are a run parameter: the memory variant uses them).

Per (world, rays, variant) run: the per-level figures averaged over the frames, the levels with
rate 0 (:func:`sim.experiment.zero_rate_levels`), the ray-pair comparisons of the tree against
all pairs, identification precision and recall of blob → marker (the simulator's ground truth),
and the compute per frame of the camera and coordinator work (im_overlap, cost rows, tree),
timed on this machine while the run is played.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from camsel.config import RAYS
from sim.experiment import GRIDS, pool_map, write_csv, zero_rate_levels
from sim.simulate import RunParams, run_simulation

# name → (RunParams overrides, what it is). The report's algorithm first; "combined" is the
# variants that each helped, together.
VARIANTS: dict[str, tuple[dict[str, Any], str]] = {
    "report": ({}, "the report: greedy first level, no memory, a tree every frame, greedy im_overlap"),
    "max": ({"first_level": "max"}, "first level by the report's association1 (largest c first)"),
    "matching": ({"first_level": "matching"}, "first level by a maximum-weight matching on C"),
    "memory": ({"memory": True}, "higher levels score only markers not reconstructed below"),
    "rebuild-5": ({"rebuild_every": 5}, "the tree is built every 5 frames, reused in between"),
    "rebuild-10": ({"rebuild_every": 10}, "the tree is built every 10 frames"),
    "global": ({"assign": "global"}, "im_overlap by a minimum-cost assignment of blobs"),
    "combined": ({"first_level": "matching", "memory": True, "assign": "global"},
                 "matching + memory + global"),
}
GRID = GRIDS["paper"]
SMALL = {"markers": (40,), "cameras": (6, 10)}
CSV_FIELDS = ("world", "markers", "cameras", "repeat", "seed", "rays", "variant", "cost",
              "first_level", "memory", "rebuild_every", "assign", "level", "groups", "merges",
              "new", "rate", "unmatched", "cumulative_share", "ray_comparisons",
              "reconstructable", "all_pairs_ray_comparisons", "zero_rate_levels",
              "zero_rate_chances", "precision", "recall", "compute_ms")


@dataclass(frozen=True)
class VariantWorld:
    """One world: every variant × rays is run on it."""

    index: int
    name: str            # "M300xN20" or "real"
    params: RunParams    # the world's base parameters (the report's algorithm)
    repeat: int
    variants: tuple[str, ...]


def variant_worlds(repeats: int, frames: int, base_seed: int = 0, small: bool = False,
                   base: RunParams | None = None, variants: Sequence[str] | None = None
                   ) -> list[VariantWorld]:
    """The worlds in output order. ``base`` (a rig file and/or a take) replaces the grid: one
    world per repeat on it; else the report's grid cells (``small``: a tiny one for tests)."""
    names = tuple(variants or VARIANTS)
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(unknown)}")
    out: list[VariantWorld] = []
    if base is not None:
        for r in range(repeats):
            p = dataclasses.replace(base, frames=frames, seed=base_seed + r)
            out.append(VariantWorld(len(out), "real", p, r, names))
        return out
    g = SMALL if small else GRID
    for m in g["markers"]:
        for n in g["cameras"]:
            for r in range(repeats):
                p = RunParams(cameras=n, markers=m, frames=frames, seed=base_seed + r)
                out.append(VariantWorld(len(out), f"M{m}xN{n}", p, r, names))
    return out


def run_variant_world(world: VariantWorld) -> list[dict[str, Any]]:
    """Every (rays, variant) run of one world, rays outer, variants in ``world.variants`` order."""
    runs = []
    for rays in RAYS:
        for name in world.variants:
            p = dataclasses.replace(world.params, rays=rays, **VARIANTS[name][0])
            compute: dict[str, int] = {}
            res = run_simulation(p, compute_ns=compute)
            frames = res.get("frames") or [res]
            zero, chances = zero_rate_levels(frames)
            ident = res.get("identification") or {}
            runs.append({
                "world": world.name, "markers": p.markers, "cameras": res["params"]["cameras"],
                "repeat": world.repeat, "seed": p.seed, "rays": rays, "variant": name,
                "cost": p.cost, "first_level": p.first_level, "memory": p.memory,
                "rebuild_every": p.rebuild_every, "assign": p.assign,
                "levels": res["levels"], "reconstructable": res["reconstructable"],
                "all_pairs_ray_comparisons": res["all_pairs_ray_comparisons"],
                "zero_rate_levels": zero, "zero_rate_chances": chances,
                "precision": ident.get("precision"), "recall": ident.get("recall"),
                "compute_ms": compute.get("total", 0) / 1e6 / p.frames})
    return runs


def _indexed(world: VariantWorld) -> tuple[int, list[dict[str, Any]]]:
    return world.index, run_variant_world(world)


def run_variant_grid(worlds: Sequence[VariantWorld], jobs: int,
                     on_done: Callable[[], None] | None = None) -> list[dict[str, Any]]:
    """Every run of ``worlds`` in world order; ``jobs`` > 1 uses a spawn pool (one BLAS thread
    per worker). The output does not depend on ``jobs`` (but for the measured compute_ms)."""
    return [r for rs in pool_map(_indexed, worlds, jobs, on_done) for r in rs]


def _share(run: dict[str, Any], level: int) -> float:
    lv = run["levels"]
    return float(lv[min(level, len(lv) - 1)]["cumulative_share"])


def _mean(xs: Sequence[float | None]) -> float | None:
    vals = [x for x in xs if x is not None and not math.isnan(x)]
    return float(np.mean(vals)) if vals else None


def variant_table(runs: Sequence[dict[str, Any]],
                  latency: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """One row per variant, pooled over every world and repeat: shares after levels 0, 1, 2 with
    2 rays and after 1, 2 with 3 rays; levels with rate 0 (of the chances, per frame); tree ray
    pairs / all pairs (2 rays, the mean of the runs' ratios); precision, recall; compute ms per
    frame; and, given ``latency`` (variant → the figures of its distributed run), the end-to-end
    and round-trip p50 and p99 and the sustained rate."""
    names = list(dict.fromkeys(r["variant"] for r in runs))
    rows = []
    for v in names:
        rs = {ray: [r for r in runs if r["variant"] == v and r["rays"] == ray] for ray in RAYS}
        r2, r3 = rs[2], rs[3]
        ratios = [sum(lv["ray_comparisons"] for lv in r["levels"]) / r["all_pairs_ray_comparisons"]
                  for r in r2 if r["all_pairs_ray_comparisons"]]
        row = {"variant": v, "what": VARIANTS[v][1],
               "share2_L0": _mean([_share(r, 0) for r in r2]),
               "share2_L1": _mean([_share(r, 1) for r in r2]),
               "share2_L2": _mean([_share(r, 2) for r in r2]),
               "share3_L1": _mean([_share(r, 1) for r in r3]),
               "share3_L2": _mean([_share(r, 2) for r in r3]),
               "zero_rate": sum(r["zero_rate_levels"] for r in r2 + r3),
               "zero_rate_of": sum(r["zero_rate_chances"] for r in r2 + r3),
               "ray_ratio": _mean(ratios),
               "precision": _mean([r["precision"] for r in r2]),
               "recall": _mean([r["recall"] for r in r2]),
               "compute_ms": _mean([r["compute_ms"] for r in r2 + r3])}
        lat = (latency or {}).get(v) or {}
        rt = lat.get("round_trip") or {}
        row["e2e_p50_ms"] = lat["p50_us"] / 1e3 if lat.get("n") else None
        row["e2e_p99_ms"] = lat["p99_us"] / 1e3 if lat.get("n") else None
        row["round_trip_p50_ms"] = rt["p50_us"] / 1e3 if rt.get("n") else None
        row["round_trip_p99_ms"] = rt["p99_us"] / 1e3 if rt.get("n") else None
        row["sustained_hz"] = lat.get("sustained_hz")
        rows.append(row)
    return rows


def _f(x: Any, fmt: str) -> str:
    return "–" if x is None else format(x, fmt)


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The variant table as Markdown (docs/results.md's form)."""
    head = ("| variant | share L0 (2 rays) | L1 | L2 | share L1 (3 rays) | L2 | levels with rate 0 "
            "| tree / all ray pairs % | precision | recall | compute ms/frame | e2e p50 ms | p99 ms "
            "| round trip p50 ms | p99 ms | lock-step Hz |")
    lines = [head, "|---|" + "---:|" * 15]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {_f(r['share2_L0'], '.3f')} | {_f(r['share2_L1'], '.3f')} | "
            f"{_f(r['share2_L2'], '.3f')} | {_f(r['share3_L1'], '.3f')} | "
            f"{_f(r['share3_L2'], '.3f')} | {r['zero_rate']} / {r['zero_rate_of']} | "
            f"{_f(None if r['ray_ratio'] is None else 100 * r['ray_ratio'], '.3f')} | "
            f"{_f(r['precision'], '.4f')} | "
            f"{_f(r['recall'], '.4f')} | {_f(r['compute_ms'], '.2f')} | "
            f"{_f(r['e2e_p50_ms'], '.1f')} | {_f(r['e2e_p99_ms'], '.1f')} | "
            f"{_f(r['round_trip_p50_ms'], '.1f')} | {_f(r['round_trip_p99_ms'], '.1f')} | "
            f"{_f(r['sustained_hz'], '.1f')} |")
    return "\n".join(lines)


def run_variants(worlds: Sequence[VariantWorld], out: str | Path, jobs: int | None = None,
                 on_task: Callable[[], None] | None = None) -> dict[str, Any]:
    """Run ``worlds`` and write DIR/runs.csv; returns {"runs", "wall_seconds", "csv_rows",
    "outputs"}. The table, with the distributed latency, is the caller's (:func:`write_table`)."""
    outp = Path(out)
    outp.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    runs = run_variant_grid(worlds, jobs or os.cpu_count() or 1, on_task)
    wall = time.perf_counter() - t0
    rows = write_csv(runs, outp / "runs.csv", CSV_FIELDS)
    return {"runs": runs, "wall_seconds": round(wall, 3), "csv_rows": rows,
            "outputs": [str(outp / "runs.csv")]}


def write_table(runs: Sequence[dict[str, Any]], out: str | Path, header: str,
                latency: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """DIR/variants.md (the table under ``header``) and DIR/variants.json; returns the rows."""
    import json
    rows = variant_table(runs, latency)
    outp = Path(out)
    text = f"# camsel variants\n\n{header}\n\n{format_table(rows)}\n\n" + "\n".join(
        f"- `{r['variant']}`: {r['what']}" for r in rows) + "\n"
    (outp / "variants.md").write_text(text)
    (outp / "variants.json").write_text(json.dumps({"table": rows, "latency": latency or {}},
                                                   indent=1))
    return rows
