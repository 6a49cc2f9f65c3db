"""Every input of `camsel launch` checked before any child starts (:func:`check_launch`), and the
output directory made ready for a new run (:func:`prepare_out`).

A refused run exits 2 with one line, has started no process and written nothing: not the output
directory, not a file in it. The checks, in order: each option's range (finite numbers only);
the run id, router endpoint and output directory; the run parameters and the rig (a rig file is
loaded and validated, see camsel.rigio); the relations between the timing options; the number
of processes a router accepts; the memory the run needs against what is available now; and an
external router's credentials (--auth-dir). launch then checks an external router is reachable
(within 2 s) and that no node of the run id is on it, still before it writes anything.

A reused output directory: once every check has passed, :func:`prepare_out` moves the previous
run's outputs (:data:`RUN_OUTPUTS`) into ``DIR/previous/`` (replacing an older ``previous/``) before
any child starts, so a run that then fails never leaves an earlier results.json looking like its
own. A refused run leaves the directory exactly as it was: its results are still the latest.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass, fields, replace
from pathlib import Path

from camsel import profiling, security, topology, wire
from camsel.errors import InputError
from camsel.geometry import Rig, grid_shape
from camsel.rigio import GIB, available_memory
from camsel.runspec import (
    DEADLINE_FRACTION,
    FILE_NAME,
    MAX_MS,
    MAX_RATE_HZ,
    MAX_S,
    TABLE_WAIT_FRACTION,
    Outputs,
    RunSpec,
    default_budget_ms,
)
from camsel.runtime import parse_ids
from camsel.zconf import check_endpoint
from camsel_cli.commands._params import params_from_args, resolve_rate
from camsel_cli.runfolder import ROUTER_JSON
from sim.limits import check_memory, launch_needs
from sim.simulate import RunParams, make_rig

# Client sessions one zenoh 1.10 router process accepts: the 352nd handshake finds "No available
# SHM counters" (shared memory is on by default) and that client's connect times out. Measured
# with bare client sessions on an EmbeddedRouter, spread over 1, 4 or 12 processes: 351 each
# time; 344 connect and close cleanly; two routers on one host take 250 each. The margin covers
# the launcher's own session (external router) and a restarted node's overlap.
MAX_SESSIONS = 340
MAX_RESTARTS = 1000
# The sim's files in the output directory (the run spec's outputs, relative to it).
SIM_RESULT, FRAMES_FILE, TREES_FILE = "sim-result.json", "frames.jsonl", "trees.jsonl"
RIG_FILE = "rig.json"
# What a launch writes into its output directory; a reused directory has these moved aside.
RUN_OUTPUTS = ("results.json", "levels.csv", "latency.csv", SIM_RESULT, FRAMES_FILE, TREES_FILE,
               ROUTER_JSON, "topology.json", "pids.json", RIG_FILE, FILE_NAME, "logs", "auth",
               "report.html", "markers.c3d", "truth.c3d")  # the C3D files: sim.c3d.C3D_FILES
# RunSpec settings whose launch option has another name (every other one: the option of its name).
SPEC_OPTIONS = {"startup_timeout_s": "startup_timeout", "tree_timeout_s": "tree_timeout"}
PREVIOUS = "previous"


@dataclass(frozen=True)
class LaunchPlan:
    """What a checked launch runs: parameters, rig, ids, output directory and effective timings
    (defaults resolved), and the memory estimate."""

    params: RunParams
    rig: Rig
    run: str
    out: Path
    absent: frozenset[int]
    present: list[int]
    groups: list[list[int]]    # camera ids of each camnode process
    budget_ms: float
    deadline_ms: float         # the coordinator's tree deadline after the due time
    table_wait_ms: float       # a camera's wait for neighbour tables after the due time
    memory_bytes: float
    spec: RunSpec              # what every node reads (DIR/run.json)
    auth: dict[str, Path] | None = None  # an external router's credentials (--auth-dir), by user


def _number(name: str, value: float, lo: float, hi: float, unit: str, lo_open: bool = True) -> float:
    """``value`` if finite and in (lo, hi) (or [lo, hi) with ``lo_open`` False), else InputError."""
    ok = math.isfinite(value) and (value > lo if lo_open else value >= lo) and value < hi
    if not ok:
        rel = ">" if lo_open else ">="
        raise InputError(f"--{name} must be a finite number of {unit} {rel} {lo:g} and < {hi:g}, "
                         f"got {value}")
    return value


def _check_options(args: argparse.Namespace) -> None:
    if isinstance(args.rate, str):  # launch resolves --rate auto before its checks
        raise InputError(f"--rate {args.rate} searches the rate this machine keeps, but --prepare "
                         "writes a take for other hosts: give --rate in Hz (camsel capacity "
                         "finds it where the take runs)")
    _number("rate", args.rate, 0, MAX_RATE_HZ, "Hz")
    if args.per_process < 1:
        raise InputError(f"--per-process must be >= 1, got {args.per_process}")
    # The sim gets 60 s more than the others (launch outwaits the coordinator's own wait).
    _number("startup-timeout", args.startup_timeout, 0, MAX_S - 60, "seconds")
    _number("tree-timeout", args.tree_timeout, 0, MAX_S, "seconds")
    if args.budget_ms is not None:
        _number("budget-ms", args.budget_ms, 0, MAX_MS, "ms")
    if args.deadline_ms is not None:
        _number("deadline-ms", args.deadline_ms, 0, MAX_MS, "ms")
    if args.table_wait_ms is not None:
        _number("table-wait-ms", args.table_wait_ms, 0, MAX_MS, "ms", lo_open=False)
    restarts = getattr(args, "max_restarts", None)
    if restarts is not None and not 0 <= restarts <= MAX_RESTARTS:
        raise InputError(f"--max-restarts must be in 0..{MAX_RESTARTS}, got {restarts}")
    if getattr(args, "history", None) is not None:
        profiling.check_history(args.history)
    check_security_options(args)


def check_security_options(args: argparse.Namespace) -> None:
    """A take is secured unless --insecure: with the embedded router launch makes the run's
    credentials; an external router was started with them (camsel secure, --auth-dir)."""
    insecure, auth_dir = getattr(args, "insecure", False), getattr(args, "auth_dir", None)
    if insecure and getattr(args, "secure", False):
        raise InputError("--secure and --insecure contradict each other (a take is secured "
                         "unless --insecure)")
    if insecure and getattr(args, "tls", False):
        raise InputError("--tls encrypts a secured take's links: not with --insecure")
    if args.router is None:
        if auth_dir is not None:
            raise InputError("--auth-dir is for an external --router (the embedded router gets "
                             "fresh credentials in DIR/auth/)")
        return
    try:
        check_endpoint(args.router)
    except InputError as exc:
        raise InputError(f"--router: {exc}") from None
    if getattr(args, "tls", False):
        raise InputError("--tls works with the embedded router; an external one has the TLS "
                         "certificate camsel secure --tls-host made for it")
    if insecure and auth_dir is not None:
        raise InputError("--auth-dir and --insecure contradict each other")
    if not insecure and auth_dir is None:
        raise InputError("--router: a take is secured by the credentials its router was started "
                         "with: give --auth-dir DIR (camsel secure, camsel router --auth-dir DIR), "
                         "or --insecure for an open router")


def check_auth_dir(auth_dir: str | Path, run: str, groups: list[list[int]]) -> dict[str, Path]:
    """``{user: credentials file}`` of every process of run ``run`` (camnode processes
    ``groups``, coordinator, sim, operator) in ``auth_dir`` (camsel secure); InputError (one
    line) if one is missing, malformed or made for another run."""
    files = {u: security.credentials_file(auth_dir, u)
             for u in security.users_for(groups)}
    for user, f in files.items():
        try:
            security.load_credentials(f)
            made_for = json.loads(f.read_text()).get("run")
        except InputError as exc:
            raise InputError(f"--auth-dir: {exc} (camsel secure --cameras as this take's "
                             "--per-process groups them)") from None
        if made_for != run:
            raise InputError(f"--auth-dir: {user}'s credentials are for run {made_for!r}, not "
                             f"{run!r}: give --run-id {made_for} or make them for this run")
    return files


def _check_run_id(run_id: str | None) -> str:
    if run_id is None:
        return f"r{uuid.uuid4().hex[:10]}"
    try:
        return wire.check_run(run_id)
    except InputError as exc:
        raise InputError(f"--run-id: {exc}") from None


def check_out(out: Path) -> None:
    """InputError unless ``out`` is a directory, or can be made one, that this user may write.
    Writes nothing (:func:`prepare_out` finds what only trying shows, e.g. a read-only file
    system)."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    parent = out
    while not parent.exists():
        if parent.is_symlink():
            raise InputError(f"--out {out}: {parent} is a dangling symbolic link")
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"--out {out}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"--out {out}: {parent} is not writable by this user")


