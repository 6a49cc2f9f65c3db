"""Find the highest real-time rate this machine keeps for one configuration of `camsel launch`.

A rate is kept when at least 99 % of a take's frames get a whole tree within the latency budget
(`latency.take`: kept / total) and, with --reconstruct, their 3D points too (kept_with_points /
total: in real time the coordinator sheds the points of frames that come while it still matches
one, so a rate whose trees keep up may give points for a third of its frames). The search plays
short real-time takes, the probes, each one `camsel launch` of the same configuration (every
launch option works: --cameras, --markers, --per-process, --exchange, --cap, --cost, --budget-ms,
--reconstruct, …) at one rate of a ladder of rates about 10 % apart, and
bisects the ladder: up after a kept probe, down after one not kept; after a first probe not kept
that kept at least half its frames it goes to the rate of the frames it did keep (its rate × the
share kept), where a bisection step would waste a slow probe far below. The rate it reports is kept
twice: the highest rate kept is probed a second time, and if that probe misses, the search goes on
below it.

A probe counts --probe-s seconds of frames, at least --frames frames (150; at most 4 × --probe-s
seconds of them, at low rates), after 10 warm-up frames it plays and does not count (a take's first
frames pay for first calls in every process), plus the take's start-up and end (with
--reconstruct, without the offline baselines a take runs after its last frame). The whole search
keeps to --capacity-s seconds (90): a probe whose predicted length (its frames plus the start-up and
end the probes so far took) no longer fits is not started, and the best rate proven so far is
reported, said to be unconfirmed if it was kept only once. A probe that fails (a process that exits,
a start-up that times out) counts as not kept and the search goes on.

It prints the rate, the share of frames kept there, the CPU per frame by role (each process's CPU
after it was ready ÷ frames sent: sim, camnode, coordinator and the embedded router), every probe,
and what to change for a higher rate (--per-process K, --cap K, fewer cameras) with the figures it
measured. --json prints {"rate_hz", "kept", "probes": [...], …}; DIR/capacity.json holds the same,
DIR/probe-NN-<rate>Hz/ each probe's launch outputs.

`camsel launch --rate auto` runs this search first (at most 120 Hz) and plays at the rate found.

Examples:
  camsel capacity --cameras 20 --markers 300 --cost quantity --first-level greedy
  camsel capacity --cameras 20 --markers 300 --per-process 10 --json
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import platform
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from camsel import profiling
from camsel.errors import InputError
from camsel.process import cores
from camsel.runspec import points_workers_for
from camsel_cli.commands import launch as launch_cmd
from camsel_cli.commands import profile
from camsel_cli.commands._checks import check_launch
from camsel_cli.progress import enabled as progress_enabled
from camsel_cli.progress import progress

HELP = "the highest real-time rate this machine keeps (99 in 100 frames or more) for a launch configuration"
KEPT_SHARE = 0.99        # a probe keeps its rate if this share of its frames is kept
BUDGET_S = 90.0          # default length of the whole search
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 240.0
AUTO_MAX_HZ = 120.0      # launch --rate auto plays at most this
PROBE_S, MIN_FRAMES = 2.5, 150
WARMUP_FRAMES = 10       # a probe's first frames, played and not counted (first calls everywhere)
MAX_PROBE_FACTOR = 4.0   # a probe's frames last at most this × --probe-s
ROLES = profile.ROLES
# Rates about 10 % apart, the ones a person would pick.
LADDER = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 15, 16, 18, 20, 22, 24, 27, 30, 33, 36, 40,
          45, 50, 55, 60, 66, 72, 80, 90, 100, 110, 120, 135, 150, 165, 180, 200, 220, 240)


# ---- the search (pure) -------------------------------------------------------------------------------
@dataclass
class Probe:
    """One probe: a real-time take at ``rate_hz``. ``kind``: "search" (a step of the bisection)
    or "confirm" (the highest rate kept, played again). ``kept``: share of the take's frames
    kept (None if it failed); ``estimate_hz``: for a probe not kept, :func:`next_guess`."""

    rate_hz: float
    kind: str = "search"
    ok: bool = False
    frames: int = 0                       # frames counted, after the warm-up
    warmup: int = 0                       # frames played before them, not counted
    kept: float | None = None             # share of the counted frames kept
    take: dict[str, Any] | None = None    # their outcomes (profiling.take_outcomes)
    take_all: dict[str, Any] | None = None  # the whole take's, warm-up included (launch's take)
    cpu_ms_per_frame: dict[str, float] = field(default_factory=dict)
    e2e_p50_ms: float | None = None
    e2e_p99_ms: float | None = None
    growth: float | None = None
    elapsed_s: float = 0.0
    error: str | None = None
    out: str | None = None
    estimate_hz: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Found:
    """What a search proved: ``rate_hz`` the highest rate kept (None: none), ``confirmed`` kept
    by two probes, ``first_not_kept_hz`` the lowest rate above it seen not kept (None: none was),
    ``stopped`` why the search ended: "converged", "top" (the highest rate was kept), "none" (the
    lowest was not) or "time" (the next probe did not fit the time budget)."""

    rate_hz: float | None
    confirmed: bool
    first_not_kept_hz: float | None
    stopped: str
    probes: list[Probe]


def ladder(min_hz: float, max_hz: float) -> list[float]:
    """The rates of :data:`LADDER` within [min_hz, max_hz], with both ends, ascending."""
    inner = [float(r) for r in LADDER if min_hz < r < max_hz]
    return sorted({float(min_hz), *inner, float(max_hz)})


def probe_frames(rate_hz: float, probe_s: float = PROBE_S, min_frames: int = MIN_FRAMES) -> int:
    """Frames of a probe at ``rate_hz``: ``probe_s`` seconds of them, at least ``min_frames`` but
    no more than MAX_PROBE_FACTOR × ``probe_s`` seconds (so a low rate does not take minutes)."""
    return max(1, math.ceil(rate_hz * probe_s),
               min(min_frames, math.ceil(rate_hz * probe_s * MAX_PROBE_FACTOR)))


def next_guess(rate_hz: float, kept: float) -> float | None:
    """Where to look after a first probe at ``rate_hz`` that kept only the share ``kept`` of its
    frames: the rate of the frames it did keep (Hz), if it kept at least half; below that, kept
    collapses faster than the load grows and says little (None: bisect)."""
    return rate_hz * kept if kept >= 0.5 else None


def _floor_index(rates: Sequence[float], hz: float) -> int:
    """Index of the highest rate <= hz (0 if none)."""
    return max([i for i, r in enumerate(rates) if r <= hz], default=0)


def bisect_rates(rates: Iterable[float], probe: Callable[[float, str], Probe],
                 affordable: Callable[[float], bool], first: float | None = None,
                 confirm: int = 1) -> Found:
    """The highest of ``rates`` that ``probe`` keeps, assuming kept is monotone (kept at r ⇒ kept
    below r), each answer confirmed by ``confirm`` more probes at the same rate.

    ``probe(rate, kind)`` plays one probe (kind "search" or "confirm") and says whether it was
    kept (``Probe.ok``); the first probe's ``estimate_hz``, if any, is where the second one goes
    (the highest rate at or below it, if still unknown), else the middle of what is unknown.
    ``affordable(rate)``: whether a probe at ``rate`` still fits the time budget; the search
    stops at the first that does not. A confirming probe that misses makes its rate not kept,
    and the search goes on below it. ``first``: the first probe's rate (the highest rate at or
    below it; default the middle).
    """
    rs = sorted({float(r) for r in rates})
    if not rs:
        raise ValueError("no rates to search")
    passes = [0] * len(rs)
    lo, hi = -1, len(rs)  # rs[lo] kept (its last probe), rs[hi] not kept; -1 / len: none yet
    nxt: int | None = _floor_index(rs, first) if first is not None else (len(rs) - 1) // 2
    probes: list[Probe] = []
    while True:
        if hi - lo > 1:
            i = nxt if nxt is not None and lo < nxt < hi else (lo + hi) // 2
            kind = "search"
        elif lo >= 0 and passes[lo] < 1 + confirm:
            i, kind = lo, "confirm"
        else:
            stopped = "none" if lo < 0 else "top" if lo == len(rs) - 1 else "converged"
            break
        if not affordable(rs[i]):
            stopped = "time"
            break
        r = probe(rs[i], kind)
        probes.append(r)
        nxt = None
        if r.ok:
            passes[i] += 1
            lo = max(lo, i)
        else:
            hi = min(hi, i)
            if lo >= hi:  # a confirmation missed: the highest rate below still kept
                lo = max((j for j in range(hi) if passes[j]), default=-1)
        if len(probes) == 1 and r.estimate_hz is not None:
            nxt = _floor_index(rs, r.estimate_hz)
    return Found(rs[lo] if lo >= 0 else None, lo >= 0 and passes[lo] >= 1 + confirm,
                 rs[hi] if hi < len(rs) else None, stopped, probes)


# ---- one probe ---------------------------------------------------------------------------------------
def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _why(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text[:200]


def _probe_args(args: argparse.Namespace, rate: float, frames: int, out: Path, index: int,
                startup_s: float) -> argparse.Namespace:
    a = copy.copy(args)
    a.rate, a.frames, a.pace, a.out = rate, frames, "realtime", str(out)
    a.run_id = f"{args.run_id}-p{index}" if args.run_id else None
    a.no_progress, a.json, a.view = True, True, False
    a.startup_timeout = startup_s
    # The offline baselines a reconstructing take runs after its last frame (seconds of all
    # pairs) are not what the machine carries in real time: a probe would only wait for them.
    a.baseline_frames = 0
    if getattr(a, "markers_from", None) is not None:
        a.markers_loop = True  # a probe may be longer than the take: it only measures
    return a


def counted_take(res: dict[str, Any], warmup: int) -> dict[str, int]:
    """The take's outcomes (profiling.take_outcomes) over its frames from ``warmup`` on, from the
    raw per-frame stamps of a launch result (``raw``: frame_pub_ns, due_ns, tree_rx_ns, partial,
    indexed from ``first_frame``); the whole take's if the raw stamps are not there."""
    raw = res.get("raw") or {}
    if not all(k in raw for k in ("frame_pub_ns", "due_ns", "tree_rx_ns", "partial")):
        return dict(res["latency"]["take"])
    w = max(0, warmup - int(raw.get("first_frame", 0)))
    points = raw.get("points_rx_ns")
    return profiling.take_outcomes(*(np.asarray(raw[k])[w:] for k in
                                     ("frame_pub_ns", "due_ns", "tree_rx_ns", "partial")),
                                   int(res["latency"]["budget_ms"] * 1e6),
                                   None if points is None else np.asarray(points)[w:])


