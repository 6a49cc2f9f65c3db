"""Who says what to whom (SPEC §10): every key of a run, its publisher and its receivers, declared once.

Two halves, one per question a process asks:

* **Keys** — every key expression of a run is built here from the prefix ``camsel`` and a run id,
  e.g. ``camsel/<run>/rows/<host>`` (:func:`rows_key`, …), and parsed back from received keys
  (:func:`parse_id`, :func:`parse_role_id`). Bad run ids or camera ids given to a key builder raise
  :class:`camsel.errors.InputError` (they come from the user's command line); a received key that
  does not parse is a :class:`camsel.codec.WireError` (reason ``key``).
* **Routes** — :data:`ROUTES`, the table of every key's publisher and receivers. The node runtime
  (:class:`camsel.runtime.Node`) refuses a declaration that is not listed here, so the processes
  cannot drift from this table; `camsel topology` prints it, docs/protocol.md §2 documents it, and
  it is what access-control rules for a shared router are built from.

Keys are templates under ``camsel/<run>/``: ``<host>`` is a camnode process's host id (its lowest
camera id), ``<cam>`` a camera id, ``<role>``/``<id>`` a node. ``how`` is the Zenoh primitive:
``put`` (publisher → subscribers), ``query`` (a queryable answers a get) or ``token`` (liveliness).
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from camsel.codec import WireError
from camsel.errors import InputError

__all__ = [
    "PREFIX", "ROLES", "EXCHANGES", "PER_HOST_KINDS", "PER_CAMERA_KINDS", "ALL_HOSTS", "KEY_CHUNK",
    "check_run", "check_role", "frame_key", "input_key", "tables_key", "bundle_key",
    "bundle_all_key", "rows_key", "host_key", "voxels_key", "tree_key", "scene_key", "alive_key",
    "ready_key", "control_key",
    "stats_key", "route_key", "run_wildcard", "kind_wildcard", "alive_wildcard", "ready_wildcard",
    "stats_wildcard", "parse_id", "parse_role_id",
    "Route", "ROUTES", "routes", "allows", "as_dicts",
]

PREFIX = "camsel"
ROLES = ("camnode", "coordinator", "sim")
EXCHANGES = ("mesh", "forward")
#: ``auto``: mesh up to this many camnode processes, forward above. In real time at N = 20,
#: 120 Hz, with 2-4 processes the coordinator's relay was the frames' weak link (rows waiting for
#: its bundle were partial): mesh kept more frames; with one process per camera forward costs
#: half mesh's CPU (bench/README.md).
MESH_MAX_PROCESSES = 4


def auto_exchange(processes: int) -> str:
    """The exchange ``auto`` chooses for a take of ``processes`` camnode processes."""
    return "mesh" if processes <= MESH_MAX_PROCESSES else "forward"
#: Kinds with one key per camnode process, named by its host id (the lowest camera id it hosts; a
#: process with one camera is named by that camera's id), and kinds with one key per camera.
PER_HOST_KINDS = ("input", "tables", "bundle", "rows", "host")
PER_CAMERA_KINDS = ("voxels",)
#: Host id of the shared bundle: one message for every process whose cameras need every other
#: camera's table (a dense rig), on ``bundle/all``.
ALL_HOSTS = -1

#: One key chunk (a run id, a node id): no '/', no Zenoh wildcards or reserved characters
#: ('*', '$', '?', '#').
KEY_CHUNK = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
_DIGITS = re.compile(r"0|[1-9][0-9]{0,8}")


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------

def check_run(run: str) -> str:
    """``run`` if it is a valid run id (1–64 chars of ``[A-Za-z0-9_.-]``), else InputError."""
    if not isinstance(run, str) or not KEY_CHUNK.fullmatch(run):
        raise InputError(f"bad run id {run!r}: use 1-64 characters from [A-Za-z0-9_.-]")
    return run


def _cam_chunk(cam: int) -> str:
    if isinstance(cam, bool) or not isinstance(cam, int | np.integer) or cam < 0:
        raise InputError(f"bad camera id {cam!r}: need an int >= 0")
    return str(int(cam))


def _id_chunk(ident: int | str) -> str:
    if isinstance(ident, int | np.integer) and not isinstance(ident, bool) and ident >= 0:
        return str(int(ident))
    if isinstance(ident, str) and KEY_CHUNK.fullmatch(ident):
        return ident
    raise InputError(f"bad node id {ident!r}: need an int >= 0 or a name from [A-Za-z0-9_.-]")


def check_role(role: str) -> str:
    """``role`` if it is one of :data:`ROLES`, else InputError."""
    if role not in ROLES:
        raise InputError(f"bad role {role!r}: expected one of {', '.join(ROLES)}")
    return role


def _base(run: str) -> str:
    return f"{PREFIX}/{check_run(run)}"


def frame_key(run: str) -> str:
    """``camsel/<run>/frame``: sim → coordinator, frame t is out (id, due time, budget)."""
    return f"{_base(run)}/frame"


def input_key(run: str, host: int) -> str:
    """``camsel/<run>/input/<host>``: sim → camnode process ``host``, predictions + its blobs."""
    return f"{_base(run)}/input/{_cam_chunk(host)}"


def tables_key(run: str, host: int) -> str:
    """``camsel/<run>/tables/<host>``: camnode process → neighbours (mesh) or the relay (forward),
    the im_overlap tables of the cameras it hosts."""
    return f"{_base(run)}/tables/{_cam_chunk(host)}"


def bundle_key(run: str, host: int) -> str:
    """``camsel/<run>/bundle/<host>``: relay → camnode process, the tables its cameras need."""
    return f"{_base(run)}/bundle/{_cam_chunk(host)}"


def bundle_all_key(run: str) -> str:
    """``camsel/<run>/bundle/all``: relay → every camnode process whose cameras need every other
    camera's table, one shared bundle per frame (host id :data:`ALL_HOSTS`)."""
    return f"{_base(run)}/bundle/all"


