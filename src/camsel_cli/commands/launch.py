"""Run the distributed system on this host: an embedded Zenoh router, N camera nodes, the coordinator
and the sim, each its own OS process (SPEC §10).

It prints the router endpoint and run id (also in DIR/router.json), waits until every node is
ready (liveliness tokens), lets the sim play the take, prints the per-level reconstruction table,
the take (frames kept / partial / late / skipped against the latency budget), the latency per
stage, what the box adds and the projection to one CPU per camera, and the messages per frame by
role; writes results.json, levels.csv, latency.csv and topology.json to --out, and stops every
process it started.

A take is secured unless --insecure: fresh per-role credentials in DIR/auth/ and deny-by-default
access rules on the router (from camsel.topology: each process publishes and subscribes only to its
own keys); what the router refused is counted by user and key in results.json drops.router.

It supervises the take: a camnode or the coordinator that fails is restarted (``--restart``,
``--max-restarts``) while the take goes on without it, and results.json says which frames had
which cameras missing and why (``faults``). Its children die with it, even on SIGKILL. A first
Ctrl-C or SIGTERM stops the take cleanly: the sim reports what was played, and results.json says
the take was cut short (``status``; exit 128 + the signal). A take the sim ended early (a ``stop``
with the take's token; in lock-step, a coordinator that never came back or trees that stopped
coming) is cut short too, exit 1. For the same seed and parameters the
trees and scores equal those of `camsel simulate` whenever every frame is kept (always with
--pace lockstep, where the budget is the tree timeout).

With --rate auto it first finds the highest rate this machine keeps for the configuration (the
search of `camsel capacity`, at most 120 Hz, in --capacity-s seconds; probes in DIR/capacity/),
says on one line which rate it chose and why (also in results.json, run.rate_auto), and plays the
take at it.

On a terminal a bar on stderr shows the frames played, the rate and the ETA: launch subscribes to
the run's `frame` key for it, one more delivery per frame for the router; none with --json,
--no-progress or when stderr is not a terminal.

Examples:
  camsel launch --cameras 20 --markers 300 --rate auto --frames 600 --out results/demo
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
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import zenoh

from camsel import profiling, security, topology, wire
from camsel.clock import CLOCKS, Clock
from camsel.denials import Capture
from camsel.denials import ask as denials_ask
from camsel.denials import summary as refusals
from camsel.drops import drops_by_cause
from camsel.errors import InputError
from camsel.files import write_atomic
from camsel.geometry import Rig, listed
from camsel.process import cores
from camsel.rigio import rig_from_dict, rig_to_dict, save_rig
from camsel.runspec import (
    AUTO_POINTS_WORKERS,
    DEFAULT_BASELINE_FRAMES,
    DEFAULT_STARTUP_TIMEOUT_S,
    DEFAULT_TREE_TIMEOUT_S,
    FILE_NAME,
    RECONSTRUCT,
    points_workers_for,
)
from camsel.runtime import LINK_LOST, PARENT_ENV, Presence
from camsel.spawner import Forked, Spawner
from camsel.spawner import available as spawner_available
from camsel.zconf import LEASE_MS, EmbeddedRouter, check_endpoint, client_config, open_error
from camsel_cli.commands._checks import (
    FRAMES_FILE,
    RIG_FILE,
    SIM_RESULT,
    TREES_FILE,
    LaunchPlan,
    check_launch,
    check_security_options,
    prepare_out,
)
from camsel_cli.commands._params import add_run_arguments, check_rig
from camsel_cli.fault_events import event_lines
from camsel_cli.progress import TakeProgress
from camsel_cli.progress import enabled as progress_enabled
from camsel_cli.runfolder import ROUTER_JSON
from sim.pacing import SILENT_WAITS
from sim.simulate import format_levels_table

HELP = "run the distributed system: embedded Zenoh router, camera nodes, coordinator, sim"
SIM_REPORT_S = 30.0  # after a stop signal, how long the sim may take to collect and write results
STREAMS = {"frames": FRAMES_FILE, "trees": TREES_FILE}  # the sim's per-frame files
# What a node process imports: preloaded by the spawner that forks them (camsel.spawner).
NODE_MODULES = ["numpy", "zenoh", "camnode.node", "coordinator.node", "sim.node"]
INLINE_FRAMES = 10_000  # takes up to this long get them copied into results.json
SIMULATE_KEYS = ("params", "reconstructable", "levels", "all_pairs_ray_comparisons",
                 "group_comparisons", "all_pairs_group_comparisons", "frames", "motion",
                 "reconstruction", "c3d")
AUTO = "auto"  # --rate auto: the capacity search's rate (camsel_cli.commands.capacity.choose_rate)


def _or_auto(convert: Any, what: str) -> Any:
    """An argparse type: ``auto``, or ``convert(text)`` (``what``: what a number stands for)."""
    def parse(text: str) -> Any:
        if text.strip().lower() == AUTO:
            return AUTO
        try:
            return convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of {what} or 'auto', got "
                                             f"{text!r}") from None
    return parse


_rate_or_auto = _or_auto(float, "Hz")  # --rate
_workers_or_auto = _or_auto(int, "processes")  # --points-workers


def _rate_takes_auto(p: argparse.ArgumentParser) -> None:
    """launch's --rate also takes ``auto``."""
    for action in p._actions:
        if action.dest == "rate":
            action.type = _rate_or_auto
            action.help = ("frame rate in Hz, > 0, or auto: first find the highest rate this "
                           "machine keeps for this configuration (camsel capacity, at most 120 Hz, "
                           "--capacity-s) and play at it; a --markers-from take without "
                           "--markers-loop only at rates where it lasts --frames (default: the "
                           "take's own with --markers-from, else 120)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p)
    _rate_takes_auto(p)
    g = p.add_argument_group("distributed run")
    _add_timing_arguments(g)
    g.add_argument("--absent", default=None, metavar="IDS",
                   help="camera ids NOT to start (a failed camera); the run goes on without them")
    g.add_argument("--restart", choices=("never", "on-failure"), default="on-failure",
                   help="restart a camnode or the coordinator that fails during the take "
                        "(default on-failure); the take goes on without it meanwhile")
    g.add_argument("--max-restarts", type=int, default=3, metavar="K",
                   help="restarts per process at most, 0..1000 (default 3)")
    g.add_argument("--router", default=None, metavar="ENDPOINT",
                   help="use this Zenoh router (e.g. a zenohd) instead of the embedded one, with "
                        "the credentials it was started with (--auth-dir) or --insecure; it must "
                        "answer within 2 s, checked before anything is written")
    g.add_argument("--run-id", default=None, help="run id of the keys camsel/<run>/ (default random)")
    g.add_argument("--out", default=None, metavar="DIR",
                   help="directory for results, logs and the rig (default results/launch-<run>); "
                        "a previous run's outputs in it move to DIR/previous/ before the start")
    g.add_argument("--save-trees", action="store_true",
                   help="write every tree to DIR/trees.jsonl (and into results.json for "
                        f"takes of up to {INLINE_FRAMES} frames)")
    g.add_argument("--capacity-s", type=float, default=90.0, metavar="S",
                   help="seconds the capacity search may take (with --rate auto; default 90)")
    profiling.add_history_argument(g)
    g.add_argument("--floor", action="store_true",
                   help="bus floor: same processes, keys and message sizes, all compute removed")
    _add_reconstruct_arguments(g)
    g.add_argument("--clock", choices=CLOCKS, default="monotonic",
                   help="stamp clock of every node: monotonic (one host, the default) or wall "
                        "(across hosts, clocks synchronised by NTP/PTP)")
    g.add_argument("--prepare", action="store_true",
                   help="check every input, write DIR/rig.json and DIR/run.json (the run's "
                        "description every node reads) and start nothing: the files of a "
                        "multi-host run, see deploy/README.md")
    g.add_argument("--insecure", action="store_true",
                   help="an open take: no credentials, no access control, anyone who reaches the "
                        "router may read and send any key of the run. By default every node "
                        "authenticates to the embedded router (fresh per-role passwords in "
                        "DIR/auth/, mode 0600) and may publish and subscribe only to its own keys "
                        "(rules from camsel topology; refusals counted in results.json drops)")
    g.add_argument("--secure", action="store_true",
                   help="the default (kept so that older command lines still work)")
    g.add_argument("--auth-dir", default=None, metavar="DIR",
                   help="with --router: the run's credentials the router was started with "
                        "(camsel secure; camsel router --auth-dir DIR); --run-id their run")
    g.add_argument("--tls", action="store_true",
                   help="TLS links too (tls/127.0.0.1, a certificate made for the run with "
                        "openssl): the traffic is encrypted; not with --insecure")
    g.add_argument("--view", action="store_true",
                   help="serve the live view of the take (camsel view) from this process on "
                        "127.0.0.1, its address on stderr (it reads the take as the operator)")
    g.add_argument("--view-port", type=int, default=0, metavar="P",
                   help="port of --view (default: a free one)")


def _add_reconstruct_arguments(g: Any) -> None:
    """--reconstruct, its baselines and where the coordinator matches."""
    g.add_argument("--reconstruct", "--match", choices=RECONSTRUCT, default="off",
                   help="(or --match, simulate's name) rebuild the markers in 3D during the take "
                        "(SPEC 9b): the cameras' blobs ride on their rows (rows that carry only "
                        "them where the tree is static or reused), the coordinator matches their "
                        "rays along each tree (geometry, or identity: im_overlap's labels "
                        "propose, geometry confirms) "
                        "and publishes each frame's points on camsel/<run>/points; results.json "
                        "gets reconstruction (the tree's points scored), DIR gets truth.c3d and "
                        "markers.c3d. Default off: the matching is CPU in the coordinator every "
                        "frame (its own thread, after each tree; N=20, M=300 on a shared 2-core box: "
                        "coordinator 3 -> 22 ms CPU a frame, lock-step 63 -> 28 Hz, at 30 Hz "
                        "142-145 -> 98-132 of 150 frames kept). Lock-step gives every frame's "
                        "points; real time matches one frame at a time and, of the frames that "
                        "come meanwhile, only the newest (the others' points are shed, counted); "
                        "--rate auto keeps a rate only if its frames get their points")
    g.add_argument("--baseline-frames", type=int, default=DEFAULT_BASELINE_FRAMES, metavar="K",
                   help="with --reconstruct: on K frames (evenly spaced; default "
                        f"{DEFAULT_BASELINE_FRAMES}; 0: none), after the take and on the same "
                        "images, the sim runs all camera pairs, the oracle and the tree level by "
                        "level as `camsel simulate` does; all pairs takes ~0.2 s a frame at N = 20, "
                        "M = 300, growing as cameras³ × markers: not run where over 30 s a frame "
                        "(N = 100, M = 300: ~25 s) nor past 120 s in all")
    g.add_argument("--points-workers", type=_workers_or_auto, default=AUTO, metavar="P",
                   help="with --reconstruct: the coordinator matches in P processes of its own, up "
                        "to P frames at a time (the same points; each process imports numpy at "
                        "start-up, ~0.5 s); 0: one thread of the coordinator, one frame at a time, "
                        "so one core caps the rate whose frames all get their points; default "
                        f"auto: in real time one process per core of the coordinator's host, at "
                        f"most {AUTO_POINTS_WORKERS} (on a 2-core VM, N = 20, M = 300: every frame "
                        "got its points up to 50 Hz, against 36 Hz with the thread), in lock-step 0")


def _add_timing_arguments(g: Any) -> None:
    """Pace, processes per camnode, exchange and the frame's deadlines after its due time."""
    g.add_argument("--pace", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime: frame t due at t0 + t/rate; lockstep: next frame when the tree "
                        "is in (for runs larger than the machine plays in real time)")
    g.add_argument("--per-process", type=int, default=1, metavar="K",
                   help="camera nodes hosted per camnode process, >= 1 (default 1: one process each; "
                        "a router here accepts about 340 processes, launch says which K fits)")
    g.add_argument("--budget-ms", type=float, default=None,
                   help="latency budget: a frame's tree is kept if whole within this long of the "
                        "frame's due time, > 0 (default 3 frame periods; lockstep: the tree timeout)")
    g.add_argument("--exchange", choices=("auto", "mesh", "forward"), default="auto",
                   help="how neighbour tables reach a camera: mesh (from each neighbour process "
                        "directly) or forward (the coordinator relays one bundle per frame to each "
                        "process that needs other processes' tables: fewer wake-ups per frame "
                        "with many processes); auto (the default): mesh up to "
                        f"{topology.MESH_MAX_PROCESSES} camnode processes, forward above, as "
                        "measured in bench/README.md; both give the same trees")
    g.add_argument("--deadline-ms", type=float, default=None,
                   help="coordinator builds the tree this long after the frame's due time with "
                        "the rows in by then, > 0 and at most the budget (default 0.85 × the budget)")
    g.add_argument("--table-wait-ms", type=float, default=None,
                   help="a camera sends partial rows this long after the frame's due time, >= 0 and "
                        "below the deadline (default 0.75 × the budget; with --deadline-ms alone, "
                        "0.75/0.85 of it)")
    g.add_argument("--relay-wait-ms", type=float, default=None,
                   help="forward exchange: the coordinator sends each camera process its bundle "
                        "of neighbour tables this long after the frame's due time with the tables "
                        "it has (at once when all are in), >= 0 and below the table wait (default "
                        "0.4 × the budget)")
    g.add_argument("--startup-timeout", type=float, default=DEFAULT_STARTUP_TIMEOUT_S,
                   help="seconds to wait for every node to be ready, > 0 (default "
                        f"{DEFAULT_STARTUP_TIMEOUT_S:g})")
    g.add_argument("--spawn", choices=("fork", "exec"), default="fork",
                   help="how node processes start: fork (the default, Linux: as forks of one "
                        "process that imported numpy, zenoh and the node modules once, about 0.3 s "
                        "of CPU less per process; that process is itself a fork of launch, made "
                        "before the router starts, when launch runs one thread) or exec (a new "
                        "Python interpreter each; the default elsewhere)")
    g.add_argument("--tree-timeout", type=float, default=DEFAULT_TREE_TIMEOUT_S,
                   help=f"lockstep: seconds the sim waits for a tree before it sends the next "
                        f"frame, the lockstep budget, > 0 (default {DEFAULT_TREE_TIMEOUT_S:g}); 3 "
                        "such waits in a row with no tree at all end the take, cut short (exit 1, "
                        "the rest skipped as no_trees)")


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | Forked
    log: Any
    restarts: int = 0
    handled: bool = False  # its exit has been seen by the supervisor


class Processes:
    """The children of one launch; each in its own process group so it can be stopped whole.

    Every child gets ``CAMSEL_PARENT_PID`` so that it dies with this process, even if this one
    is killed with SIGKILL (camsel.runtime.die_with_parent).
    """

    def __init__(self, log_dir: Path, hosted: dict[str, tuple[list[int], str]] | None = None,
                 spawn: str = "fork") -> None:
        self.log_dir = log_dir
        self.children: list[Child] = []
        self.hosted = hosted or {}  # camnode process → its camera ids and their labels (id, name)
        self.env = {**os.environ, PARENT_ENV: str(os.getpid())}
        self.spawner: Spawner | None = None
        if spawn == "fork" and spawner_available():
            self._spawner_log = open(log_dir / "spawner.log", "w")  # noqa: SIM115 — stop_all
            self.spawner = Spawner(NODE_MODULES, self.env, self._spawner_log)

    def __enter__(self) -> Processes:
        return self

    def __exit__(self, *exc: object) -> None:
        self._close_spawner()  # (stop_all has, unless what came after this failed to start)

    def _close_spawner(self) -> None:
        if self.spawner is not None and not self._spawner_log.closed:
            self.spawner.close()
            self._spawner_log.close()

    def _spawn(self, argv: list[str], log: Any) -> subprocess.Popen | Forked:
        if self.spawner is not None and argv[1:2] == ["-m"]:
            return self.spawner.spawn(argv[2:], log)
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=self.env)

    def _write_pids(self) -> None:
        # pids.json: so a user (or a test) can see exactly which processes this launch owns.
        own = {} if self.spawner is None else {"spawner": self.spawner.proc.pid}
        write_atomic(self.log_dir.parent / "pids.json", json.dumps(
            {**own, **{c.name: c.proc.pid for c in self.children}}, indent=1) + "\n")

    def start(self, name: str, argv: list[str]) -> Child:
        log = open(self.log_dir / f"{name}.log", "w")  # noqa: SIM115 — closed in stop_all
        child = Child(name, argv, self._spawn(argv, log), log)
        self.children.append(child)
        self._write_pids()
        return child

    def restart(self, child: Child) -> None:
        """Start ``child`` again with the same arguments, its log continued."""
        child.log.write(f"--- camsel launch: exited with {child.proc.returncode}; restart "
                        f"{child.restarts + 1} ---\n")
        child.log.flush()
        child.proc = self._spawn(child.argv, child.log)
        child.restarts += 1
        child.handled = False
        self._write_pids()

    def dead(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is not None]

    def signal(self, child: Child, sig: int) -> None:
        if child.proc.poll() is None:
            try:
                os.killpg(child.proc.pid, sig)
            except ProcessLookupError:
                pass

    def stop_all(self, grace_s: float = 5.0) -> None:
        """Let children exit on their own (they got the stop command), then TERM, then KILL."""
        deadline = time.monotonic() + grace_s
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            for c in self.children:
                if sig is not None:
                    self.signal(c, sig)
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
        self._close_spawner()


