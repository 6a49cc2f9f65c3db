"""Latency figures from the stage stamps of a distributed run (SPEC §11): pure functions on arrays.

Every process keeps, per frame, the stamps of the stages it runs (ns of one clock: monotonic on one
host, wall across hosts) and hands them over at the end of the run as a report. This module turns
them into per-stage intervals and percentiles. Stages, in pipeline order:

==================  =========================================================  ==========
stage               interval                                                   samples
==================  =========================================================  ==========
frame_transport     camnode frame_rx − sim frame_pub                           cam×frame
im_overlap          overlap_done − frame_rx                                    cam×frame
table_publish       table_pub − overlap_done (building the table message)       cam×frame
table_exchange      tables_in − table_pub (waiting for the neighbours' tables)  cam×frame
cost_row            row_pub − tables_in (cost row + building the message)      cam×frame
row_gather          coordinator rows_in − last row_pub before it (see below)   frame
tree_build          tree_built − rows_in (assemble + tree)                     frame
tree_publish        tree_pub − tree_built (encoding the tree message)          frame
tree_transport      camnode tree_rx − coordinator tree_pub                     cam×frame
==================  =========================================================  ==========

End to end: sim frame_pub → tree_rx of the last camnode (frames every camnode got a tree of).
row_gather counts only the rows published before the coordinator stopped gathering (rows_in): a row
past the deadline is not in the tree, and measuring to it would make the interval negative.
Encoding and the put of a table or row fall into the next stage's interval (the transport).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

STAGE_ORDER = ("frame_transport", "im_overlap", "table_publish", "table_exchange", "cost_row",
               "row_gather", "tree_build", "tree_publish", "tree_transport")


def percentiles_us(samples_ns: np.ndarray) -> dict[str, float]:
    """p50, p95, p99, max of ns samples, in µs ({} stays {} — no samples, no figures)."""
    s = np.asarray(samples_ns, dtype=np.float64)
    if s.size == 0:
        return {"p50_us": None, "p95_us": None, "p99_us": None, "max_us": None, "n": 0}
    p50, p95, p99 = np.percentile(s, [50, 95, 99]) / 1e3
    return {"p50_us": round(float(p50), 1), "p95_us": round(float(p95), 1),
            "p99_us": round(float(p99), 1), "max_us": round(float(s.max()) / 1e3, 1),
            "n": int(s.size)}


class Report:
    """One process's end-of-run report: frames (F,) and a stamp table (F, S) named by stages."""

    def __init__(self, stages: Sequence[str], frames: np.ndarray, table: np.ndarray) -> None:
        self.stages = list(stages)
        self.frames = np.asarray(frames, dtype=np.int64)
        self.table = np.asarray(table, dtype=np.int64).reshape(len(self.frames), len(self.stages))

    def column(self, stage: str, frames: np.ndarray) -> np.ndarray:
        """Stamp of ``stage`` at each of ``frames`` (0 where the frame or stamp is absent)."""
        out = np.zeros(len(frames), dtype=np.int64)
        if stage not in self.stages or self.frames.size == 0:
            return out
        pos = np.searchsorted(self.frames, frames)
        pos = np.clip(pos, 0, len(self.frames) - 1)
        hit = self.frames[pos] == frames
        out[hit] = self.table[pos[hit], self.stages.index(stage)]
        return out


