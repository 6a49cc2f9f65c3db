"""The wire of the distributed system (SPEC §10, §11): key expressions, codec, messages, validation.

Everything a process puts on or takes off Zenoh goes through this module, so the protocol lives in
one place (documented for outside clients in ``docs/protocol.md``):

* **Keys** — every key expression is built here from the prefix ``camsel`` and a run id, e.g.
  ``camsel/<run>/rows/<host>``. Bad run ids / camera ids given to a key builder raise
  :class:`camsel.errors.InputError` (they come from the user's command line).
* **Codec** — msgpack; a numpy array travels as msgpack extension type 1 (dtype, shape, C-order
  little-endian data; dtype whitelist :data:`DTYPES`; see :func:`encode`). :func:`decode` never
  raises anything but :class:`WireError`.
* **Messages** — flat maps with the envelope ``v, kind, run, frame, cam, stamps`` plus the kind's
  body; built by ``make_<kind>(...)`` and checked by :func:`validate` / :func:`decode_validated`.
* **Stamps** — :func:`stamp` writes one clock read (monotonic or wall ns, :func:`set_clock`).
* **Drops** — :class:`DropCounter` counts and logs rejected payloads; :func:`decode_or_drop`.
"""

from __future__ import annotations

import functools
import logging
import math
import operator
import re
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from itertools import chain
from typing import Any

import msgpack
import numpy as np

from camsel.config import COSTS, FIRST_LEVELS
from camsel.errors import InputError

__all__ = [
    "PREFIX", "SCHEMA_VERSION", "KINDS", "PER_HOST_KINDS", "PER_CAMERA_KINDS", "TIMED_KINDS",
    "ENCODING", "STAGES", "ROLES", "PACES", "EXCHANGES", "COMMANDS", "DTYPES", "MAX_PAYLOAD",
    "MAX_CAMERAS", "MAX_MARKERS", "MAX_BLOBS", "MAX_VOXELS", "max_payload",
    "WireError", "check_run",
    "frame_key", "input_key", "tables_key", "bundle_key", "bundle_all_key", "ALL_HOSTS",
    "rows_key", "host_key", "voxels_key", "scene_key",
    "tree_key", "alive_key", "ready_key", "control_key", "stats_key", "run_wildcard",
    "kind_wildcard", "alive_wildcard", "ready_wildcard", "stats_wildcard", "parse_id",
    "parse_role_id", "encode", "decode", "set_clock", "get_clock", "now_ns", "stamp",
    "make_frame", "make_input", "make_tables", "split_tables", "make_bundle", "make_rows",
    "make_host", "make_voxels", "unpack_voxels", "make_tree", "make_control", "make_stats",
    "make_report", "make_scene", "SCENE_ABSENT", "SCENE_FEW_RAYS",
    "check_tree", "validate", "decode_validated", "DropCounter", "decode_or_drop",
]

PREFIX = "camsel"
SCHEMA_VERSION = 2

#: Message kinds. Per-host kinds have one key per camnode process, named by its host id (the
#: lowest camera id it hosts; a process with one camera is named by that camera's id).
KINDS = ("frame", "input", "tables", "bundle", "rows", "host", "voxels", "tree", "control", "stats",
         "scene")
PER_HOST_KINDS = ("input", "tables", "bundle", "rows", "host")
PER_CAMERA_KINDS = ("voxels",)
#: Per-frame kinds that carry the frame's due time and latency budget.
TIMED_KINDS = ("frame", "input", "tables", "bundle", "rows", "tree")
#: Zenoh encoding declared on every put, so generic Zenoh tools can tell the payload format.
ENCODING = "application/msgpack"

#: Stage names of SPEC §11, in pipeline order.
STAGES = ("frame_pub", "frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "rows_in",
          "tree_built", "tree_pub", "tree_rx")
ROLES = ("camnode", "coordinator", "sim")
PACES = ("realtime", "lockstep")
EXCHANGES = ("mesh", "forward")
COMMANDS = ("start", "stop")
_STAGE_SET = frozenset(STAGES)

#: Array dtypes allowed on the wire, as numpy's canonical ``dtype.str`` (little-endian, or
#: byte-order free for one-byte types, which numpy spells with "|"). Decode accepts "<u1" too.
DTYPES = ("<f8", "<f4", "<i8", "<i4", "|u1", "|b1")
_DTYPE_ALIASES = {"<u1": "|u1", "<b1": "|b1"}
_MAX_NDIM = 4
_INT64_MAX = 2**63 - 1
#: Decoder refuses payloads above this size (a garbage length field must not allocate GBs).
MAX_PAYLOAD = 64 * 1024 * 1024
#: The largest rig and world the per-kind payload limits (:func:`max_payload`) are sized for:
#: cameras, markers, blobs per camera (every marker and as many spurious ones), voxels per camera.
MAX_CAMERAS = 500
MAX_MARKERS = 10_000
MAX_BLOBS = 2 * MAX_MARKERS
MAX_VOXELS = 2**24
_HEAD = 4096  # envelope, stamps, names and scalars of any kind, with room to spare
_INT = 9  # the largest msgpack int

# One key chunk: no '/', no Zenoh wildcards or reserved characters ('*', '$', '?', '#').
_CHUNK = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
_DIGITS = re.compile(r"0|[1-9][0-9]{0,8}")


class WireError(ValueError):
    """A payload or key that does not follow the protocol; the message is one line.

    ``reason`` is a short category for drop counting: ``decode``, ``version``, ``kind``, ``run``,
    ``field``, ``dtype``, ``shape``, ``range``, ``nonfinite``, ``key``, ``oversize`` (above
    :func:`max_payload`), or ``internal`` (a validator bug caught by the safety net; never
    expected).
    """

    def __init__(self, message: str, reason: str = "field") -> None:
        super().__init__(message)
        self.reason = reason


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------

def check_run(run: str) -> str:
    """``run`` if it is a valid run id (1–64 chars of ``[A-Za-z0-9_.-]``), else InputError."""
    if not isinstance(run, str) or not _CHUNK.fullmatch(run):
        raise InputError(f"bad run id {run!r}: use 1-64 characters from [A-Za-z0-9_.-]")
    return run


def _cam_chunk(cam: int) -> str:
    if isinstance(cam, bool) or not isinstance(cam, int | np.integer) or cam < 0:
        raise InputError(f"bad camera id {cam!r}: need an int >= 0")
    return str(int(cam))


def _id_chunk(ident: int | str) -> str:
    if isinstance(ident, int | np.integer) and not isinstance(ident, bool) and ident >= 0:
        return str(int(ident))
    if isinstance(ident, str) and _CHUNK.fullmatch(ident):
        return ident
    raise InputError(f"bad node id {ident!r}: need an int >= 0 or a name from [A-Za-z0-9_.-]")


def _role_chunk(role: str) -> str:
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


#: Host id of the shared bundle: one message for every process whose cameras need every other
#: camera's table (a dense rig), on ``bundle/all``.
ALL_HOSTS = -1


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
    return f"{_base(run)}/alive/{_role_chunk(role)}/{_id_chunk(ident)}"