def run_probe(args: argparse.Namespace, rate: float, kind: str, frames: int, out: Path,
              index: int, startup_s: float, warmup: int = WARMUP_FRAMES) -> Probe:
    """One probe: `camsel launch` of ``args`` at ``rate`` for ``warmup`` + ``frames`` frames into
    ``out``, in this process (no report page), kept if KEPT_SHARE of the ``frames`` after the
    warm-up are; a failure is a probe not kept, with its reason."""
    t0 = time.monotonic()
    p = Probe(rate, kind, frames=frames, warmup=warmup, out=str(out))
    try:
        res = launch_cmd.launch(_probe_args(args, rate, warmup + frames, out, index, startup_s),
                                echo=False, report=False)
    except Exception as exc:  # noqa: BLE001 — a failed probe (InputError too), not a failed search
        p.error = _why(exc)
        p.elapsed_s = time.monotonic() - t0
        return p
    p.elapsed_s = time.monotonic() - t0
    lat = res["latency"]
    p.take_all = dict(lat["take"])
    take = p.take = counted_take(res, warmup)
    p.kept = profiling.kept_count(take) / take["total"] if take["total"] else 0.0
    p.ok = res.get("status") == "complete" and p.kept >= KEPT_SHARE
    p.cpu_ms_per_frame = profile.summarise(res, None)["cpu_ms_per_frame"]
    e2e = lat["end_to_end"]
    p.e2e_p50_ms = None if e2e.get("p50_us") is None else round(e2e["p50_us"] / 1e3, 3)
    p.e2e_p99_ms = None if e2e.get("p99_us") is None else round(e2e["p99_us"] / 1e3, 3)
    p.growth = (lat.get("growth") or {}).get("p99_ratio")
    p.estimate_hz = None if p.ok else next_guess(rate, p.kept)
    return p


