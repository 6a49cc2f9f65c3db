"""Run the distributed system on this host: an embedded Zenoh router, N camera nodes, the coordinator
and the sim, each its own OS process (SPEC §10).

It prints the router endpoint and run id (also in DIR/router.json), waits until every node is
ready (liveliness tokens), lets the sim play the take, prints the per-level reconstruction table,
the take (frames kept / partial / late / skipped against the latency budget), the latency per
stage, what the box adds and the projection to one CPU per camera, and the messages per frame by
role; writes results.json, levels.csv, latency.csv and topology.json to --out, and stops every
process it started — also on Ctrl-C or when a child dies. For the same seed and parameters the
trees and scores equal those of `camsel simulate` whenever every frame is kept (always with
--pace lockstep, where the budget is the tree timeout).

Examples:
  camsel launch --cameras 20 --markers 300 --rate 20 --frames 600 --out results/demo
  camsel launch --cameras 20 --markers 300 --pace lockstep --frames 600 --exchange mesh
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from app.commands._params import add_run_arguments, params_from_args
from camsel import profiling, topology, wire
from camsel.config import DEFAULT_RATE_HZ
from camsel.errors import InputError
from camsel.rigio import save_rig
from camsel.runtime import Presence, parse_ids
from camsel.zconf import EmbeddedRouter, check_endpoint, client_config
from sim.simulate import format_levels_table, make_rig

HELP = "run the distributed system: embedded Zenoh router, camera nodes, coordinator, sim"
SIMULATE_KEYS = ("params", "reconstructable", "levels", "all_pairs_ray_comparisons",
                 "group_comparisons", "all_pairs_group_comparisons", "frames")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p)
    g = p.add_argument_group("distributed run")
    g.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="frame rate in Hz (default 120)")
    g.add_argument("--pace", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime: frame t due at t0 + t/rate; lockstep: next frame when the tree "
                        "is in (for runs larger than the machine plays in real time)")
    g.add_argument("--per-process", type=int, default=1, metavar="K",
                   help="camera nodes hosted per camnode process (default 1: one process each)")
    g.add_argument("--budget-ms", type=float, default=None,
                   help="latency budget: a frame's tree is kept if whole within this long of the "
                        "frame's due time (default 3 frame periods; lockstep: the tree timeout)")
    g.add_argument("--exchange", choices=("mesh", "forward"), default="forward",
                   help="how neighbour tables reach a camera: mesh (from each neighbour process "
                        "directly) or forward (the coordinator relays one bundle per frame to each "
                        "process that needs other processes' tables; the default: fewer wake-ups "
                        "per frame, see bench/README.md); both "
                        "give the same trees")
    g.add_argument("--deadline-ms", type=float, default=None,
                   help="coordinator builds the tree this long after the frame's due time with "
                        "the rows in by then (default 0.85 × the budget)")
    g.add_argument("--table-wait-ms", type=float, default=None,
                   help="a camera sends partial rows this long after the frame's due time "
                        "(default 0.5 × the budget)")
    g.add_argument("--startup-timeout", type=float, default=180.0,
                   help="seconds to wait for every node to be ready (default 180)")
    g.add_argument("--tree-timeout", type=float, default=25.0,
                   help="lockstep: seconds the sim waits for a tree before it sends the next "
                        "frame; it is the lockstep budget (default 25)")
    g.add_argument("--absent", default=None, metavar="IDS",
                   help="camera ids NOT to start (a failed camera); the run goes on without them")
    g.add_argument("--router", default=None, metavar="ENDPOINT",
                   help="use this Zenoh router (e.g. a zenohd) instead of the embedded one")
    g.add_argument("--run-id", default=None, help="run id of the keys camsel/<run>/ (default random)")
    g.add_argument("--out", default=None, metavar="DIR",
                   help="directory for results, logs and the rig (default results/launch-<run>)")
    g.add_argument("--save-trees", action="store_true", help="keep every tree in results.json")
    g.add_argument("--floor", action="store_true",
                   help="bus floor: same processes, keys and message sizes, all compute removed")


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Any


class Processes:
    """The children of one launch; each in its own process group so it can be stopped whole."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.children: list[Child] = []

    def start(self, name: str, argv: list[str]) -> Child:
        log = open(self.log_dir / f"{name}.log", "w")  # noqa: SIM115 — closed in stop_all
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
        child = Child(name, proc, log)
        self.children.append(child)
        # pids.json: so a user (or a test) can see exactly which processes this launch owns.
        (self.log_dir.parent / "pids.json").write_text(json.dumps(
            {c.name: c.proc.pid for c in self.children}, indent=1) + "\n")
        return child

    def dead(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is not None]

    def stop_all(self, grace_s: float = 5.0) -> None:
        """Let children exit on their own (they got the stop command), then TERM, then KILL."""
        deadline = time.monotonic() + grace_s
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            for c in self.children:
                if c.proc.poll() is None and sig is not None:
                    try:
                        os.killpg(c.proc.pid, sig)
                    except ProcessLookupError:
                        pass
            for c in self.children:
                try:
                    c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
            if all(c.proc.poll() is not None for c in self.children):
                break
            deadline = time.monotonic() + 2.0
        for c in self.children:
            c.log.close()