def rows_key(run: str, host: int) -> str:
    """``camsel/<run>/rows/<host>``: camnode process → coordinator, its cameras' cost rows."""
    return f"{_base(run)}/rows/{_cam_chunk(host)}"


def host_key(run: str, host: int) -> str:
    """``camsel/<run>/host/<host>``: queryable of a camnode process, which cameras it hosts and
    whose tables they need."""
    return f"{_base(run)}/host/{_cam_chunk(host)}"


def voxels_key(run: str, cam: int) -> str:
    """``camsel/<run>/voxels/<cam>``: queryable, camera ``cam``'s voxel set (start-up)."""
    return f"{_base(run)}/voxels/{_cam_chunk(cam)}"


def tree_key(run: str) -> str:
    """``camsel/<run>/tree``: coordinator → all, the association tree."""
    return f"{_base(run)}/tree"


def scene_key(run: str, rig: bool = False) -> str:
    """``camsel/<run>/scene``: the sim's queryable of its latest scored frame (markers, their
    status, the frame's per-level evaluation); ``camsel/<run>/scene/rig`` adds the rig."""
    return f"{_base(run)}/scene" + ("/rig" if rig else "")


def alive_key(run: str, role: str, ident: int | str) -> str:
    """``camsel/<run>/alive/<role>/<id>``: liveliness token key of one node."""
    return f"{_base(run)}/alive/{check_role(role)}/{_id_chunk(ident)}"


def ready_key(run: str, role: str, ident: int | str) -> str:
    """``camsel/<run>/ready/<role>/<id>``: liveliness token of a node that finished its start-up
    (subscribed, neighbour graph known, static row ready): frames sent now are not lost on it."""
    return f"{_base(run)}/ready/{check_role(role)}/{_id_chunk(ident)}"


def control_key(run: str) -> str:
    """``camsel/<run>/control``: start/stop commands (operator → all)."""
    return f"{_base(run)}/control"


def stats_key(run: str, role: str, ident: int | str) -> str:
    """``camsel/<run>/stats/<role>/<id>``: a node's report (queryable while it runs, and put once
    when it stops)."""
    return f"{_base(run)}/stats/{check_role(role)}/{_id_chunk(ident)}"


_PLACEHOLDER = re.compile(r"<(host|cam|role|id)>")


def route_key(run: str, template: str, **parts: int | str) -> str:
    """The key of a :data:`ROUTES` template for ``run``, e.g. ``route_key(r, "rows/<host>",
    host=3)`` → ``camsel/<r>/rows/3``: ``host`` / ``cam`` are ids ≥ 0, ``role`` one of
    :data:`ROLES`, ``id`` a node id (InputError otherwise, as every key builder). A new kind's key
    needs no builder of its own."""
    check = {"host": _cam_chunk, "cam": _cam_chunk, "role": check_role, "id": _id_chunk}
    names = _PLACEHOLDER.findall(template)
    if set(names) != set(parts) or "<" in _PLACEHOLDER.sub("", template):
        raise ValueError(f"template {template!r} takes {names}, got {sorted(parts)}")
    return f"{_base(run)}/" + _PLACEHOLDER.sub(lambda m: check[m[1]](parts[m[1]]), template)