def _reconstruction_text(rec: dict[str, Any], rays: int) -> str:
    """The take's points over every frame, then the baselines' table on the frames they ran on
    (sim.points), both as `camsel simulate` prints its one table."""
    from sim.reconstruct import format_reconstruction

    whole = format_reconstruction({**rec, "tree": {**rec["tree"], "by_level": []}},
                                  rays).splitlines()
    table = whole[:whole.index("", 2)]  # title, blank, the table; not its legend
    table = [line for line in table if not line.startswith(("all pairs", "oracle"))]
    b = rec.get("baselines")
    if b is None:
        return "\n".join([*table, "", "(no baselines: --baseline-frames 0; camsel simulate with "
                           "the same seed runs all pairs and the oracle on the same images)"])
    same = format_reconstruction(
        {"mode": rec["mode"], "frames": b["frames"], "all_pairs": rec["all_pairs"],
         "oracle": rec["oracle"], "tree": {**b["tree"], "by_level": rec["tree"]["by_level"]}},
        rays).splitlines()
    return "\n".join([*table, "", f"after the take, on {b['frames']} of its frames (every "
                       f"{b['every']}), on the same images: the tree level by level, all camera "
                       "pairs and the oracle", *same[1:]])


def _exit_text(code: int) -> str:
    return f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit {code}"