# ---- the command's search ----------------------------------------------------------------------------
class _Budget:
    """The time budget of one search: what the probes so far took beyond their frames (start-up,
    end), to predict the next; a bar of the seconds used on stderr."""

    def __init__(self, budget_s: float, processes: int, on: bool) -> None:
        self.budget_s, self.t0 = budget_s, time.monotonic()
        self.overhead_s: float | None = None
        self.guess_s = 3.0 + 0.4 * processes  # start-up and end of a take before one was seen
        self.bar = progress(int(math.ceil(budget_s)), "camsel capacity", on, unit="s")
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick, daemon=True) if on else None
        if self._ticker is not None:
            self._ticker.start()

    def used(self) -> float:
        return time.monotonic() - self.t0

    def left(self) -> float:
        return self.budget_s - self.used()

    def predicted(self, rate: float, frames: int) -> float:
        over = self.overhead_s if self.overhead_s is not None else self.guess_s
        return over + (WARMUP_FRAMES + frames) / rate

    def fits(self, rate: float, frames: int) -> bool:
        return self.predicted(rate, frames) * 1.1 <= self.left()

    def seen(self, p: Probe) -> None:
        if p.take is not None:  # a take that ran: what it took beyond its frames
            over = p.elapsed_s - (p.warmup + p.frames) / p.rate_hz
            self.overhead_s = over if self.overhead_s is None else max(self.overhead_s, over)
        post = getattr(self.bar, "set_postfix_str", None)
        if post is not None:
            post(f"{p.rate_hz:g} Hz {'kept' if p.ok else 'not kept'}"
                 + (f" {100 * p.kept:.1f} %" if p.kept is not None else " (failed)"), refresh=False)

    def _tick(self) -> None:
        while not self._stop.wait(0.5):
            self._set(min(self.bar.total, int(self.used())))

    def _set(self, n: int) -> None:
        if n > self.bar.n:
            self.bar.update(n - self.bar.n)

    def close(self) -> None:
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join()
        self.bar.close()


