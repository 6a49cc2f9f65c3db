"""The description of one run, declared once and read by every process (SPEC §5–§10).

:class:`RunParams` is what decides a run's world and strategy: the offline run
(`camsel simulate`) needs nothing else. :class:`RunSpec` adds what a distributed take needs: the
run id, the rig file, the clock and pace, the latency budget and the node settings. `camsel
launch` builds a RunSpec from its command line, checks it once and writes it as ``DIR/run.json``;
every node reads that file (``--spec FILE``) and takes on its command line only what differs per
process (``--connect``, ``--id``/``--ids``, ``--auth``). ``rig`` names the rig file, or holds the
rig itself (its SPEC §3 object): such a spec is self-contained, and a multi-host run is set up by
copying that one file to every host (``camsel launch --prepare``).

The file is JSON::

    {"spec": 1, "run": "r1234", "rig": "rig.json", "params": {...RunParams...},
     "rate": 120.0, "pace": "realtime", "budget_ms": 25.0, ...}

Paths in it (``rig``, ``outputs``, a take) are relative to the file's folder unless absolute. Reading a
file checks its shape and every value's type and range (:func:`RunSpec.from_dict`): a file written
by hand or damaged on the way is a one-line :class:`InputError`, never a node that crashes later.
"""

from __future__ import annotations

import json
import math
import re
import secrets
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from camsel.clock import CLOCKS
from camsel.config import ASSIGNS, COSTS, DEFAULT_RATE_HZ, FIRST_LEVELS, RAYS, WorldConfig
from camsel.errors import InputError
from camsel.geometry import Rig
from camsel.profiling import DEFAULT_HISTORY
from camsel.rigio import load_rig, rig_from_dict
from camsel.schema import PACES, RECONSTRUCT_MODES
from camsel.topology import EXCHANGES, check_run

SPEC_VERSION = 1
FILE_NAME = "run.json"  # the spec's name in a launch's output directory, beside rig.json
BUDGET_PERIODS = 3.0  # a real-time frame's default latency budget, in frame periods
DEADLINE_FRACTION = 0.85  # the coordinator's default tree deadline: due + this share of the budget
TABLE_WAIT_FRACTION = 0.75  # a camera's default wait for tables: due + this share of the budget
# (bench/waits.py: at N = 20, K = 10, 120 Hz, 0.5 kept 53–92 % of frames, most misses rows made
# without a table that was still on its way; 0.75 kept 95 %, leaving 0.1 × the budget for the rows)
RELAY_FRACTION = 0.4  # forward exchange: the relay's default bundle time, due + this share
MAX_MS, MAX_S, MAX_RATE_HZ = 1e9, 1e6, 1e6  # upper bounds of every duration and rate
RECONSTRUCT = ("off", *RECONSTRUCT_MODES)  # the take's real reconstruction (RunSpec.reconstruct)
DEFAULT_BASELINE_FRAMES = 20  # frames the baselines are also run on after the take
# A spec that leaves them out waits as long as `camsel launch` does by default: a large run's
# start-up (hundreds of processes on a few cores) and a large lock-step frame both take seconds.
DEFAULT_STARTUP_TIMEOUT_S = 180.0
DEFAULT_TREE_TIMEOUT_S = 25.0
MAX_BASELINE_FRAMES = 1000  # their frames (images, truth) stay in RAM until the take ends
MAX_POINTS_WORKERS = 64  # matching processes of the coordinator (--reconstruct)
# points_workers "auto" in real time: a process per core, at most this many. Measured on 2 cores
# (N = 20, M = 300, bench/README.md): every frame got its points up to 36 Hz with the thread or
# one process, 50 Hz with two.
AUTO_POINTS_WORKERS = 4
_W = WorldConfig()


