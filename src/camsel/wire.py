"""The wire of the distributed system (SPEC §10, §11): one import for everything a process puts on
or takes off Zenoh (documented for outside clients in ``docs/protocol.md``).

This module is the facade; each job lives in a module of its own, and every name here is the same
object as there:

* **Keys** — :mod:`camsel.topology` (with the routes): ``camsel/<run>/...`` builders (and
  :func:`route_key` for any route's template), parsers.
* **Codec** — :mod:`camsel.codec`: msgpack, numpy arrays as extension type 1; :class:`WireError`.
* **Schema** — :mod:`camsel.schema`: one declaration per message kind, from which :func:`validate`,
  :func:`max_payload` and the field tables of docs/protocol.md come (field types:
  :mod:`camsel.fields`; the tree's validator: :mod:`camsel.treecheck`).
* **Messages** — :mod:`camsel.messages`: ``make_<kind>(...)`` builders, and :func:`make` for any
  kind from its schema.
* **Stamps** — :mod:`camsel.clock`: a :class:`Clock` value a process owns and passes to what
  stamps (``Node.clock``).
* **Drops** — :mod:`camsel.drops`: :class:`DropCounter`, :func:`decode_or_drop`.

:func:`now_ns` and :func:`stamp` read a monotonic :class:`Clock` (one host's), for tools and tests;
no process-wide clock is set anywhere.
"""

from __future__ import annotations

from typing import Any

from camsel.clock import STAGES, Clock
from camsel.codec import DTYPES, MAX_PAYLOAD, ND_EXT, WireError, decode, encode
from camsel.config import COSTS, FIRST_LEVELS  # noqa: F401 — names this module always had
from camsel.drops import DropCounter, decode_or_drop, decode_validated
from camsel.errors import InputError  # noqa: F401
from camsel.messages import (
    make,
    make_bundle,
    make_control,
    make_frame,
    make_host,
    make_input,
    make_report,
    make_rows,
    make_scene,
    make_stats,
    make_tables,
    make_tree,
    make_voxels,
    split_tables,
    unpack_voxels,
)
from camsel.schema import (
    COMMANDS,
    KINDS,
    MAX_BLOBS,
    MAX_CAMERAS,
    MAX_MARKERS,
    MAX_VOXELS,
    PACES,
    SCENE_ABSENT,
    SCENE_FEW_RAYS,
    SCHEMA_VERSION,
    TIMED_KINDS,
    max_payload,
    validate,
)
from camsel.topology import (
    ALL_HOSTS,
    EXCHANGES,
    PER_CAMERA_KINDS,
    PER_HOST_KINDS,
    PREFIX,
    ROLES,
    alive_key,
    alive_wildcard,
    bundle_all_key,
    bundle_key,
    check_run,
    control_key,
    frame_key,
    host_key,
    input_key,
    kind_wildcard,
    parse_id,
    parse_role_id,
    ready_key,
    ready_wildcard,
    route_key,
    rows_key,
    run_wildcard,
    scene_key,
    stats_key,
    stats_wildcard,
    tables_key,
    tree_key,
    voxels_key,
)
from camsel.treecheck import check_tree

__all__ = [
    "PREFIX", "SCHEMA_VERSION", "KINDS", "PER_HOST_KINDS", "PER_CAMERA_KINDS", "TIMED_KINDS",
    "ENCODING", "STAGES", "ROLES", "PACES", "EXCHANGES", "COMMANDS", "DTYPES", "MAX_PAYLOAD",
    "MAX_CAMERAS", "MAX_MARKERS", "MAX_BLOBS", "MAX_VOXELS", "max_payload", "ND_EXT",
    "WireError", "check_run",
    "frame_key", "input_key", "tables_key", "bundle_key", "bundle_all_key", "ALL_HOSTS",
    "rows_key", "host_key", "voxels_key", "scene_key",
    "tree_key", "alive_key", "ready_key", "control_key", "stats_key", "route_key", "run_wildcard",
    "kind_wildcard", "alive_wildcard", "ready_wildcard", "stats_wildcard", "parse_id",
    "parse_role_id", "encode", "decode", "Clock", "now_ns", "stamp",
    "make", "make_frame", "make_input", "make_tables", "split_tables", "make_bundle", "make_rows",
    "make_host", "make_voxels", "unpack_voxels", "make_tree", "make_control", "make_stats",
    "make_report", "make_scene", "SCENE_ABSENT", "SCENE_FEW_RAYS",
    "check_tree", "validate", "decode_validated", "DropCounter", "decode_or_drop",
]

#: Zenoh encoding declared on every put, so generic Zenoh tools can tell the payload format.
ENCODING = "application/msgpack"

_monotonic = Clock("monotonic")  # one host's stamps, for tools and tests; a node has its own clock


def now_ns() -> int:
    """One read of the monotonic stamp clock, in ns (a node reads its own :class:`Clock`)."""
    return _monotonic.now_ns()


def stamp(msg: dict[str, Any], stage: str) -> int:
    """Write ``msg["stamps"][stage]`` with one read of the monotonic clock and return it (ns)."""
    return _monotonic.stamp(msg, stage)
