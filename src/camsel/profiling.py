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

from camsel.errors import InputError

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
    (stages of ``camnode.frame.CAM_STAGES``); ``coordinator`` the coordinator's report.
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
    """A human-readable table of :func:`summarise`, in ms (the summary itself is in µs)."""
    lines = [f"{'stage':<16} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} {'max ms':>8} {'frames':>7}"]

    def row(name: str, p: Mapping[str, Any]) -> str:
        if not p.get("n"):
            return f"{name:<16} {'-':>8} {'-':>8} {'-':>8} {'-':>8} {0:>7}"
        return (f"{name:<16} {ms_text(p['p50_us']):>8} {ms_text(p['p95_us']):>8} {ms_text(p['p99_us']):>8} "
                f"{ms_text(p['max_us']):>8} {p['n']:>7}")

    for name, p in summary["stages"].items():
        lines.append(row(name, p))
    lines.append(row("end_to_end", summary["end_to_end"]))
    if frames:
        lines.append(f"frames: {frames['total']} total, {frames['on_time']} on time, "
                     f"{frames['late']} late, {frames['dropped']} dropped")
    return "\n".join(lines)


def ms_text(us: float | None) -> str:
    """µs as ms for people: two decimals under 10 ms, one under 100, none above."""
    if us is None:
        return "-"
    ms = us / 1e3
    return f"{ms:.2f}" if ms < 10 else f"{ms:.1f}" if ms < 100 else f"{ms:.0f}"


def take_outcomes(pub_ns: np.ndarray, due_ns: np.ndarray, tree_rx_ns: np.ndarray,
                  partial: np.ndarray, budget_ns: int,
                  points_rx_ns: np.ndarray | None = None) -> dict[str, int]:
    """What became of each frame of a take, against its latency budget (mutually exclusive).

    pub_ns (F,) when the sim sent the frame (0: skipped, never sent); due_ns (F,) when it was due;
    tree_rx_ns (F,) when its tree reached the sim (0: never); partial (F,) the tree listed missing
    cameras. ``kept``: a whole tree by due + budget; ``partial``: a tree by then with cameras
    missing; ``late``: a tree after it; ``no_tree``: sent, no tree came; ``skipped``: never sent.
    With ``points_rx_ns`` (F,) (a reconstructing take: when the frame's 3D points reached the
    sim, 0: never) also ``points``: frames whose points came, and ``kept_with_points``: kept
    frames whose points came (:data:`POINTS_KEYS`).
    """
    pub = np.asarray(pub_ns, dtype=np.int64)
    rx = np.asarray(tree_rx_ns, dtype=np.int64)
    sent, got = pub > 0, rx > 0
    within = got & (rx <= np.asarray(due_ns, dtype=np.int64) + int(budget_ns))
    part = np.asarray(partial, dtype=bool)
    out = {"total": int(pub.size), "kept": int((within & ~part).sum()),
           "partial": int((within & part).sum()), "late": int((got & ~within).sum()),
           "no_tree": int((sent & ~got).sum()), "skipped": int((~sent).sum())}
    if points_rx_ns is not None:
        pts = got & (np.asarray(points_rx_ns, dtype=np.int64) > 0)
        out.update(points=int(pts.sum()), kept_with_points=int((pts & within & ~part).sum()))
    return out


#: The counts a reconstructing take adds to its outcomes: frames whose 3D points came, and of
#: those the kept ones (a whole tree within the budget).
POINTS_KEYS = ("points", "kept_with_points")


def kept_count(take: Mapping[str, Any]) -> int:
    """The frames a take kept: a whole tree within the budget, and with ``--reconstruct`` its 3D
    points too (``kept_with_points`` where the take counts it)."""
    return int(take["kept_with_points"] if "kept_with_points" in take else take["kept"])


def stopped_count(take: Mapping[str, Any]) -> int:
    """The frames of a take that a stop (TERM, INT, a control stop) left unplayed: skipped as
    ``stopped``."""
    return int((take.get("skipped_by_reason") or {}).get("stopped") or 0)