@dataclass(frozen=True)
class RunParams:
    """Everything that determines one offline run (and the world and strategy of a take)."""

    cameras: int = 20
    markers: int = 300
    cost: str = "quantity"                 # quantity | quality | static
    first_level: str = "greedy"            # greedy | max | matching
    rays: int = 2                          # r of SPEC §9
    frames: int = 1
    sigma: float = _W.sigma                # prediction error σ, m (world and im_overlap)
    seed: int = 0
    rig: str | None = None                 # rig file; None → generated from the seed
    cap: int | None = None                 # neighbour cap K of the overlap graph; None → all
    dropout: float = _W.dropout
    spurious: float = _W.spurious
    occluders: int = _W.occluders
    pixel_noise: float = _W.pixel_noise
    marker_radius: float = _W.marker_radius  # m: a marker's image disc, where blobs merge (§5)
    # Real motion (sim.motion): a take's file; then markers is the take's M.
    markers_from: str | None = None
    markers_transform: str | None = None   # None → the default placement
    markers_loop: bool = False             # loop the take (else the run may not outlast it)
    markers_rate: float | None = None      # Hz the take is resampled to; None → its own
    # Variants beyond the report (its behaviour is the default of each).
    memory: bool = False                   # higher levels score only markers not yet reconstructed
    rebuild_every: int = 1                 # build the tree every K frames, reuse it in between
    assign: str = "greedy"                 # im_overlap: greedy (the report) | global

    def world_config(self) -> WorldConfig:
        """The :class:`WorldConfig` of this run (defaults for every field not a run parameter)."""
        return WorldConfig(sigma=self.sigma, dropout=self.dropout, spurious=self.spurious,
                           occluders=self.occluders, pixel_noise=self.pixel_noise,
                           marker_radius=self.marker_radius)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.markers_from is None:  # a synthetic run's params stay as they always were
            for k in MOTION_FIELDS:
                del d[k]
        if self.marker_radius == _W.marker_radius:  # and so do those of the default markers
            del d["marker_radius"]
        return d


MOTION_FIELDS = ("markers_from", "markers_transform", "markers_loop", "markers_rate")


@dataclass(frozen=True)
class Outputs:
    """Where the sim writes a take's files (relative to the spec's folder unless absolute)."""

    result: str | None = None      # the sim's result JSON (None: stdout)
    frames: str | None = None      # one line a frame: its scores and outcome (None: not kept)
    trees: str | None = None       # one line a tree, as they come (None: not kept)