def ready_key(run: str, role: str, ident: int | str) -> str:
    """``camsel/<run>/ready/<role>/<id>``: liveliness token of a node that finished its start-up
    (subscribed, neighbour graph known, static row ready): frames sent now are not lost on it."""
    return f"{_base(run)}/ready/{_role_chunk(role)}/{_id_chunk(ident)}"


def control_key(run: str) -> str:
    """``camsel/<run>/control``: start/stop commands (operator → all)."""
    return f"{_base(run)}/control"


def stats_key(run: str, role: str, ident: int | str) -> str:
    """``camsel/<run>/stats/<role>/<id>``: a node's report (queryable while it runs, and put once
    when it stops)."""
    return f"{_base(run)}/stats/{_role_chunk(role)}/{_id_chunk(ident)}"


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
    return f"{_base(run)}/alive/{_role_chunk(role)}/*"


def ready_wildcard(run: str, role: str | None = None) -> str:
    """``camsel/<run>/ready/**`` or, with a role, ``camsel/<run>/ready/<role>/*``."""
    if role is None:
        return f"{_base(run)}/ready/**"
    return f"{_base(run)}/ready/{_role_chunk(role)}/*"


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
    if (len(parts) == 4 and parts[0] == PREFIX and _CHUNK.fullmatch(parts[1])
            and parts[2] == "bundle" and "bundle" in kinds and parts[3] == "all"):
        return ALL_HOSTS  # the shared bundle
    if (len(parts) != 4 or parts[0] != PREFIX or not _CHUNK.fullmatch(parts[1])
            or parts[2] not in kinds or not _DIGITS.fullmatch(parts[3])):
        raise WireError(f"not a {kind or 'per-host'} key: {str(key)[:120]!r}", "key")
    return int(parts[3])


def parse_role_id(key: Any) -> tuple[str, str]:
    """``(role, id)`` from an alive, ready or stats key ``camsel/<run>/(alive|ready|stats)/<role>/<id>``.

    The id is returned as the string chunk (``"3"`` for camnode 3). Raises WireError otherwise.
    """
    parts = str(key).split("/")
    if (len(parts) != 5 or parts[0] != PREFIX or not _CHUNK.fullmatch(parts[1])
            or parts[2] not in ("alive", "ready", "stats") or parts[3] not in ROLES
            or not _CHUNK.fullmatch(parts[4])):
        raise WireError(f"not an alive, ready or stats key: {str(key)[:120]!r}", "key")
    return parts[3], parts[4]



# --------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------

#: msgpack extension type code of a numpy array (see :func:`encode`).
ND_EXT = 1
_DT = {d: np.dtype(d) for d in DTYPES}
_DT_BYTES = {d.encode(): d for d in DTYPES} | {k.encode(): v for k, v in _DTYPE_ALIASES.items()}
_DT_HEAD = {d: d.encode() for d in DTYPES}
# An array header's d (1 byte) and its d dimensions (little-endian uint32), per d ≤ _MAX_NDIM.
_SHAPE = [struct.Struct(f"<B{d}I") for d in range(_MAX_NDIM + 1)]
_DIMS = [struct.Struct(f"<{d}I") for d in range(_MAX_NDIM + 1)]
_U4_MAX = 2**32 - 1


def _default(obj: Any) -> Any:
    """msgpack hook for the types msgpack does not know: numpy arrays and numpy scalars."""
    if isinstance(obj, np.ndarray):
        dt = obj.dtype.newbyteorder("<") if obj.dtype.byteorder == ">" else obj.dtype
        if dt.str not in DTYPES:
            raise WireError(f"dtype {obj.dtype.str} not allowed on the wire", "dtype")
        if obj.ndim > _MAX_NDIM:
            raise WireError(f"array with {obj.ndim} dimensions not allowed on the wire", "shape")
        arr = np.asarray(obj, dtype=dt, order="C")  # not ascontiguousarray: it makes 0-d 1-d
        if max(arr.shape, default=0) > _U4_MAX:
            raise WireError(f"array dimension {max(arr.shape)} too large for the wire", "shape")
        head = _DT_HEAD[dt.str] + _SHAPE[arr.ndim].pack(arr.ndim, *arr.shape)
        return msgpack.ExtType(ND_EXT, head + arr.tobytes())
    if isinstance(obj, np.generic):
        return obj.item()  # numpy scalar → Python scalar (msgpack int/float/bool)
    raise WireError(f"cannot encode {type(obj).__name__}", "field")


def encode(msg: Mapping[str, Any]) -> bytes:
    """msgpack bytes of ``msg``; numpy arrays become extension type :data:`ND_EXT`, numpy
    scalars plain scalars.

    An array's extension data is: its dtype as 3 ASCII bytes (``<f8``, ``<i8``, ``|u1``, …, one
    of :data:`DTYPES`), the number of dimensions d (1 byte, ≤ 4), d dimensions as little-endian
    uint32, then the elements in C order. Raises WireError for a dtype outside :data:`DTYPES` or
    a type msgpack cannot carry.
    """
    try:
        return msgpack.packb(msg, default=_default, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"cannot encode message: {exc}", "field") from None


def _ext_hook(code: int, data: bytes) -> Any:
    """msgpack extension hook: extension :data:`ND_EXT` → a (writable, owned) numpy array."""
    if code != ND_EXT:
        raise WireError(f"unknown msgpack extension type {code}", "decode")
    dtype = _DT_BYTES.get(data[:3])
    if dtype is None:
        raise WireError(f"array dtype {data[:3]!r} not allowed", "dtype")
    if len(data) < 4 or data[3] > _MAX_NDIM or len(data) < 4 + 4 * data[3]:
        raise WireError("malformed array header", "decode")
    nd = data[3]
    shape = _DIMS[nd].unpack_from(data, 4)
    dt = _DT[dtype]
    body = len(data) - 4 - 4 * nd
    if math.prod(shape) * dt.itemsize != body:
        raise WireError(f"array data has {body} bytes, shape {list(shape)} of {dtype} needs "
                        f"{math.prod(shape) * dt.itemsize}", "decode")
    # copy: writable and owning its memory, not a view on the payload
    arr = np.frombuffer(data, dt, offset=4 + 4 * nd).reshape(shape).copy()
    if dtype == "|b1" and arr.size and arr.view(np.uint8).max() > 1:
        raise WireError("bool array holds bytes other than 0/1", "decode")
    return arr