def run_wildcard(run: str) -> str:
    """``camsel/<run>/**``: every key of the run."""
    return f"{_base(run)}/**"


def kind_wildcard(run: str, kind: str) -> str:
    """``camsel/<run>/<kind>/*`` for a per-host or per-camera kind (input, tables, bundle, rows,
    host, voxels)."""
    if kind not in PER_HOST_KINDS + PER_CAMERA_KINDS:
        raise ValueError(f"{kind!r} has no per-id keys")
    return f"{_base(run)}/{kind}/*"


def alive_wildcard(run: str, role: str | None = None) -> str:
    """``camsel/<run>/alive/**`` or, with a role, ``camsel/<run>/alive/<role>/*``."""
    if role is None:
        return f"{_base(run)}/alive/**"
    return f"{_base(run)}/alive/{check_role(role)}/*"


def ready_wildcard(run: str, role: str | None = None) -> str:
    """``camsel/<run>/ready/**`` or, with a role, ``camsel/<run>/ready/<role>/*``."""
    if role is None:
        return f"{_base(run)}/ready/**"
    return f"{_base(run)}/ready/{check_role(role)}/*"


def stats_wildcard(run: str) -> str:
    """``camsel/<run>/stats/**``."""
    return f"{_base(run)}/stats/**"


def parse_id(key: Any, kind: str | None = None) -> int:
    """Host or camera id from a received key ``camsel/<run>/<kind>/<id>``.

    ``kind`` (if given, else any per-host or per-camera kind) must match and ``id`` be a plain
    decimal (no sign, no leading zero). Accepts ``str`` or a ``zenoh.KeyExpr``. Raises WireError
    (reason ``key``) otherwise.
    """
    parts = str(key).split("/")
    kinds = (kind,) if kind is not None else PER_HOST_KINDS + PER_CAMERA_KINDS
    if (len(parts) == 4 and parts[0] == PREFIX and KEY_CHUNK.fullmatch(parts[1])
            and parts[2] == "bundle" and "bundle" in kinds and parts[3] == "all"):
        return ALL_HOSTS  # the shared bundle
    if (len(parts) != 4 or parts[0] != PREFIX or not KEY_CHUNK.fullmatch(parts[1])
            or parts[2] not in kinds or not _DIGITS.fullmatch(parts[3])):
        raise WireError(f"not a {kind or 'per-host'} key: {str(key)[:120]!r}", "key")
    return int(parts[3])


def parse_role_id(key: Any) -> tuple[str, str]:
    """``(role, id)`` from an alive, ready or stats key ``camsel/<run>/(alive|ready|stats)/<role>/<id>``.

    The id is returned as the string chunk (``"3"`` for camnode 3). Raises WireError otherwise.
    """
    parts = str(key).split("/")
    if (len(parts) != 5 or parts[0] != PREFIX or not KEY_CHUNK.fullmatch(parts[1])
            or parts[2] not in ("alive", "ready", "stats") or parts[3] not in ROLES
            or not KEY_CHUNK.fullmatch(parts[4])):
        raise WireError(f"not an alive, ready or stats key: {str(key)[:120]!r}", "key")
    return parts[3], parts[4]


# --------------------------------------------------------------------------------------------
# Routes
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Route:
    """One row of :data:`ROUTES`: a key template, its primitive, its sender and its receivers."""

    kind: str  # message kind (wire.KINDS), or "alive" / "ready" for liveliness tokens
    key: str  # key template under camsel/<run>/
    how: str  # put | query | token
    sender: str  # the role that puts, answers the query, or declares the token
    receivers: tuple[str, ...]  # roles that subscribe, query, or watch the token
    exchange: str | None = None  # None: both exchanges; else only with that one
    what: str = ""


_ALL = ROLES

