"""The per-frame passes of issue 17 at N = 20, M = 300 (the seed's rate on a 2-core machine), each
beside the path it replaced, for bench/core.py's side-by-side table (PAIRS: name, before, after):

- one camnode process's im_overlap + cost rows for its K hosted cameras: camera by camera
  (``predicted_in_view`` + ``im_overlap``, then ``cost_row``) → one pass
  (:func:`camnode.im_overlap.hosted_overlaps` + :func:`camnode.cost.cost_rows`), K = 10 and 20;
- the render of the N cameras: one ``in_view`` per camera (the reference kept in
  tests/test_render_projection.py) → one projection of all (:func:`sim.render.render_images`);
and, in CASES, the coordinator's frame at N = 20 (assemble + tree + encode; target 1 ms).

Inputs are real frames of the seed-0 world (sim.simulate), cycled; the neighbour tables of a
process are the other cameras' tables of the same frame, as the relay's bundle brings them.
"""

from __future__ import annotations

import pathlib
import sys
from itertools import cycle, islice

import numpy as np

from camnode.cost import cost_row, cost_rows
from camnode.im_overlap import hosted_overlaps, im_overlap, predicted_in_view
from camnode.partition import neighbours
from camsel import wire
from camsel.geometry import axis_sines_row
from coordinator.assemble import assemble_cost_matrix
from coordinator.tree import association_tree
from sim.render import render_images
from sim.simulate import RunParams, frame_source, make_rig, make_world

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from test_render_projection import reference_render  # noqa: E402 — the per-camera render

_P = RunParams(cameras=20, markers=300, seed=0)
_RIG = make_rig(_P)
_WORLD = make_world(_RIG, None)
_SOURCE = frame_source(_P, _RIG)
_FRAMES = list(islice(_SOURCE, 8))
_SINES = np.stack([axis_sines_row(_RIG.optical_axes, j) for j in range(_P.cameras)])
_NBRS = {j: [int(k) for k in neighbours(_WORLD.adjacency, j)] for j in range(_P.cameras)}
_TABLES = [{j: (t.ids, t.p) for j, t in enumerate(hosted_overlaps(
    _RIG, list(range(_P.cameras)), f.predictions, _P.sigma, f.images.centroids, f.images.offsets))}
    for f in _FRAMES]


def _inputs(cams: list[int]) -> list[tuple]:
    """Per frame: the process's input (predictions, centroids, offsets) and every table."""
    out = []
    for f, tables in zip(_FRAMES, _TABLES, strict=True):
        im = f.images
        a, b = int(im.offsets[cams[0]]), int(im.offsets[cams[-1] + 1])
        out.append((f.predictions, im.centroids[a:b], im.offsets[cams[0]:cams[-1] + 2] - a, tables))
    return out


def _process_before(k: int):
    cams = list(range(k))
    it = cycle(_inputs(cams))

    def run() -> None:
        pred, xy, off, others = next(it)
        tables = dict(others)
        for i, j in enumerate(cams):
            ids = predicted_in_view(_RIG, j, pred)
            t = im_overlap(_RIG, j, ids, pred[ids], _P.sigma, xy[off[i]:off[i + 1]])
            tables[j] = (t.ids, t.p)
        np.stack([cost_row("quantity", j, tables[j], {n: tables[n] for n in _NBRS[j]}, _SINES[j])
                  for j in cams])
    return run


def _process_after(k: int):
    cams = list(range(k))
    it = cycle(_inputs(cams))
    mask = _WORLD.adjacency[cams]
    sines = _SINES[cams]

    def run() -> None:
        pred, xy, off, others = next(it)
        tables = dict(others)
        for j, t in zip(cams, hosted_overlaps(_RIG, cams, pred, _P.sigma, xy, off), strict=True):
            tables[j] = (t.ids, t.p)
        cost_rows("quantity", cams, tables, mask, sines)
    return run


def _render(fn):
    truths = cycle([f.truth for f in _FRAMES])
    rng = np.random.default_rng(1)
    cfg = _P.world_config()
    return lambda: fn(_RIG, next(truths), rng, cfg, _SOURCE.occluders)


_ROWS = [np.stack([cost_row("quantity", j, t[j], {n: t[n] for n in _NBRS[j]}, _SINES[j])
                   for j in range(_P.cameras)]) for t in _TABLES]
_REPORTED = np.ones(_P.cameras, dtype=bool)
_ROW_CYCLE = cycle(_ROWS)


def _coordinator_frame() -> bytes:
    C, dis = assemble_cost_matrix(next(_ROW_CYCLE), _REPORTED)
    tree = association_tree(C, "greedy", "quantity", trusted=True)
    return wire.encode(wire.make_tree("bench", 0, tree, [], dis))


PAIRS = [
    ("camnode process K=10: im_overlap + cost rows", _process_before(10), _process_after(10)),
    ("camnode process K=20: im_overlap + cost rows", _process_before(20), _process_after(20)),
    ("render N=20 M=300", _render(reference_render), _render(render_images)),
]

CASES = [("coordinator frame N=20 (assemble + tree + encode)", _coordinator_frame, 1.0)]
