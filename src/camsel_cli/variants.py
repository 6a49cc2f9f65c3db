"""`camsel experiment --grid variants`: the variants beyond the report against the report's
algorithm, offline on the same worlds (:mod:`sim.variants`) and, for the latency, each variant
played by the distributed system in turn, side by side in one run (`camsel launch`, 20 cameras,
lock-step: every frame gets its tree, so the latency is the system's, not a queue's; this
machine cannot keep 20 camera processes at 120 Hz in real time)."""

from __future__ import annotations

import argparse
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sim.simulate import RunParams
from sim.variants import VARIANTS, VariantWorld, run_variants, write_table

# The distributed run of each variant: the brief's size, in lock-step.
LATENCY_RUN = {"cameras": 20, "markers": 300, "rate": 120.0, "pace": "lockstep"}


def _launch_args(variant: str, out: Path, frames: int, base: RunParams | None,
                 seed: int) -> argparse.Namespace:
    from camsel_cli.cli import build_parser

    o = VARIANTS[variant][0]
    argv = ["launch", "--seed", str(seed), "--frames", str(frames),
            "--rate", repr(LATENCY_RUN["rate"]), "--out", str(out), "--pace", LATENCY_RUN["pace"],
            "--no-progress", "--json"]
    if base is not None and base.rig is not None:
        argv += ["--rig", base.rig]
    else:
        argv += ["--cameras", str(LATENCY_RUN["cameras"])]
    if base is not None and base.markers_from is not None:
        argv += ["--markers-from", base.markers_from, "--markers-loop"]
        if base.markers_transform:
            argv += ["--markers-transform", base.markers_transform]
    else:
        argv += ["--markers", str(LATENCY_RUN["markers"])]
    if "first_level" in o:
        argv += ["--first-level", o["first_level"]]
    if o.get("memory"):
        argv.append("--memory")
    if "rebuild_every" in o:
        argv += ["--rebuild-every", str(o["rebuild_every"])]
    if "assign" in o:
        argv += ["--assign", o["assign"]]
    return build_parser().parse_args(argv)


def distributed_latency(variants: list[str], out: Path, frames: int, base: RunParams | None,
                        seed: int = 0, echo: Any = None) -> dict[str, dict[str, Any]]:
    """Each variant launched in turn (a real distributed run on an embedded router) → its
    end-to-end latency percentiles (frames whose tree was built: frame published → tree at the
    last camnode), the sim's round trip of every frame (``round_trip``), the sustained rate, CPU
    per role and deliveries per frame."""
    from camsel_cli.commands import launch as launch_cmd

    lat: dict[str, dict[str, Any]] = {}
    for v in variants:
        if echo:
            echo(f"camsel experiment variants: distributed run of {v}")
        res = launch_cmd.launch(_launch_args(v, out / "launch" / v, frames, base, seed),
                                echo=False)
        e2e = res["latency"]["end_to_end"]
        lat[v] = {**e2e, "round_trip": res["latency"]["sim_round_trip"],
                  "sustained_hz": res["latency"]["sustained_rate_hz"],
                  "take": res["latency"]["take"], "cpu_run_s": res["latency"]["cpu_run_s"],
                  "deliveries_per_frame": {r: d["rx_per_frame"] + d["tx_per_frame"]
                                           for r, d in res["deliveries"]["by_role"].items()},
                  "status": res["status"]}
    return lat


def run(args: argparse.Namespace, base: RunParams | None, worlds: Sequence[VariantWorld],
        names: list[str], on_task: Any, echo: Any) -> dict[str, Any]:
    """Run ``worlds`` (:func:`sim.variants.variant_worlds` of ``args``; ``base``: a rig file
    and/or a take instead of the report's grid) and each of ``names`` distributed; writes
    runs.csv, variants.md, variants.json under --out."""
    frames = args.frames
    out = Path(args.out)
    res = run_variants(worlds, out, args.jobs, on_task)
    latency = None
    if args.latency_frames:
        latency = distributed_latency(names, out, args.latency_frames, base, args.seed, echo)
    where = ("a real rig and take" if base is not None else
             "the report's grid" + (" (small)" if args.small else ""))
    header = (f"{where}: {len(worlds)} worlds × {len(names)} variants × rays 2, 3; "
              f"{args.repeats} repeats (seeds {args.seed}..{args.seed + args.repeats - 1}), "
              f"{frames} frames each; quantity cost. Compute per frame timed here "
              f"({os.cpu_count()} cores, {platform.machine()}); latency: each variant launched "
              f"with {LATENCY_RUN['cameras']} cameras and {LATENCY_RUN['markers']} markers, "
              f"{LATENCY_RUN['pace']}, {args.latency_frames} frames (0: not run). Wall "
              f"{res['wall_seconds']:.0f} s offline.")
    rows = write_table(res["runs"], out, header, latency)
    return {"grid": "variants", "worlds": len(worlds), "runs": len(res["runs"]),
            "wall_seconds": res["wall_seconds"], "table": rows,
            "outputs": res["outputs"] + [str(out / "variants.md"), str(out / "variants.json")]}