def played(take: Mapping[str, Any]) -> Mapping[str, Any]:
    """``take`` (:func:`take_outcomes`) without the frames a stop left unplayed (itself when
    none)."""
    stopped = stopped_count(take)
    if not stopped:
        return take
    reasons = take["skipped_by_reason"]
    return {**take, "total": take["total"] - stopped, "skipped": take["skipped"] - stopped,
            "skipped_by_reason": {k: v for k, v in reasons.items() if k != "stopped"}}


def growth(pub_ns: np.ndarray, tree_rx_ns: np.ndarray, share: float = 0.1,
           warmup: int = 20) -> dict[str, Any]:
    """Does latency grow over the take? p50/p99 (µs) of the sim's round trip (frame sent → tree
    in) over the first and the last ``share`` of the trees, and last/first p99.

    The first ``min(warmup, n // 10)`` trees are left out: the first frames of a take pay for
    first calls in every process and would make the start look slow and hide a growth.
    """
    pub = np.asarray(pub_ns, dtype=np.int64)
    rx = np.asarray(tree_rx_ns, dtype=np.int64)
    ok = (pub > 0) & (rx > 0)
    rt = (rx - pub)[ok]
    rt = rt[min(warmup, rt.size // 10):]
    if rt.size == 0:
        return {"window": 0, "first": percentiles_us(rt), "last": percentiles_us(rt),
                "p99_ratio": None}
    w = max(1, int(round(share * rt.size)))
    first, last = percentiles_us(rt[:w]), percentiles_us(rt[-w:])
    ratio = last["p99_us"] / first["p99_us"] if first["p99_us"] else None
    return {"window": w, "first": first, "last": last,
            "p99_ratio": None if ratio is None else round(ratio, 3)}


def deliveries(counters: Mapping[str, Mapping[str, int]], frames: int) -> dict[str, Any]:
    """Messages (and bytes) received and sent, by role, in total and per frame sent.

    counters: process name ``role/id`` → its counters, of which ``rx:<kind>``, ``tx:<kind>``
    (messages) and ``rxb:<kind>``, ``txb:<kind>`` (bytes) are read; ``frames`` the frames sent.
    Returns {"frames", "by_role": {role: {"processes", "rx", "tx", "rx_bytes", "tx_bytes",
    "rx_per_frame", "tx_per_frame", "by_kind": {"rx:<kind>": n, ...}}}, "total": {...}}.
    """
    by_role: dict[str, dict[str, Any]] = {}
    for name, c in counters.items():
        role = name.split("/")[0]
        r = by_role.setdefault(role, {"processes": 0, "rx": 0, "tx": 0, "rx_bytes": 0,
                                      "tx_bytes": 0, "by_kind": {}})
        if not any(k.startswith(("rx:", "tx:", "rxb:", "txb:")) for k in c):
            continue  # a report with no counters of its own (a co-hosted camera)
        r["processes"] += 1
        for k, v in c.items():
            d = k.partition(":")[0]
            if d in ("rx", "tx"):
                r[d] += v
                r["by_kind"][k] = r["by_kind"].get(k, 0) + v
            elif d in ("rxb", "txb"):
                r[f"{d[:2]}_bytes"] += v
    n = max(1, int(frames))
    total = {"rx": 0, "tx": 0, "rx_bytes": 0, "tx_bytes": 0}
    for r in by_role.values():
        r["rx_per_frame"] = round(r["rx"] / n, 3)
        r["tx_per_frame"] = round(r["tx"] / n, 3)
        for k in total:
            total[k] += r[k]
    total.update(rx_per_frame=round(total["rx"] / n, 3), tx_per_frame=round(total["tx"] / n, 3),
                 bytes_per_frame=round((total["rx_bytes"] + total["tx_bytes"]) / n, 1))
    return {"frames": int(frames), "by_role": by_role, "total": total}


def _share(n: int, total: int) -> str:
    return f"{100.0 * n / total:.1f} %" if total else "- %"


def _by_count(counts: Mapping[str, int], words: Mapping[str, str] | None = None) -> str:
    """The non-zero counts, largest first: "behind 280, in_flight 20" (reasons by name), or
    "30 with cameras missing" (``words``: key → what the count is)."""
    items = sorted(((v, k) for k, v in counts.items() if v), key=lambda x: -x[0])
    return ", ".join(f"{v} {words[k]}" if words else f"{k} {v}" for v, k in items)


PARTIAL_CAUSES = {"cameras_missing": "with cameras missing", "rows_partial": "with partial rows"}


def format_take(take: Mapping[str, Any], budget_ms: float) -> str:
    """One line: what became of the take's frames against the budget (:func:`take_outcomes`),
    with the skip reasons (``skipped_by_reason``). A take stopped before its end (skipped:
    ``stopped``) gives its shares of the frames it played."""
    stopped, frames = stopped_count(take), played(take)["total"]

    def share(n: int) -> str:
        return _share(n, frames) + (f" of the {frames} played" if stopped else "")

    line = (f"take: {take['total']} frames, {take['kept']} kept "
            f"({share(take['kept'])}: whole tree within the {budget_ms:g} ms budget), "
            f"{take['partial']} partial, {take['late']} late, {take['no_tree']} without a tree, "
            f"{take['skipped']} skipped")
    reasons = _by_count(take.get("skipped_by_reason") or {})
    line += f" ({reasons})" if reasons else ""
    if "kept_with_points" in take:  # --reconstruct: the frames that also got their 3D points
        line += (f"; with their 3D points: {take['kept_with_points']} of the kept frames "
                 f"({share(take['kept_with_points'])}{'' if stopped else ' of the take'}), "
                 f"{take['points']} frames in all")
    return line


def format_misses(take: Mapping[str, Any]) -> str:
    """The frames a take did not keep, by cause with its share of all frames, largest first:
    "300 skipped (30.0 %: behind 280, in_flight 20), 50 partial (5.0 %: 30 with cameras missing,
    20 with partial rows), 30 late (3.0 %: 10 with cameras missing), 20 without a tree (2.0 %)";
    "" if none."""
    total = take["total"]
    detail = {"skipped": _by_count(take.get("skipped_by_reason") or {}),
              "partial": _by_count(take.get("partial_by_cause") or {}, PARTIAL_CAUSES),
              "late": _by_count(take.get("late_by_cause") or {}, PARTIAL_CAUSES)}
    parts = []
    for key, word in (("skipped", "skipped"), ("partial", "partial"), ("late", "late"),
                      ("no_tree", "without a tree")):
        n = int(take.get(key) or 0)
        if n:
            more = f": {detail[key]}" if detail.get(key) else ""
            parts.append((n, f"{n} {word} ({_share(n, total)}{more})"))
    return ", ".join(text for _, text in sorted(parts, key=lambda x: -x[0]))


def format_period(frames: Mapping[str, int], period_ms: float) -> str:
    """One line of :func:`frame_outcomes`, named for what it measures: trees in within one
    frame period of their frame's due time (SPEC §11)."""
    return (f"within one period ({period_ms:.3g} ms): {frames['on_time']} of {frames['total']} frames "
            f"had their tree before the next frame was due, {frames['late']} after it, "
            f"{frames['dropped']} no tree")


def _pct(x: np.ndarray, q: float) -> float | None:
    return None if x.size == 0 else round(float(np.percentile(x, q)) / 1e3, 1)


def split_and_project(frames: np.ndarray, frame_pub: np.ndarray, cams: Sequence[Report],
                      coordinator: Report | None) -> dict[str, Any]:
    """What the box adds: each stage split into wire / waiting / computing, and the end-to-end
    latency projected with one CPU per camnode process (docs/latency.md has the method).

    Per hop, *wire* is the fastest that hop was anywhere in the take (the message found its
    receiver idle: transport, router and wake-up, no queue). Per handler, *computing* is the CPU
    time of the handler's thread (``input_cpu_ns``, ``row_cpu_ns``, ``build_cpu_ns``); the rest of
    a stage's measured time is *waiting*: for a CPU, or for the slowest neighbour. The projection
    replays every frame's critical path from its own computing times and the wire times:
    A_j = w_in + cpu_in(j); tables at j = max_k A_k + w_tab; row of j = max(A_j, tables) +
    cpu_row(j); tree at the last camera = max_j row_j + w_row + cpu_tree + w_tree. (Every camera
    is taken to wait for the slowest table, as in a dense rig; with K cameras per process a
    process's CPU covers all K.) Only whole frames are used: every row in before the tree.
    """
    frames = np.asarray(frames, dtype=np.int64)
    F = frames.size
    need = ("frame_rx", "table_pub", "tables_in", "row_pub", "tree_rx", "input_cpu_ns",
            "row_cpu_ns", "table_wire_ns")
    nothing = {"stages": {}, "projected_end_to_end": percentiles_us(np.zeros(0)), "parts": {}}
    if not cams or coordinator is None or F == 0:
        return nothing
    col = {s: np.stack([c.column(s, frames) for c in cams]) for s in need}
    co = {s: coordinator.column(s, frames) for s in ("rows_in", "tree_pub", "build_cpu_ns")}
    pub = np.asarray(frame_pub, dtype=np.int64)
    # Whole frames only: every camera's row in before the coordinator built the tree.
    whole = (pub > 0) & (co["tree_pub"] > 0) & (col["tree_rx"] > 0).all(0) \
        & (col["row_pub"] > 0).all(0) & (col["frame_rx"] > 0).all(0) \
        & (col["row_pub"] <= co["rows_in"][None, :]).all(0)
    if not whole.any():
        return nothing
    c = {s: v[:, whole] for s, v in col.items()}
    o = {s: v[whole] for s, v in co.items()}
    p = pub[whole]
    frame_tr = c["frame_rx"] - p
    handler_in = c["table_pub"] - c["frame_rx"]
    exchange = c["tables_in"] - c["table_pub"]
    handler_row = c["row_pub"] - c["tables_in"]
    gather = o["rows_in"] - c["row_pub"].max(0)
    build = o["tree_pub"] - o["rows_in"]
    tree_tr = c["tree_rx"] - o["tree_pub"]
    # One-hop wire times: the fastest each hop ever was in this take.
    w_in = int(frame_tr.min())
    tw = c["table_wire_ns"][c["table_wire_ns"] > 0]
    w_tab = int(tw.min()) if tw.size else 0
    w_row = int(max(0, gather.min()))
    w_tree = int(tree_tr.min())
    a = w_in + c["input_cpu_ns"]
    tables = a.max(0) + w_tab
    rows = np.maximum(a, tables[None, :]) + c["row_cpu_ns"]
    projected = rows.max(0) + w_row + o["build_cpu_ns"] + w_tree

    def split(measured: np.ndarray, wire_ns: int = 0, cpu: np.ndarray | None = None) -> dict:
        cpu = np.zeros_like(measured) if cpu is None else np.minimum(cpu, measured)
        waiting = np.maximum(0, measured - cpu - wire_ns)
        return {"measured_p50_us": _pct(measured, 50), "wire_us": round(wire_ns / 1e3, 1),
                "computing_p50_us": _pct(cpu, 50), "waiting_p50_us": _pct(waiting, 50),
                "measured_p99_us": _pct(measured, 99)}

    stages = {
        "frame_transport": split(frame_tr, w_in),
        "table_handler": split(handler_in, 0, c["input_cpu_ns"]),
        "table_exchange": split(exchange, w_tab),
        "row_handler": split(handler_row, 0, c["row_cpu_ns"]),
        "row_gather": split(gather, w_row),
        "tree_handler": split(build, 0, o["build_cpu_ns"]),
        "tree_transport": split(tree_tr, w_tree),
    }
    measured = c["tree_rx"].max(0) - p
    return {
        "frames": int(whole.sum()),
        "stages": stages,
        "measured_end_to_end": percentiles_us(measured),
        "projected_end_to_end": percentiles_us(projected),
        "parts": {"wire_frame_us": round(w_in / 1e3, 1), "wire_tables_us": round(w_tab / 1e3, 1),
                  "wire_row_us": round(w_row / 1e3, 1), "wire_tree_us": round(w_tree / 1e3, 1),
                  "cpu_table_p50_us": _pct(c["input_cpu_ns"], 50),
                  "cpu_row_p50_us": _pct(c["row_cpu_ns"], 50),
                  "cpu_tree_p50_us": _pct(o["build_cpu_ns"], 50)},
    }


def format_split(sp: Mapping[str, Any]) -> str:
    """The :func:`split_and_project` table, in ms."""
    if not sp.get("stages"):
        return ("what the box adds: not split, no frame has the stamps of every stage (a static "
                "or reused tree has no camera stages; else every frame lacked a camera or a row)")
    lines = ["what the box adds (p50 ms; wire = the fastest that hop was in the take):",
             f"{'stage':<16} {'measured':>9} {'wire':>8} {'computing':>10} {'waiting':>9}"]
    for name, s in sp["stages"].items():
        lines.append(f"{name:<16} {ms_text(s['measured_p50_us']):>9} {ms_text(s['wire_us']):>8} "
                     f"{ms_text(s['computing_p50_us']):>10} {ms_text(s['waiting_p50_us']):>9}")
    m, pr = sp["measured_end_to_end"], sp["projected_end_to_end"]
    lines.append(f"end to end: measured here p50 {ms_text(m['p50_us'])} ms, p99 {ms_text(m['p99_us'])} ms; "
                 f"projected with one CPU per camera p50 {ms_text(pr['p50_us'])} ms, "
                 f"p99 {ms_text(pr['p99_us'])} ms ({sp['frames']} whole frames)")
    return "\n".join(lines)


# ---- bounded per-frame storage ------------------------------------------------------------------

#: Frames of full per-frame detail a node keeps (the last H): what its report carries.
DEFAULT_HISTORY = 16384
#: Frames at the start of a take whose memory growth is not counted (first calls, buffers).
RSS_WARMUP_FRAMES = 500
#: Frames per window of the take's windowed latency summary (``latency.windows``).
WINDOW_FRAMES = 10_000


def proc_status_mb(field: str) -> float | None:
    """A memory field of /proc/self/status (``VmRSS``, ``VmHWM``, ...), MiB; None where there
    is none."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(f"{field}:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def vmrss_mb() -> float:
    """Current resident memory of this process (VmRSS), MiB; 0.0 where /proc has none."""
    mb = proc_status_mb("VmRSS")
    return 0.0 if mb is None else mb


def _touched(shape: int | tuple[int, ...], dtype: Any, value: int = 0) -> np.ndarray:
    """An array written once now: its pages are resident from the start, so filling it during
    the take does not show as growth (np.zeros alone maps pages lazily)."""
    a = np.empty(shape, dtype=dtype)
    a.fill(value)
    return a


class StampRing:
    """Per-frame rows of ``width`` int64 values for the last ``capacity`` frames, preallocated.

    Frame t lives in row ``t % capacity``; a row is claimed (zeroed) by the newer frame that
    needs it, so memory is fixed however long the take. ``frames[i]`` is the frame row i holds
    (-1: none yet).
    """

    def __init__(self, capacity: int, width: int) -> None:
        if capacity < 1:
            raise ValueError(f"history must be >= 1 frame, got {capacity}")
        self.capacity = int(capacity)
        self.frames = _touched(self.capacity, np.int64, -1)
        self.table = _touched((self.capacity, width), np.int64)

    def has(self, t: int) -> bool:
        return bool(self.frames[t % self.capacity] == t)

    def row(self, t: int) -> np.ndarray | None:
        """Frame t's row (a view to write into), claimed if a row of an older frame holds its
        place; None if t is older than the frames kept."""
        i = t % self.capacity
        held = int(self.frames[i])
        if held != t:
            if held > t:
                return None
            self.frames[i] = t
            self.table[i] = 0
        return self.table[i]

    def window(self, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(frames ascending, their rows) of the frames held; ``keep`` (capacity,) bool selects."""
        ok = self.frames >= 0 if keep is None else (self.frames >= 0) & keep
        idx = np.flatnonzero(ok)
        idx = idx[np.argsort(self.frames[idx], kind="stable")]
        return self.frames[idx].copy(), self.table[idx].copy()


class RingColumn:
    """One column of per-frame values of the last ``capacity`` frames, indexed by frame id."""

    def __init__(self, data: np.ndarray) -> None:
        self.data = data
        self.capacity = len(data)

    def __getitem__(self, t: int) -> Any:
        return self.data[t % self.capacity]

    def __setitem__(self, t: int, value: Any) -> None:
        self.data[t % self.capacity] = value


#: Bits of a frame's ``partial`` flags: its tree listed missing cameras (their rows not in by the
#: coordinator's deadline), or rows computed without some neighbour's table (``partial_rows``).
PARTIAL_MISSING, PARTIAL_ROWS = 1, 2


class TakeTally:
    """What became of every frame of a take, accumulated frame by frame in order (t = 0, 1, …),
    so a take of any length costs fixed memory.

    ``add`` takes a frame's final stamps (pub 0: never sent; rx 0: no tree) and its partial flags
    (:data:`PARTIAL_MISSING` | :data:`PARTIAL_ROWS`, or a bool) and classifies it as
    :func:`take_outcomes` and :func:`frame_outcomes` do; ``partial_by_cause`` splits the partial
    frames into ``cameras_missing`` (missing cameras, with or without partial rows) and
    ``rows_partial`` (every camera's row in, some computed without a neighbour's table), and
    ``late_by_cause`` the late frames whose tree was not whole either, the same way. With
    ``points`` (a reconstructing take) ``add`` also takes when the frame's 3D points came
    (0: never) and ``take`` counts :data:`POINTS_KEYS` as :func:`take_outcomes` does. Per
    window of ``window`` frames it keeps the counts and the sim's round trips (tree in − frame
    sent), summarised when the window closes (:meth:`windows`).
    """

    KINDS = ("kept", "partial", "late", "no_tree", "skipped")

    def __init__(self, budget_ns: int, period_ns: int, window: int = WINDOW_FRAMES,
                 points: bool = False) -> None:
        self.budget_ns, self.period_ns, self.window = int(budget_ns), int(period_ns), int(window)
        self.next = 0  # the next frame to add
        self.take = dict.fromkeys(("total", *self.KINDS, *(POINTS_KEYS if points else ())), 0)
        self.frames = {"total": 0, "on_time": 0, "late": 0, "dropped": 0}
        self.partial_by_cause = {"cameras_missing": 0, "rows_partial": 0}
        self.late_by_cause = {"cameras_missing": 0, "rows_partial": 0}
        self.sent, self.first_pub, self.last_pub = 0, 0, 0
        self._closed: list[dict[str, Any]] = []
        self._rt = _touched(self.window, np.int64)
        self._open()

    def _open(self) -> None:
        self._w = {"first": self.next, **dict.fromkeys(self.KINDS, 0)}
        self._n_rt = 0

    def _close(self) -> None:
        self._closed.append(self._current())

    def add(self, t: int, pub: int, due: int, rx: int, partial: int | bool,
            points_rx: int = 0) -> None:
        if t != self.next:
            raise ValueError(f"frame {t} added out of order (expected {self.next})")
        if pub > 0 and rx > 0:
            kind = ("partial" if partial else "kept") if rx <= due + self.budget_ns else "late"
            if points_rx > 0 and "points" in self.take:
                self.take["points"] += 1
                self.take["kept_with_points"] += kind == "kept"
            if partial:
                causes = self.partial_by_cause if kind == "partial" else self.late_by_cause
                causes["rows_partial" if int(partial) == PARTIAL_ROWS else "cameras_missing"] += 1
            self._rt[self._n_rt] = rx - pub
            self._n_rt += 1
        else:
            kind = "no_tree" if pub > 0 else "skipped"
        self.take["total"] += 1
        self.take[kind] += 1
        self._w[kind] += 1
        self.frames["total"] += 1
        if rx > 0:
            self.frames["on_time" if rx <= due + self.period_ns else "late"] += 1
        else:
            self.frames["dropped"] += 1
        if pub > 0:
            self.sent += 1
            self.first_pub = pub if self.first_pub == 0 else min(self.first_pub, pub)
            self.last_pub = max(self.last_pub, pub)
        self.next += 1
        if self.next - self._w["first"] == self.window:
            self._close()
            self._open()

    def add_unsent(self, count: int) -> None:
        """The next ``count`` frames were never sent (a take that ended early): counted at
        once, in fixed time and memory whatever ``count``. The open window is filled first;
        the rest of the take is one window of its own."""
        count = int(count)
        fill = max(0, min(count, self.window - (self.next - self._w["first"])))
        for part, rest in ((fill, False), (count - fill, True)):
            if part <= 0:
                continue
            for counts, key in ((self.take, "total"), (self.take, "skipped"), (self._w, "skipped"),
                                (self.frames, "total"), (self.frames, "dropped")):
                counts[key] += part
            self.next += part
            if rest or self.next - self._w["first"] == self.window:
                self._close()
                self._open()

    def windows(self) -> list[dict[str, Any]]:
        """One entry per window of the take (the last one possibly shorter): ``{"first", "last",
        "frames", "kept", "partial", "late", "no_tree", "skipped", "round_trip":
        percentiles_us}``."""
        if self.next > self._w["first"]:
            return [*self._closed, self._current()]
        return list(self._closed)

    def _current(self) -> dict[str, Any]:
        w = self._w
        return {"first": w["first"], "last": self.next - 1, "frames": self.next - w["first"],
                **{k: w[k] for k in self.KINDS},
                "round_trip": percentiles_us(self._rt[:self._n_rt])}


def add_history_argument(p: Any) -> None:
    """``--history H`` of every node (an argparse parser)."""
    p.add_argument("--history", type=int, default=DEFAULT_HISTORY, metavar="H",
                   help="frames of per-frame stamps kept for the end report, the last H "
                        f"(fixed memory; default {DEFAULT_HISTORY})")


def check_history(h: int) -> None:
    """InputError unless ``--history`` is a usable ring size."""
    if not 1 <= h <= 10_000_000:
        raise InputError(f"--history must be a number of frames in 1..10000000, got {h}")


class RssTrace:
    """VmRSS of this process at frame 0 and every ``every`` frames after, in fixed memory: when
    ``capacity`` points are taken, every other one is dropped and the spacing doubles, so the
    trace spans any take. ``points()``: [[frame, MiB], ...] ascending."""

    def __init__(self, every: int = 250, capacity: int = 128) -> None:
        self.every, self.capacity = int(every), int(capacity)
        self.next = 0
        self._points: list[list[float]] = []

    def tick(self, frame: int) -> None:
        """Call once per frame handled (cheap unless a point is due)."""
        if frame < self.next:
            return
        self._points.append([int(frame), round(vmrss_mb(), 3)])
        if len(self._points) >= self.capacity:
            self._points = self._points[::2]
            self.every *= 2
        self.next = (frame // self.every + 1) * self.every

    def points(self) -> list[list[float]]:
        return [list(p) for p in self._points]


def rss_growth(trace: Sequence[Sequence[float]], warmup: int) -> dict[str, Any] | None:
    """Growth of VmRSS over the take after its first ``warmup`` frames (start-up's and the
    first frames' allocations left out): from the first point of ``trace`` (:class:`RssTrace`)
    at a frame >= ``warmup`` to its last point, in MiB and MiB per 10,000 frames; None if the
    take is too short to have two such points."""
    after = [p for p in trace if p[0] >= warmup]
    if len(after) < 2:
        return None
    (f0, mb0), (f1, mb1) = after[0], after[-1]
    return {"from_frame": int(f0), "to_frame": int(f1), "mb": round(mb1 - mb0, 3),
            "mb_per_10k_frames": round((mb1 - mb0) / (f1 - f0) * 1e4, 3)}
