"""Profile the distributed system's latency (SPEC §11): run it, report every stage and end to end.

It runs `camsel launch` (every launch option works) and reports, per stage and end to end
(frame published → tree received by the last camnode), p50/p95/p99/max in µs; frames on time,
late and dropped against the frame period; CPU seconds per process role (sim, camnode, coordinator,
and the embedded router, which runs in the launching process).

With --floor it first runs the bus floor — the same processes, keys and message sizes with all
compute removed — into DIR/floor, then the real system into DIR/real, and compares the two: on a
shared, noisy machine a tail means something only next to the floor measured in the same run.
Writes DIR/profile.json (the summary plus every raw latency sample, ns, per stage, of each run),
DIR/profile.png (stacked stages per percentile, end-to-end CDF) and DIR/report.html (the same,
interactive, with the CPU per role: `camsel report DIR`).

Example:
  camsel profile --cameras 20 --markers 300 --rate 120 --frames 600 --floor --out results/prof
"""

from __future__ import annotations

import argparse
import copy
import json
import signal
import sys
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from camsel import profiling
from camsel.errors import InputError
from camsel.geometry import Rig
from camsel_cli.commands import launch as launch_cmd

HELP = "profile the distributed system: per-stage latency, frames on time, CPU (against the bus floor)"
PCTS = ("p50_us", "p95_us", "p99_us", "max_us")
ROLES = ("sim", "camnode", "coordinator", "router")  # router: the embedded one
# Stages whose time is the system's own computation; the rest is messaging and waiting.
COMPUTE_STAGES = ("im_overlap", "cost_row", "tree_build")


def add_arguments(p: argparse.ArgumentParser) -> None:
    launch_cmd.add_arguments(p)
    for action in p._actions:  # same flag, profile's meaning: floor run first, then the real one
        if action.dest == "floor":
            action.help = ("first run the bus floor (same processes, keys and message sizes, all "
                           "compute removed) into DIR/floor, then the real system into DIR/real")
        elif action.dest == "out":
            action.help = "directory for profile.json, profile.png and each run's results " \
                          "(default results/profile-<id>)"


# ---- running --------------------------------------------------------------------------------------
def run_profile(args: argparse.Namespace, echo: bool = False) -> dict[str, Any]:
    """Run (the floor and) the real system for ``args``; write profile.json and profile.png.

    Returns {"summary": the --json object, "real": launch result, "floor": launch result or None,
    "out": Path}.
    """
    out = Path(args.out or f"results/profile-{uuid.uuid4().hex[:8]}")
    runs: dict[str, dict[str, Any] | None] = {"floor": None, "real": None}
    todo = {}
    for name in ("floor", "real"):
        if name == "floor" and not args.floor:
            continue
        a = copy.copy(args)
        a.floor = name == "floor"
        a.out = str(out / name)
        a.run_id = f"{args.run_id}-{name}" if args.run_id else None
        if not isinstance(a.rate, str):  # both runs checked before either writes (auto: later)
            launch_cmd.check_run(copy.copy(a))
        todo[name] = a
    for name, a in todo.items():  # each launch makes DIR/<name> (and DIR) once its checks pass
        runs[name] = launch_cmd.launch(a, echo=echo)
    real, floor = runs["real"], runs["floor"]
    summary = summarise(real, floor, args)
    write_profile_json(out / "profile.json", summary, real, floor)
    plot_profile(out / "profile.png", real, floor)
    try:  # the page is a view of the profile: its failure must not fail the profile
        from camsel_cli.report import write_profile_report
        write_profile_report(out)
    except Exception as exc:  # noqa: BLE001
        print(f"camsel profile: warning: no report.html ({exc})", file=sys.stderr)
    return {"summary": summary, "real": real, "floor": floor, "out": out}


def _pcts(p: Mapping[str, Any]) -> dict[str, Any]:
    return {k: p.get(k) for k in PCTS}