def _check(args: argparse.Namespace, command: str) -> None:
    """The search's own options; InputError (one line) on a bad one."""
    if args.pace != "realtime":
        raise InputError(f"{command} finds a real-time rate; --pace {args.pace} plays each frame "
                         "when the previous tree is in, at no set rate")
    for name, value, hi in (("capacity-s", args.capacity_s, 86400.0),
                            ("probe-s", getattr(args, "probe_s", PROBE_S), 600.0)):
        if not (math.isfinite(value) and 0 < value <= hi):
            raise InputError(f"--{name} must be a number of seconds > 0 and <= {hi:g}, got {value}")
    lo, hi = getattr(args, "min_rate", MIN_RATE_HZ), getattr(args, "max_rate", MAX_RATE_HZ)
    for name, value in (("min-rate", lo), ("max-rate", hi)):
        if not (math.isfinite(value) and 0 < value <= 1e6):
            raise InputError(f"--{name} must be a number of Hz > 0 and <= 1e6, got {value}")
    if lo > hi:
        raise InputError(f"--min-rate ({lo:g} Hz) must not exceed --max-rate ({hi:g} Hz)")


def _first_rate(args: argparse.Namespace, lo: float, hi: float) -> float | None:
    rate = getattr(args, "rate", None)
    if rate is None or rate == launch_cmd.AUTO:
        return None
    if not (math.isfinite(rate) and lo <= rate <= hi):
        raise InputError(f"--rate {rate:g} (the first probe's) must be within --min-rate "
                         f"{lo:g} .. --max-rate {hi:g} Hz")
    return float(rate)


def find_capacity(args: argparse.Namespace, out: Path, min_hz: float, max_hz: float,
                  budget_s: float, probe_s: float = PROBE_S, min_frames: int = MIN_FRAMES,
                  first: float | None = None, show: bool = False) -> dict[str, Any]:
    """Search the highest rate in [min_hz, max_hz] that `camsel launch` of ``args`` keeps
    (:func:`bisect_rates` over :func:`ladder`, probes from :func:`run_probe` into ``out``), in at
    most ``budget_s`` seconds. Checks the configuration first (InputError, nothing started).
    Returns the --json object of `camsel capacity` (also written to out/capacity.json)."""
    checked = _probe_args(args, min_hz, probe_frames(min_hz, probe_s, min_frames),
                          out / "probe-00", 0, args.startup_timeout)
    plan = check_launch(checked)
    args.exchange = checked.exchange  # "auto" resolved: every probe and the answer say which
    clock = _Budget(budget_s, len(plan.groups), show)
    index = [0]

    def frames_at(rate: float) -> int:
        return probe_frames(rate, probe_s, min_frames)

    def probe(rate: float, kind: str) -> Probe:
        index[0] += 1
        frames = frames_at(rate)
        # A start-up may use what the budget has left, no more than the launch's own limit.
        startup = max(5.0, min(args.startup_timeout, clock.left() - (WARMUP_FRAMES + frames) / rate))
        p = run_probe(args, rate, kind, frames, out / f"probe-{index[0]:02d}-{rate:g}Hz", index[0],
                      startup)
        clock.seen(p)
        return p

    try:
        found = bisect_rates(ladder(min_hz, max_hz), probe,
                             lambda rate: clock.fits(rate, frames_at(rate)), first)
    finally:
        clock.close()
    doc = summary(found, plan, args, budget_s, clock.used(), (min_hz, max_hz))
    out.mkdir(parents=True, exist_ok=True)
    (out / "capacity.json").write_text(json.dumps(doc) + "\n")
    return doc