@dataclass(frozen=True)
class RunSpec:
    """One take: its world and strategy (``params``) and how its processes play it.

    rig : the rig file, or the rig's SPEC §3 object itself. rate : Hz. pace : realtime (frame t due
    at t0 + t/rate) or lockstep (the next frame when the tree is in). budget_ms : a frame's latency
    budget after its due time; None when built means :func:`default_budget_ms`, and the file always
    holds the number. deadline_ms / table_wait_ms : the coordinator's tree deadline and the cameras'
    wait for neighbour tables after the due time (None: :data:`DEADLINE_FRACTION` /
    :data:`TABLE_WAIT_FRACTION` of each frame's own budget). relay_wait_ms : forward exchange, when
    the coordinator's relay sends a camera process its bundle with the tables it has, after the
    due time (None: :data:`RELAY_FRACTION` of the budget; a whole bundle goes at once). exchange :
    how tables reach a camera
    (forward: the coordinator's relay; mesh: directly). expect : the camera ids that take part,
    ascending (empty: every camera of the rig; the rest of the rig is absent). per_process : camera
    nodes per camnode process. history : frames of full per-frame detail each node keeps. floor :
    the bus floor (same messages, no computing). clock : the stamp clock (wall across hosts).
    startup_timeout_s : how long a node waits for the others at start-up (the sim a minute more: it
    outwaits the coordinator's own wait). tree_timeout_s : in lockstep, and for the take's last
    tree, how long the sim waits for a tree. token : the take's own secret, fresh for each spec
    built (a file without one: null, any stop is taken); a ``stop`` must carry it
    (docs/protocol.md §8). reconstruct : ``off``, or how the coordinator matches the rays
    (``geometry`` | ``identity``, SPEC §9b): the camnodes' rows then carry their blobs (and, for
    identity, im_overlap's labels), the coordinator publishes each frame's 3D points on
    ``points``, and the sim scores them into the result's ``reconstruction`` and writes
    ``truth.c3d`` and ``markers.c3d`` beside its result file. baseline_frames : with
    reconstruct, on how many of the take's frames (evenly spaced) the sim also runs, after the
    take and on the same images, all camera pairs and the oracle, and the tree's offline
    reconstruction level by level (0: none; all pairs costs about 0.2 s a frame at N = 20,
    M = 300, and is not run on a frame where it would take over
    :data:`sim.reconstruct.ALL_PAIRS_MAX_S`). points_workers : with reconstruct, where the
    coordinator matches: 0, one thread of its own process (one frame at a time, one core at
    most); P ≥ 1, P processes of its own, up to P frames at a time (the same points); ``"auto"``
    (the default), what :func:`points_workers_for` gives on the coordinator's host.
    """

    run: str
    rig: str | dict[str, Any]
    params: RunParams
    rate: float = DEFAULT_RATE_HZ
    pace: str = "realtime"
    budget_ms: float | None = None
    deadline_ms: float | None = None
    table_wait_ms: float | None = None
    relay_wait_ms: float | None = None
    exchange: str = "forward"
    expect: tuple[int, ...] = ()
    per_process: int = 1
    history: int = DEFAULT_HISTORY
    floor: bool = False
    clock: str = "monotonic"
    startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S
    tree_timeout_s: float = DEFAULT_TREE_TIMEOUT_S
    reconstruct: str = "off"
    baseline_frames: int = DEFAULT_BASELINE_FRAMES
    points_workers: int | str = "auto"
    outputs: Outputs = field(default_factory=Outputs)
    token: str | None = field(default_factory=lambda: secrets.token_hex(16), compare=False)

    def __post_init__(self) -> None:
        if self.budget_ms is None and _is_number(self.rate) and self.rate > 0 \
                and _is_number(self.tree_timeout_s):
            object.__setattr__(self, "budget_ms",
                               default_budget_ms(self.rate, self.pace, self.tree_timeout_s))
        object.__setattr__(self, "expect", tuple(self.expect))

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of the file (``spec`` first: the format's version)."""
        d = asdict(self)
        d["params"] = self.params.as_dict()
        d["expect"] = list(self.expect)
        return {"spec": SPEC_VERSION, **d}

    def save(self, path: str | Path) -> Path:
        """Write the spec as JSON to ``path``; InputError (one line) if it cannot be written."""
        path = Path(path)
        try:
            path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        except OSError as exc:
            raise InputError(f"cannot write {path} ({exc.strerror or exc})") from None
        return path

    @classmethod
    def from_dict(cls, data: Any, source: str = "run spec") -> RunSpec:
        """A RunSpec from its JSON object, every field's type and range checked: InputError, one
        line naming ``source`` and the field."""
        if not isinstance(data, dict):
            raise InputError(f"{source}: expected a JSON object")
        if data.get("spec") != SPEC_VERSION:
            raise InputError(f"{source}: spec version {data.get('spec')!r}, this camsel reads "
                             f"{SPEC_VERSION}")
        _known(data, {f.name for f in fields(cls)} | {"spec"}, source)
        for key in ("run", "rig", "params"):
            if key not in data:
                raise InputError(f"{source}: missing field '{key}'")
        kw = {k: v for k, v in data.items() if k not in ("spec", "params", "outputs", "expect")}
        kw.setdefault("token", None)  # not a fresh one: every process must read the same
        spec = cls(params=_params(data["params"], f"{source}: params"),
                   outputs=_outputs(data.get("outputs", {}), f"{source}: outputs"),
                   expect=tuple(_ids(data.get("expect", []), f"{source}: expect")), **kw)
        spec.check(source)
        return spec

    @classmethod
    def load(cls, path: str | Path) -> RunSpec:
        """Read and check a spec file (InputError, one line); its relative paths are taken from
        the file's folder."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise InputError(f"cannot read run spec {path} ({exc.strerror or exc})") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: not valid JSON ({exc})") from None
        return cls.from_dict(data, str(path)).relative_to(path.parent)

    def relative_to(self, folder: str | Path) -> RunSpec:
        """The spec with each relative path (rig, outputs, the take, params.rig) taken from
        ``folder``."""
        def at(p: str | None) -> str | None:
            return p if p is None or Path(p).is_absolute() else str(Path(folder) / p)

        o, p = self.outputs, self.params
        rig = at(self.rig) if isinstance(self.rig, str) else self.rig
        return replace(self, rig=rig, outputs=Outputs(at(o.result), at(o.frames), at(o.trees)),
                       params=replace(p, rig=at(p.rig), markers_from=at(p.markers_from)))

    def check(self, source: str = "run spec") -> None:
        """The settings' types, ranges and relations (InputError). The params' own ranges and
        the memory a run needs are :mod:`sim.limits`'s, checked where the spec is built and by
        the sim (which holds the world)."""
        _check_values(self, source)

    def load_rig(self) -> Rig:
        """The run's rig: its file read, or its object built (InputError, one line)."""
        return load_rig(self.rig) if isinstance(self.rig, str) else rig_from_dict(self.rig, "run spec: rig")

    def expected(self, n_cameras: int) -> list[int]:
        """The camera ids that take part in a rig of ``n_cameras`` (InputError for an id not in
        it)."""
        if not self.expect:
            return list(range(n_cameras))
        if self.expect[-1] >= n_cameras:
            raise InputError(f"camera id {self.expect[-1]} of the spec's expect is not in the rig "
                             f"(ids 0..{n_cameras - 1})")
        return list(self.expect)

    @property
    def period_ms(self) -> float:
        return 1e3 / self.rate


def default_budget_ms(rate: float, pace: str, tree_timeout_s: float) -> float:
    """A frame's default latency budget, ms: 3 periods in real time, the tree timeout in lockstep."""
    return BUDGET_PERIODS * 1e3 / rate if pace == "realtime" else tree_timeout_s * 1e3


_TOKEN = re.compile(r"[0-9a-f]{16,128}")


# --- checks -----------------------------------------------------------------------------------

def _known(data: dict, names: set[str], source: str) -> None:
    extra = sorted(set(data) - names)
    if extra:
        raise InputError(f"{source}: unknown field '{extra[0]}'")


def _ids(value: Any, where: str) -> list[int]:
    if not isinstance(value, list) or not all(_is_int(v) and v >= 0 for v in value):
        raise InputError(f"{where}: expected a list of camera ids >= 0")
    if value != sorted(set(value)):
        raise InputError(f"{where}: camera ids must be ascending, each once")
    return value


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


#: RunParams fields by JSON type (the rest are choices, paths or optional; see _params).
_PARAM_KINDS = {"int": ("cameras", "markers", "frames", "seed", "occluders", "rebuild_every"),
                "number": ("sigma", "dropout", "spurious", "pixel_noise", "marker_radius"),
                "bool": ("memory", "markers_loop")}
_CHECK_KIND = {"int": (_is_int, "an integer"), "number": (_is_number, "a finite number"),
               "bool": (lambda v: isinstance(v, bool), "true or false")}


def _params(value: Any, where: str) -> RunParams:
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected an object")
    _known(value, {f.name for f in fields(RunParams)}, where)
    p = RunParams(**value)
    for kind, names in _PARAM_KINDS.items():
        ok, what = _CHECK_KIND[kind]
        for name in names:
            if not ok(getattr(p, name)):
                raise InputError(f"{where}: {name} must be {what}, got {getattr(p, name)!r}")
    for name, choices in (("cost", COSTS), ("first_level", FIRST_LEVELS), ("assign", ASSIGNS),
                          ("rays", RAYS)):
        v = getattr(p, name)
        if isinstance(v, bool) or v not in choices:
            raise InputError(f"{where}: {name} must be one of {', '.join(map(str, choices))}, "
                             f"got {v!r}")
    if p.cap is not None and not (_is_int(p.cap) and p.cap >= 1):
        raise InputError(f"{where}: cap must be an integer >= 1 or null, got {p.cap!r}")
    for name in ("rig", "markers_from", "markers_transform"):
        v = getattr(p, name)
        if v is not None and not (isinstance(v, str) and v):
            raise InputError(f"{where}: {name} must be a non-empty string or null, got {v!r}")
    if p.markers_rate is not None and not (_is_number(p.markers_rate) and p.markers_rate > 0):
        raise InputError(f"{where}: markers_rate must be a number of Hz > 0 or null, "
                         f"got {p.markers_rate!r}")
    return p


def _outputs(value: Any, where: str) -> Outputs:
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected an object")
    _known(value, {f.name for f in fields(Outputs)}, where)
    for k, v in value.items():
        if v is not None and not (isinstance(v, str) and v):
            raise InputError(f"{where}: {k} must be a path or null, got {v!r}")
    return Outputs(**value)


def _check_reconstruct(s: RunSpec, fail: Any) -> None:
    """A reconstructing take needs every frame's blobs, which ride on the rows: real ones (not
    the bus floor). Where the tree is not made from the frame's rows (a static cost, the frames
    between two builds) the rows carry the blobs only."""
    if s.reconstruct not in RECONSTRUCT:
        fail(f"reconstruct must be one of {', '.join(RECONSTRUCT)}, got {s.reconstruct!r}")
    if s.reconstruct != "off" and s.floor is True:
        fail(f"--reconstruct {s.reconstruct} needs every frame's blobs, and the bus floor "
             "(--floor) computes none")


def _check_values(s: RunSpec, source: str) -> None:
    def fail(message: str) -> None:
        raise InputError(f"{source}: {message}")

    try:
        check_run(s.run)
    except InputError as exc:
        fail(str(exc))
    if isinstance(s.rig, dict):
        rig_from_dict(s.rig, f"{source}: rig")  # a rig held in the spec: checked as a rig file is
    elif not (isinstance(s.rig, str) and s.rig):
        fail(f"rig must name a rig file or be a rig object, got {s.rig!r}")
    for name, v, hi, unit in (("rate", s.rate, MAX_RATE_HZ, "Hz"), ("budget_ms", s.budget_ms, MAX_MS, "ms"),
                              ("startup_timeout_s", s.startup_timeout_s, MAX_S, "s"),
                              ("tree_timeout_s", s.tree_timeout_s, MAX_S, "s")):
        if not (_is_number(v) and 0 < v < hi):
            fail(f"{name} must be a number of {unit} > 0 and < {hi:g}, got {v!r}")
    for name, v in (("deadline_ms", s.deadline_ms), ("table_wait_ms", s.table_wait_ms),
                    ("relay_wait_ms", s.relay_wait_ms)):
        if v is not None and not (_is_number(v) and 0 <= v < MAX_MS):
            fail(f"{name} must be a number of ms >= 0 or null, got {v!r}")
    if s.deadline_ms == 0:
        fail("deadline_ms must be > 0 (a tree built at the due time has no rows)")
    for name, v, choices in (("pace", s.pace, PACES), ("exchange", s.exchange, EXCHANGES),
                             ("clock", s.clock, CLOCKS)):
        if v not in choices:
            fail(f"{name} must be one of {', '.join(choices)}, got {v!r}")
    if not (_is_int(s.baseline_frames) and 0 <= s.baseline_frames <= MAX_BASELINE_FRAMES):
        fail(f"baseline_frames must be an integer from 0 to {MAX_BASELINE_FRAMES}, "
             f"got {s.baseline_frames!r}")
    if s.points_workers != "auto" and not (_is_int(s.points_workers)
                                           and 0 <= s.points_workers <= MAX_POINTS_WORKERS):
        fail(f"points_workers must be auto or an integer from 0 to {MAX_POINTS_WORKERS}, "
             f"got {s.points_workers!r}")
    for name, v, hi in (("per_process", s.per_process, None), ("history", s.history, 10_000_000)):
        if not (_is_int(v) and v >= 1 and (hi is None or v <= hi)):
            fail(f"{name} must be an integer >= 1{'' if hi is None else f' and <= {hi}'}, got {v!r}")
    if not isinstance(s.floor, bool):
        fail(f"floor must be true or false, got {s.floor!r}")
    if s.token is not None and not (isinstance(s.token, str) and _TOKEN.fullmatch(s.token)):
        fail("token must be 16 to 128 hex digits or null")
    _check_reconstruct(s, fail)
    deadline = s.deadline_ms if s.deadline_ms is not None else DEADLINE_FRACTION * s.budget_ms
    wait = s.table_wait_ms if s.table_wait_ms is not None else TABLE_WAIT_FRACTION * s.budget_ms
    if deadline > s.budget_ms:
        fail(f"deadline_ms ({deadline:g}) exceeds budget_ms ({s.budget_ms:g}): no tree is kept")
    if wait >= deadline:
        fail(f"table_wait_ms ({wait:g}) must be below the deadline ({deadline:g} ms)")
    if s.exchange == "forward" and s.relay_wait_ms is not None and s.relay_wait_ms >= wait:
        fail(f"relay_wait_ms ({s.relay_wait_ms:g}) must be below the cameras' table wait "
             f"({wait:g} ms): a bundle sent after it is never used")


def points_workers_for(value: int | str, pace: str, cores: int) -> int:
    """The coordinator's matching processes for the run spec's ``points_workers`` on a host of
    ``cores`` cores: a number is itself; ``"auto"`` is 0 (one thread) in lock-step, where one
    frame is in flight at a time, or on one core, and else one process per core, at most
    :data:`AUTO_POINTS_WORKERS`: in real time one thread caps the frames that get their points
    at what one core matches."""
    if value != "auto":
        return int(value)
    if pace != "realtime" or cores < 2:
        return 0
    return min(int(cores), AUTO_POINTS_WORKERS)
