"""Real-time targets of the distributed system (SPEC §11): is real time kept, and at what cost.

  python bench/latency.py [--quick] [--only SECTION] [--frames F] [--out DIR] [section flags]

Every run is one `camsel launch` (its Python API, in this process: the embedded Zenoh router runs
here) writing results.json, CSVs and logs under DIR/<section>/<tag>/. The tables, headed by the
machine (cores, CPU model, Python, zenoh) and the git commit, are printed and written to
DIR/latency.md (rewritten after every row, so an interrupted matrix keeps what it measured).
Progress goes to stderr. A run that fails prints "failed: reason" in its row; the matrix goes on.
Nothing is asserted: it only measures.

Shared definitions (every section):
  take            what became of each frame against its latency budget (`latency.take`): kept =
                  a whole tree within budget of the frame's due time; partial = within budget,
                  cameras missing; late = past the budget; no_tree = sent, no tree; skipped =
                  never sent (the sim sheds frames it cannot make in time). kept % = kept / total.
  budget ms       `latency.budget_ms`: launch's default is 3 frame periods (--budget-ms to fix it).
  e2e p50/p99     `latency.end_to_end`: frame published by the sim → tree at the *last* camnode, ms.
  growth ×        `latency.growth.p99_ratio`: round-trip p99 over the last tenth of the trees /
                  over the first tenth (> 1: latency grows over the take, i.e. work queues).
  verdict         "kept" if kept % ≥ 99 and growth × ≤ 1.2, else "not kept".
  CPU ms/frame    `latency.cpu_run_s` (each process's CPU after it was ready, start-up left out;
                  router = the embedded router, i.e. this process) / frames sent
                  (`deliveries.frames`); "total" sums sim, camnode, coordinator and router. The
                  sim renders only the frames it sends (the world moves on without rendering).
  rx/tx per frame `deliveries.by_role.camnode`: messages received / sent by all camnode processes
                  together, per frame sent.
  projected e2e   `latency.box.projected_end_to_end`: each frame's critical path replayed from its
                  own handler CPU times and the fastest wire time of each hop, as if every camnode
                  process had a CPU of its own (see camsel.profiling.split_and_project).
  K, procs        cameras per camnode process (--per-process K), camnode processes = ceil(N / K).

Sections (all run by default; --only SECTION runs one):

1. kept — real time kept? Rows N:K:Hz (--kept, default 10:1:60, 20:1:30, 20:10:120), M = 300,
   --kept-frames F (default 1200: 10 s at 120 Hz). Columns: N, M, K, procs, Hz, budget ms,
   frames, kept %, partial, late, skipped (by reason, `take.skipped_by_reason`: in_flight = the
   sim's window of frames in flight is full, the pipeline is behind; predicted_late = the tree
   would come back past the budget; behind = the sim itself was more than a period late; any
   other reason the sim records is listed too), no_tree, e2e p50/p99 ms,
   growth ×, CPU ms/frame (total, sim, camnode, coordinator, router), camnode rx/tx per frame,
   projected e2e p50/p99 ms, verdict.
2. max-rate — the highest rate kept, per N (--rate-n, default 10,20,50,100) × K (--rate-k,
   default 1,10; K > 1 only where N ≥ 2K), M = 300: `camsel capacity` of each configuration
   (camsel_cli.commands.capacity.find_capacity: short probes bisected over its ladder of rates ~10 %
   apart up to --rate-max Hz, default 240, the rate kept confirmed by a second probe, kept = kept %
   ≥ 99; --rate-budget-s seconds each, default 90; probes of at least --rate-frames frames,
   default 150), then a take right after it at the rate found (--after-frames, default 600):
   is the capacity's rate kept? Columns: N, M, K, procs, capacity Hz ("none" if no rate was
   kept), kept % over its probes, confirmed, first not kept Hz, CPU ms/frame at the rate (total,
   sim, camnode, coordinator, router), search s, probes (Hz ✓/✗ with kept %, in probe order),
   and the take after: frames, kept %, verdict (kept ≥ 99 %).
3. lockstep — the sustained rate: the sim sends frame t+1 when the tree of t is in. N from
   --lockstep-n (default 20,100), K = 1 and K = 10 where N ≥ 100 (--lockstep-k), M = 300 for
   N < 50 else 500, --lockstep-frames (default 300). Columns: N, M, K, procs, frames, sustained
   Hz (`latency.sustained_rate_hz`), e2e p50/p99 ms, CPU ms/frame total, camnode CPU ms/frame per
   camera (camnode CPU / frames / N), and by role (sim, camnode, coordinator, router). Each
   configuration is followed by its bus floor (run = floor: `--floor`, the same processes and
   messages without computing; --no-lockstep-floor skips it): what no faster compute can beat.
4. overload — sustained overload: N = 50 (--overload-n), K = 1, M = 300, 120 Hz
   (--overload-rate), --overload-frames (default 10,000; --quick 1200). First a bus-floor run
   (`--floor`, lockstep, --floor-frames, default 300) of the same N, M, K for the floor's p99,
   then a lock-step run (--overload-lockstep-frames, default 300; --quick 100), then the take.
   Columns: frames, kept, skipped (by reason, as in kept), partial, late,
   no_tree; trees/s of the take and of the lock-step run side by side, and realtime / lock-step
   (trees in ÷ (last tree in − first frame sent), from the raw stamps; in brackets whole trees
   only: no camera missing, no partial row; frame 0, played alone in both paces before the
   real-time clock starts, counts in both); tree age p99 ms = p99 of (tree in at the sim − frame
   due) over the trees produced; lock-step p99 ms = the lock-step run's round trip at the sim
   (each frame alone, sent = due: what one frame takes with nothing beside it);
   floor p99 ms = the floor run's round trip at the sim (`latency.sim_round_trip`, lockstep: sent
   = due); bound ms = budget + floor p99; within = tree age p99 ≤ bound; growth: p99 of the round
   trips (tree in − frame sent, from results.json raw frame_pub_ns / tree_rx_ns) over the first
   and the last W trees (--window W, default 1000; W = trees / 2 if fewer than 2W trees) and
   last/first; RSS: the results hold only each camnode's *peak* RSS (ru_maxrss at the end,
   `processes.rss_mb`): the column gives their max; so this bench also samples every camnode's
   VmRSS from /proc during the run (every 0.1–1 s: ~50 samples over the take) and compares the
   mean over camnodes in the first and the last tenth of the take: "flat" if it grew by at most
   max(2 MB, 2 %).
5. exchange — forward against mesh: N = 20, K = 1, M = 300, lockstep, --exchange-frames
   (default 300), run alternately forward, mesh, forward, mesh … (--pairs, default 3) so slow
   drifts of a shared machine hit both. One row per run: pair, exchange, sustained Hz, e2e p50
   ms, CPU ms/frame total, camnode CPU ms/frame per camera, camnode rx/tx per frame, kB per frame
   (`deliveries.total.bytes_per_frame`, in + out of every process). Then the median of each
   exchange, forward/mesh per pair, and the median of those ratios.

--frames F sets the frames of every section's main runs (not the overload floor run); a
section's own flag wins over it. --n N,... sets the N list of max-rate and lockstep; --markers M
the M of every section; --budget-ms the budget of every real-time run. --quick: kept 240 frames;
max-rate N = 10, 20, probes of at least 100 frames, 240 after; lockstep N = 20 and 100 frames;
overload 1200 frames, floor 100; exchange 1 pair of 100 frames.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from soak import Sampler  # bench/ is on sys.path: these run as scripts

from camsel_cli.cli import build_parser
from camsel_cli.commands import capacity, profile
from camsel_cli.commands import launch as launch_cmd

SECTIONS = ("kept", "max-rate", "lockstep", "overload", "exchange")
ROLES = ("sim", "camnode", "coordinator", "router")
KEPT_SHARE, GROWTH_MAX = 0.99, 1.2


# ---- machine ----------------------------------------------------------------------------------------
cpu_model = capacity.cpu_model


def machine_header(title: str = "latency") -> str:
    try:
        zv = importlib.metadata.version("eclipse-zenoh")
    except importlib.metadata.PackageNotFoundError:
        zv = "?"
    return (f"# camsel {title} — {os.cpu_count()} cores, {cpu_model()}, Python {sys.version.split()[0]}, "
            f"zenoh {zv}")


def git_state() -> str:
    """The commit measured, and whether src/ had uncommitted changes."""
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "src"], cwd=root, capture_output=True,
                               text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "commit ?"
    return f"commit {rev or '?'}" + (" + uncommitted changes in src/" if dirty else "")


# ---- formatting -------------------------------------------------------------------------------------
def _f(x: float | None, fmt: str = ".2f") -> str:
    return "-" if x is None else format(x, fmt)


def _ms(us: float | None) -> float | None:
    return None if us is None else us / 1e3


def _ratio(a: float | None, b: float | None) -> str:
    return f"{a / b:.2f}" if a is not None and b else "-"


def md_table(columns: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    return "\n".join(["| " + " | ".join(columns) + " |", "|" + "|".join("---:" for _ in columns) + "|"]
                     + ["| " + " | ".join(r) + " |" for r in rows])


def failed_row(head: Sequence[str], n_columns: int, error: str) -> list[str]:
    return [*head, f"failed: {error}"] + [""] * (n_columns - len(head) - 1)


def _why(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text.replace("|", "/")[:160]


def progress(t0: float, msg: str) -> None:
    print(f"[{time.monotonic() - t0:6.0f} s] {msg}", file=sys.stderr, flush=True)


# ---- one run ----------------------------------------------------------------------------------------
def run_launch(out: Path, n: int, m: int, k: int, frames: int, pace: str, seed: int,
               rate: float | None = None, exchange: str = "forward", floor: bool = False,
               budget_ms: float | None = None, extra: Sequence[str] = ()) -> dict[str, Any]:
    """One `camsel launch` into ``out`` (``extra``: more launch options); its result (without the
    raw samples, which stay in out/results.json). Raises on failure (InputError from launch, or
    anything else)."""
    argv = ["launch", "--cameras", str(n), "--markers", str(m), "--frames", str(frames),
            "--pace", pace, "--per-process", str(k), "--exchange", exchange, "--seed", str(seed),
            "--out", str(out)]
    if rate is not None:
        argv += ["--rate", repr(rate)]
    if budget_ms is not None:
        argv += ["--budget-ms", repr(budget_ms)]
    if floor:
        argv.append("--floor")
    argv += extra
    res = launch_cmd.launch(build_parser().parse_args(argv), echo=False)
    res.pop("raw", None)
    res.pop("trees", None)
    return res


def stats(res: dict[str, Any], n: int) -> dict[str, Any]:
    """The figures the tables use, from one launch result."""
    lat = res["latency"]
    dv = res.get("deliveries") or {}
    sent = max(1, int(dv.get("frames") or 0) or int(lat["take"]["total"] - lat["take"]["skipped"]))
    cpu = {r: 1e3 * float(lat.get("cpu_run_s", {}).get(r, 0.0)) / sent for r in ROLES}
    cam = (dv.get("by_role") or {}).get("camnode", {})
    take = lat["take"]
    growth = (lat.get("growth") or {}).get("p99_ratio")
    kept_share = take["kept"] / take["total"] if take["total"] else 0.0
    box = lat.get("box") or {}
    proj = box.get("projected_end_to_end") or {}
    return {
        "take": take, "budget_ms": lat.get("budget_ms"), "sent": sent,
        "kept_pct": 100.0 * kept_share, "growth": growth,
        "ok": kept_share >= KEPT_SHARE and growth is not None and growth <= GROWTH_MAX,
        "p50": _ms(lat["end_to_end"].get("p50_us")), "p99": _ms(lat["end_to_end"].get("p99_us")),
        "sustained": lat.get("sustained_rate_hz"),
        "cpu": cpu, "cpu_total": sum(cpu.values()), "cpu_cam_per_camera": cpu["camnode"] / n,
        "cam_rx": cam.get("rx_per_frame"), "cam_tx": cam.get("tx_per_frame"),
        "kb_per_frame": ((dv.get("total") or {}).get("bytes_per_frame") or 0) / 1e3 if dv else None,
        "proj_p50": _ms(proj.get("p50_us")), "proj_p99": _ms(proj.get("p99_us")),
        "sim_rt_p99": _ms((lat.get("sim_round_trip") or {}).get("p99_us")),
    }


def skipped(take: dict[str, Any]) -> str:
    """Skipped frames and their non-zero reasons, e.g. "547 (in_flight 3, behind 544)"."""
    why = ", ".join(f"{r} {v}" for r, v in (take.get("skipped_by_reason") or {}).items() if v)
    return f"{take['skipped']}" + (f" ({why})" if why else "")


def procs(n: int, k: int) -> int:
    return math.ceil(n / k)


# ---- report -----------------------------------------------------------------------------------------
class Report:
    """The markdown document: header, then one block per section, rewritten to disk as it grows."""

    def __init__(self, path: Path, head: list[str]) -> None:
        self.path, self.head = path, head
        self.blocks: dict[str, list[str]] = {}

    def set(self, section: str, lines: list[str]) -> None:
        self.blocks[section] = lines
        self.write()

    def text(self, footer: str = "") -> str:
        parts = ["\n".join(self.head)] + ["\n".join(b) for b in self.blocks.values()]
        return "\n\n".join(parts) + (f"\n\n{footer}" if footer else "") + "\n"

    def write(self, footer: str = "") -> None:
        self.path.write_text(self.text(footer))


class Ctx:
    """What every section needs: parsed flags, output root, report, clock."""

    def __init__(self, a: argparse.Namespace, out: Path, report: Report) -> None:
        self.a, self.out, self.report = a, out, report
        self.t0 = time.monotonic()

    def frames(self, own: int | None, quick: int, full: int) -> int:
        if own is not None:
            return own
        if self.a.frames is not None:
            return self.a.frames
        return quick if self.a.quick else full

    def markers(self, default: int) -> int:
        return self.a.markers if self.a.markers is not None else default


def _section(ctx: Ctx, name: str, title: str, note: str, columns: Sequence[str],
             rows: list[list[str]], extra: Sequence[str] = ()) -> None:
    ctx.report.set(name, [f"## {name} — {title}", "", note, "", md_table(columns, rows), *extra])


# ---- 1. kept ----------------------------------------------------------------------------------------
KEPT_COLUMNS = ("N", "M", "K", "procs", "Hz", "budget ms", "frames", "kept %", "partial", "late",
                "skipped (by reason)", "no_tree", "e2e p50 ms", "e2e p99 ms", "growth ×",
                "CPU ms/frame total", "sim", "camnode", "coordinator", "router", "camnode rx/frame",
                "camnode tx/frame", "projected p50 ms", "projected p99 ms", "verdict")


def section_kept(ctx: Ctx) -> None:
    a = ctx.a
    frames = ctx.frames(a.kept_frames, 240, 1200)
    m = ctx.markers(300)
    rows: list[list[str]] = []
    note = (f"Real-time takes of {frames} frames (--pace realtime). kept: a whole tree within the "
            f"budget of the frame's due time; verdict \"kept\" if kept % ≥ {100 * KEPT_SHARE:g} and "
            f"growth × ≤ {GROWTH_MAX:g}. CPU per frame sent, after ready.")
    for n, k, hz in a.kept:
        tag = f"N{n}-K{k}-{hz:g}Hz"
        head = [str(n), str(m), str(k), str(procs(n, k)), f"{hz:g}"]
        progress(ctx.t0, f"kept {tag}: {frames} frames realtime")
        try:
            s = stats(run_launch(ctx.out / "kept" / tag, n, m, k, frames, "realtime", a.seed, rate=hz,
                                 budget_ms=a.budget_ms), n)
        except Exception as exc:  # one failed row; the matrix goes on
            rows.append(failed_row(head, len(KEPT_COLUMNS), _why(exc)))
        else:
            t = s["take"]
            rows.append(head + [
                _f(s["budget_ms"], "g"), str(t["total"]), _f(s["kept_pct"], ".1f"), str(t["partial"]),
                str(t["late"]), skipped(t), str(t["no_tree"]), _f(s["p50"]), _f(s["p99"]),
                _f(s["growth"]), _f(s["cpu_total"]), *(_f(s["cpu"][r]) for r in ROLES),
                _f(s["cam_rx"], ".1f"), _f(s["cam_tx"], ".1f"), _f(s["proj_p50"]), _f(s["proj_p99"]),
                "kept" if s["ok"] else "not kept"])
        print("| " + " | ".join(rows[-1]) + " |", file=sys.stderr, flush=True)
        _section(ctx, "kept", "real time kept", note, KEPT_COLUMNS, rows)


# ---- 2. max-rate ------------------------------------------------------------------------------------
RATE_COLUMNS = ("N", "M", "K", "procs", "capacity Hz", "kept % (probes)", "confirmed",
                "first not kept Hz", "CPU ms/frame total", "sim", "camnode", "coordinator", "router",
                "search s", "probes (Hz ✓/✗ kept %)", "take after: frames", "kept %", "verdict")


def section_max_rate(ctx: Ctx) -> None:
    a = ctx.a
    min_frames = ctx.frames(a.rate_frames, 100, capacity.MIN_FRAMES)
    after = a.after_frames or (240 if a.quick else 600)
    m = ctx.markers(300)
    ns = a.rate_n or a.n or ([10, 20] if a.quick else [10, 20, 50, 100])
    configs = [(n, k) for n in ns for k in a.rate_k if k == 1 or n >= 2 * k]
    rows: list[list[str]] = []
    note = (f"`camsel capacity` of each configuration ({a.rate_budget_s:g} s each, rates "
            f"{capacity.MIN_RATE_HZ:g}..{a.rate_max:g} Hz, probes of {capacity.PROBE_S:g} s and at least "
            f"{min_frames} frames; kept = kept % ≥ {100 * capacity.KEPT_SHARE:g}, confirmed = kept by a "
            f"second probe), then a take of {after} frames at the rate found, right after it.")
    for n, k in configs:
        tag = f"N{n}-K{k}"
        head = [str(n), str(m), str(k), str(procs(n, k))]
        progress(ctx.t0, f"max-rate {tag}: capacity, {a.rate_budget_s:g} s")
        argv = ["capacity", "--cameras", str(n), "--markers", str(m), "--per-process", str(k),
                "--seed", str(a.seed), "--no-progress"]
        if a.budget_ms is not None:
            argv += ["--budget-ms", repr(a.budget_ms)]
        try:
            doc = capacity.find_capacity(build_parser().parse_args(argv), ctx.out / "max-rate" / tag,
                                         capacity.MIN_RATE_HZ, a.rate_max, a.rate_budget_s,
                                         min_frames=min_frames)
        except Exception as exc:
            rows.append(failed_row(head, len(RATE_COLUMNS), _why(exc)))
        else:
            cpu = doc["cpu_ms_per_frame"]
            rate = doc["rate_hz"]
            cells = [("none" if rate is None else f"{rate:g}"), _f(doc["kept"] and 100 * doc["kept"], ".1f"),
                     "yes" if doc["confirmed"] else "no", _f(doc["first_not_kept_hz"], "g"),
                     _f(sum(cpu.values()) if cpu else None), *(_f(cpu.get(r)) for r in ROLES),
                     _f(doc["search"]["elapsed_s"], ".0f"),
                     ", ".join(capacity.format_probe(p) for p in doc["probes"]).replace("|", "/")]
            if rate is None:
                rows.append(head + cells + ["-", "-", "-"])
            else:
                play = doc["run_at_hz"]  # the rate capacity says to play at (headroom below)
                progress(ctx.t0, f"max-rate {tag}: take after, {after} frames at {play:g} Hz")
                try:
                    s = stats(run_launch(ctx.out / "max-rate" / f"{tag}-after", n, m, k, after,
                                         "realtime", a.seed, rate=play, budget_ms=a.budget_ms), n)
                except Exception as exc:
                    rows.append(head + cells + [str(after), f"failed: {_why(exc)}", "-"])
                else:
                    ok = s["kept_pct"] >= 100 * capacity.KEPT_SHARE
                    rows.append(head + cells + [str(s["take"]["total"]), _f(s["kept_pct"], ".1f"),
                                                "kept" if ok else "not kept"])
        print("| " + " | ".join(rows[-1]) + " |", file=sys.stderr, flush=True)
        _section(ctx, "max-rate", "highest rate kept (camsel capacity), and the take after it", note,
                 RATE_COLUMNS, rows)


# ---- 3. lockstep ------------------------------------------------------------------------------------
LOCK_COLUMNS = ("N", "M", "K", "procs", "frames", "run", "sustained Hz", "e2e p50 ms", "e2e p99 ms",
                "CPU ms/frame total", "camnode CPU ms/frame per camera", "sim", "camnode",
                "coordinator", "router")


def section_lockstep(ctx: Ctx) -> None:
    a = ctx.a
    frames = ctx.frames(a.lockstep_frames, 100, 300)
    ns = a.lockstep_n or a.n or ([20] if a.quick else [20, 100])
    configs = [(n, k) for n in ns for k in a.lockstep_k if k == 1 or n >= 10 * k]
    rows: list[list[str]] = []
    runs = ("real", "floor") if a.lockstep_floor else ("real",)
    note = (f"Lockstep takes of {frames} frames: frame t+1 goes out when the tree of t is in, so the "
            "sustained rate is the most this machine does. CPU ms per frame after ready, by role; "
            "per camera = camnode CPU / frames / N."
            + (" Each configuration runs twice, back to back: run = real, then its bus floor "
               "(`--floor`: the same processes, messages and sizes with every computation "
               "removed). A rate above the floor's, or a CPU per frame below it, cannot be reached "
               "by faster computing on this machine, only by fewer or cheaper messages."
               if a.lockstep_floor else ""))
    for n, k in configs:
        m = ctx.markers(300 if n < 50 else 500)
        for run in runs:
            tag = f"N{n}-K{k}-M{m}" + ("-floor" if run == "floor" else "")
            head = [str(n), str(m), str(k), str(procs(n, k)), str(frames), run]
            progress(ctx.t0, f"lockstep {tag}: {frames} frames")
            try:
                s = stats(run_launch(ctx.out / "lockstep" / tag, n, m, k, frames, "lockstep", a.seed,
                                     floor=run == "floor"), n)
            except Exception as exc:
                rows.append(failed_row(head, len(LOCK_COLUMNS), _why(exc)))
            else:
                rows.append(head + [_f(s["sustained"], ".1f"), _f(s["p50"]), _f(s["p99"]),
                                    _f(s["cpu_total"]), _f(s["cpu_cam_per_camera"]),
                                    *(_f(s["cpu"][r]) for r in ROLES)])
            print("| " + " | ".join(rows[-1]) + " |", file=sys.stderr, flush=True)
            _section(ctx, "lockstep", "sustained lockstep rate", note, LOCK_COLUMNS, rows)


# ---- 4. overload ------------------------------------------------------------------------------------
class RssSampler(Sampler):
    """VmRSS of every process of a launch once a second (bench/soak.py's sampler), read for the
    camnode processes."""

    def __init__(self, pids_json: Path, period_s: float = 1.0) -> None:
        super().__init__(pids_json, period_s)

    def flatness(self, start_ns: int, end_ns: int) -> tuple[float | None, float | None, int]:
        """Mean camnode RSS (MB) over the first and the last tenth of [start, end], and the
        samples in each (same clock as the sim's stamps: monotonic, one host)."""
        t0, t1 = start_ns / 1e9, end_ns / 1e9
        tenth = (t1 - t0) / 10
        cams = [s for name, s in self.samples.items() if name.startswith("camnode")]
        first = [r for s in cams for t, r in s if t0 <= t <= t0 + tenth]
        last = [r for s in cams for t, r in s if t1 - tenth <= t <= t1]
        if not first or not last:
            return None, None, 0
        n = max(1, len(cams))
        return float(np.mean(first)), float(np.mean(last)), min(len(first), len(last)) // n


def round_trip_growth(results_json: Path, window: int) -> dict[str, Any]:
    """p99 (ms) of the sim's round trips (tree in − frame sent) over the first and the last
    ``window`` frames that got a tree (W = trees / 2 if fewer than 2W), from the raw stamps."""
    raw = json.loads(results_json.read_text())["raw"]
    pub = np.asarray(raw["frame_pub_ns"], dtype=np.int64)
    rx = np.asarray(raw["tree_rx_ns"], dtype=np.int64)
    due = np.asarray(raw["due_ns"], dtype=np.int64)
    got = (pub > 0) & (rx > 0)
    rt = (rx - pub)[got]
    w = min(window, rt.size // 2)
    age = (rx - due)[got]
    if w == 0:
        return {"window": 0, "first": None, "last": None, "ratio": None, "age_p99": None,
                "start_ns": 0, "end_ns": 0}
    first, last = np.percentile(rt[:w], 99) / 1e6, np.percentile(rt[-w:], 99) / 1e6
    sent = pub[pub > 0]
    return {"window": w, "first": float(first), "last": float(last),
            "ratio": float(last / first) if first else None,
            "age_p99": float(np.percentile(age, 99) / 1e6),
            "start_ns": int(sent.min()), "end_ns": int(rx.max())}


def tree_rates(results_json: Path) -> dict[str, Any]:
    """Trees per second of one take from its raw stamps: trees in (and whole trees: no camera
    missing, no partial row) over first frame sent → last tree in, the same for both paces."""
    raw = json.loads(results_json.read_text())["raw"]
    pub = np.asarray(raw["frame_pub_ns"], dtype=np.int64)
    rx = np.asarray(raw["tree_rx_ns"], dtype=np.int64)
    got = (pub > 0) & (rx > 0)
    whole = got & ~np.asarray(raw["partial"], dtype=bool)
    span = (rx.max() - pub[pub > 0].min()) / 1e9 if got.any() else 0.0
    return {"trees": int(got.sum()), "whole": int(whole.sum()),
            "per_s": got.sum() / span if span > 0 else None,
            "whole_per_s": whole.sum() / span if span > 0 else None}


OVER_COLUMNS = ("N", "M", "K", "Hz", "budget ms", "frames", "kept", "skipped (by reason)", "partial",
                "late", "no_tree", "trees/s realtime (whole)", "trees/s lock-step (whole)",
                "realtime / lock-step (whole)", "tree age p99 ms", "lock-step p99 ms", "floor p99 ms",
                "bound ms", "within", "window", "round-trip p99 first / last ms", "growth ×",
                "camnode peak RSS MB (max)", "camnode RSS first / last tenth MB (sampled)", "RSS")


def section_overload(ctx: Ctx) -> None:
    a = ctx.a
    frames = ctx.frames(a.overload_frames, 1200, 10000)
    floor_frames = a.floor_frames or (100 if a.quick else 300)
    lock_frames = a.overload_lockstep_frames or (100 if a.quick else 300)
    m, k, hz = ctx.markers(300), 1, a.overload_rate
    rows: list[list[str]] = []
    note = (f"{frames} frames at {hz:g} Hz, after a bus-floor lockstep run of {floor_frames} frames and "
            f"a lock-step run of {lock_frames} frames of the same N, M, K, back to back. trees/s: trees "
            "in at the sim ÷ (last tree in − first frame sent), from the raw stamps, the same for both "
            "paces (frame 0, sent alone before the real-time clock starts, in both); (whole): trees "
            "with no camera missing and no partial row. tree age: tree in at the "
            "sim − frame due, over the trees produced; lock-step p99: the lock-step run's (a frame "
            "played alone, nothing beside it: sent = due); bound: budget + the floor's round-trip "
            "p99. "
            "Growth from the raw stamps in results.json. Peak RSS is all a result "
            "holds; the sampled columns are VmRSS read from /proc during the take (~50 samples), "
            "mean over camnodes; \"flat\": grew ≤ max(2 MB, 2 %).")
    for n in a.overload_n:
        head = [str(n), str(m), str(k), f"{hz:g}"]
        base = ctx.out / "overload"
        try:
            progress(ctx.t0, f"overload N{n}: bus floor, {floor_frames} frames lockstep")
            fl = stats(run_launch(base / f"N{n}-floor", n, m, k, floor_frames, "lockstep", a.seed,
                                  floor=True), n)
            progress(ctx.t0, f"overload N{n}: lock-step, {lock_frames} frames")
            ls = stats(run_launch(base / f"N{n}-lockstep", n, m, k, lock_frames, "lockstep",
                                  a.seed), n)
            lock = tree_rates(base / f"N{n}-lockstep" / "results.json")
            tag = f"N{n}-K{k}-{hz:g}Hz"
            progress(ctx.t0, f"overload {tag}: {frames} frames realtime")
            # About 50 samples over the take's nominal length, 0.1..1 s apart.
            period = max(0.1, min(1.0, frames / hz / 50))
            with RssSampler(base / tag / "pids.json", period) as rss:
                res = run_launch(base / tag, n, m, k, frames, "realtime", a.seed, rate=hz,
                                 budget_ms=a.budget_ms)
            s = stats(res, n)
            g = round_trip_growth(base / tag / "results.json", a.window)
            real = tree_rates(base / tag / "results.json")
        except Exception as exc:
            rows.append(failed_row(head, len(OVER_COLUMNS), _why(exc)))
        else:
            t = s["take"]
            bound = s["budget_ms"] + fl["sim_rt_p99"] if fl["sim_rt_p99"] is not None else None
            within = "-" if bound is None or g["age_p99"] is None else \
                ("yes" if g["age_p99"] <= bound else "no")
            peaks = [v for p, v in res["processes"]["rss_mb"].items() if p.startswith("camnode/")]
            r0, r1, nsamp = rss.flatness(g["start_ns"], g["end_ns"]) if g["window"] else (None, None, 0)
            if r0 is None or r1 is None:
                flat = "too few samples"
            else:
                grew = r1 - r0
                flat = "flat" if grew <= max(2.0, 0.02 * r0) else "grew"
                flat += f" ({grew:+.1f} MB, {nsamp} samples)"
            rows.append(head + [
                _f(s["budget_ms"], "g"), str(t["total"]), str(t["kept"]), skipped(t), str(t["partial"]),
                str(t["late"]), str(t["no_tree"]),
                f"{_f(real['per_s'])} ({_f(real['whole_per_s'])})",
                f"{_f(lock['per_s'])} ({_f(lock['whole_per_s'])})",
                f"{_ratio(real['per_s'], lock['per_s'])} "
                f"({_ratio(real['whole_per_s'], lock['whole_per_s'])})",
                _f(g["age_p99"]), _f(ls["sim_rt_p99"]), _f(fl["sim_rt_p99"]), _f(bound), within,
                str(g["window"]),
                f"{_f(g['first'])} / {_f(g['last'])}", _f(g["ratio"]),
                _f(max(peaks) if peaks else None, ".0f"), f"{_f(r0, '.1f')} / {_f(r1, '.1f')}", flat])
        print("| " + " | ".join(rows[-1]) + " |", file=sys.stderr, flush=True)
        _section(ctx, "overload", "sustained overload", note, OVER_COLUMNS, rows)


# ---- 5. exchange ------------------------------------------------------------------------------------
EXCH_COLUMNS = ("pair", "exchange", "sustained Hz", "e2e p50 ms", "CPU ms/frame total",
                "camnode CPU ms/frame per camera", "camnode rx/frame", "camnode tx/frame", "kB/frame")
EXCH_KEYS = ("sustained", "p50", "cpu_total", "cpu_cam_per_camera", "cam_rx", "cam_tx", "kb_per_frame")
EXCHANGES = ("forward", "mesh")


def section_exchange(ctx: Ctx) -> None:
    a = ctx.a
    frames = ctx.frames(a.exchange_frames, 100, 300)
    pairs = a.pairs if a.pairs is not None else (1 if a.quick else 3)
    n, k, m = 20, 1, ctx.markers(300)
    runs: dict[tuple[int, str], dict[str, Any] | None] = {}
    rows: list[list[str]] = []
    note = (f"N = {n}, K = {k}, M = {m}, lockstep takes of {frames} frames, run forward, mesh, forward, "
            f"mesh … ({pairs} pair(s)). Both exchanges give the same trees; this compares their cost.")

    def cells(s: dict[str, Any]) -> list[str]:
        return [_f(s["sustained"], ".1f"), _f(s["p50"]), _f(s["cpu_total"]), _f(s["cpu_cam_per_camera"]),
                _f(s["cam_rx"], ".1f"), _f(s["cam_tx"], ".1f"), _f(s["kb_per_frame"], ".1f")]

    def summary_rows() -> list[list[str]]:
        out = []
        for ex in EXCHANGES:
            got = [s for (_, e), s in runs.items() if e == ex and s]
            if got:
                med = {key: statistics.median(s[key] for s in got if s[key] is not None)
                       if any(s[key] is not None for s in got) else None for key in EXCH_KEYS}
                out.append([f"median ({len(got)})", ex, *cells(med)])
        ratios: dict[str, list[float]] = {key: [] for key in EXCH_KEYS}
        for p in range(1, pairs + 1):
            fw, me = runs.get((p, "forward")), runs.get((p, "mesh"))
            if fw and me:
                out.append([str(p), "forward / mesh", *(_ratio(fw[key], me[key]) for key in EXCH_KEYS)])
                for key in EXCH_KEYS:
                    if fw[key] is not None and me[key]:
                        ratios[key].append(fw[key] / me[key])
        if any(ratios.values()):
            out.append(["median", "forward / mesh",
                        *(f"{statistics.median(v):.2f}" if v else "-" for v in ratios.values())])
        return out

    for p in range(1, pairs + 1):
        for ex in EXCHANGES:
            tag = f"pair{p}-{ex}"
            progress(ctx.t0, f"exchange {tag}: N{n} {frames} frames lockstep")
            try:
                s = stats(run_launch(ctx.out / "exchange" / tag, n, m, k, frames, "lockstep", a.seed,
                                     exchange=ex), n)
            except Exception as exc:
                runs[(p, ex)] = None
                rows.append(failed_row([str(p), ex], len(EXCH_COLUMNS), _why(exc)))
            else:
                runs[(p, ex)] = s
                rows.append([str(p), ex, *cells(s)])
            print("| " + " | ".join(rows[-1]) + " |", file=sys.stderr, flush=True)
            _section(ctx, "exchange", "forward against mesh", note, EXCH_COLUMNS, rows + summary_rows())


RUNNERS: dict[str, Callable[[Ctx], None]] = {
    "kept": section_kept, "max-rate": section_max_rate, "lockstep": section_lockstep,
    "overload": section_overload, "exchange": section_exchange}


# ---- command line -----------------------------------------------------------------------------------
def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _kept_rows(text: str) -> list[tuple[int, int, float]]:
    """N:K:Hz,N:K:Hz,…"""
    out = []
    for item in text.split(","):
        n, k, hz = item.split(":")
        out.append((int(n), int(k), float(hz)))
    return out


def build_args() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=SECTIONS, default=None, help="run this section only")
    ap.add_argument("--quick", action="store_true", help="short takes, fewer N (see above)")
    ap.add_argument("--frames", type=int, default=None,
                    help="frames of every section's main runs (a section's own flag wins)")
    ap.add_argument("--markers", type=int, default=None, help="M for every section (default: its own)")
    ap.add_argument("--n", type=_ints, default=None, metavar="N,...",
                    help="N list of max-rate and lockstep, e.g. 10,20")
    ap.add_argument("--budget-ms", type=float, default=None,
                    help="latency budget of every real-time run (default: launch's, 3 frame periods)")
    ap.add_argument("--out", default=None, help="output directory (default results/bench-latency-<time>)")
    ap.add_argument("--seed", type=int, default=0)
    g = ap.add_argument_group("kept")
    g.add_argument("--kept", type=_kept_rows, default=[(10, 1, 60.0), (20, 1, 30.0), (20, 10, 120.0)],
                   metavar="N:K:HZ,...", help="rows (default 10:1:60,20:1:30,20:10:120)")
    g.add_argument("--kept-frames", type=int, default=None, help="frames per take (default 1200)")
    g = ap.add_argument_group("max-rate")
    g.add_argument("--rate-n", type=_ints, default=None, help="N list (default 10,20,50,100)")
    g.add_argument("--rate-k", type=_ints, default=[1, 10], help="K list (default 1,10; K > 1 where N ≥ 2K)")
    g.add_argument("--rate-max", type=float, default=capacity.MAX_RATE_HZ, metavar="HZ",
                   help=f"highest rate searched (default {capacity.MAX_RATE_HZ:g})")
    g.add_argument("--rate-budget-s", type=float, default=capacity.BUDGET_S, metavar="S",
                   help=f"seconds of each capacity search (default {capacity.BUDGET_S:g})")
    g.add_argument("--rate-frames", type=int, default=None,
                   help=f"fewest frames per probe (default {capacity.MIN_FRAMES}; --quick 100)")
    g.add_argument("--after-frames", type=int, default=None,
                   help="frames of the take after each search (default 600; --quick 240)")
    g = ap.add_argument_group("lockstep")
    g.add_argument("--lockstep-n", type=_ints, default=None, help="N list (default 20,100)")
    g.add_argument("--lockstep-k", type=_ints, default=[1, 10],
                   help="K list (default 1,10; K > 1 where N ≥ 10K)")
    g.add_argument("--lockstep-frames", type=int, default=None, help="frames per take (default 300)")
    g.add_argument("--no-lockstep-floor", dest="lockstep_floor", action="store_false",
                   help="skip the bus-floor run after each lockstep configuration")
    g = ap.add_argument_group("overload")
    g.add_argument("--overload-n", type=_ints, default=[50], help="N list (default 50)")
    g.add_argument("--overload-rate", type=float, default=120.0, help="Hz (default 120)")
    g.add_argument("--overload-frames", type=int, default=None, help="frames (default 10000; --quick 1200)")
    g.add_argument("--floor-frames", type=int, default=None, help="frames of the floor run (default 300)")
    g.add_argument("--overload-lockstep-frames", type=int, default=None,
                   help="frames of the lock-step run beside the take (default 300; --quick 100)")
    g.add_argument("--window", type=int, default=1000, help="growth window, trees (default 1000)")
    g = ap.add_argument_group("exchange")
    g.add_argument("--pairs", type=int, default=None, help="forward/mesh pairs (default 3; --quick 1)")
    g.add_argument("--exchange-frames", type=int, default=None, help="frames per take (default 300)")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_args().parse_args(argv)
    signal.signal(signal.SIGTERM, profile._interrupt)  # a TERM unwinds launch: its children stop
    out = Path(a.out or time.strftime("results/bench-latency-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    sections = [a.only] if a.only else list(SECTIONS)
    head = [machine_header(), "",
            f"{time.strftime('%Y-%m-%d %H:%M')}, {git_state()}, seed {a.seed}"
            + (", --quick" if a.quick else "") + f"; sections: {', '.join(sections)}. "
            "CPU: each process's CPU after it was ready, per frame sent. Runs under " + str(out) + "."]
    report = Report(out / "latency.md", head)
    ctx = Ctx(a, out, report)
    print(machine_header(), file=sys.stderr)
    try:
        for name in sections:
            RUNNERS[name](ctx)
    except KeyboardInterrupt:  # launch has stopped its children; keep what was measured
        report.write(footer="**Interrupted**: the tables above are what was measured before it.")
        print(report.text(), end="")
        print(f"\ninterrupted; written: {out / 'latency.md'}", file=sys.stderr)
        return 130
    report.write(footer=f"Took {(time.monotonic() - ctx.t0) / 60:.1f} min.")
    print(report.text(), end="")
    print(f"\nwritten: {out / 'latency.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