def _inline_streams(out: Path, result: dict[str, Any], frames: int) -> None:
    """Per-frame scores and trees, which the sim streams to DIR/frames.jsonl and trees.jsonl:
    into the result (``frames`` sorted by frame, as simulate gives them; ``trees`` one per frame,
    None where none came) for takes of up to INLINE_FRAMES frames; for longer ones the result
    names the files instead (``frames_file``, ``trees_file``)."""
    for key, name in STREAMS.items():
        path = out / name
        if not path.is_file():
            continue
        if frames > INLINE_FRAMES:
            result[f"{key}_file"] = name
            continue
        lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        if key == "frames":
            if frames > 1:  # simulate's rule: per-frame scores of takes of several frames
                result["frames"] = sorted(lines, key=lambda e: e["frame"])
                _frames_baselines(result)
        else:
            trees: list[Any] = [None] * frames
            for e in lines:
                trees[e["frame"]] = e["tree"]
            result["trees"] = trees


def _frames_baselines(result: dict[str, Any]) -> None:
    """The baselines run after the take (``reconstruction.baselines.by_frame``) into the
    ``reconstruction`` of their frames' entries, whose lines were written with them null: a frame
    they ran on then has all three parts, as simulate's frames do. A frame whose points never
    came keeps null (its baselines stay in ``by_frame``)."""
    rec = result.get("reconstruction")
    by_frame = (rec.get("baselines") or {}).get("by_frame") if isinstance(rec, dict) else None
    if not by_frame:
        return
    entries = {e["frame"]: e for e in result["frames"]}
    for b in by_frame:
        own = entries.get(b["frame"], {}).get("reconstruction")
        if isinstance(own, dict):
            own["all_pairs"], own["oracle"] = b["all_pairs"], b["oracle"]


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