def summarise(real: Mapping[str, Any], floor: Mapping[str, Any] | None,
              args: argparse.Namespace | None = None) -> dict[str, Any]:
    """The --json object of one profile from launch results (``floor`` may be None)."""
    lat = real["latency"]
    params = dict(real.get("params", {}))
    params.update(rate_hz=lat.get("rate_hz"), pace=lat.get("pace"))
    if args is not None:
        params.update(per_process=args.per_process, floor=bool(floor))
    stages = lat["stages"]
    out: dict[str, Any] = {
        "params": params,
        "stages": {s: _pcts(stages[s]) for s in profiling.STAGE_ORDER if s in stages},
        "end_to_end": _pcts(lat["end_to_end"]),
        "frames": {k: int(lat["frames"][k]) for k in ("total", "on_time", "late", "dropped")},
        "take": lat.get("take"),
        "budget_ms": lat.get("budget_ms"),
        "growth": lat.get("growth"),
        "cpu_s": {r: float(lat.get("cpu_s", {}).get(r, 0.0)) for r in ROLES},
        "cpu_run_s": {r: float(lat.get("cpu_run_s", {}).get(r, 0.0)) for r in ROLES},
        "cpu_ms_per_frame": {r: round(1e3 * float(_run_cpu(lat).get(r, 0.0)) / _played(real), 3)
                             for r in ROLES},
        "deliveries": _deliveries_summary(real.get("deliveries")),
        "box": lat.get("box"),
    }
    if floor is not None:
        fl = floor["latency"]
        out["floor"] = {"end_to_end": _pcts(fl["end_to_end"]),
                        "frames": {k: int(fl["frames"][k]) for k in ("total", "on_time", "late", "dropped")}}
    return out


def _played(res: Mapping[str, Any]) -> int:
    """Frames the sim sent (skipped ones cost nothing); the take's length if not recorded."""
    d = res.get("deliveries") or {}
    return max(1, int(d.get("frames") or res["latency"]["frames"]["total"]))