def _timings(args: argparse.Namespace) -> tuple[float, float, float]:
    """(budget, deadline, table wait) in ms with the defaults resolved; InputError if a tree
    could never be kept or a camera's partial rows would always come after the tree."""
    lockstep = args.pace == "lockstep"
    if args.budget_ms is not None:
        budget, how = args.budget_ms, "--budget-ms"
    else:
        budget = default_budget_ms(args.rate, args.pace, args.tree_timeout)
        how = "the lockstep budget, --tree-timeout" if lockstep else "the budget, 3 periods of --rate"
    if not budget < MAX_MS:
        raise InputError(f"the latency budget ({how}) must be < {MAX_MS:g} ms, got {budget:g} ms")
    deadline = args.deadline_ms if args.deadline_ms is not None else DEADLINE_FRACTION * budget
    if deadline > budget:
        raise InputError(f"--deadline-ms ({deadline:g}) must not exceed the latency budget "
                         f"({how}: {budget:g} ms): a tree built after it is never kept")
    wait = args.table_wait_ms if args.table_wait_ms is not None else TABLE_WAIT_FRACTION * budget
    if args.table_wait_ms is None and args.deadline_ms is not None:
        # A deadline given alone: the cameras' wait keeps its default share of it, and the spec
        # carries that number (a share of each frame's budget could fall after the deadline).
        wait = args.table_wait_ms = deadline * TABLE_WAIT_FRACTION / DEADLINE_FRACTION
    if wait >= deadline:
        w = f"{wait:g}" if args.table_wait_ms is not None else \
            f"default {TABLE_WAIT_FRACTION:g} × budget = {wait:g}"
        d = f"{deadline:g}" if args.deadline_ms is not None else \
            f"default {DEADLINE_FRACTION:g} × budget = {deadline:g}"
        raise InputError(f"--table-wait-ms ({w} ms) must be below --deadline-ms ({d} ms): rows "
                         "sent after the tree is built are never used")
    return budget, deadline, wait