def _choose_rate(args: argparse.Namespace, echo: bool) -> dict[str, Any]:
    """--rate auto: the capacity search's rate, written to ``args.rate``; what it found."""
    from camsel_cli.commands.capacity import choose_rate

    return choose_rate(args, echo)


def check_run(args: argparse.Namespace) -> LaunchPlan:
    """Check every input, the rig, --out, the process count and the memory before anything is
    started or written (camsel_cli.commands._checks)."""
    plan = check_launch(args)
    check_rig(plan.rig, plan.params.rig or "the generated rig", args.strict)
    return plan


def write_run(args: argparse.Namespace, plan: LaunchPlan | None = None) -> tuple[LaunchPlan, Path]:
    """Once every input is checked (``plan``, else :func:`check_run` now), move a reused --out's
    old outputs aside and write DIR/rig.json and the run's description DIR/run.json, which
    every node reads (its command line says only what differs per process). Returns the plan
    and run.json's path."""
    plan = plan if plan is not None else check_run(args)
    prepare_out(plan.out)
    args.out = str(plan.out)  # the summary names where the results went
    args.take_started = True  # DIR is this take's now (--record of a failed take reads it)
    save_rig(plan.rig, plan.out / RIG_FILE)
    return plan, plan.spec.save(plan.out / FILE_NAME)


def prepare(args: argparse.Namespace) -> int:
    """--prepare: the run's one self-contained file (its rig inside) for a multi-host run, and
    DIR/rig.json beside it for people; nothing started (deploy/README.md)."""
    plan, spec_path = write_run(args)
    replace(plan.spec, rig=rig_to_dict(plan.rig)).save(spec_path)
    print(f"camsel launch: run {plan.run}: wrote {spec_path} ({len(plan.present)} cameras, its rig "
          f"included, {plan.params.frames} frames, budget {plan.budget_ms:g} ms, clock "
          f"{plan.spec.clock}); copy it to every host and start each host's share with "
          f"deploy/run-host.sh --spec FILE", file=sys.stderr)
    return 0


def _reachable(args: argparse.Namespace) -> None:
    """InputError (one line) unless the options of an external router agree and it answers
    within :data:`REACH_MS` (with the operator's credentials of --auth-dir, if given)."""
    check_security_options(args)
    auth = None if args.auth_dir is None else security.credentials_file(args.auth_dir,
                                                                          security.OPERATOR)
    try:
        zenoh.open(client_config([args.router], timeout_ms=REACH_MS, auth_file=auth)).close()
    except zenoh.ZError as exc:
        raise open_error(args.router, exc, auth is not None) from None


def _checked_and_written(args: argparse.Namespace
                         ) -> tuple[_External | None, LaunchPlan, Path, dict[str, Path] | None]:
    """Every check first (the options, and an external router reachable with the run id free on
    it), then the run's files and credentials: ``(external router session or None, plan,
    run.json, credentials by user or None)``."""
    plan = check_run(args)
    external = None if args.router is None else _External(args.router, plan).__enter__()
    try:
        plan, spec_path = write_run(args, plan)
        return external, plan, spec_path, _credentials(args, plan)
    except BaseException:
        if external is not None:
            external.__exit__()
        raise