def max_payload(kind: str, n_cameras: int | None = None) -> int:
    """The largest payload of ``kind`` a receiver takes (bytes; docs/protocol.md §3).

    The size of the largest legitimate message of that kind in a rig of ``n_cameras`` (default
    :data:`MAX_CAMERAS`) with :data:`MAX_MARKERS` markers, :data:`MAX_BLOBS` blobs per camera and
    :data:`MAX_VOXELS` voxels, assuming one process hosts every camera; at most
    :data:`MAX_PAYLOAD`. Larger payloads are dropped unread as ``<kind>/oversize``.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown message kind {kind!r}")
    return _max_payload(kind, MAX_CAMERAS if n_cameras is None
                        else max(1, min(int(n_cameras), MAX_CAMERAS)))


@functools.lru_cache(maxsize=256)  # asked for on every message received; a pure function
def _max_payload(kind: str, n: int) -> int:
    m = MAX_MARKERS
    lists = 5 * _INT * (n + 1)  # cams, offsets, n_certain, n_probable, table_pub / needs
    body = {
        "frame": 0,
        "control": 60 * 1024,  # free-form args
        "input": 24 * m + 16 * n * MAX_BLOBS + lists,  # predictions (M,3), centroids (B,2)
        "tables": 16 * n * m + lists,  # ids and p, at most M entries per camera
        "bundle": 16 * n * m + lists,
        "rows": 8 * n * n + lists,  # (K, N) float64
        "host": lists,
        "voxels": MAX_VOXELS // 8,
        # groups of ≤ 2 children (≤ 64 bytes each with their keys), every camera id once per
        # level, ⌈log2 N⌉ + 1 levels; the missing / absent lists
        "tree": (math.ceil(math.log2(n)) + 1) * n * (64 + _INT) + lists,
        "stats": MAX_PAYLOAD,  # end-of-run reports: per-frame stamp tables
        # truth (M,3) <f8, seen_by and status (M,) <i4; per level 5 numbers with their keys;
        # the rig: T (N,3), R and K (N,3,3) <f8, size (N,2) <i8, volume and origin
        "scene": 32 * m + (math.ceil(math.log2(n)) + 1) * 128 + n * 200 + 128,
    }[kind]
    return min(MAX_PAYLOAD, _HEAD + body)


def decode(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """The message map of ``payload``; arrays come back as numpy arrays.

    ``payload`` may also be a ``zenoh.ZBytes`` (``sample.payload``: it has ``len`` and ``bytes``).

    Never raises anything but WireError (reason ``decode``, ``dtype``): not msgpack, trailing
    bytes, a top level that is not a map with str keys, a bad array extension, too large.
    """
    try:
        if len(payload) > MAX_PAYLOAD:
            raise WireError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}", "decode")
        msg = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True,
                              ext_hook=_ext_hook, use_list=True)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 — garbage must never escape as anything else
        raise WireError(f"not a msgpack payload: {type(exc).__name__}: "
                        f"{str(exc).splitlines()[0][:100] if str(exc) else ''}", "decode") from None
    if not isinstance(msg, dict) or not _STR_TYPE.issuperset(map(type, msg)):
        raise WireError(f"top level is {type(msg).__name__}, not a map with str keys", "decode")
    return msg


# --------------------------------------------------------------------------------------------
# Stamps
# --------------------------------------------------------------------------------------------

_CLOCKS: dict[str, Callable[[], int]] = {"monotonic": time.monotonic_ns, "wall": time.time_ns}
_clock_name = "monotonic"
_clock: Callable[[], int] = time.monotonic_ns


def set_clock(name: str) -> None:
    """Choose the stamp clock for this process: ``"monotonic"`` (one host) or ``"wall"`` (hosts)."""
    global _clock, _clock_name
    if name not in _CLOCKS:
        raise InputError(f"bad clock {name!r}: expected monotonic or wall")
    _clock_name, _clock = name, _CLOCKS[name]


def get_clock() -> str:
    """The current stamp clock name."""
    return _clock_name


def now_ns() -> int:
    """One read of the current stamp clock, in ns."""
    return _clock()


def stamp(msg: dict[str, Any], stage: str) -> int:
    """Write ``msg["stamps"][stage]`` with one clock read and return it (ns)."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}")
    t = _clock()
    msg.setdefault("stamps", {})[stage] = t
    return t


# --------------------------------------------------------------------------------------------
# Builders
# --------------------------------------------------------------------------------------------

def _envelope(kind: str, run: str, frame: int, cam: int,
              stamps: Mapping[str, int] | None) -> dict[str, Any]:
    return {"v": SCHEMA_VERSION, "kind": kind, "run": check_run(run), "frame": int(frame),
            "cam": int(cam), "stamps": dict(stamps) if stamps else {}}


def _timing(msg: dict[str, Any], due_ns: int, budget_ns: int) -> dict[str, Any]:
    msg["due_ns"] = int(due_ns)
    msg["budget_ns"] = int(budget_ns)
    return msg


def _ids(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype="<i8").reshape(-1)


def _ints(a: Any) -> list[int]:
    """A short list of ints (camera ids, offsets, counts): msgpack decodes these in C, with no
    array to build, which is what a per-frame message with one or a few cameras wants."""
    return np.asarray(a, dtype=np.int64).reshape(-1).tolist()


def make_frame(run: str, frame: int, n_markers: int, due_ns: int, budget_ns: int,
               pace: str = "realtime", stamps: Mapping[str, int] | None = None) -> dict[str, Any]:
    """Frame message (sim → coordinator): frame ``frame`` is out, due at ``due_ns``; its tree is
    wanted within ``budget_ns`` of that."""
    msg = _timing(_envelope("frame", run, frame, -1, stamps), due_ns, budget_ns)
    msg.update(n_markers=int(n_markers), pace=pace)
    return msg


def make_input(run: str, frame: int, cams: Sequence[int] | np.ndarray, predictions: np.ndarray,
               offsets: np.ndarray, centroids: np.ndarray, due_ns: int, budget_ns: int,
               pace: str = "realtime", stamps: Mapping[str, int] | None = None) -> dict[str, Any]:
    """Input message (sim → one camnode process): the predictions (M,3) m, and the blob
    centroids (B,2) px of the hosted cameras ``cams`` (K,) ascending: camera ``cams[i]``'s blobs
    are rows ``offsets[i]:offsets[i+1]`` (offsets (K+1,)), in the (shuffled) order sent."""
    c = _ints(cams)
    msg = _timing(_envelope("input", run, frame, c[0], stamps), due_ns, budget_ns)
    msg.update(cams=c, predictions=np.ascontiguousarray(predictions, dtype="<f8"),
               offsets=_ints(offsets),
               centroids=np.ascontiguousarray(centroids, dtype="<f8").reshape(-1, 2), pace=pace)
    return msg


def make_tables(run: str, frame: int, cams: Sequence[int] | np.ndarray,
                tables: Sequence[tuple[np.ndarray, np.ndarray]], n_certain: Sequence[int],
                n_probable: Sequence[int], due_ns: int, budget_ns: int,
                stamps: Mapping[str, int] | None = None) -> dict[str, Any]:
    """Tables message (camnode process → neighbours or relay): camera ``cams[i]``'s identified
    marker ids (ascending) and their p are ``ids/p[offsets[i]:offsets[i+1]]``; ``n_certain`` /
    ``n_probable`` (K,) count its certainly / probably occluded predicted markers (SPEC §6)."""
    c = _ints(cams)
    msg = _timing(_envelope("tables", run, frame, c[0], stamps), due_ns, budget_ns)
    return _table_body(msg, c, tables, n_certain, n_probable)


