"""Who says what to whom: every key of a run, its publisher and its receivers, declared once.

The node runtime (:class:`camsel.runtime.Node`) refuses a declaration that is not listed here, so
the processes cannot drift from this table; `camsel topology` prints it, docs/protocol.md
documents it, and it is what access-control rules for a shared router are built from.

Keys are templates under ``camsel/<run>/``: ``<host>`` is a camnode process's host id (its lowest
camera id), ``<cam>`` a camera id, ``<role>``/``<id>`` a node. ``how`` is the Zenoh primitive:
``put`` (publisher → subscribers), ``query`` (a queryable answers a get) or ``token`` (liveliness).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from camsel.wire import EXCHANGES, ROLES

__all__ = ["Route", "ROUTES", "routes", "allows"]


@dataclass(frozen=True)
class Route:
    kind: str  # message kind (wire.KINDS), or "alive" / "ready" for liveliness tokens
    key: str  # key template under camsel/<run>/
    how: str  # put | query | token
    sender: str  # the role that puts, answers the query, or declares the token
    receivers: tuple[str, ...]  # roles that subscribe, query, or watch the token
    exchange: str | None = None  # None: both exchanges; else only with that one
    what: str = ""


_ALL = ("camnode", "coordinator", "sim")

ROUTES: tuple[Route, ...] = (
    Route("frame", "frame", "put", "sim", ("coordinator",), None,
          "frame t is out: id, due time, budget, M"),
    Route("input", "input/<host>", "put", "sim", ("camnode",), None,
          "predictions and the process's cameras' blobs (dynamic cost only)"),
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
          "the process's cameras' cost rows"),
    Route("rows", "rows/<host>", "query", "camnode", ("coordinator",), None,
          "static cost: the static rows, asked once at start-up (frame -1)"),
    Route("tree", "tree", "put", "coordinator", ("camnode", "sim"), None,
          "the association tree of frame t and the cameras missing from it"),
    Route("host", "host/<host>", "query", "camnode", ("camnode", "coordinator", "sim"), None,
          "which cameras a process hosts and whose tables they need"),
    Route("voxels", "voxels/<cam>", "query", "camnode", ("camnode",), None,
          "camera's voxel set V_j (start-up)"),
    Route("control", "control", "put", "sim", _ALL, None, "stop (and start) for every node"),
    Route("stats", "stats/<role>/<id>", "query", "camnode", ("sim",), None, "camera's report"),
    Route("stats", "stats/<role>/<id>", "query", "coordinator", ("sim",), None, "its report"),
    Route("stats", "stats/<role>/<id>", "put", "camnode", (), None, "final report, on stop"),
    Route("stats", "stats/<role>/<id>", "put", "coordinator", (), None, "final report, on stop"),
    Route("scene", "scene", "query", "sim", (), None,
          "the latest scored frame: markers, their status, its per-level rates (for a view "
          "client: camsel view, any operator)"),
    Route("scene", "scene/rig", "query", "sim", (), None, "the same with the rig's cameras"),
    Route("alive", "alive/<role>/<id>", "token", "camnode", ("camnode",), None, "camera is up"),
    Route("alive", "alive/<role>/<id>", "token", "coordinator", ("coordinator",), None,
          "coordinator is up (a second one of the run sees it and refuses to start)"),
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


def as_dicts(exchange: str | None = None) -> list[dict]:
    return [asdict(r) for r in routes(exchange)]
