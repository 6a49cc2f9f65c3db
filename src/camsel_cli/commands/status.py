"""How a running take goes, asked once over Zenoh: the sim's report (`stats/sim/0`: frames sent
and skipped by reason, trees in, the last frames' round trips, drops) and which nodes answer for
their own (`stats/**`), with their drops. Nothing is changed; ask again for the next state.

Examples:
  camsel status results/take                                      (a take's run folder)
  camsel status --connect tcp/127.0.0.1:41937 --run r7c6acf4705   (from a take's router.json)

A run folder gives the router, the run id and, for a secured take, the operator's credentials
(its router.json). Exit 0 with the state of a running take, or when the folder's take is over
(its results.json); 1 when no node of the run answers; 2 on bad arguments or an unreachable
router.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from camsel import wire
from camsel.drops import DropCounter, report_drops
from camsel.errors import InputError
from camsel.geometry import listed
from camsel.profiling import PARTIAL_MISSING, PARTIAL_ROWS
from camsel.zconf import client_config, open_error
from camsel_cli.runfolder import take_router

HELP = "how a running take goes: the sim's frames, skips, trees and drops, and the nodes answering"
ASK_S = 5.0  # how long the get waits for the nodes' replies


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", nargs="?", default=None, metavar="RUN_DIR",
                   help="the take's run folder (camsel launch --out): its router.json")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="Zenoh router of the take, e.g. tcp/127.0.0.1:7447 (router.json)")
    p.add_argument("--run", default=None, help="run id of that take (router.json)")
    p.add_argument("--auth", default=None, metavar="FILE",
                   help="credentials file for a secured router (a take's DIR/auth/operator.json)")


def _target(args: argparse.Namespace) -> tuple[str, str, str | None, Path | None]:
    """(endpoint, run id, credentials file, run folder) from the arguments; InputError."""
    if args.run_dir is not None and (args.connect is not None or args.run is not None):
        raise InputError("give a run folder or --connect and --run, not both")
    if args.run_dir is None:
        if args.connect is None or args.run is None:
            raise InputError("give a run folder, or --connect and --run")
        return args.connect, wire.check_run(args.run), args.auth, None
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir} is not a directory")
    got = take_router(run_dir)
    if got is None:
        raise InputError(f"{run_dir} is not the folder of a take (no router.json)")
    endpoint, run, auth = got
    return endpoint, run, args.auth or auth, run_dir


def _ask(endpoint: str, run: str, auth: str | None) -> dict[str, dict[str, Any]]:
    """Every valid report on ``stats/**`` of ``run``, by ``role/id``; InputError if the router
    cannot be reached."""
    drops = DropCounter("camsel status")
    try:
        with zenoh.open(client_config([endpoint], timeout_ms=3_000, auth_file=auth)) as session:
            replies = list(session.get(wire.stats_wildcard(run), timeout=ASK_S,
                                       consolidation=zenoh.ConsolidationMode.NONE))
    except zenoh.ZError as exc:  # nothing there, or credentials refused: which one
        raise open_error(endpoint, exc, auth is not None) from None
    got = {}
    for reply in replies:
        if reply.ok is None:
            continue
        msg = wire.decode_or_drop(reply.ok.payload.to_bytes(), "stats", drops, run=run,
                                  key=str(reply.ok.key_expr))
        if msg is not None and "role" in msg:
            got[f"{msg['role']}/{msg['ident']}"] = msg
    return got


def _sim_state(rep: dict[str, Any]) -> dict[str, Any]:
    """The sim's report in a take's words: frames sent, trees in, skips by reason, and over the
    last frames it holds, the trees whole / partial / not in yet and their round trip."""
    c = rep["counters"]
    table = np.asarray(rep["table"], dtype=np.int64).reshape(-1, len(rep["stages"]))
    col = {name: table[:, i] for i, name in enumerate(rep["stages"])}
    rx, pub, flags = col["tree_rx"], col["frame_pub"], col["partial"]
    points = col.get("points_rx", np.zeros_like(rx))
    trip = (rx - pub)[rx > 0] / 1e6
    frames = np.asarray(rep["frames"], dtype=np.int64)
    total = rep.get("take_frames")
    return {
        "take_frames": int(total) if isinstance(total, int) and total > 0 else None,
        "frames_sent": int(c.get("tx:frame", 0)), "trees_in": int(c.get("rx:tree", 0)),
        "points_in": int(c.get("rx:points", 0)),
        "newest_frame": int(frames[-1]) if frames.size else None,
        "skipped": {k.split(":", 1)[1]: int(v) for k, v in c.items()
                    if k.startswith("skipped:") and v},
        "window": {"frames": int(frames.size), "whole": int(((rx > 0) & (flags == 0)).sum()),
                   "cameras_missing": int(((rx > 0) & (flags & PARTIAL_MISSING > 0)).sum()),
                   "partial_rows": int(((rx > 0) & (flags & PARTIAL_ROWS > 0)).sum()),
                   "no_tree_yet": int((rx == 0).sum()),
                   "with_points": int(((rx > 0) & (points > 0)).sum()),
                   "round_trip_p50_ms": round(float(np.median(trip)), 2) if trip.size else None,
                   "round_trip_p99_ms": round(float(np.percentile(trip, 99)), 2)
                   if trip.size else None},
        "drops": _drops(rep),
        "cpu_s": round(float(rep["cpu_s"]), 3)}


def _drops(rep: dict[str, Any]) -> dict[str, int]:
    return {k: int(v) for k, v in report_drops(rep["counters"]).items() if v}


def _lines(run: str, endpoint: str, sim: dict[str, Any] | None,
           nodes: dict[str, dict[str, Any]]) -> list[str]:
    out = [f"take {run} on {endpoint}: running"]
    if sim is None:
        out.append("sim: no answer (still starting, or gone)")
    else:
        skipped = sum(sim["skipped"].values())
        by = sorted(sim["skipped"].items(), key=lambda kv: -kv[1])
        why = f" ({', '.join(f'{k} {v}' for k, v in by)})" if skipped else ""
        of = "" if sim["take_frames"] is None else f" of {sim['take_frames']}"
        out.append(f"sim: {sim['frames_sent']}{of} frames sent, {skipped} skipped{why}, "
                   f"{sim['trees_in']} trees in; newest frame sent {sim['newest_frame']}; "
                   f"{sim['cpu_s']:g} s of CPU")
        w = sim["window"]
        if w["frames"]:
            trip = "" if w["round_trip_p50_ms"] is None else \
                f"; round trip p50 {w['round_trip_p50_ms']:g} ms, p99 {w['round_trip_p99_ms']:g} ms"
            out.append(f"  of its last {w['frames']} frames sent: {w['whole']} whole trees, "
                       f"{w['cameras_missing']} with cameras missing, {w['partial_rows']} with "
                       f"partial rows, {w['no_tree_yet']} without a tree yet{trip}")
        if sim["points_in"]:  # --reconstruct
            out.append(f"  3D points: {sim['points_in']} frames' points in; of its last "
                       f"{w['frames']} frames sent, {w['with_points']} with a tree and its points")
        out.append("  drops: " + (", ".join(f"{k} {v}" for k, v in sim["drops"].items())
                                  or "none"))
    cams = sorted(int(k.split("/")[1]) for k in nodes if k.startswith("camnode/"))
    coord = "the coordinator" if "coordinator/0" in nodes else "no coordinator"
    answering = f"{len(cams)} camera(s) ({listed([str(j) for j in cams])})" if cams else "no camera"
    out.append(f"nodes answering: {answering} and {coord}")
    if sim is not None and sim["take_frames"] is not None and \
            sim["frames_sent"] + sum(sim["skipped"].values()) >= sim["take_frames"]:
        out.append("  every frame is played: the take is ending (the sim takes the last trees "
                   "and the nodes' reports, then tells every node to stop)")
    dropped = {k: d for k, rep in nodes.items() if (d := _drops(rep))}
    out.append("  their drops: " + ("; ".join(
        f"{k}: " + ", ".join(f"{r} {v}" for r, v in d.items()) for k, d in sorted(dropped.items()))
        or "none"))
    return out


def run(args: argparse.Namespace) -> int:
    endpoint, run_id, auth, run_dir = _target(args)
    if run_dir is not None and (run_dir / "results.json").is_file():
        text = f"take {run_id} is over: {run_dir / 'results.json'}"
        print(json.dumps({"run": run_id, "running": False, "results": str(run_dir / "results.json")})
              if args.json else text)
        return 0
    reports = _ask(endpoint, run_id, auth)
    if not reports:
        print(f"camsel status: no node of run {run_id} answered on {endpoint} within {ASK_S:g} s "
              "(the take is over, not started yet, or these credentials cannot read it)",
              file=sys.stderr)
        return 1
    sim_rep = reports.pop("sim/0", None)
    sim = _sim_state(sim_rep) if sim_rep is not None else None
    if args.json:
        print(json.dumps({"run": run_id, "running": True, "endpoint": endpoint, "sim": sim,
                          "nodes": {k: {"drops": _drops(r), "cpu_s": r["cpu_s"]}
                                    for k, r in sorted(reports.items())}}))
    else:
        print("\n".join(_lines(run_id, endpoint, sim, reports)))
    return 0