def _node_argv(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def _write_csvs(out: Path, result: dict[str, Any]) -> None:
    with open(out / "levels.csv", "w", newline="") as f:
        w = csv.writer(f)
        keys = list(result["levels"][0]) if result["levels"] else []
        w.writerow(keys)
        for lv in result["levels"]:
            w.writerow([lv[k] for k in keys])
    with open(out / "latency.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stage", "p50_us", "p95_us", "p99_us", "max_us", "n"])
        lat = result["latency"]
        for name, p in [*lat["stages"].items(), ("end_to_end", lat["end_to_end"])]:
            w.writerow([name, p["p50_us"], p["p95_us"], p["p99_us"], p["max_us"], p["n"]])


def launch(args: argparse.Namespace, echo: bool = True) -> dict[str, Any]:
    """Run the distributed system for parsed ``args``; return the sim's full result."""
    params = params_from_args(args)
    if not 0 < args.rate < 1e6:  # also refuses nan and inf
        raise InputError(f"--rate must be a number of Hz > 0, got {args.rate}")
    if args.per_process < 1:
        raise InputError(f"--per-process must be >= 1, got {args.per_process}")
    run = f"r{uuid.uuid4().hex[:10]}" if args.run_id is None else args.run_id
    wire.check_run(run)
    rig = make_rig(params)
    n = rig.n_cameras
    absent = set(parse_ids(args.absent, n)) if args.absent else set()
    if len(absent) >= n:
        raise InputError("--absent leaves no camera to start")
    out = Path(args.out or f"results/launch-{run}")
    args.out = str(out)  # the summary names where the results went
    (out / "logs").mkdir(parents=True, exist_ok=True)
    rig_path = out / "rig.json"
    save_rig(rig, rig_path)
    lockstep = args.pace == "lockstep"
    budget_ms = args.budget_ms if args.budget_ms is not None else \
        (args.tree_timeout * 1e3 if lockstep else 3e3 / args.rate)
    for name, v in (("budget-ms", budget_ms), ("tree-timeout", args.tree_timeout),
                    ("startup-timeout", args.startup_timeout)):
        if not (0 < v < 1e9):
            raise InputError(f"--{name} must be a positive number, got {v}")
    for name, v in (("deadline-ms", args.deadline_ms), ("table-wait-ms", args.table_wait_ms)):
        if v is not None and not (0 < v < 1e9):
            raise InputError(f"--{name} must be a positive number of ms, got {v}")
    common = ["--rig", str(rig_path), "--run", run, "--startup-timeout", str(args.startup_timeout)]
    present = [j for j in range(n) if j not in absent]
    t0 = time.monotonic()
    # The embedded router lives in this process, which otherwise only waits: its CPU over the run
    # is the router's relaying (role "router"; not measurable for an external router).
    cpu0 = time.process_time()
    with EmbeddedRouter() if args.router is None else _External(args.router) as router:
        connect = ["--connect", router.endpoint]
        (out / "router.json").write_text(json.dumps(
            {"endpoint": router.endpoint, "run": run, "embedded": args.router is None}) + "\n")
        # The keys of this run, who sends and who receives them (camsel.topology).
        routes = topology.as_dicts(args.exchange)
        for r in routes:
            r["key"] = f"{wire.PREFIX}/{run}/{r['key']}"
        (out / "topology.json").write_text(json.dumps(routes, indent=1) + "\n")
        if echo:
            print(f"camsel launch: run {run} on zenoh router {router.endpoint} "
                  f"({'embedded' if args.router is None else 'external'}), {params.frames} frames, "
                  f"exchange {args.exchange}, budget {budget_ms:g} ms", file=sys.stderr)
        procs = Processes(out / "logs")
        t_spawn = time.monotonic()  # start-up runs from the first process spawned to all ready
        try:
            sim_out = out / "sim-result.json"
            cam_args = ["--cost", params.cost, "--sigma", repr(params.sigma),
                        "--exchange", args.exchange, "--expect", ",".join(map(str, present))]
            if args.table_wait_ms is not None:
                cam_args += ["--table-wait-ms", repr(args.table_wait_ms)]
            floor = ["--floor"] if args.floor else []
            if params.cap is not None:
                cam_args += ["--cap", str(params.cap)]
            for i in range(0, len(present), args.per_process):
                ids = present[i:i + args.per_process]
                who = ["--id", str(ids[0])] if len(ids) == 1 else ["--ids", ",".join(map(str, ids))]
                procs.start(f"camnode-{ids[0]}", _node_argv("camnode.node", *who, *connect, *common,
                                                             *cam_args, *floor))
            coord_args = [] if args.deadline_ms is None else ["--deadline-ms", repr(args.deadline_ms)]
            procs.start("coordinator", _node_argv(
                "coordinator.node", *connect, *common, "--cost", params.cost,
                "--first-level", params.first_level, "--exchange", args.exchange, *coord_args,
                "--expect", ",".join(map(str, present)), *floor))
            sim_argv = ["--markers", str(params.markers), "--frames", str(params.frames),
                        "--rate", repr(args.rate), "--seed", str(params.seed), "--pace", args.pace,
                        "--budget-ms", repr(budget_ms),
                        "--rays", str(params.rays), "--cost", params.cost,
                        "--first-level", params.first_level, "--sigma", repr(params.sigma),
                        "--dropout", repr(params.dropout), "--spurious", repr(params.spurious),
                        "--occluders", str(params.occluders), "--pixel-noise", repr(params.pixel_noise),
                        "--expect", ",".join(map(str, present)), "--tree-timeout", repr(args.tree_timeout),
                        "--out", str(sim_out)]
            if params.cap is not None:
                sim_argv += ["--cap", str(params.cap)]
            if args.save_trees:
                sim_argv.append("--save-trees")
            sim_argv += floor
            # The sim outwaits the coordinator's own start-up wait (which may run to the full
            # --startup-timeout when a camera is absent) before it gives up.
            sim_common = [*common[:-1], str(args.startup_timeout + 60)]
            sim = procs.start("sim", _node_argv("sim.node", *connect, *sim_common, *sim_argv))
            startup_s = _await_ready(router, run, present, procs, args.startup_timeout + 60, echo,
                                     t_spawn)
            cpu_ready = time.process_time()
            while True:  # supervise: the sim ends the run; any other death aborts it
                try:
                    sim.proc.wait(timeout=0.5)
                    break
                except subprocess.TimeoutExpired:
                    # Nodes exit 0 on the sim's stop command; any other exit is a death.
                    dead = [c for c in procs.dead() if c is not sim and c.proc.returncode != 0]
                    if dead:
                        raise InputError(  # noqa: B904 — a child's death is the cause
                            f"{dead[0].name} died (exit {dead[0].proc.returncode}); "
                            f"see {out / 'logs' / (dead[0].name + '.log')}")
            if sim.proc.returncode != 0:
                raise InputError(f"sim failed (exit {sim.proc.returncode}); see {out / 'logs' / 'sim.log'}")
        finally:
            procs.stop_all()
        router_cpu_s, router_run_s = time.process_time() - cpu0, time.process_time() - cpu_ready
    result = json.loads(sim_out.read_text())
    p = params.as_dict()
    p["cameras"] = n
    result["params"] = p
    result["run"] = {"id": run, "router": router.endpoint, "embedded_router": args.router is None,
                     "exchange": args.exchange, "per_process": args.per_process,
                     "pace": args.pace, "frames": params.frames, "out": str(out)}
    result["latency"]["launch_startup_s"] = round(startup_s, 3)
    result["latency"]["launch_total_s"] = round(time.monotonic() - t0, 3)
    result["latency"]["cpu_s"] = _cpu_by_role(result["processes"]["cpu_s"])
    result["latency"]["cpu_run_s"] = _cpu_by_role(result["processes"]["cpu_run_s"])
    if args.router is None:
        result["latency"]["cpu_s"]["router"] = round(router_cpu_s, 3)
        result["latency"]["cpu_run_s"]["router"] = round(router_run_s, 3)
    result["latency"]["camnode_rss_mb"] = _camnode_rss(result["processes"]["rss_mb"])
    if absent:
        result["drops"]["absent_cameras"] = sorted(absent)
    (out / "results.json").write_text(json.dumps(result) + "\n")
    _write_csvs(out, result)
    return result