def _table_body(msg: dict[str, Any], cams: list[int], tables: Sequence[tuple[np.ndarray, np.ndarray]],
                n_certain: Sequence[int], n_probable: Sequence[int]) -> dict[str, Any]:
    offsets = [0]
    for t in tables:
        offsets.append(offsets[-1] + len(t[0]))
    msg.update(cams=cams, offsets=offsets,
               ids=_ids(np.concatenate([t[0] for t in tables]) if tables else []),
               p=np.ascontiguousarray(np.concatenate([t[1] for t in tables]) if tables else [],
                                      dtype="<f8"),
               n_certain=_ints(n_certain), n_probable=_ints(n_probable))
    return msg


def split_tables(msg: Mapping[str, Any]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Camera id → (ids, p) of a validated tables or bundle message (views into its arrays)."""
    o, ids, p = msg["offsets"], msg["ids"], msg["p"]
    return {c: (ids[o[i]:o[i + 1]], p[o[i]:o[i + 1]]) for i, c in enumerate(msg["cams"])}


def make_bundle(run: str, frame: int, host: int, cams: Sequence[int],
                tables: Sequence[tuple[np.ndarray, np.ndarray]], n_certain: Sequence[int],
                n_probable: Sequence[int], table_pub: Sequence[int], due_ns: int, budget_ns: int,
                stamps: Mapping[str, int] | None = None) -> dict[str, Any]:
    """Bundle message (relay → camnode process ``host``): the tables of the other cameras
    ``cams`` (ascending) that its cameras need, in the body of a tables message, plus each
    table's ``table_pub`` stamp (ns, when its camera published it)."""
    msg = _timing(_envelope("bundle", run, frame, host, stamps), due_ns, budget_ns)
    msg["table_pub"] = _ints(table_pub)
    return _table_body(msg, _ints(cams), tables, n_certain, n_probable)


def make_rows(run: str, frame: int, cams: Sequence[int] | np.ndarray, rows: np.ndarray, cost: str,
              due_ns: int = 0, budget_ns: int = 1,
              stamps: Mapping[str, int] | None = None, partial: bool = False) -> dict[str, Any]:
    """Rows message (camnode process → coordinator): cost rows (K,N) of cameras ``cams``;
    frame −1 for the static rows (start-up). ``partial``: computed without some neighbour's
    table (its table wait ran out)."""
    c = _ints(cams)
    msg = _timing(_envelope("rows", run, frame, c[0], stamps), due_ns, budget_ns)
    msg.update(cams=c, rows=np.ascontiguousarray(rows, dtype="<f8").reshape(len(c), -1), cost=cost,
               partial=bool(partial))
    return msg


def make_host(run: str, cams: Sequence[int] | np.ndarray, needs: Sequence[int] | np.ndarray
              ) -> dict[str, Any]:
    """Host message (a camnode process's queryable): the cameras it hosts (ascending; the first is
    its host id) and the other cameras whose tables they need (their overlap-graph neighbours)."""
    c = _ints(cams)
    msg = _envelope("host", run, -1, c[0], None)
    msg.update(cams=c, needs=_ints(needs))
    return msg


def make_voxels(run: str, cam: int, voxels: np.ndarray,
                stamps: Mapping[str, int] | None = None) -> dict[str, Any]:
    """Voxels message (start-up, frame −1): V_j (V,) bool packed to |u1 bits, MSB first."""
    vox = np.asarray(voxels, dtype=bool).reshape(-1)
    msg = _envelope("voxels", run, -1, cam, stamps)
    msg.update(voxels=np.packbits(vox, bitorder="big"), n_voxels=int(vox.size))
    return msg


def unpack_voxels(msg: Mapping[str, Any]) -> np.ndarray:
    """The (n_voxels,) bool voxel set of a validated voxels message."""
    return np.unpackbits(msg["voxels"], count=msg["n_voxels"], bitorder="big").astype(bool)


def make_tree(run: str, frame: int, tree: Mapping[str, Any], missing: Sequence[int] = (),
              disagreements: int = 0, due_ns: int = 0, budget_ns: int = 1,
              stamps: Mapping[str, int] | None = None, absent: Sequence[int] = (),
              partial_rows: Sequence[int] = (), reused_from: int | None = None
              ) -> dict[str, Any]:
    """Tree message (coordinator → all): the SPEC §8 tree, the cameras whose rows are missing
    from it, which of those were ``absent`` (no ready token: down or restarting) rather than
    late, and the cameras whose rows came computed without some neighbour's table.
    ``reused_from``: the earlier frame whose rows built the tree (``--rebuild-every``); left
    out of the message when None (built from this frame's rows)."""
    msg = _timing(_envelope("tree", run, frame, -1, stamps), due_ns, budget_ns)
    msg.update(tree=dict(tree), missing=sorted(int(c) for c in missing),
               absent=sorted(int(c) for c in absent),
               partial_rows=sorted(int(c) for c in partial_rows), disagreements=int(disagreements))
    if reused_from is not None:
        msg["reused_from"] = int(reused_from)
    return msg


def make_control(run: str, cmd: str, args: Mapping[str, Any] | None = None,
                 frame: int = -1) -> dict[str, Any]:
    """Control message: ``cmd`` start/stop with free-form ``args`` (str keys)."""
    msg = _envelope("control", run, frame, -1, None)
    msg.update(cmd=cmd, args=dict(args) if args else {})
    return msg


def make_stats(run: str, counters: Mapping[str, int], cpu_s: float, cam: int = -1,
               stamps: Mapping[str, int] | None = None) -> dict[str, Any]:
    """Stats message (end of run): counters str → int, process CPU s; cam −1 unless camnode."""
    msg = _envelope("stats", run, -1, cam, stamps)
    msg.update(counters={str(k): int(v) for k, v in counters.items()}, cpu_s=float(cpu_s))
    return msg


#: Status of a marker in a scene message that is not a level: absent from the frame (a gap of
#: a recorded take), or seen by fewer than ``rays`` cameras (never reconstructed).
SCENE_ABSENT, SCENE_FEW_RAYS = -2, -1
_SCENE_LEVEL = ("level", "new", "rate", "unmatched", "cumulative_share")
_SCENE_RIG = ("rig_T", "rig_R", "rig_K", "rig_size", "volume", "origin")


def make_scene(run: str, frame: int, n_cameras: int, rays: int, truth: np.ndarray,
               seen_by: np.ndarray, status: np.ndarray, levels: Sequence[Mapping[str, Any]],
               reconstructable: int, rig: Any = None) -> dict[str, Any]:
    """Scene message (the sim's ``scene`` queryable): frame ``frame``'s marker positions
    ``truth`` (M, 3), NaN rows for absent markers; per marker the cameras that truly see it and
    its status (the tree level that reconstructs it, or :data:`SCENE_FEW_RAYS`,
    :data:`SCENE_ABSENT`); the frame's per-level evaluation (``levels`` as sim.evaluate gives them,
    trimmed to level, new, rate, unmatched, cumulative_share). With ``rig`` (a camsel.rigio.Rig):
    every camera's pose, intrinsics and image size, and the volume."""
    msg = _envelope("scene", run, frame, -1, None)
    msg.update(n_cameras=int(n_cameras), rays=int(rays), reconstructable=int(reconstructable),
               truth=np.ascontiguousarray(truth, dtype="<f8").reshape(-1, 3),
               seen_by=np.ascontiguousarray(seen_by, dtype="<i4").reshape(-1),
               status=np.ascontiguousarray(status, dtype="<i4").reshape(-1),
               levels=[{k: (float(e[k]) if k in ("rate", "cumulative_share") else int(e[k]))
                        for k in _SCENE_LEVEL} for e in levels])
    if rig is not None:
        n = int(n_cameras)
        size = np.stack([np.asarray(rig.width), np.asarray(rig.height)], axis=1)
        msg.update(rig_T=np.ascontiguousarray(rig.T_wc, dtype="<f8").reshape(n, 3),
                   rig_R=np.ascontiguousarray(rig.R_wc, dtype="<f8").reshape(n, 3, 3),
                   rig_K=np.ascontiguousarray(rig.K, dtype="<f8").reshape(n, 3, 3),
                   rig_size=np.ascontiguousarray(size, dtype="<i8").reshape(n, 2),
                   volume=np.ascontiguousarray(rig.volume, dtype="<f8").reshape(3),
                   origin=np.ascontiguousarray(rig.origin, dtype="<f8").reshape(3))
    return msg


def _check_scene(msg: dict[str, Any], n_cameras: int | None, n_markers: int | None) -> None:
    nc = _int(msg, "n_cameras", 1, MAX_CAMERAS if n_cameras is None else n_cameras)
    if n_cameras is not None and nc != n_cameras:
        raise WireError(f"scene has n_cameras {nc}, expected {n_cameras}", "range")
    rays = _int(msg, "rays", 1, 3)
    truth = _array(msg, "truth", "<f8", (None, 3), finite=False)
    m = truth.shape[0]
    if n_markers is not None and m > n_markers:
        raise WireError(f"scene has {m} markers, expected at most {n_markers}", "range")
    nan = np.isnan(truth)
    absent = nan.all(axis=1)
    if (nan.any(axis=1) != absent).any() or np.isinf(truth).any():
        raise WireError("field 'truth' has inf or a partly NaN row", "nonfinite")
    seen = _array(msg, "seen_by", "<i4", (m,))
    status = _array(msg, "status", "<i4", (m,))
    levels = msg.get("levels")
    if not isinstance(levels, list) or not levels or not all(
            type(e) is dict and set(e) == set(_SCENE_LEVEL) for e in levels):
        raise WireError(f"field 'levels' is not a non-empty list of maps of "
                        f"{', '.join(_SCENE_LEVEL)}", "field")
    for ell, e in enumerate(levels):
        if _int(e, "level", 0) != ell:
            raise WireError(f"scene level {ell} is numbered {e['level']}", "range")
        _int(e, "new", 0, m)
        _int(e, "unmatched", 0, m)
        if _number(e, "rate", 0.0) > 1 or _number(e, "cumulative_share", 0.0) > 1:
            raise WireError("scene rate or cumulative_share above 1", "range")
    _int(msg, "reconstructable", 0, m)
    if m and (seen.min() < 0 or seen.max() > nc):
        raise WireError(f"field 'seen_by' outside 0..{nc}", "range")
    if m and (status.min() < SCENE_ABSENT or status.max() >= len(levels)):
        raise WireError(f"field 'status' outside {SCENE_ABSENT}..{len(levels) - 1}", "range")
    # The statuses are the levels' counts: absent exactly where truth is NaN, too few rays exactly
    # where fewer than `rays` cameras see a present marker, and each level's `new` markers.
    few = ~absent & (seen < rays)
    if ((status == SCENE_ABSENT) != absent).any() or ((status == SCENE_FEW_RAYS) != few).any() \
            or (seen[absent] != 0).any():
        raise WireError("field 'status' does not match 'truth' and 'seen_by'", "field")
    got = np.bincount(status[status >= 0], minlength=len(levels))
    if got.tolist() != [e["new"] for e in levels]:
        raise WireError("field 'status' does not match the levels' 'new' counts", "field")
    has = [k in msg for k in _SCENE_RIG]
    if any(has):
        if not all(has):
            raise WireError(f"a scene's rig needs all of {', '.join(_SCENE_RIG)}", "field")
        _array(msg, "rig_T", "<f8", (nc, 3))
        _array(msg, "rig_R", "<f8", (nc, 3, 3))
        _array(msg, "rig_K", "<f8", (nc, 3, 3))
        size = _array(msg, "rig_size", "<i8", (nc, 2))
        if size.min() < 1:
            raise WireError("field 'rig_size' has an image size below 1 px", "range")
        if (_array(msg, "volume", "<f8", (3,)) <= 0).any():
            raise WireError("field 'volume' is not > 0", "range")
        _array(msg, "origin", "<f8", (3,))


def make_report(run: str, role: str, ident: int | str, counters: Mapping[str, int], cpu_s: float,
                rss_mb: float, stages: Sequence[str], frames: np.ndarray,
                table: np.ndarray, cpu_ready_s: float = 0.0) -> dict[str, Any]:
    """End-of-run report (a stats message): counters, CPU s, peak RSS MiB, and the per-frame stamps.

    ``frames`` (F,) <i8 ascending frame ids; ``table`` (F, S) <i8 stamps (ns, 0 = not reached) of
    ``stages`` (S names) at each frame. ``role``/``ident`` say which process it is. ``cpu_ready_s``
    is the process's CPU s when it became ready, so ``cpu_s − cpu_ready_s`` is the run's own CPU.
    """
    cam = int(ident) if role == "camnode" else -1
    msg = make_stats(run, counters, cpu_s, cam=cam)
    frames = np.ascontiguousarray(frames, dtype="<i8").reshape(-1)
    msg.update(role=_role_chunk(role), ident=str(ident), rss_mb=float(rss_mb), cpu_ready_s=float(cpu_ready_s),
               stages=[str(x) for x in stages], frames=frames,
               table=np.ascontiguousarray(table, dtype="<i8").reshape(frames.size, len(stages)))
    return msg



# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------

def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _int(msg: Mapping[str, Any], name: str, lo: int, hi: int = _INT64_MAX) -> int:
    x = msg.get(name)
    if not _is_int(x):
        raise WireError(f"field {name!r} is {type(x).__name__}, expected int", "field")
    if not lo <= x <= hi:
        raise WireError(f"field {name!r} = {x} outside [{lo}, {hi}]", "range")
    return x


def _number(msg: Mapping[str, Any], name: str, lo: float) -> float:
    x = msg.get(name)
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise WireError(f"field {name!r} is {type(x).__name__}, expected float", "field")
    if not math.isfinite(x):
        raise WireError(f"field {name!r} is not finite", "nonfinite")
    if x < lo:
        raise WireError(f"field {name!r} = {x} below {lo}", "range")
    return float(x)


def _choice(msg: Mapping[str, Any], name: str, allowed: Sequence[str]) -> str:
    x = msg.get(name)
    if not isinstance(x, str) or x not in allowed:
        raise WireError(f"field {name!r} = {str(x)[:32]!r}, expected one of "
                        f"{', '.join(allowed)}", "field")
    return x


def _array(msg: Mapping[str, Any], name: str, dtype: str,
           shape: tuple[int | None, ...], finite: bool = True) -> np.ndarray:
    """Field ``name`` as an array of exactly ``dtype`` and ``shape`` (None = any length); float
    elements must be finite unless ``finite`` is False (the caller checks a range that NaN fails)."""
    a = msg.get(name)
    if not isinstance(a, np.ndarray):
        raise WireError(f"field {name!r} is {type(a).__name__}, expected array", "field")
    if a.dtype.str != dtype:
        raise WireError(f"field {name!r} has dtype {a.dtype.str}, expected {dtype}", "dtype")
    ash = a.shape
    ok = len(ash) == len(shape)
    if ok:
        for s, t in zip(shape, ash, strict=True):
            if s is not None and s != t:
                ok = False
                break
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise WireError(f"field {name!r} has shape {tuple(a.shape)}, expected {want}", "shape")
    # One reduction on the hot path: a NaN or ±inf element makes the sum non-finite; only then
    # (or on an overflowing sum of finite values) is every element looked at.
    if finite and a.dtype.kind == "f" and not math.isfinite(a.sum()) and not np.isfinite(a).all():
        raise WireError(f"field {name!r} has NaN or inf", "nonfinite")
    return a


def _limit(name: str, x: int | None) -> int | None:
    if x is not None and (not _is_int(x) or x < 0):
        raise ValueError(f"limit {name} must be an int >= 0 or None, got {x!r}")
    return x


def check_tree(tree: Any, n_cameras: int | None = None) -> int:
    """Check a SPEC §8 association tree; return its n_cameras, else WireError (one line).

    The one tree validator: the receivers of ``tree`` messages use it through :func:`validate`,
    the coordinator's ``validate_tree`` (JSON trees) through this. Rules: ``n_cameras`` an int
    ≥ 1 (equal to ``n_cameras`` if given), ``first_level`` and ``cost`` known names, ``levels`` a
    non-empty list of non-empty lists; every group a map of exactly ``children``, ``cameras``,
    ``score``; 1 or 2 children, ints; ``score`` an int or float, finite, ≥ 0, and 0 for a lone
    child; level 0: children are camera ids, each once, and ``cameras == children``; level ℓ > 0:
    children index level ℓ−1, each once, and ``cameras`` are the children's cameras in order;
    every level ℓ > 0 has fewer groups than ℓ−1; only the last level has one group. Extra
    top-level keys are allowed. Reasons: ``field`` (type, structure), ``range`` (a value out of
    bounds, a camera or index not used exactly once).
    """
    if type(tree) is not dict:
        raise WireError(f"field 'tree' is {type(tree).__name__}, expected map", "field")
    nc = _int(tree, "n_cameras", 1)
    if n_cameras is not None and nc != n_cameras:
        raise WireError(f"tree has n_cameras {nc}, expected {n_cameras}", "range")
    _choice(tree, "first_level", FIRST_LEVELS)
    _choice(tree, "cost", COSTS)
    levels = tree.get("levels")
    if type(levels) is not list or not levels:
        raise WireError("tree 'levels' is not a non-empty list", "field")
    last = len(levels) - 1
    inf = math.inf
    prev: list[list[int]] | None = None  # cameras of each group of the level below
    for li, level in enumerate(levels):
        if type(level) is not list or not level:
            raise WireError(f"tree level {li} is not a non-empty list", "field")
        if len(level) == 1 and li != last:
            raise WireError(f"tree level {li} has one group but is not the last level", "field")
        width = nc if prev is None else len(prev)
        if prev is not None and len(level) >= width:
            raise WireError(f"tree level {li} merges nothing ({len(level)} groups above {width})",
                            "field")
        chs: list[list[int]] = []
        cams_of: list[list[int]] = []
        # One pass per group with only constant-time checks and one list comparison; the
        # per-element type and "each exactly once" checks run after it over the whole level, in C
        # (set/map/min/max). Indexing the level below with a child that is out of range, or
        # comparing with a non-int element, raises inside the pass and is reported here.
        try:
            for gi, g in enumerate(level):
                if type(g) is not dict or len(g) != 3:  # 3 entries, all 3 keys found: exactly
                    raise WireError(f"tree level {li} group {gi}: not a map of children, cameras, "
                                    "score", "field")
                ch, cams, score = g["children"], g["cameras"], g["score"]
                if type(ch) is not list or type(cams) is not list or not 1 <= len(ch) <= 2:
                    raise WireError(f"tree level {li} group {gi}: not a group of 1 or 2 children",
                                    "field")
                ts = type(score)
                if (ts is not float and ts is not int) or not 0 <= score < inf:
                    raise WireError(f"tree level {li} group {gi}: score {str(score)[:24]} is not "
                                    "a finite number >= 0", "range")
                if len(ch) == 1:
                    if score != 0:
                        raise WireError(f"tree level {li} group {gi}: a lone child must score 0",
                                        "range")
                    a = ch[0]
                    if type(a) is not int:
                        raise WireError(f"tree level {li} group {gi}: a child is not an int",
                                        "field")
                    expect = ch if prev is None else prev[a]
                else:
                    a, b = ch
                    if type(a) is not int or type(b) is not int:
                        raise WireError(f"tree level {li} group {gi}: a child is not an int",
                                        "field")
                    expect = ch if prev is None else prev[a] + prev[b]
                if cams != expect:
                    raise WireError(f"tree level {li} group {gi}: cameras do not match its "
                                    "children", "field")
                chs.append(ch)
                cams_of.append(cams)
        except WireError:
            raise
        except KeyError:
            raise WireError(f"tree level {li}: a group is not a map of children, cameras, score",
                            "field") from None
        except IndexError:
            raise WireError(f"tree level {li}: a child outside level {li - 1}", "range") from None
        except (TypeError, ValueError):
            raise WireError(f"tree level {li}: a group holds something other than ints",
                            "field") from None
        flat = list(chain.from_iterable(chs))
        # ints (checked above) of which `width` are distinct within 0..width-1: a permutation
        if len(flat) != width or len(set(flat)) != width or min(flat) != 0 or max(flat) != width - 1:
            what = "camera ids" if prev is None else f"indices into level {li - 1}"
            raise WireError(f"tree level {li}: children are not the {what} 0..{width - 1}, each "
                            "once", "range")
        if not set(map(type, chain.from_iterable(cams_of))) <= _INT_TYPE:
            raise WireError(f"tree level {li}: cameras are not ints", "field")
        prev = cams_of
    if len(levels[-1]) != 1:
        raise WireError(f"tree's last level has {len(levels[-1])} groups, expected 1", "field")
    return nc


_INT_TYPE = frozenset((int,))
_STR_TYPE = frozenset((str,))


def validate(msg: Any, kind: str, n_cameras: int | None = None, n_markers: int | None = None,
             n_voxels: int | None = None, *, run: str | None = None,
             cam: int | None = None) -> dict[str, Any]:
    """Check a decoded message of ``kind``, return it unchanged; else WireError (one line).

    Checks the envelope (schema version, kind, run id — equal to ``run`` if given —, frame id,
    camera / host id — equal to ``cam`` if given, e.g. from :func:`parse_id`, and in
    0..n_cameras−1 —, stamps: known stage → int ns ≥ 0) and the kind's body: dtypes, shapes, ids in
    range (markers in 0..n_markers−1), finite numbers, value bounds. Limits left None are not
    checked. Unknown extra fields are allowed and ignored (additive changes need no new version).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown message kind {kind!r}")
    n_cameras = _limit("n_cameras", n_cameras)
    n_markers = _limit("n_markers", n_markers)
    n_voxels = _limit("n_voxels", n_voxels)
    if not isinstance(msg, dict):
        raise WireError(f"message is {type(msg).__name__}, not a map", "decode")
    try:
        return _validate(msg, kind, n_cameras, n_markers, n_voxels, run, cam)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 — defence in depth: a payload must never crash a node
        raise WireError(f"unexpected {type(exc).__name__} while validating {kind}", "internal"
                        ) from None


def _int_list(msg: Mapping[str, Any], name: str, n: int | None = None, lo: int = 0,
              hi: int = _INT64_MAX) -> list[int]:
    """Field ``name`` as a list of ints in [lo, hi] (of length ``n`` if given)."""
    x = msg.get(name)
    # type() in C, not a generator: bools (type bool) are refused as before
    if not isinstance(x, list) or not _INT_TYPE.issuperset(map(type, x)):
        raise WireError(f"field {name!r} is not a list of ints", "field")
    if n is not None and len(x) != n:
        raise WireError(f"field {name!r} has {len(x)} entries, expected {n}", "shape")
    if x and (min(x) < lo or max(x) > hi):
        raise WireError(f"field {name!r} has an entry outside [{lo}, {hi}]", "range")
    return x


def _ascending(x: list[int]) -> bool:
    """Whether the ints ``x`` are strictly ascending (compared in C: no generator per entry)."""
    return all(map(operator.lt, x, x[1:]))


def _cams(msg: Mapping[str, Any], host: int, n_cameras: int | None) -> list[int]:
    """Field ``cams``: K ≥ 1 strictly ascending camera ids, the first one ``host``."""
    c = _int_list(msg, "cams", None, 0, _INT64_MAX if n_cameras is None else n_cameras - 1)
    if not c or c[0] != host:
        raise WireError(f"field 'cams' must start with the host id {host}", "field")
    if len(c) > 1 and not _ascending(c):
        raise WireError("field 'cams' is not strictly ascending", "field")
    return c


def _offsets(msg: Mapping[str, Any], k: int, total: int) -> list[int]:
    """Field ``offsets``: k+1 ints from 0, non-decreasing, ending at ``total``."""
    o = _int_list(msg, "offsets", k + 1, 0, total)
    if o[0] != 0 or o[-1] != total or not all(map(operator.le, o, o[1:])):
        raise WireError(f"field 'offsets' is not 0 <= ... <= {total} non-decreasing", "field")
    return o


def _validate(msg: dict[str, Any], kind: str, n_cameras: int | None, n_markers: int | None,
              n_voxels: int | None, run: str | None, cam: int | None) -> dict[str, Any]:
    v = msg.get("v")
    # Type checks before comparisons: a decoded field may be an array, whose == is elementwise.
    if not _is_int(v) or v != SCHEMA_VERSION:
        raise WireError(f"schema version {str(v)[:16]!r}, expected {SCHEMA_VERSION}", "version")
    k = msg.get("kind")
    if not isinstance(k, str) or k != kind:
        raise WireError(f"kind {str(k)[:16]!r}, expected {kind!r}", "kind")
    r = msg.get("run")
    if not isinstance(r, str) or (r != run if run is not None else not _CHUNK.fullmatch(r)):
        raise WireError(f"run {str(r)[:70]!r}, expected {run or 'a run id'!r}", "run")

    frame_lo = -1 if kind in ("rows", "voxels", "host", "control", "stats") else 0
    frame = _int(msg, "frame", frame_lo)
    if kind in ("voxels", "host") and frame != -1:
        raise WireError(f"{kind} message has frame {frame}, expected -1", "range")
    cam_hi = _INT64_MAX if n_cameras is None else n_cameras - 1
    if kind == "bundle":
        c = _int(msg, "cam", ALL_HOSTS, cam_hi)  # -1: the shared bundle
    elif kind in PER_CAMERA_KINDS or kind in PER_HOST_KINDS:
        c = _int(msg, "cam", 0, cam_hi)
    elif kind == "stats":
        c = _int(msg, "cam", -1, cam_hi)
    else:
        c = _int(msg, "cam", -1, -1)
    if cam is not None and c != cam:
        raise WireError(f"payload id {c} does not match key id {cam}", "range")

    stamps = msg.get("stamps")
    if not isinstance(stamps, dict):
        raise WireError(f"field 'stamps' is {type(stamps).__name__}, expected map", "field")
    # Fast path first (a handful of stamps on every message); the loop only names the culprit.
    if not (_STAGE_SET.issuperset(stamps)
            and all(type(t) is int and 0 <= t <= _INT64_MAX for t in stamps.values())):
        for s, t in stamps.items():
            if s not in _STAGE_SET:
                raise WireError(f"unknown stamp stage {str(s)[:24]!r}", "field")
            if not _is_int(t) or not 0 <= t <= _INT64_MAX:
                raise WireError(f"stamp {s!r} is not an int ns >= 0", "field")
    if kind in TIMED_KINDS:
        _int(msg, "due_ns", 0)
        _int(msg, "budget_ns", 1)

    if kind == "frame":
        _int(msg, "n_markers", 1, _INT64_MAX if n_markers is None else n_markers)
        if n_markers is not None and msg["n_markers"] != n_markers:
            raise WireError(f"frame has {msg['n_markers']} markers, expected {n_markers}", "range")
        _choice(msg, "pace", PACES)
    elif kind == "input":
        cams = _cams(msg, c, n_cameras)
        _array(msg, "predictions", "<f8", (n_markers, 3))
        xy = _array(msg, "centroids", "<f8", (None, 2))
        _offsets(msg, len(cams), xy.shape[0])
        _choice(msg, "pace", PACES)
    elif kind in ("tables", "bundle"):
        if kind == "tables":
            cams = _cams(msg, c, n_cameras)
        else:  # a bundle's cameras are others'; may be none
            cams = _int_list(msg, "cams", None, 0,
                             _INT64_MAX if n_cameras is None else n_cameras - 1)
            if not _ascending(cams):
                raise WireError("field 'cams' is not strictly ascending", "field")
            _int_list(msg, "table_pub", len(cams))
        ids = _array(msg, "ids", "<i8", (None,))
        p = _array(msg, "p", "<f8", (ids.shape[0],), finite=False)
        k = len(cams)
        o = _offsets(msg, k, ids.shape[0])
        if ids.size > 1:
            up = ids[1:] > ids[:-1]
            if k > 1:
                starts = [x - 1 for x in o[1:-1] if 0 < x < ids.size]
                up[starts] = True  # a new camera's segment may start lower
            if not up.all():
                raise WireError("table ids are not strictly ascending per camera", "field")
        # The offsets cover every id, so the array's extremes are the segments' extremes.
        lo, hi = (int(ids.min()), int(ids.max())) if ids.size else (0, 0)
        if lo < 0 or (n_markers is not None and ids.size and hi >= n_markers):
            raise WireError(f"table marker id outside 0..{'M' if n_markers is None else n_markers}"
                            "-1", "range")
        if p.size and not ((p > 0) & (p <= 1)).all():  # NaN fails both comparisons
            raise WireError("table p outside (0, 1] or not finite", "range")
        nc = _int_list(msg, "n_certain", k)
        npb = _int_list(msg, "n_probable", k)
        # Per camera: its table's entries + certainly + probably occluded markers (in C).
        if n_markers is not None and k and max(map(operator.add, map(operator.sub, o[1:], o),
                                                   map(operator.add, nc, npb))) > n_markers:
            raise WireError(f"a table accounts for more than {n_markers} markers", "range")
    elif kind == "rows":
        cams = _cams(msg, c, n_cameras)
        rows = _array(msg, "rows", "<f8", (len(cams), n_cameras))
        if rows.shape[1] <= cams[-1]:
            raise WireError(f"rows of {rows.shape[1]} entries for camera {cams[-1]}", "shape")
        if rows.size and rows.min() < 0:
            raise WireError("rows have negative costs", "range")
        if (rows[np.arange(len(cams)), cams] != 0).any():
            raise WireError("a row's diagonal entry is not zero", "range")
        _choice(msg, "cost", COSTS)
        if not isinstance(msg.setdefault("partial", False), bool):  # optional: v2 may omit it
            raise WireError("field 'partial' is not a bool", "field")
    elif kind == "host":
        cams = _cams(msg, c, n_cameras)
        needs = _int_list(msg, "needs", None, 0, _INT64_MAX if n_cameras is None else n_cameras - 1)
        if not _ascending(needs) or set(needs) & set(cams):
            raise WireError("field 'needs' is not ascending ids of other cameras", "field")
    elif kind == "voxels":
        nv = _int(msg, "n_voxels", 0)
        if n_voxels is not None and nv != n_voxels:
            raise WireError(f"n_voxels {nv}, expected {n_voxels}", "range")
        bits = _array(msg, "voxels", "|u1", (-(-nv // 8),))
        if nv % 8 and bits[-1] & ((1 << (8 - nv % 8)) - 1):
            raise WireError("voxels padding bits are not zero", "field")
    elif kind == "tree":
        nc = check_tree(msg.get("tree"), n_cameras)
        missing = msg.get("missing")
        if (not isinstance(missing, list) or not all(map(_is_int, missing))
                or any(b <= a for a, b in zip(missing, missing[1:], strict=False))
                or (missing and not (0 <= missing[0] and missing[-1] < nc))):
            raise WireError(f"field 'missing' is not an ascending list of ids in 0..{nc - 1}",
                            "field")
        absent = msg.setdefault("absent", [])  # optional: a v2 peer may leave it out
        if (not isinstance(absent, list) or not all(map(_is_int, absent))
                or not set(absent) <= set(missing)):
            raise WireError("field 'absent' is not a list of ids in 'missing'", "field")
        partial_rows = msg.setdefault("partial_rows", [])
        if (not isinstance(partial_rows, list) or not all(map(_is_int, partial_rows))
                or (partial_rows and not 0 <= min(partial_rows) <= max(partial_rows) < nc)):
            raise WireError(f"field 'partial_rows' is not a list of ids in 0..{nc - 1}", "field")
        _int(msg, "disagreements", 0)
        if "reused_from" in msg:  # optional: the tree of an earlier frame, sent again
            _int(msg, "reused_from", 0, frame)
    elif kind == "control":
        _choice(msg, "cmd", COMMANDS)
        args = msg.get("args")
        if not isinstance(args, dict):
            raise WireError(f"field 'args' is {type(args).__name__}, expected map", "field")
    elif kind == "scene":
        _check_scene(msg, n_cameras, n_markers)
    elif kind == "stats":
        counters = msg.get("counters")
        if not isinstance(counters, dict) or not all(
                isinstance(k, str) and _is_int(x) for k, x in counters.items()):
            raise WireError("field 'counters' is not a map str -> int", "field")
        _number(msg, "cpu_s", 0.0)
        if "role" in msg:  # an end-of-run report (make_report)
            _choice(msg, "role", ROLES)
            if not isinstance(msg.get("ident"), str) or not _CHUNK.fullmatch(msg["ident"]):
                raise WireError("report field 'ident' is not an id string", "field")
            _number(msg, "rss_mb", 0.0)
            if "cpu_ready_s" in msg:  # optional (default 0): CPU s at ready
                _number(msg, "cpu_ready_s", 0.0)
            stages = msg.get("stages")
            if not isinstance(stages, list) or not all(isinstance(x, str) for x in stages):
                raise WireError("report field 'stages' is not a list of str", "field")
            frames = _array(msg, "frames", "<i8", (None,))
            _array(msg, "table", "<i8", (frames.shape[0], len(stages)))
    return msg


def decode_validated(payload: bytes | bytearray | memoryview, kind: str,
                     **limits: Any) -> dict[str, Any]:
    """``validate(decode(payload), kind, **limits)``: the one call a subscriber needs."""
    return validate(decode(payload), kind, **limits)



# --------------------------------------------------------------------------------------------
# Drops
# --------------------------------------------------------------------------------------------

class DropCounter:
    """Counts dropped payloads by reason; logs the first ``log_first`` of each reason (WARNING)."""

    def __init__(self, name: str = "camsel.wire", log_first: int = 3,
                 logger: logging.Logger | None = None) -> None:
        self.name = name
        self.log_first = log_first
        self.logger = logger or logging.getLogger(name)
        self._counts: dict[str, int] = {}

    def drop(self, reason: str, detail: str = "") -> None:
        """Count one drop under ``reason``; log it if it is among the first few of that reason."""
        n = self._counts.get(reason, 0) + 1
        self._counts[reason] = n
        if n <= self.log_first:
            more = " (further drops of this reason are only counted)" if n == self.log_first else ""
            self.logger.warning("%s: dropped payload [%s] %s%s", self.name, reason, detail, more)

    def count(self, reason: str) -> int:
        """Drops counted under ``reason``."""
        return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        """All drops."""
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """Reason → count (a copy, sorted by reason)."""
        return dict(sorted(self._counts.items()))


def decode_or_drop(payload: bytes | bytearray | memoryview, kind: str, drops: DropCounter,
                   key: Any = None, **limits: Any) -> dict[str, Any] | None:
    """Decode and validate, or count the drop under ``"<kind>/<reason>"`` and return None.

    With a per-host or per-camera ``key`` given, its id must parse and match the payload's ``cam``.
    """
    try:
        limit = max_payload(kind, limits.get("n_cameras"))
        if len(payload) > limit:
            raise WireError(f"payload of {len(payload)} bytes exceeds the {kind} limit {limit}",
                            "oversize")
        if key is not None and (kind in PER_CAMERA_KINDS or kind in PER_HOST_KINDS):
            limits["cam"] = parse_id(key, kind)
        return decode_validated(payload, kind, **limits)
    except WireError as exc:
        drops.drop(f"{kind}/{exc.reason}", f"{str(key)[:80] if key is not None else ''}: {exc}")
        return None