def launch(args: argparse.Namespace, echo: bool = True, report: bool = True) -> dict[str, Any]:
    """Run the distributed system for parsed ``args``; return the sim's full result. With
    --rate auto, the capacity search runs first and ``args.rate`` becomes its rate; ``report``
    False: no report.html (the capacity's probes)."""
    if args.rate == AUTO and args.router is not None:
        _reachable(args)  # before the search, whose probes write DIR/capacity/
    auto = _choose_rate(args, echo) if args.rate == AUTO else None
    external, plan, spec_path, auth = _checked_and_written(args)
    params, rig, run, out, present = plan.params, plan.rig, plan.run, plan.out, plan.present
    n, absent = rig.n_cameras, set(plan.absent)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    # The embedded router's CPU over the run (this process otherwise only waits): role "router".
    cpu0 = cpu_ready = time.process_time()
    exits: list[dict[str, Any]] = []  # children that failed during the take, and what was done
    interrupt = Interrupt()

    refused = Capture() if auth is not None and external is None else nullcontext(None)
    # The processes before the router: their spawner is then a fork of this process, which has
    # one thread until zenoh's runtime starts (camsel.spawner.Spawner).
    hosted = {f"camnode-{ids[0]}": (ids, rig.camera_labels(ids)) for ids in plan.groups}
    with Processes(out / "logs", hosted, getattr(args, "spawn", "fork")) as procs, refused as denials, \
            external or EmbeddedRouter(auth_dir=out / "auth" if auth else None, tls=args.tls) as router:
        _announce(router.endpoint, args, plan, echo, auth)
        view = _start_view(args, router.endpoint, run, out,
                           None if auth is None else auth[security.OPERATOR])
        t_spawn = time.monotonic()  # start-up runs from the first process spawned to all ready
        sim_out = out / SIM_RESULT  # a reused --out's older one is in DIR/previous/ (prepare_out)
        try:
            sim = _start_nodes(procs, plan.groups, spec_path, router.endpoint, auth)
            startup_s = _await_ready(router, run, present, procs, args.startup_timeout + 60, echo,
                                     t_spawn, interrupt)
            cpu_ready = time.process_time()
            with TakeProgress(router.session, run, params.frames, progress_enabled(args),
                              f"camsel launch {run}"):
                status, reason = _supervise(procs, sim, args, exits, interrupt, echo)
        except _CutShort:
            status, reason = "cut_short", f"interrupted by {interrupt.name} during start-up"
        finally:
            procs.stop_all()
            if view is not None:
                view.close()
            interrupt.restore()
        router_cpu_s, router_run_s = time.process_time() - cpu0, time.process_time() - cpu_ready
        asked = denials_ask(router.session, run) if external is not None and auth else None
    # What the router refused: the embedded one's counted here, a camsel router's asked for.
    refused_counts = denials.as_dict() if denials is not None else asked
    p = {**params.as_dict(), "cameras": n}
    run_info = _run_info(args, plan, router.endpoint, auth is not None, auto)
    restarts = {c.name: c.restarts for c in procs.children if c.restarts}
    if status == "failed" or not sim_out.is_file():
        # No take to report: say so in results.json, so nothing older looks current.
        write_atomic(out / "results.json", json.dumps(
            {"status": status if status != "complete" else "failed", "reason": reason,
             "params": p, "run": run_info, "faults": {"exits": exits, "restarts": restarts},
             **({} if refused_counts is None else {"drops": {"router": refused_counts}})}) + "\n")
        if status == "cut_short":
            raise CutShort(interrupt.signum, reason)
        raise InputError(f"{reason}; see {out / 'logs'}")
    result = json.loads(sim_out.read_text())
    _inline_streams(out, result, params.frames)
    status, reason = _ended_early(result, params.frames, status, reason)
    result["status"], result["reason"] = status, reason
    result["faults"] = {**result.get("faults", {}), "exits": exits, "restarts": restarts}
    result["params"] = p
    result["run"] = run_info
    router_cpu = (router_cpu_s, router_run_s) if args.router is None else None
    _add_launch_figures(result, round(startup_s, 3), round(time.monotonic() - t0, 3), router_cpu)
    if absent:
        result["drops"]["absent_cameras"] = sorted(absent)
    if refused_counts is not None:  # what the router's access control refused, and whose
        result["drops"]["router"] = refused_counts
    _write_results(out, result, report)
    if status == "cut_short":
        raise CutShort(interrupt.signum, reason, result)
    return result


def _ended_early(result: dict[str, Any], frames: int, status: str, reason: str | None
                 ) -> tuple[str, str | None]:
    """A take the sim ended before its last frame, with no signal here, is cut short (exit 1), and
    the reason says where and why: a stop with the take's token (its frames skipped as
    ``stopped``), lock-step's trees that stopped coming (``no_trees``) or a coordinator that never
    came back (``coordinator_lost``). Its frames played are scored as any take's; a script tells
    it from a whole take by the exit code."""
    if status != "complete":
        return status, reason
    skipped = result["latency"]["take"].get("skipped_by_reason", {})
    faults = result.get("faults", {})
    if skipped.get("stopped"):
        n = skipped["stopped"]
        return "cut_short", (f"stopped by a control message at frame {frames - n} "
                             f"({n} frames not played)")
    if skipped.get("no_trees"):
        n = skipped["no_trees"]
        return "cut_short", (f"no tree came back for {SILENT_WAITS} tree timeouts in a row with "
                             f"the coordinator up: the take ended at frame {frames - n} "
                             f"({n} frames not played)")
    if faults.get("coordinator_lost"):
        n = faults.get("frames_without_coordinator", 0)
        return "cut_short", ("the coordinator went down and did not come back within the start-up "
                             f"timeout ({n} frames not played)")
    return status, reason


def _add_launch_figures(result: dict[str, Any], startup_s: float, total_s: float,
                        router_cpu: tuple[float, float] | None) -> None:
    """results.json latency: launch's start-up and total time (s), CPU by role (the embedded
    router's, this process's, as ``router``: its whole life and after ready), camnode RSS."""
    lat = result["latency"]
    lat["launch_startup_s"], lat["launch_total_s"] = startup_s, total_s
    lat["cpu_s"] = _cpu_by_role(result["processes"]["cpu_s"])
    lat["cpu_run_s"] = _cpu_by_role(result["processes"]["cpu_run_s"])
    if router_cpu is not None:
        lat["cpu_s"]["router"], lat["cpu_run_s"]["router"] = (round(c, 3) for c in router_cpu)
    lat["camnode_rss_mb"] = _camnode_rss(result["processes"]["rss_mb"])


def _run_info(args: argparse.Namespace, plan: LaunchPlan, endpoint: str, secured: bool,
              auto: dict[str, Any] | None) -> dict[str, Any]:
    """results.json ``run``: the run id, its router, whether it was secured, how it ran."""
    return {"id": plan.run, "router": endpoint, "embedded_router": args.router is None,
            "secured": secured, "exchange": args.exchange, "per_process": args.per_process,
            "pace": args.pace, "frames": plan.params.frames, "out": str(plan.out),
            **({"rate_auto": auto} if auto else {})}


def _write_results(out: Path, result: dict[str, Any], report: bool) -> None:
    """results.json, levels.csv, latency.csv and (``report``) report.html, whose failure is a
    warning: the report is a view of the take, not the take."""
    write_atomic(out / "results.json", json.dumps(result) + "\n")
    _write_csvs(out, result)
    try:
        if report:
            from camsel_cli.commands.report import write_report
            write_report(out)
    except Exception as exc:  # noqa: BLE001
        print(f"camsel launch: warning: no report.html ({exc})", file=sys.stderr)


def _credentials(args: argparse.Namespace, plan: LaunchPlan) -> dict[str, Path] | None:
    """``{user: credentials file}`` of a secured take, None for --insecure: fresh per-role
    credentials and ACL in DIR/auth/ for the embedded router (camsel.security), or the ones an
    external router was started with (--auth-dir, checked)."""
    if args.insecure:
        return None
    if plan.auth is not None:
        return plan.auth
    return security.generate(plan.out / "auth", plan.run, plan.groups, args.exchange,
                             ["127.0.0.1"] if args.tls else None)