class _External:
    """An external router (e.g. zenohd) in the shape of :class:`EmbeddedRouter`: ``.session`` is
    a client session on it, used only to watch the nodes' liveliness tokens."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = check_endpoint(endpoint)
        self.session: zenoh.Session | None = None

    def __enter__(self) -> _External:
        try:
            self.session = zenoh.open(client_config([self.endpoint], timeout_ms=5000))
        except zenoh.ZError as exc:
            raise InputError(f"cannot reach zenoh router {self.endpoint}: "
                             f"{str(exc).splitlines()[0][:120]}") from None
        return self

    def __exit__(self, *exc: object) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None


def _await_ready(router: Any, run: str, cams: list[int], procs: Processes, timeout: float,
                 echo: bool, t_spawn: float) -> float:
    """Block until every node's ready token is up (liveliness) or a child dies; return the
    seconds since ``t_spawn`` (the first process started)."""
    t0 = time.monotonic()
    presence = Presence(router.session, wire.ready_wildcard(run))
    want = {wire.ready_key(run, "camnode", j) for j in cams} | {wire.ready_key(run, "coordinator", 0)}
    try:
        while True:
            missing = presence.wait_for(want, 1.0)
            if not missing:
                break
            if procs.dead():
                d = procs.dead()[0]
                raise InputError(f"{d.name} exited (code {d.proc.returncode}) during start-up; "
                                 f"see its log in {procs.log_dir}")
            if time.monotonic() - t0 > timeout:
                raise InputError(f"{len(missing)} node(s) not ready after {timeout:.0f} s")
    finally:
        presence.undeclare()
    elapsed = time.monotonic() - t_spawn
    if echo:
        print(f"camsel launch: {len(cams)} camera nodes + coordinator ready in "
              f"{elapsed:.1f} s (since the first process started)", file=sys.stderr)
    return elapsed


def _cpu_by_role(cpu: dict[str, float]) -> dict[str, float]:
    roles: dict[str, float] = {}
    for k, v in cpu.items():
        role = k.split("/")[0]
        roles[role] = round(roles.get(role, 0.0) + v, 3)
    return roles


def _camnode_rss(rss: dict[str, float]) -> float | None:
    vals = [v for k, v in rss.items() if k.startswith("camnode/")]
    return round(max(vals), 1) if vals else None


def _interrupt(signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt  # unwinds launch()'s finally: every child is stopped


def run(args: argparse.Namespace) -> int:
    signal.signal(signal.SIGTERM, _interrupt)
    result = launch(args, echo=not args.json)
    if args.json:
        print(json.dumps({**{k: result[k] for k in SIMULATE_KEYS if k in result},
                          "run": result["run"], "latency": dict(result["latency"]),
                          "deliveries": result["deliveries"], "drops": result["drops"]}))
        return 0
    print(format_levels_table(result).replace("camsel simulate:", "camsel launch:", 1))
    lat = result["latency"]
    print()
    print(f"latency ({lat['pace']}, {lat['rate_hz']:g} Hz requested, sustained "
          f"{lat['sustained_rate_hz']} Hz, clock {lat['clock']}):")
    print(profiling.format_latency(lat, lat["frames"]))
    print(profiling.format_take(lat["take"], lat["budget_ms"]))
    print(profiling.format_split(lat["box"]))
    dv = result["deliveries"]
    print("deliveries per frame: " + ", ".join(
        f"{role} rx {r['rx_per_frame']:g} tx {r['tx_per_frame']:g}"
        for role, r in sorted(dv["by_role"].items()))
        + f"; {dv['total']['bytes_per_frame'] / 1e3:.1f} kB in + out per frame")
    d = result["drops"]
    print(f"drops: {d['total']} payloads, {d['trees_with_missing_cameras']} trees with missing "
          f"cameras {d['missing_cameras'][:10]}, {d['row_disagreements']} row disagreements")
    warning = overload_warning(lat)
    if warning:
        print(warning)
    print(f"results: {args.out}")
    return 0


def overload_warning(lat: dict[str, Any]) -> str | None:
    """One line when a real-time take did not keep its frames (more than 1 % of them without a
    whole tree within the budget), saying what to do about it; None otherwise."""
    take = lat["take"]
    missed = take["total"] - take["kept"]
    if lat.get("pace") != "realtime" or take["total"] == 0 or missed <= 0.01 * take["total"]:
        return None
    return (f"warning: this machine did not keep {lat['rate_hz']:g} Hz within {lat['budget_ms']:g} ms: "
            f"{take['kept']} of {take['total']} frames kept ({take['skipped']} skipped, "
            f"{take['partial']} partial, {take['late']} late, {take['no_tree']} without a tree). "
            "A lower --rate, --per-process K (fewer processes), --cap K (fewer tables) or a larger "
            "--budget-ms lower the load; --pace lockstep gives whole trees at the rate it can sustain.")