def _check_processes(n_camnodes: int, n_present: int, per_process: int, external: bool) -> None:
    sessions = n_camnodes + 2 + (1 if external else 0)  # + coordinator, sim (+ launch's own)
    if sessions <= MAX_SESSIONS:
        return
    k = math.ceil(n_present / (MAX_SESSIONS - 2 - (1 if external else 0)))
    raise InputError(
        f"{n_camnodes} camnode processes ({per_process} camera(s) each) + coordinator + sim need "
        f"{sessions} zenoh sessions, more than the {MAX_SESSIONS} one router accepts here: use "
        f"--per-process {k} ({math.ceil(n_present / k)} camnode processes)")


def check_launch(args: argparse.Namespace) -> LaunchPlan:
    """Check every option of `camsel launch` (parsed ``args``) before anything is started or
    written; InputError (one line) on the first bad one. Loads or generates the rig."""
    resolve_rate(args)  # --rate's default: the take's own rate with --markers-from
    _check_options(args)
    run = _check_run_id(args.run_id)
    if args.out is not None and not args.out.strip():
        raise InputError("--out must name a directory, got an empty string")
    out = Path(args.out if args.out is not None else f"results/launch-{run}")
    check_out(out)
    params = params_from_args(args)
    rig = make_rig(params)
    n = rig.n_cameras
    try:
        absent = frozenset(parse_ids(args.absent, n)) if args.absent is not None else frozenset()
    except InputError as exc:
        raise InputError(f"--absent: {exc}") from None
    if len(absent) >= n:
        raise InputError("--absent leaves no camera to start")
    budget, deadline, wait = _timings(args)
    present = [j for j in range(n) if j not in absent]
    k = args.per_process
    groups = [present[i:i + k] for i in range(0, len(present), k)]
    _check_processes(len(groups), len(present), k, args.router is not None)
    if args.exchange == "auto":  # from here on every part of the take reads the one it is
        args.exchange = topology.auto_exchange(len(groups))
    n_vox = math.prod(grid_shape(rig.volume, rig.voxel))
    history = getattr(args, "history", profiling.DEFAULT_HISTORY)
    need = _check_launch_memory(params, n, n_vox, present, k, history,
                                getattr(args, "reconstruct", "off") != "off")
    _check_take_length(params.frames, n, args.rate, args.pace, out, getattr(args, "save_trees", False),
                       getattr(args, "reconstruct", "off") != "off")
    spec = run_spec(args, run, replace(params, cameras=n), present, budget)
    auth_dir = getattr(args, "auth_dir", None)
    auth = None if auth_dir is None else check_auth_dir(auth_dir, run, groups)
    return LaunchPlan(params, rig, run, out, absent, present, groups, budget, deadline, wait, need,
                      spec, auth)