def _announce(endpoint: str, args: argparse.Namespace, plan: LaunchPlan, echo: bool,
              auth: dict[str, Path] | None) -> None:
    """DIR/router.json (the endpoint, run id and, on a secured take, the operator's credentials
    file, for an outside client such as camsel view), DIR/topology.json (the run's keys, who
    sends and who receives them: camsel.topology), and one line on stderr."""
    out, run = plan.out, plan.run
    operator = None if auth is None else str(auth[security.OPERATOR].resolve())
    write_atomic(out / ROUTER_JSON, json.dumps(
        {"endpoint": endpoint, "run": run, "embedded": args.router is None,
         "secured": auth is not None, "auth": operator}) + "\n")
    routes = topology.as_dicts(args.exchange)
    for r in routes:
        r["key"] = f"{wire.PREFIX}/{run}/{r['key']}"
    write_atomic(out / "topology.json", json.dumps(routes, indent=1) + "\n")
    if echo:
        print(f"camsel launch: run {run} on zenoh router {endpoint} "
              f"({'embedded' if args.router is None else 'external'}, "
              f"{'open: --insecure' if auth is None else 'secured'}), {plan.params.frames} frames, "
              f"exchange {args.exchange}, budget {plan.budget_ms:g} ms", file=sys.stderr)


def _start_nodes(procs: Processes, groups: list[list[int]], spec_path: Path, endpoint: str,
                 auth: dict[str, Path] | None) -> Child:
    """Every camnode process (its cameras ``groups[i]``), the coordinator and the sim, each with
    only ``--spec`` and what differs per process (router, cameras, credentials); the sim's child."""
    def node(module: str, user: str, *who: str) -> list[str]:
        return [sys.executable, "-m", module, "--spec", str(spec_path), "--connect", endpoint, *who,
                *([] if auth is None else ["--auth", str(auth[user])])]

    for ids in groups:
        who = ["--id", str(ids[0])] if len(ids) == 1 else ["--ids", ",".join(map(str, ids))]
        procs.start(f"camnode-{ids[0]}", node("camnode.node", security.camnode_user(ids[0]), *who))
    procs.start("coordinator", node("coordinator.node", "coordinator"))
    return procs.start("sim", node("sim.node", "sim"))


def _start_view(args: argparse.Namespace, endpoint: str, run: str, out: Path,
                auth_file: Path | None) -> Any:
    """With --view: the live view of this take served from a thread here (camsel_cli.view.InProcess);
    on a secured router it reads the run as the operator (``auth_file``)."""
    if not args.view:
        return None
    from camsel_cli.view import InProcess  # starlette and uvicorn only when asked for

    view = InProcess(endpoint, run, args.view_port, out / "takes", auth_file=auth_file,
                     clock=Clock(args.clock))
    print(f"camsel launch: live view {view.url}", file=sys.stderr, flush=True)
    return view


class CutShort(KeyboardInterrupt):
    """The take was stopped by a signal; results.json says so (``result``: what was played)."""

    def __init__(self, signum: int, reason: str | None, result: dict[str, Any] | None = None
                 ) -> None:
        super().__init__(reason)
        self.signum, self.reason, self.result = signum, reason, result


class _CutShort(Exception):
    """A signal arrived during start-up (internal to launch())."""


class Interrupt:
    """SIGTERM / SIGINT while a take runs: the first asks for a clean stop (the sim stops
    playing, collects the reports and writes what was played); a second one stops at once."""

    def __init__(self) -> None:
        self.signum = 0
        self._previous = {s: signal.signal(s, self._handle) for s in (signal.SIGTERM, signal.SIGINT)}

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum else "nothing"

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.signum:
            raise KeyboardInterrupt  # a second signal: unwind now (every child is still stopped)
        self.signum = signum

    def restore(self) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)


def _supervise(procs: Processes, sim: Child, args: argparse.Namespace, exits: list[dict],
               interrupt: Interrupt, echo: bool) -> tuple[str, str | None]:
    """Watch the children until the sim ends the take; restart a camnode or the coordinator
    that fails (``--restart``); on a signal, have the sim stop and write what it has. Returns the
    take's status ("complete", "cut_short" or "failed") and why."""
    t0 = time.monotonic()
    sim_deadline = None
    while True:
        if interrupt.signum and sim_deadline is None:
            procs.signal(sim, signal.SIGTERM)  # the sim stops playing and reports what it played
            sim_deadline = time.monotonic() + SIM_REPORT_S
        try:
            sim.proc.wait(timeout=0.2)
            break
        except subprocess.TimeoutExpired:
            if sim_deadline is not None and time.monotonic() > sim_deadline:
                procs.signal(sim, signal.SIGKILL)
                sim.proc.wait()
                break
        for c in procs.children:
            if c is sim or c.handled or c.proc.poll() is None:
                continue
            c.handled = True
            code = c.proc.returncode
            if code == 0:  # a node stops with 0 only when told to (control stop)
                continue
            restart = (args.restart == "on-failure" and c.restarts < args.max_restarts
                       and not interrupt.signum)
            ids, labels = procs.hosted.get(c.name, ([], ""))
            exits.append({"node": c.name, "exit": code, "t_s": round(time.monotonic() - t0, 3),
                          "restarted": restart, **({"cameras": ids} if ids else {})})
            if echo:
                hosts = f" (camera {labels})" if labels else ""
                print(f"camsel launch: {c.name}{hosts} {_exit_text(code)}; " + (
                    f"restarting it ({c.restarts + 1} of {args.max_restarts})" if restart else
                    "not restarted (--restart never)" if args.restart == "never" else
                    f"not restarted (--max-restarts {args.max_restarts} reached)"),
                    file=sys.stderr)
            if restart:
                procs.restart(c)
    if interrupt.signum:
        return "cut_short", f"interrupted by {interrupt.name}"
    if sim.proc.returncode != 0:
        return "failed", f"sim failed ({_exit_text(sim.proc.returncode)})"
    return "complete", None


def _refuse_run_in_use(session: zenoh.Session, run: str, endpoint: str) -> None:
    """InputError if any node of run ``run`` is already on this router (its liveliness tokens):
    two takes with one run id would read each other's frames."""
    for reply in session.liveliness().get(wire.run_wildcard(run), timeout=2.0):
        if reply.ok is not None:
            raise InputError(f"run id {run!r} is in use on {endpoint} ({reply.ok.key_expr} is "
                             "up): give another --run-id")


REACH_MS = 2_000  # an external router that has not answered by then is refused