def _delta(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """b − a where both stamps exist (> 0), flattened."""
    ok = (a > 0) & (b > 0)
    return (b - a)[ok]


def stage_samples(frames: np.ndarray, frame_pub: np.ndarray, cams: Sequence[Report],
                  coordinator: Report | None) -> dict[str, np.ndarray]:
    """Per-stage interval samples (ns) and ``end_to_end`` for the published ``frames``.

    frames (F,) frame ids, frame_pub (F,) sim publish stamps; ``cams`` one report per camnode
    (stages of ``camnode.node.CAM_STAGES``); ``coordinator`` the coordinator's report.
    """
    frames = np.asarray(frames, dtype=np.int64)
    frame_pub = np.asarray(frame_pub, dtype=np.int64)
    F = len(frames)
    col = {s: np.stack([c.column(s, frames) for c in cams]) if cams else np.zeros((0, F), np.int64)
           for s in ("frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "tree_rx")}
    co = {s: coordinator.column(s, frames) if coordinator else np.zeros(F, np.int64)
          for s in ("rows_in", "tree_built", "tree_pub")}
    pub = np.broadcast_to(frame_pub, col["frame_rx"].shape)
    in_time = col["row_pub"] <= co["rows_in"][None, :]  # rows that made it into the tree
    last_row = np.where(in_time, col["row_pub"], 0).max(axis=0) if cams else np.zeros(F, np.int64)
    tree_pub = np.broadcast_to(co["tree_pub"], col["tree_rx"].shape)
    out = {
        "frame_transport": _delta(pub, col["frame_rx"]),
        "im_overlap": _delta(col["frame_rx"], col["overlap_done"]),
        "table_publish": _delta(col["overlap_done"], col["table_pub"]),
        "table_exchange": _delta(col["table_pub"], col["tables_in"]),
        "cost_row": _delta(col["tables_in"], col["row_pub"]),
        "row_gather": _delta(last_row, co["rows_in"]),
        "tree_build": _delta(co["rows_in"], co["tree_built"]),
        "tree_publish": _delta(co["tree_built"], co["tree_pub"]),
        "tree_transport": _delta(tree_pub, col["tree_rx"]),
    }
    if cams:
        got_all = (col["tree_rx"] > 0).all(axis=0) & (frame_pub > 0)
        out["end_to_end"] = (col["tree_rx"].max(axis=0) - frame_pub)[got_all]
    else:
        out["end_to_end"] = np.zeros(0, np.int64)
    return out


def summarise(samples: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """{"stages": {stage: percentiles}, "end_to_end": percentiles} from :func:`stage_samples`."""
    return {"stages": {s: percentiles_us(samples[s]) for s in STAGE_ORDER if s in samples},
            "end_to_end": percentiles_us(samples.get("end_to_end", np.zeros(0)))}


def frame_outcomes(due_ns: np.ndarray, tree_rx_ns: np.ndarray, period_ns: int) -> dict[str, int]:
    """On time / late / dropped per frame against the frame period (SPEC §11).

    due_ns (F,) when each frame was due; tree_rx_ns (F,) when the sim received its tree (0: never).
    On time: the tree arrived before the next frame was due (due + period).
    """
    rx = np.asarray(tree_rx_ns, dtype=np.int64)
    got = rx > 0
    on_time = got & (rx <= np.asarray(due_ns, dtype=np.int64) + period_ns)
    return {"total": int(rx.size), "on_time": int(on_time.sum()),
            "late": int((got & ~on_time).sum()), "dropped": int((~got).sum())}


def format_latency(summary: Mapping[str, Any], frames: Mapping[str, int] | None = None) -> str:
    """A human-readable table of :func:`summarise` (µs)."""
    lines = [f"{'stage':<16} {'p50 µs':>9} {'p95 µs':>9} {'p99 µs':>9} {'max µs':>10} {'n':>8}"]

    def row(name: str, p: Mapping[str, Any]) -> str:
        if not p.get("n"):
            return f"{name:<16} {'-':>9} {'-':>9} {'-':>9} {'-':>10} {0:>8}"
        return (f"{name:<16} {p['p50_us']:>9.1f} {p['p95_us']:>9.1f} {p['p99_us']:>9.1f} "
                f"{p['max_us']:>10.1f} {p['n']:>8}")

    for name, p in summary["stages"].items():
        lines.append(row(name, p))
    lines.append(row("end_to_end", summary["end_to_end"]))
    if frames:
        lines.append(f"frames: {frames['total']} total, {frames['on_time']} on time, "
                     f"{frames['late']} late, {frames['dropped']} dropped")
    return "\n".join(lines)
