"""Message builders of the wire (SPEC §10; docs/protocol.md §4): ``make_<kind>(...)``.

Each builder returns the flat map of one message — the envelope ``v, kind, run, frame, cam,
stamps`` plus the kind's body, arrays in their wire dtypes and C order, short id lists as plain
ints — ready for :func:`camsel.codec.encode`; what a receiver accepts is
:data:`camsel.schema.SCHEMAS`. Two readers undo the packing: :func:`split_tables` and
:func:`unpack_voxels`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from camsel.fields import Array, Group, IdSet, Int, IntList, Number, Rule
from camsel.schema import SCENE_LEVEL_KEYS, SCHEMA_VERSION, SCHEMAS
from camsel.topology import check_role, check_run

__all__ = ["make", "make_frame", "make_input", "make_tables", "split_tables", "make_bundle", "make_rows",
           "make_host", "make_voxels", "unpack_voxels", "make_tree", "make_control", "make_stats",
           "make_scene", "make_report"]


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


def make(kind: str, run: str, frame: int = -1, cam: int = -1,
         stamps: Mapping[str, int] | None = None, **body: Any) -> dict[str, Any]:
    """A message of ``kind`` from its schema alone: the envelope plus ``body``, each field
    converted as :data:`camsel.schema.SCHEMAS` declares it (arrays to their dtype, C order; id
    lists to plain ints; ints and numbers to Python scalars; the rest as given). A field the kind
    does not declare is a ValueError. What ``make_<kind>`` does for the kinds that have one,
    without the shaping those builders add."""
    declared = {f.name: f for f in _fields(SCHEMAS[kind].head + SCHEMAS[kind].body)}
    unknown = set(body) - set(declared)
    if unknown:
        raise ValueError(f"{kind} has no field {', '.join(sorted(unknown))}")
    msg = _envelope(kind, run, frame, cam, stamps)
    for name, value in body.items():
        f = declared[name]
        if isinstance(f, Array):
            value = np.ascontiguousarray(value, dtype=f.dtype)
        elif isinstance(f, IntList | IdSet):
            value = _ints(value)
        elif isinstance(f, Int):
            value = int(value)
        elif isinstance(f, Number):
            value = float(value)
        msg[name] = value
    return msg


def _fields(checks: Sequence[Any]) -> list[Any]:
    """The fields among ``checks``, groups opened (rules have no name)."""
    out: list[Any] = []
    for c in checks:
        if isinstance(c, Group):
            out += _fields(c.checks)
        elif not isinstance(c, Rule):
            out.append(c)
    return out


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
              stamps: Mapping[str, int] | None = None, partial: bool = False,
              blobs: tuple[Sequence[int], np.ndarray, np.ndarray | None] | None = None,
              without: Sequence[int] = ()) -> dict[str, Any]:
    """Rows message (camnode process → coordinator): cost rows (K,N) of cameras ``cams``;
    frame −1 for the static rows (start-up). ``partial``: computed without some neighbour's
    table (its table wait ran out); ``without``: the neighbours whose tables the rows lack, for
    whatever reason (sent only when some). ``blobs`` (``--reconstruct``): (offsets (K+1,), centroids
    (B, 2) px, labels (B,) or None) of the cameras' blobs, as their input carried them."""
    c = _ints(cams)
    msg = _timing(_envelope("rows", run, frame, c[0], stamps), due_ns, budget_ns)
    msg.update(cams=c, rows=np.ascontiguousarray(rows, dtype="<f8").reshape(len(c), -1), cost=cost,
               partial=bool(partial))
    if len(without):
        msg["without"] = sorted(int(k) for k in without)
    if blobs is not None:
        offsets, xy, labels = blobs
        msg.update(blobs=np.ascontiguousarray(xy, dtype="<f8").reshape(-1, 2),
                   blob_offsets=_ints(offsets))
        if labels is not None:
            msg["blob_labels"] = _ids(labels)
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


def make_scene(run: str, frame: int, n_cameras: int, rays: int, truth: np.ndarray,
               seen_by: np.ndarray, status: np.ndarray, levels: Sequence[Mapping[str, Any]],
               reconstructable: int, rig: Any = None) -> dict[str, Any]:
    """Scene message (the sim's ``scene`` queryable): frame ``frame``'s marker positions
    ``truth`` (M, 3), NaN rows for absent markers; per marker the cameras that truly see it and
    its status (the tree level that reconstructs it, or :data:`camsel.schema.SCENE_FEW_RAYS`,
    :data:`camsel.schema.SCENE_ABSENT`); the frame's per-level evaluation (``levels`` as
    sim.evaluate gives them, trimmed to level, new, rate, unmatched, cumulative_share). With
    ``rig`` (a camsel.rigio.Rig): every camera's pose, intrinsics and image size, and the volume."""
    msg = _envelope("scene", run, frame, -1, None)
    msg.update(n_cameras=int(n_cameras), rays=int(rays), reconstructable=int(reconstructable),
               truth=np.ascontiguousarray(truth, dtype="<f8").reshape(-1, 3),
               seen_by=np.ascontiguousarray(seen_by, dtype="<i4").reshape(-1),
               status=np.ascontiguousarray(status, dtype="<i4").reshape(-1),
               levels=[{k: (float(e[k]) if k in ("rate", "cumulative_share") else int(e[k]))
                        for k in SCENE_LEVEL_KEYS} for e in levels])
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
    msg.update(role=check_role(role), ident=str(ident), rss_mb=float(rss_mb), cpu_ready_s=float(cpu_ready_s),
               stages=[str(x) for x in stages], frames=frames,
               table=np.ascontiguousarray(table, dtype="<i8").reshape(frames.size, len(stages)))
    return msg