class _External:
    """An external router (e.g. zenohd) in the shape of :class:`EmbeddedRouter`: ``.session`` is
    a client session on it (the operator's, on a secured take), used only to watch the nodes'
    liveliness tokens. Entering it checks that the router answers within :data:`REACH_MS` and
    that no node of the run is on it yet."""

    def __init__(self, endpoint: str, plan: LaunchPlan) -> None:
        self.endpoint = check_endpoint(endpoint)
        self.run = plan.run
        self.auth = None if plan.auth is None else plan.auth[security.OPERATOR]
        self.session: zenoh.Session | None = None

    def __enter__(self) -> _External:
        if self.session is not None:  # entered once already (launch checks it before writing)
            return self
        try:
            self.session = zenoh.open(client_config([self.endpoint], timeout_ms=REACH_MS,
                                                    auth_file=self.auth))
        except zenoh.ZError as exc:
            raise open_error(self.endpoint, exc, self.auth is not None) from None
        try:
            _refuse_run_in_use(self.session, self.run, self.endpoint)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None


def _await_ready(router: Any, run: str, cams: list[int], procs: Processes, timeout: float,
                 echo: bool, t_spawn: float, interrupt: Interrupt) -> float:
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
            if interrupt.signum:
                raise _CutShort
            if procs.dead():
                d = procs.dead()[0]
                hosts = procs.hosted.get(d.name, ([], ""))[1]
                raise InputError(f"{d.name}{f' (camera {hosts})' if hosts else ''} exited (code "
                                 f"{d.proc.returncode}) during start-up; "
                                 f"see its log in {procs.log_dir}")
            if time.monotonic() - t0 > timeout:
                raise InputError(f"{len(missing)} node(s) not ready after {timeout:.0f} s: "
                                 f"{_not_ready(set(missing), run, procs)}"
                                 f"{_links_lost(procs)}")
    finally:
        presence.undeclare()
    elapsed = time.monotonic() - t_spawn
    if echo:
        print(f"camsel launch: {len(cams)} camera nodes + coordinator ready in "
              f"{elapsed:.1f} s (since the first process started)", file=sys.stderr)
    return elapsed


def _not_ready(missing: set[str], run: str, procs: Processes) -> str:
    """The processes behind the ready tokens ``missing``, each camnode with its cameras named."""
    names = [f"{name} (camera {labels})" for name, (ids, labels) in procs.hosted.items()
             if any(wire.ready_key(run, "camnode", j) in missing for j in ids)]
    if wire.ready_key(run, "coordinator", 0) in missing:
        names.append("coordinator")
    return listed(names)


def _links_lost(procs: Processes) -> str:
    """What the nodes' logs say of their links to the router during the start-up: "" if none
    went, else how many times and what to do (each loss takes the node's tokens with it, and
    under load they go again before every one is back)."""
    lost = 0
    for log in procs.log_dir.glob("*.log"):
        try:
            lost += log.read_text(errors="replace").count(LINK_LOST)
        except OSError:
            continue
    if not lost:
        return ""
    n, cores = len(procs.hosted) + 2, os.cpu_count() or 1
    return (f"; the nodes' links to the router went {lost} time(s) meanwhile ({n} processes on "
            f"{cores} cores: keep-alives missed the {LEASE_MS / 1e3:g} s lease under the load): "
            "--per-process K "
            "hosts K cameras a process, fewer processes")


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
    """The take (or --prepare's files), then --record's recording of what it played: the whole
    take, or the frames a take cut short or failed played (one line if none)."""
    from camsel_cli.commands import record as record_cmd

    if args.prepare:
        return _take(args)
    if args.record is not None:
        record_cmd.check_path(args.record, "--record")  # refused before the take, not after it
    try:
        code = _take(args)
    except InputError:
        if getattr(args, "take_started", False):  # this take's folder, not an older take's
            record_cmd.record_take(args, args.out, "launch", complete=False)
        raise
    record_cmd.record_take(args, args.out, "launch", complete=code == 0)
    return code


def _take(args: argparse.Namespace) -> int:
    if args.prepare:
        return prepare(args)
    signal.signal(signal.SIGTERM, _interrupt)
    code = 0
    try:
        result = launch(args, echo=not args.json)
    except CutShort as cut:
        print(f"camsel launch: take cut short ({cut.reason}); results: {args.out}", file=sys.stderr)
        code = 128 + cut.signum if cut.signum else 1  # 1: the take ended early, not by a signal
        if cut.result is None:
            return code
        result = cut.result
    if args.json:
        print(json.dumps({**{k: result[k] for k in SIMULATE_KEYS if k in result},
                          "status": result["status"], "run": result["run"],
                          "latency": dict(result["latency"]), "deliveries": result["deliveries"],
                          "drops": result["drops"], "faults": result["faults"],
                          **({"rebuild": result["rebuild"]} if "rebuild" in result else {})}))
        return code
    print(format_levels_table(result).replace("camsel simulate:", "camsel launch:", 1))
    if "reconstruction" in result:  # --reconstruct: the tree's points, and the baselines
        print("\n" + _reconstruction_text(result["reconstruction"], result["params"]["rays"]))
    lat = result["latency"]
    print()
    print(f"latency ({lat['pace']}, {lat['rate_hz']:g} Hz requested, sustained "
          f"{lat['sustained_rate_hz']} Hz, clock {lat['clock']}):")
    print(profiling.format_latency(lat))
    print(profiling.format_take(lat["take"], lat["budget_ms"]))  # the take's one summary
    workers = points_workers_for(getattr(args, "points_workers", 0), args.pace, cores())
    if lat.get("points_round_trip", {}).get("n"):
        pr = lat["points_round_trip"]
        where = (f"{workers} matching processes of the coordinator" if workers else
                 "the coordinator's matching thread")
        print(f"3D points: in at the sim p50 {profiling.ms_text(pr['p50_us'])} ms, p99 "
              f"{profiling.ms_text(pr['p99_us'])} ms after their frame went out ({pr['n']} frames; "
              f"{where}, --points-workers {getattr(args, 'points_workers', 0)})")
    if lat["pace"] == "realtime":
        stopped = profiling.stopped_count(lat["take"])
        print(profiling.format_period(lat["frames"], 1e3 / lat["rate_hz"])
              + (f" ({stopped} of them not played: the take was stopped)" if stopped else ""))
    print(profiling.format_split(lat["box"]))
    dv = result["deliveries"]
    print("deliveries per frame: " + ", ".join(
        f"{role} rx {r['rx_per_frame']:g} tx {r['tx_per_frame']:g}"
        for role, r in sorted(dv["by_role"].items()))
        + f"; {dv['total']['bytes_per_frame'] / 1e3:.1f} kB in + out per frame")
    rig = _saved_rig(Path(args.out))
    print(format_drops(result["drops"], rig))
    rb = result.get("rebuild")
    if rb and rb.get("every", 1) > 1:
        print(f"trees: built every {rb['every']} frames: {rb['built']} built, {rb['reused']} "
              f"reused ({rb['reused_other']} from an older frame: their base was not played)")
    faults = format_faults(result["faults"], rig)
    if faults:
        print(faults)
    rec = result.get("reconstruction") or {}
    warning = overload_warning(lat, (rec.get("tree") or {}).get("ms"), workers)
    if warning:
        print(warning)
    print(written_line(Path(args.out)))
    return code