ROUTES: tuple[Route, ...] = (
    Route("frame", "frame", "put", "sim", ("coordinator",), None,
          "frame t is out: id, due time, budget, M"),
    Route("input", "input/<host>", "put", "sim", ("camnode",), None,
          "predictions and the process's cameras' blobs (each frame; a static cost: only "
          "with --reconstruct)"),
    Route("tables", "tables/<host>", "put", "camnode", ("camnode",), "mesh",
          "the process's cameras' im_overlap tables, to the processes that need them"),
    Route("tables", "tables/<host>", "put", "camnode", ("coordinator",), "mesh",
          "with --memory: every process's tables, for the tree's memory of matches"),
    Route("tables", "tables/<host>", "put", "camnode", ("coordinator",), "forward",
          "the process's cameras' im_overlap tables, to the relay"),
    Route("bundle", "bundle/<host>", "put", "coordinator", ("camnode",), "forward",
          "the tables of the other cameras the process's cameras need, one message a frame"),
    Route("bundle", "bundle/all", "put", "coordinator", ("camnode",), "forward",
          "every camera's table, one message a frame shared by the processes that need them all"),
    Route("rows", "rows/<host>", "put", "camnode", ("coordinator",), None,
          "the process's cameras' cost rows (with --reconstruct their blobs too, or only them "
          "where the tree is static or reused)"),
    Route("rows", "rows/<host>", "query", "camnode", ("coordinator",), None,
          "static cost: the static rows, asked once at start-up (frame -1)"),
    Route("tree", "tree", "put", "coordinator", ("camnode", "sim"), None,
          "the association tree of frame t and the cameras missing from it"),
    Route("points", "points", "put", "coordinator", ("sim",), None,
          "with --reconstruct: frame t's 3D points rebuilt along its tree (any operator may "
          "subscribe: the rig's output)"),
    Route("host", "host/<host>", "query", "camnode", ("camnode", "coordinator", "sim"), None,
          "which cameras a process hosts and whose tables they need"),
    Route("voxels", "voxels/<cam>", "query", "camnode", ("camnode",), None,
          "camera's voxel set V_j (start-up)"),
    Route("control", "control", "put", "sim", _ALL, None, "stop (and start) for every node"),
    Route("stats", "stats/<role>/<id>", "query", "camnode", ("sim",), None, "camera's report"),
    Route("stats", "stats/<role>/<id>", "query", "coordinator", ("sim", "camnode"), None,
          "its report (a camnode's and the sim's learn the coordinator's session by it)"),
    Route("stats", "stats/<role>/<id>", "query", "sim", (), None,
          "the take so far: messages, drops, frames sent and skipped by reason, the last frames' "
          "stamps (for an operator's tools)"),
    Route("stats", "stats/<role>/<id>", "put", "camnode", (), None, "final report, on stop"),
    Route("stats", "stats/<role>/<id>", "put", "coordinator", (), None, "final report, on stop"),
    Route("scene", "scene", "query", "sim", (), None,
          "the latest scored frame: markers, their status, its per-level rates (for a view "
          "client: camsel view, any operator)"),
    Route("scene", "scene/rig", "query", "sim", (), None, "the same with the rig's cameras"),
    Route("alive", "alive/<role>/<id>", "token", "camnode", ("camnode",), None, "camera is up"),
    Route("alive", "alive/<role>/<id>", "token", "coordinator", ("coordinator", "camnode"), None,
          "coordinator is up (a second one of the run sees it and refuses to start; a camnode "
          "learns its session then)"),
    Route("alive", "alive/<role>/<id>", "token", "sim", ("sim",), None,
          "sim is up (a second one of the run sees it and refuses to start)"),
    Route("ready", "ready/<role>/<id>", "token", "camnode", ("camnode", "coordinator", "sim"),
          None, "camera finished its start-up: frames sent now are not lost on it, and its "
          "table is awaited"),
    Route("ready", "ready/<role>/<id>", "token", "coordinator", ("sim",), None,
          "coordinator finished its start-up; the sim watches it for the whole take"),
)


def routes(exchange: str | None = None) -> list[Route]:
    """The routes in force with ``exchange`` (both exchanges' if None)."""
    if exchange is not None and exchange not in EXCHANGES:
        raise ValueError(f"unknown exchange {exchange!r}")
    return [r for r in ROUTES if exchange is None or r.exchange in (None, exchange)]


def allows(role: str, direction: str, kind: str, how: str, exchange: str | None = None) -> bool:
    """Whether ``role`` may ``direction`` ("send" or "receive") ``kind`` by ``how``."""
    if role not in ROLES or direction not in ("send", "receive"):
        raise ValueError(f"bad role/direction {role!r}/{direction!r}")
    for r in routes(exchange):
        if r.kind == kind and r.how == how and (
                r.sender == role if direction == "send" else role in r.receivers):
            return True
    return False


def as_dicts(exchange: str | None = None) -> list[dict[str, Any]]:
    """The routes in force with ``exchange`` as plain dicts (for JSON)."""
    return [asdict(r) for r in routes(exchange)]