def _deliveries_summary(d: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """Messages and bytes per frame by role, and in total (``deliveries`` of a launch result)."""
    if not d:
        return None
    return {"frames": d["frames"], "total": d["total"],
            "by_role": {role: {k: r[k] for k in ("processes", "rx_per_frame", "tx_per_frame",
                                                 "rx_bytes", "tx_bytes")}
                        for role, r in d["by_role"].items()}}


def _run_detail(result: Mapping[str, Any]) -> dict[str, Any]:
    return {"latency": result["latency"], "drops": result.get("drops"),
            "processes": result.get("processes")}


def write_profile_json(path: Path, summary: Mapping[str, Any], real: Mapping[str, Any],
                       floor: Mapping[str, Any] | None) -> None:
    """The summary, each run's full latency section and every raw sample (ns)."""
    doc = {**summary,
           "sustained_rate_hz": {"real": real["latency"].get("sustained_rate_hz")},
           "runs": {"real": _run_detail(real)},
           "raw": {"real": real["raw"]}}
    if floor is not None:
        doc["sustained_rate_hz"]["floor"] = floor["latency"].get("sustained_rate_hz")
        doc["runs"]["floor"] = _run_detail(floor)
        doc["raw"]["floor"] = floor["raw"]
    path.write_text(json.dumps(doc) + "\n")


# ---- CPU split --------------------------------------------------------------------------------------
def _run_cpu(lat: Mapping[str, Any]) -> Mapping[str, float]:
    """CPU s per role after ready (``cpu_run_s``); the whole life (``cpu_s``) for results without it."""
    return lat.get("cpu_run_s", lat.get("cpu_s", {}))


def cpu_split(real: Mapping[str, Any], floor: Mapping[str, Any] | None) -> dict[str, Any]:
    """CPU ms per frame: total, and split into compute and messaging.

    CPU is the run's own (``cpu_run_s``: each process's CPU after it became ready, so start-up
    is left out), or the whole life (``cpu_s``) for results without it. With a floor run:
    compute = (real CPU − floor CPU) / frame, messaging = floor CPU / frame (the floor is the same
    messaging with the compute removed). Without: compute ≈ the summed time of the compute stages
    (im_overlap, cost_row, tree_build), messaging = the rest.
    """
    def per_frame(res: Mapping[str, Any]) -> float:
        return 1e3 * sum(_run_cpu(res["latency"]).values()) / _played(res)

    total = per_frame(real)
    frames = _played(real)
    samples = real.get("raw", {}).get("samples_ns", {})
    stage_ms = sum(sum(samples.get(s, ())) for s in COMPUTE_STAGES) / 1e6 / frames
    out = {"total_ms": total, "compute_stages_ms": stage_ms, "method": "stages",
           "compute_ms": min(stage_ms, total), "messaging_ms": max(0.0, total - stage_ms)}
    if floor is not None:
        fl = per_frame(floor)
        out.update(method="floor", floor_total_ms=fl, compute_ms=total - fl, messaging_ms=fl)
    return out


# ---- text table ----------------------------------------------------------------------------------
def _ratio(a: Any, b: Any) -> str:
    return f"{a / b:.2f}" if a is not None and b else "-"


def _num(x: Any, fmt: str = ".1f") -> str:
    return "-" if x is None else format(x, fmt)


def _pace(lat: Mapping[str, Any]) -> str:
    if lat.get("pace") == "lockstep":
        return f"lockstep (sustained {_num(lat.get('sustained_rate_hz'), '.1f')} Hz)"
    return f"realtime {lat.get('rate_hz') or 0:g} Hz"


def format_profile(real: Mapping[str, Any], floor: Mapping[str, Any] | None,
                   per_process: int = 1, rig: Rig | None = None) -> str:
    """A readable report: stages and end to end (floor side by side, real/floor ratios), frames,
    sustained rate, what the real take lost and its faults (cameras named as ``rig`` names
    them), CPU per role and per frame (compute vs messaging)."""
    lat = real["latency"]
    prm = real.get("params", {})
    rate = lat.get("rate_hz") or 0
    period = f"{1e3 / rate:.2f} ms" if rate else "-"
    lines = [f"camsel profile: {prm.get('cameras', '?')} cameras, {prm.get('markers', '?')} markers, "
             f"cost {prm.get('cost', '?')}, {prm.get('frames', '?')} frames, {_pace(lat)}, frame period "
             f"{period}, {per_process} camera(s) per camnode process"]
    lines += ["", "latency, ms (real run" + (", bus floor beside it, ratio real/floor)" if floor else ")"),
              *_latency_table(lat, floor), ""]
    lines += _take_lines(real, floor, rig)
    lines += _deliveries_lines(real.get("deliveries"))
    lines.append("")
    lines += _cpu_lines(real, floor)
    return "\n".join(lines)


def _latency_table(lat: Mapping[str, Any], floor: Mapping[str, Any] | None) -> list[str]:
    """The stages and end to end, p50 … max in ms; with the floor, its p50/p99 and the ratios."""
    summary = {"stages": {s: lat["stages"][s] for s in profiling.STAGE_ORDER if s in lat["stages"]},
               "end_to_end": lat["end_to_end"]}
    table = profiling.format_latency(summary).splitlines()
    if floor is None:
        return table
    fl = floor["latency"]
    fs = {**fl["stages"], "end_to_end": fl["end_to_end"]}
    names = [*summary["stages"], "end_to_end"]
    rows = [f"{table[0]}  │ {'floor p50':>9} {'floor p99':>9} │ {'p50 ×':>6} {'p99 ×':>6}"]
    for name, line in zip(names, table[1:], strict=True):
        r = summary["stages"].get(name) or summary["end_to_end"]
        f = fs.get(name, {})
        rows.append(f"{line}  │ {profiling.ms_text(f.get('p50_us')):>9} "
                    f"{profiling.ms_text(f.get('p99_us')):>9} │ "
                    f"{_ratio(r.get('p50_us'), f.get('p50_us')):>6} "
                    f"{_ratio(r.get('p99_us'), f.get('p99_us')):>6}")
    return rows


def _frames_line(tag: str, res: Mapping[str, Any]) -> str:
    fr = res["latency"]["frames"]
    share = 100.0 * fr["on_time"] / fr["total"] if fr["total"] else 0.0
    return (f"frames {tag:<5}: {fr['total']} total, {fr['on_time']} within one period "
            f"({share:.1f} %), {fr['late']} later, {fr['dropped']} without a tree; sustained "
            f"{_num(res['latency'].get('sustained_rate_hz'), '.2f')} Hz")


def _take_lines(real: Mapping[str, Any], floor: Mapping[str, Any] | None,
                rig: Rig | None) -> list[str]:
    """Frames (real, floor), the take's outcome and growth, the overload warning, drops, faults."""
    lat = real["latency"]
    lines = [_frames_line("real", real)]
    if floor is not None:
        lines.append(_frames_line("floor", floor))
    if "take" in lat:
        lines.append(profiling.format_take(lat["take"], lat["budget_ms"]))
        g = lat.get("growth") or {}
        if g.get("window"):
            first, last = (profiling.ms_text(g[k]["p99_us"]) for k in ("first", "last"))
            lines.append(f"growth: round-trip p99 {first} ms over the first {g['window']} trees, "
                         f"{last} ms over the last {g['window']} (× {g['p99_ratio']})")
    warning = launch_cmd.overload_warning(lat)
    if warning:
        lines.append(warning)
    if real.get("drops"):
        lines.append(launch_cmd.format_drops(real["drops"], rig))
    faults = launch_cmd.format_faults(real["faults"], rig) if real.get("faults") else None
    if faults:
        lines.append(faults)
    if lat.get("box"):
        lines += ["", profiling.format_split(lat["box"])]
    return lines


def _deliveries_lines(dv: Mapping[str, Any] | None) -> list[str]:
    """Messages and kB in and out per frame, by role."""
    if not dv:
        return []
    lines = ["", f"{'deliveries':<12} {'procs':>5} {'rx/frame':>9} {'tx/frame':>9} "
                 f"{'kB in/frame':>11} {'kB out/frame':>12}"]
    n = max(1, dv["frames"])
    for role, r in sorted(dv["by_role"].items()):
        lines.append(f"{role:<12} {r['processes']:>5} {r['rx_per_frame']:>9.2f} "
                     f"{r['tx_per_frame']:>9.2f} {r['rx_bytes'] / n / 1e3:>11.1f} "
                     f"{r['tx_bytes'] / n / 1e3:>12.1f}")
    return lines


def _cpu_lines(real: Mapping[str, Any], floor: Mapping[str, Any] | None) -> list[str]:
    """CPU by role (whole life in s; per frame from the run's own CPU, after ready), the floor
    beside it, then the per-frame split into compute and messaging."""
    lat = real["latency"]
    nf = _played(real)
    head = f"{'CPU':<12} {'life s':>8} {'run ms/frame':>12}"
    if floor is not None:
        head += f"  │ {'floor life s':>12} {'run ms/frame':>12} │ {'compute ms/frame':>16}"
    lines = [head]
    cpu = lat.get("cpu_s", {})
    run = _run_cpu(lat)
    fcpu = floor["latency"].get("cpu_s", {}) if floor is not None else {}
    frun = _run_cpu(floor["latency"]) if floor is not None else {}
    for role in [*ROLES, *sorted(set(cpu) - set(ROLES))]:
        c, r = float(cpu.get(role, 0.0)), float(run.get(role, 0.0))
        row = f"{role:<12} {c:>8.3f} {1e3 * r / nf:>12.3f}"
        if floor is not None:
            nff = _played(floor)
            fc, fr = float(fcpu.get(role, 0.0)), float(frun.get(role, 0.0))
            row += f"  │ {fc:>12.3f} {1e3 * fr / nff:>12.3f} │ {1e3 * r / nf - 1e3 * fr / nff:>16.3f}"
        lines.append(row)
    split = cpu_split(real, floor)
    lines.append("")
    if split["method"] == "floor":
        lines.append(f"CPU per frame: {split['total_ms']:.3f} ms = compute {split['compute_ms']:.3f} ms "
                     f"(real − floor) + messaging {split['messaging_ms']:.3f} ms (floor); compute "
                     f"stages' time {split['compute_stages_ms']:.3f} ms")
    else:
        lines.append(f"CPU per frame: {split['total_ms']:.3f} ms = compute ≈ {split['compute_ms']:.3f} ms "
                     f"(time in {', '.join(COMPUTE_STAGES)}) + messaging ≈ {split['messaging_ms']:.3f} "
                     "ms (the rest; run with --floor for a measured split)")
    return lines


# ---- plot ------------------------------------------------------------------------------------------
def plot_profile(path: Path, real: Mapping[str, Any], floor: Mapping[str, Any] | None) -> None:
    """Stacked per-stage bars for p50/p95/p99 (real, and floor beside it) and the end-to-end CDF."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib import ticker

    runs = [("real", real)] + ([("floor", floor)] if floor is not None else [])
    lat = real["latency"]
    prm = real.get("params", {})
    fig, (ax, cx) = plt.subplots(1, 2, figsize=(14, 6.8), gridspec_kw={"width_ratios": [1.15, 1]})
    colours = plt.get_cmap("tab10")
    pcts = ("p50", "p95", "p99")
    width = 0.8 / len(runs)
    xt, xl = [], []
    for i, pc in enumerate(pcts):
        for k, (tag, res) in enumerate(runs):
            x = i + (k - (len(runs) - 1) / 2) * width
            bottom = 0.0
            for s_i, s in enumerate(profiling.STAGE_ORDER):
                v = (res["latency"]["stages"].get(s, {}).get(f"{pc}_us") or 0.0) / 1e3
                ax.bar(x, v, width * 0.92, bottom=bottom, color=colours(s_i),
                       label=s if (i == 0 and k == 0) else None,
                       hatch="//" if tag == "floor" else None, edgecolor="white", linewidth=0.5)
                bottom += v
            e2e = (res["latency"]["end_to_end"].get(f"{pc}_us") or 0.0) / 1e3
            ax.plot([x - width * 0.46, x + width * 0.46], [e2e, e2e], color="black", lw=2.2,
                    label="end to end (measured)" if (i == 0 and k == 0) else None)
            xt.append(x)
            xl.append(f"{pc}\n{tag}" if len(runs) > 1 else pc)
    ax.set_xticks(xt, xl)
    ax.set_ylabel("latency, ms (sum of per-stage percentiles)")
    ax.set_title("per-stage latency percentiles, stacked in pipeline order"
                 + ("\n(floor hatched)" if floor is not None else ""))
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=5, frameon=False)
    ax.grid(axis="y", alpha=0.3)

    for (tag, res), colour in zip(runs, ("tab:blue", "tab:gray"), strict=False):
        s = np.sort(np.asarray(res["raw"]["samples_ns"].get("end_to_end", []), dtype=np.float64)) / 1e6
        if s.size:
            y = np.arange(1, s.size + 1) / s.size
            cx.step(s, y, where="post", color=colour, lw=1.8,
                    label=f"{tag}: p50 {np.percentile(s, 50):.2f} ms, p99 {np.percentile(s, 99):.2f} ms "
                          f"(n={s.size})")
    rate = lat.get("rate_hz")
    if rate:
        cx.axvline(1e3 / rate, color="tab:red", ls="--", lw=1.2,
                   label=f"frame period {1e3 / rate:.2f} ms ({rate:g} Hz"
                         + (", nominal in lockstep)" if lat.get("pace") == "lockstep" else ")"))
    cx.set_xscale("log")
    cx.xaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    cx.xaxis.set_minor_formatter(ticker.FuncFormatter(
        lambda v, _: f"{v:g}" if f"{v:.0e}"[0] in "25" else ""))
    cx.set_xlabel("end-to-end latency, ms (log scale)")
    cx.set_ylabel("fraction of frames ≤ latency")
    cx.set_ylim(0, 1.02)
    cx.set_title("end-to-end latency CDF\n(frame published → tree received by the last camnode)")
    cx.grid(alpha=0.3, which="both")
    cx.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"camsel profile — {prm.get('cameras', '?')} cameras, {prm.get('markers', '?')} markers, "
                 f"cost {prm.get('cost', '?')}, {_pace(lat)}, "
                 f"{lat['frames']['total']} frames")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---- command -----------------------------------------------------------------------------------------
_interrupt = launch_cmd._interrupt  # a TERM unwinds launch()'s finally: every child is stopped


def run(args: argparse.Namespace) -> int:
    if args.prepare:
        raise InputError("--prepare writes a multi-host take's files and starts nothing: camsel "
                         "launch --prepare (a profile runs its takes here)")
    signal.signal(signal.SIGTERM, _interrupt)
    done = run_profile(args, echo=not args.json)
    if args.json:
        print(json.dumps(done["summary"]))
        return 0
    real_out = done["real"].get("run", {}).get("out")
    rig = launch_cmd._saved_rig(Path(real_out)) if real_out else None
    print(format_profile(done["real"], done["floor"], args.per_process, rig))
    print(f"\nwritten: {done['out'] / 'profile.json'}, {done['out'] / 'profile.png'}"
          + (f", {done['out'] / 'report.html'}" if (done["out"] / "report.html").is_file() else ""))
    return 0