def written_line(out: Path) -> str:
    """The line naming what the take wrote in ``out``: its files and folders (an earlier take's
    outputs are in ``out/previous/``, moved there before this one wrote anything)."""
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir() if p.name != "previous")
    moved = f"; an earlier take's outputs are in {out / 'previous'}" if (out / "previous").is_dir() else ""
    return f"results: {out}: {', '.join(names)}{moved}"


def _saved_rig(out: Path) -> Rig | None:
    """The take's DIR/rig.json, for the cameras' names in its summary; None if unreadable."""
    try:  # rig_from_dict: load_rig would print the rig's warnings a second time
        return rig_from_dict(json.loads((out / RIG_FILE).read_text()), str(out / RIG_FILE))
    except (OSError, ValueError, InputError):
        return None


def _cameras(ids: list[int], rig: Rig | None) -> str:
    """``ids`` for people: each with its name where the rig has names, at most 10 and the count."""
    return rig.camera_labels(ids) if rig is not None else listed([str(j) for j in ids])


def format_drops(d: dict[str, Any], rig: Rig | None = None) -> str:
    """What the take lost or had to reconcile, each count with what it means; cameras named as
    ``rig`` names them."""
    timing, refused = drops_by_cause(d.get("by_process") or {})
    refused += d.get("total", 0) - timing - refused  # counted with no reason at hand: refused
    parts = []
    if timing:
        parts.append(f"{timing} payload(s) that came too late or twice for their frame (late, "
                     "stale, duplicate or unexpected: after a restart, a stall or a deadline)")
    if refused:
        parts.append(f"{refused} payload(s) refused as invalid (malformed, oversize, out of range, "
                     "wrong sender or token)")
    parts = [*parts, "by process and reason in results.json drops"] if parts else \
        ["no payload dropped"]
    if d.get("trees_with_missing_cameras"):
        parts.append(f"{d['trees_with_missing_cameras']} tree(s) built without some cameras' rows "
                     f"(cameras {_cameras(d['missing_cameras'], rig)}; see faults)")
    router = d.get("router")
    if router is not None:
        parts.append(refusals(router))
    if d.get("row_disagreements"):
        parts.append(f"{d['row_disagreements']} camera pair(s) whose two cost rows differed (one row "
                     "was made without the other camera's table; the tree used the lower id's)")
    return "drops: " + "; ".join(parts)


def format_faults(faults: dict[str, Any], rig: Rig | None = None) -> str | None:
    """Lines on what went wrong during the take (exits, restarts, nodes that left and why,
    cameras missing), cameras named as ``rig`` names them; None if nothing did."""
    lines = [f"fault: {e['node']}"
             + (f" (camera {_cameras(e['cameras'], rig)})" if e.get("cameras") else "")
             + f" {_exit_text(e['exit'])} at {e['t_s']:g} s"
             + (", restarted" if e["restarted"] else ", not restarted") for e in faults["exits"]]
    lines += event_lines(faults.get("events", []), lambda ids: _cameras(ids, rig))
    for g in faults.get("cameras_missing", []):
        why = "absent" if g["absent"] == g["frames"] else \
            "late rows" if g["absent"] == 0 else f"{g['absent']} absent, rest late rows"
        lines.append(f"fault: camera {_cameras([g['camera']], rig)} missing from {g['frames']} "
                     "tree(s) of frames "
                     f"{g['first']}..{g['last']} ({why})")
    if faults.get("frames_without_coordinator"):
        lines.append(f"fault: {faults['frames_without_coordinator']} frame(s) not played while "
                     "the coordinator was down" + (" (it never came back)"
                                                   if faults.get("coordinator_lost") else ""))
    if faults.get("trees_stopped"):
        lines.append(f"fault: no tree came back for {SILENT_WAITS} frames in a row with the "
                     "coordinator up (a tree timeout each): the take ended there, "
                     f"{faults['frames_after_trees_stopped']} frame(s) not played")
    if len(lines) > 12:
        lines = [*lines[:12], f"fault: ... {len(lines) - 12} more in results.json (faults)"]
    return "\n".join(lines) or None


def overload_warning(lat: dict[str, Any], matching_ms: float | None = None,
                     workers: int = 0) -> str | None:
    """One line when a real-time take did not keep its frames (more than 1 % of them without a
    whole tree within the budget or, with --reconstruct, without their 3D points): the causes of
    the misses with their shares of the take (profiling.format_misses), and what to do about it;
    None otherwise. ``matching_ms``: the coordinator's mean matching time per frame of points;
    ``workers``: its matching processes (--points-workers; 0: one thread). The frames a stop
    left unplayed (skipped, ``stopped``) are not the machine's misses: the shares are of the
    frames played."""
    take = profiling.played(lat["take"])
    total, kept = take["total"], profiling.kept_count(take)
    if lat.get("pace") != "realtime" or total == 0 or total - kept <= 0.01 * total:
        return None
    points = "kept_with_points" in take
    causes = [profiling.format_misses(take)] if take["kept"] < total else []
    if points and take["kept"] > kept:
        shed = take["kept"] - kept
        took = (f", {matching_ms:.1f} ms a frame here against a {1e3 / lat['rate_hz']:.1f} ms "
                "period" if matching_ms else "")
        at_a_time = f"up to {workers} frames" if workers else "one frame"
        causes.append(f"{shed} kept frames without their 3D points ({100.0 * shed / total:.1f} %: "
                      f"the coordinator matches {at_a_time} at a time{took}, and of the frames "
                      "that come meanwhile matches only the newest)")
    played = " played" if profiling.stopped_count(lat["take"]) else ""
    return (f"warning: this machine did not keep {lat['rate_hz']:g} Hz within {lat['budget_ms']:g} ms: "
            f"{kept} of {total} frames{played} kept"
            + (" with their 3D points" if points else "")
            + f" ({100.0 * kept / total:.1f} %); missed: {', '.join(c for c in causes if c)}. "
            + ("--rate auto finds the rate whose frames all get their points here. " if points else "")
            + "A lower --rate, --per-process K (fewer processes), --cap K (fewer tables) or a larger "
            "--budget-ms lower the load; --pace lockstep gives whole trees at the rate it can sustain.")
