"""Benchmark of one full offline frame (SPEC §5–§9): render, im_overlap on every camera, cost
rows, assembly, tree and evaluation; N = 100 cameras, M = 500 markers, quantity cost, greedy.

The rig, space partition and overlap graph are built once at import (a run's static part); each
call renders the next frame of an endless :class:`sim.frames.FrameSource`.
"""

from __future__ import annotations

from coordinator.tree import association_tree
from sim.evaluate import evaluate_tree
from sim.simulate import RunParams, dynamic_cost, frame_source, frame_tables, make_rig, make_world

_P = RunParams(cameras=100, markers=500, cost="quantity", first_level="greedy", rays=2)
_WORLD = make_world(make_rig(_P), _P.cap)
_SOURCE = frame_source(_P, _WORLD.rig)


def _one_frame() -> None:
    frame = next(_SOURCE)
    tables = frame_tables(_WORLD.rig, frame, _P.sigma)
    C = dynamic_cost(_P.cost, tables, _WORLD)
    tree = association_tree(C, _P.first_level, _P.cost)
    evaluate_tree(tree, frame.images.observed, _P.rays)


CASES = [("simulate frame N=100 M=500 (quantity, greedy)", _one_frame, 100.0)]