def _degree(plan: Any) -> float | None:
    """Mean neighbours per camera in the run's overlap graph (SPEC §7), None if unknown."""
    try:
        from sim.simulate import make_world
        adj = make_world(plan.rig, plan.params.cap).adjacency
        return float(adj.sum(axis=1).mean())
    except Exception:  # noqa: BLE001 — a hint only
        return None


HEADROOM = 0.85  # a take is played this far below the highest rate kept: real time on a shared
# machine varies from one minute to the next (a take at the very rate one probe kept kept 83 % in CI)


def run_at(rate_hz: float | None) -> float | None:
    """The rate to play a take at: :data:`HEADROOM` × the highest rate kept, to 0.1 Hz."""
    return None if rate_hz is None else round(HEADROOM * rate_hz, 1)


def summary(found: Found, plan: Any, args: argparse.Namespace, budget_s: float, used_s: float,
            bounds: tuple[float, float]) -> dict[str, Any]:
    """The --json object: the rate, the share kept there (over every probe at it), the CPU per
    frame there by role, every probe, what to change for more, and the machine."""
    at = [p for p in found.probes if found.rate_hz is not None and p.rate_hz == found.rate_hz
          and p.ok]
    kept = (sum(profiling.kept_count(p.take) for p in at) / sum(p.take["total"] for p in at)
            if at else None)
    frames = sum(p.take["total"] for p in at)
    cpu: dict[str, float] = {}
    for p in at:  # CPU per frame at the rate: the mean over its probes
        for r, v in p.cpu_ms_per_frame.items():
            cpu[r] = cpu.get(r, 0.0) + v / len(at)
    n = len(plan.present)
    doc: dict[str, Any] = {
        "rate_hz": found.rate_hz, "run_at_hz": run_at(found.rate_hz),
        "kept": None if kept is None else round(kept, 4),
        "kept_frames": frames, "confirmed": found.confirmed,
        "first_not_kept_hz": found.first_not_kept_hz, "stopped": found.stopped,
        "cpu_ms_per_frame": {r: round(v, 3) for r, v in cpu.items()},
        "probes": [p.as_dict() for p in found.probes],
        "search": {"min_hz": bounds[0], "max_hz": bounds[1], "budget_s": budget_s,
                   "elapsed_s": round(used_s, 1), "kept_share": KEPT_SHARE},
        "config": {"cameras": n, "markers": plan.params.markers, "per_process": args.per_process,
                   "processes": len(plan.groups), "exchange": args.exchange, "cap": plan.params.cap,
                   "cost": plan.params.cost, "budget_ms": args.budget_ms,
                   "reconstruct": plan.spec.reconstruct,
                   "points_workers": points_workers_for(plan.spec.points_workers, "realtime",
                                                        cores())},
        "machine": {"cores": cores(), "cpu": cpu_model(), "date": time.strftime("%Y-%m-%d %H:%M")},
    }
    doc["suggestions"] = suggestions(doc, _degree(plan) if n > 1 else None)
    return doc