def run_spec(args: argparse.Namespace, run: str, params: RunParams, present: list[int],
             budget_ms: float) -> RunSpec:
    """The run's description (DIR/run.json) from launch's checked options: each setting of
    :class:`RunSpec` is the option of its name (:data:`SPEC_OPTIONS` for the two that differ),
    its default where launch has no such option. The rig is DIR/rig.json beside it; the take's
    file is named by its absolute path."""
    names = {f.name for f in fields(RunSpec)} - {"run", "rig", "params", "expect", "outputs"}
    settings = {name: getattr(args, SPEC_OPTIONS.get(name, name)) for name in names
                if hasattr(args, SPEC_OPTIONS.get(name, name))}
    take = params.markers_from
    params = replace(params, rig=None, markers_from=None if take is None else str(Path(take).resolve()))
    outputs = Outputs(SIM_RESULT, FRAMES_FILE, TREES_FILE if getattr(args, "save_trees", False) else None)
    spec = RunSpec(run=run, rig=RIG_FILE, params=params, expect=tuple(present), outputs=outputs,
                   **{**settings, "budget_ms": budget_ms})
    spec.check("launch")
    return spec


MAX_TAKE_S = 7 * 24 * 3600.0  # a real-time take longer than a week is a typo, not a take


def take_file_bytes(frames: int, n_cameras: int, save_trees: bool,
                    reconstruct: bool = False) -> int:
    """Bytes the sim's per-frame files take (one frames.jsonl line a frame, about 1 kB at N = 20:
    the per-level scores and the missing cameras, and with ``reconstruct`` its points' scores,
    about 200 B; trees.jsonl about 80 B per camera a frame)."""
    levels = math.ceil(math.log2(max(2, n_cameras))) + 1
    line = 256 + 160 * levels + 8 * n_cameras + (80 * n_cameras if save_trees else 0) \
        + (256 if reconstruct else 0)
    return int(frames) * line


def _check_take_length(frames: int, n: int, rate: float | str, pace: str, out: Path,
                       save_trees: bool, reconstruct: bool = False) -> None:
    """Refuse a take whose real-time length or per-frame files could not be what was meant."""
    if pace == "realtime" and isinstance(rate, int | float) and frames / rate > MAX_TAKE_S:
        raise InputError(f"--frames {frames} at {rate:g} Hz is a take of {frames / rate / 86400:.3g} "
                         f"days (at most {MAX_TAKE_S / 86400:g}): use fewer --frames")
    where = next((p for p in (out, *out.resolve().parents) if p.exists()), Path("."))
    disk = shutil.disk_usage(where)
    need = take_file_bytes(frames, n, save_trees, reconstruct)
    free = disk.free
    if disk.total and need > free:  # (no size at all: no real file system; creating --out tells)
        raise InputError(f"--frames {frames}: the take's per-frame files need ~{need / GIB:.3g} GiB, "
                         f"{free / GIB:.3g} GiB free under {where}: use fewer --frames")


def _sizes(n_present: int, k: int) -> list[int]:
    return [min(k, n_present - i) for i in range(0, n_present, k)]


def _check_launch_memory(params: RunParams, n: int, n_vox: int, present: list[int], k: int,
                         history: int, c3d: bool = False) -> float:
    """The launch's estimated bytes (``c3d``: with the C3D files of --reconstruct); InputError
    with the estimate if it does not fit, naming the --per-process K that would (every camnode
    process holds the whole partition once)."""
    avail = available_memory()
    needs = launch_needs(params, n, n_vox, _sizes(len(present), k), history, c3d)
    hint = None
    if avail is not None and sum(needs.values()) > avail:
        fits = [kk for kk in range(k + 1, len(present) + 1) if sum(launch_needs(
            params, n, n_vox, _sizes(len(present), kk), history, c3d).values()) <= avail]
        if fits and max(needs, key=needs.__getitem__) == "camnode processes":
            hint = f"--per-process {fits[0]} (fewer processes, each holding the partition once)"
    return check_memory(needs, "this launch", hint, avail)


def prepare_out(out: Path) -> Path | None:
    """Create ``out`` and move an earlier run's outputs (:data:`RUN_OUTPUTS`) into
    ``out/previous/``, replacing an older one; return that directory, or None if there was
    nothing to move. InputError (one line, nothing left behind) if ``out`` cannot be written."""
    top = None  # the highest directory this call creates: removed again if out is unusable
    for d in (out, *out.parents):
        if d.exists():
            break
        top = d
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        if top is not None and top.is_dir():
            shutil.rmtree(top, ignore_errors=True)
        raise InputError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    old = [out / name for name in RUN_OUTPUTS if (out / name).exists() or (out / name).is_symlink()]
    if not old:
        return None
    prev = out / PREVIOUS
    try:
        if prev.is_dir() and not prev.is_symlink():
            shutil.rmtree(prev)
        elif prev.exists() or prev.is_symlink():
            prev.unlink()
        prev.mkdir()
        for path in old:
            path.rename(prev / path.name)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot move the previous run's outputs to {prev} "
                         f"({exc.strerror or exc})") from None
    return prev