def suggestions(doc: dict[str, Any], degree: float | None) -> list[str]:
    """What would raise the rate, from the CPU per frame by role at the rate found (or at the
    lowest rate probed, if none was kept): one sentence each."""
    cfg, cpu = doc["config"], doc["cpu_ms_per_frame"]
    rate = doc["rate_hz"]
    if not cpu:  # no rate kept: the figures of the lowest probe that ran
        ran = sorted((p for p in doc["probes"] if p["take"] is not None), key=lambda p: p["rate_hz"])
        if ran:
            cpu, rate = ran[0]["cpu_ms_per_frame"], ran[0]["rate_hz"]
    out: list[str] = []
    n, k = cfg["cameras"], cfg["per_process"]
    total = sum(cpu.values())
    cam = cpu.get("camnode", 0.0)
    if doc["stopped"] == "top":
        out.append(f"the highest rate searched, {doc['search']['max_hz']:g} Hz, was kept: "
                   "--max-rate higher looks further")
    if total > 0 and n > 1 and k < n:
        kk = min(n, 10) if k < 10 else n
        out.append(f"--per-process {kk}: the {cfg['processes']} camnode processes use {cam:.1f} of "
                   f"{total:.1f} ms CPU per frame; {kk} cameras per process share one process's "
                   f"messages and wake-ups ({math.ceil(n / kk)} process(es) instead of "
                   f"{cfg['processes']})")
    if degree is not None and degree > 4 and (cfg["cap"] is None or cfg["cap"] > 4):
        out.append(f"--cap 4: a camera has {degree:.1f} neighbours on average, each a table it "
                   "takes and scores every frame; --cap 4 keeps its 4 strongest overlaps (other "
                   "trees: another configuration)")
    coord, mode = cpu.get("coordinator", 0.0), cfg.get("reconstruct", "off")
    busy = coord * (rate or 0.0) / 1e3  # cores the coordinator used at the rate
    if mode != "off" and cfg.get("points_workers", 0) == 0 and busy >= 0.6 \
            and doc.get("machine", {}).get("cores", 2) >= 2:
        out.append(f"--points-workers 2: the coordinator matches one frame at a time in one "
                   f"thread, and used {busy:.2f} of a core at {rate:g} Hz ({coord:.1f} ms CPU a "
                   "frame); P processes of its own match up to P frames at a time, on other "
                   f"cores ({doc['machine']['cores']} here)")
    if mode != "off" and total > 0 and coord >= total / 4:
        out.append(f"--reconstruct off: the coordinator uses {coord:.1f} of {total:.1f} ms CPU per "
                   f"frame, and with --reconstruct {mode} it matches every frame's rays in 3D "
                   "after the tree; --pace lockstep gives every frame's points at the rate it "
                   "sustains")
    if total > 0 and n > 1 and cam > 0 and rate:
        n2 = max(1, n // 2)
        rest = total - cam * (n - n2) / n
        out.append(f"fewer cameras: {cam / n:.2f} ms of camnode CPU per camera per frame; "
                   f"{n2} camera{'s' if n2 > 1 else ''} would need about {rest:.1f} ms per frame, about "
                   f"{rate * total / rest:.0f} Hz at the same CPU (an estimate: camnode CPU "
                   "scaled with N)")
    return out


# ---- text --------------------------------------------------------------------------------------------
def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def format_probe(p: dict[str, Any]) -> str:
    """``45 Hz ✗ 96.0 % of 240 frames kept`` (or ``failed: why``), ``(confirm)`` for a
    confirming probe."""
    mark = "✓" if p["ok"] else "✗"
    what = f"failed: {p['error']}" if p["error"] else f"{_pct(p['kept'])} of {p['frames']} frames kept"
    return f"{p['rate_hz']:g} Hz {mark} {what}" + (" (confirm)" if p["kind"] == "confirm" else "")


def format_capacity(doc: dict[str, Any]) -> str:
    """The readable report of :func:`find_capacity`'s result."""
    cfg, s, m = doc["config"], doc["search"], doc["machine"]
    points = cfg.get("reconstruct", "off") != "off"
    lines = [f"camsel capacity: {cfg['cameras']} cameras, {cfg['markers']} markers, cost "
             f"{cfg['cost']}, {cfg['processes']} camnode process(es) of up to {cfg['per_process']} "
             f"camera(s), exchange {cfg['exchange']}" + (f", cap {cfg['cap']}" if cfg["cap"] else "")
             + (f", --reconstruct {cfg['reconstruct']} (a frame is kept with its 3D points only)"
                if points else "")
             + f"; {m['cores']} cores, {m['cpu']}, {m['date']}"]
    if doc["rate_hz"] is None:
        why = ("the time budget allowed no probe" if not doc["probes"] else
               f"not even {s['min_hz']:g} Hz was kept" if doc["stopped"] == "none" else
               "the time budget ran out before a rate was kept")
        lines.append(f"rate kept: none ({why}; --pace lockstep plays it as fast as it can)")
    else:
        above = doc["first_not_kept_hz"]
        above_p = [p for p in doc["probes"] if p["rate_hz"] == above]
        lines.append(
            f"rate kept: {doc['rate_hz']:g} Hz, {_pct(doc['kept'])} of {doc['kept_frames']} frames "
            f"kept (>= {100 * s['kept_share']:g} % needed), "
            + ("kept twice" if doc["confirmed"] else "kept once, not confirmed: the time ran out")
            + ("; the highest rate searched" if doc["stopped"] == "top" else "")
            + (f"; {above:g} Hz not kept ({format_probe(above_p[-1]).split(' ', 3)[3]})"
               if above is not None and above_p else ""))
    if doc["rate_hz"] is not None:
        lines.append(f"play takes at {doc['run_at_hz']:g} Hz: {100 * (1 - HEADROOM):.0f} % below the "
                     "rate kept, as real time on a shared machine varies from one minute to the next "
                     "(launch --rate auto does)")
    cpu = doc["cpu_ms_per_frame"]
    if cpu:
        total = sum(cpu.values())
        lines.append(f"CPU per frame at {doc['rate_hz']:g} Hz: {total:.1f} ms = "
                     + " + ".join(f"{r} {cpu.get(r, 0.0):.1f}" for r in ROLES)
                     + f" ({total * doc['rate_hz'] / 1e3:.2f} of {m['cores']} cores busy)")
    lines.append(f"probes ({len(doc['probes'])} in {s['elapsed_s']:.0f} s of the {s['budget_s']:g} s "
                 "budget): "
                 + ", ".join(format_probe(p) for p in doc["probes"]))
    if doc["suggestions"]:
        lines.append("for a higher rate:")
        lines += [f"  {t}" for t in doc["suggestions"]]
    return "\n".join(lines)


# ---- launch --rate auto ------------------------------------------------------------------------------
def _lowest_auto_rate(args: argparse.Namespace) -> tuple[float, str]:
    """The lowest rate --rate auto may search, and why it is above MIN_RATE_HZ (or ""). A take of
    --markers-from played without --markers-loop lasts fewer frames the lower the rate
    (sim.motion.played_length): the search starts where one pass, played HEADROOM below the rate
    kept, still lasts --frames. InputError (before any probe) when no rate up to AUTO_MAX_HZ does."""
    path = getattr(args, "markers_from", None)
    if not path or getattr(args, "markers_loop", False):
        return MIN_RATE_HZ, ""
    from sim.motion import played_length, read_take

    take = read_take(path)
    longest = played_length(take, run_at(AUTO_MAX_HZ))
    if args.frames > longest:
        raise InputError(f"--frames {args.frames} is longer than the take at any rate --rate auto "
                         f"plays ({longest} frames at {run_at(AUTO_MAX_HZ):g} Hz, its highest, "
                         f"{path}): use --frames {longest} or fewer, or --markers-loop")
    if take.rate is None or take.n_frames < 2:
        return MIN_RATE_HZ, ""
    need = (args.frames - 1) * take.rate / (take.n_frames - 1)   # played_length(take, need) = frames
    lo = min(AUTO_MAX_HZ, math.ceil((need + 0.05) / HEADROOM * 10) / 10)  # run_at rounds to 0.1 Hz
    if lo <= MIN_RATE_HZ:
        return MIN_RATE_HZ, ""
    return lo, (f" (the take lasts --frames {args.frames} only from {need:.1f} Hz, so the search "
                f"began at {lo:g}: use fewer --frames or --markers-loop for a lower rate)")


def choose_rate(args: argparse.Namespace, echo: bool) -> dict[str, Any]:
    """`launch --rate auto`: search the capacity of ``args``'s configuration (at most
    AUTO_MAX_HZ, --capacity-s seconds), set ``args.rate`` to it, print why on stderr (``echo``)
    and return what was chosen (results.json ``run.rate_auto``). InputError if no rate was kept."""
    _check(args, "--rate auto")
    if args.floor:
        raise InputError("--rate auto measures the real system, not the bus floor (--floor); "
                         "camsel capacity --floor finds the floor's rate")
    lo, why_lo = _lowest_auto_rate(args)
    out = Path(args.out) / "capacity" if args.out else Path("results") / f"capacity-{uuid.uuid4().hex[:8]}"
    doc = find_capacity(args, out, lo, AUTO_MAX_HZ, args.capacity_s,
                        show=progress_enabled(args))
    if doc["rate_hz"] is None:
        raise InputError(f"--rate auto: this machine kept no rate of {lo:g} to "
                         f"{AUTO_MAX_HZ:g} Hz at >= {100 * KEPT_SHARE:g} % of frames{why_lo} "
                         f"({len(doc['probes'])} probes in {doc['search']['elapsed_s']:.0f} s, {out}); "
                         "--pace lockstep plays it as fast as it can")
    args.rate = doc["run_at_hz"]
    top = doc["stopped"] == "top"
    above = doc["first_not_kept_hz"]
    missed = [q for q in doc["probes"] if q.get("rate_hz") == above and q.get("take")]
    why = (f"camsel launch: --rate auto chose {args.rate:g} Hz, {100 * (1 - HEADROOM):.0f} % below "
           f"{doc['rate_hz']:g} Hz: "
           + (f"this machine kept {_pct(doc['kept'])} of {doc['kept_frames']} frames there, and "
              f"--rate auto plays at most {AUTO_MAX_HZ:g} Hz" if top else
              f"the highest rate at which this machine kept >= {100 * KEPT_SHARE:g} % of frames "
              + ("with their 3D points " if doc["config"].get("reconstruct", "off") != "off" else "")
              + f"({_pct(doc['kept'])} of {doc['kept_frames']}"
              + (f"; {above:g} Hz kept {_pct(missed[-1]['kept'])}" if missed else
                 f"; {above:g} Hz not kept" if above is not None else "") + ")")
           + ("" if doc["confirmed"] else "; kept by one probe only, the search's time ran out")
           + f"; search: {len(doc['probes'])} probes in {doc['search']['elapsed_s']:.0f} s, {out}")
    if echo:
        print(why, file=sys.stderr, flush=True)
    return {"rate_hz": args.rate, "kept": doc["kept"], "confirmed": doc["confirmed"],
            "first_not_kept_hz": above, "why": why.removeprefix("camsel launch: "),
            "capacity": str(out / "capacity.json")}


# ---- command -----------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    launch_cmd.add_arguments(p)
    for action in p._actions:  # same flags, capacity's meaning
        if action.dest == "rate":
            action.help = ("the first probe's rate in Hz (default: the middle of the ladder of "
                           "--min-rate .. --max-rate)")
        elif action.dest == "frames":
            action.help = (f"fewest frames a probe plays (default {MIN_FRAMES}; a probe lasts at "
                           f"least --probe-s, and its frames at most {MAX_PROBE_FACTOR:g} × --probe-s)")
        elif action.dest == "out":
            action.help = ("directory for capacity.json and the probes, each a launch's outputs "
                           "in DIR/probe-NN-<rate>Hz (default results/capacity-<id>)")
        elif action.dest == "pace":
            action.help = "realtime only: the search finds a real-time rate"
        elif action.dest == "capacity_s":
            action.help = f"seconds the whole search may take, > 0 (default {BUDGET_S:g})"
    p.set_defaults(frames=MIN_FRAMES)
    g = p.add_argument_group("capacity search")
    g.add_argument("--min-rate", type=float, default=MIN_RATE_HZ, metavar="HZ",
                   help=f"lowest rate searched (default {MIN_RATE_HZ:g})")
    g.add_argument("--max-rate", type=float, default=MAX_RATE_HZ, metavar="HZ",
                   help=f"highest rate searched (default {MAX_RATE_HZ:g})")
    g.add_argument("--probe-s", type=float, default=PROBE_S, metavar="S",
                   help=f"seconds of frames per probe, > 0 (default {PROBE_S:g})")


def run(args: argparse.Namespace) -> int:
    _check(args, "camsel capacity")
    if args.view:
        raise InputError("--view does not follow the capacity's short probes; watch a take with "
                         "camsel launch --view")
    if args.prepare:
        raise InputError("--prepare writes a multi-host take's files and starts nothing: camsel "
                         "launch --prepare (the capacity's probes run here)")
    lo, hi = args.min_rate, args.max_rate
    first = _first_rate(args, lo, hi)
    out = Path(args.out or f"results/capacity-{uuid.uuid4().hex[:8]}")
    signal.signal(signal.SIGTERM, launch_cmd._interrupt)  # a TERM unwinds a probe: its children stop
    doc = find_capacity(args, out, lo, hi, args.capacity_s, args.probe_s, args.frames, first,
                        show=progress_enabled(args))
    if args.json:
        print(json.dumps(doc))
    else:
        print(format_capacity(doc))
        print(f"written: {out / 'capacity.json'}")
    return 0
