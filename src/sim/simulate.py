"""The offline run: the whole per-frame pipeline in one process, no bus (SPEC §5–§9).

Per frame t (dynamic costs):

1. the world gives predictions x̂(t) and each camera's blobs (:class:`sim.frames.FrameSource`);
2. every camera j runs im_overlap on the markers predicted in its view → table (ids, p);
3. every camera computes its cost row from its own and its neighbours' tables (overlap graph,
   computed once from the space partition);
4. the coordinator assembles C (every camera reported) and builds the association tree;
5. the simulator scores the tree against the ground-truth observations.

Static cost: the rows come from the voxel overlaps once, the tree is built once and scored on every
frame's observations. The distributed run makes exactly these calls split across processes and
must produce the same trees bit for bit, so this module is a straight composition of the pure
functions of ``camnode``, ``coordinator`` and ``sim`` and adds nothing of its own.
"""

from __future__ import annotations

import math
import textwrap
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from camnode.cost import cost_matrix, static_matrix
from camnode.im_overlap import OverlapTable, im_overlap, predicted_in_view
from camnode.partition import overlap_counts, overlap_graph, space_partition
from camsel.geometry import Rig
from camsel.rigio import load_rig
from camsel.runspec import RunParams
from coordinator.assemble import assemble_cost_matrix
from coordinator.memory import MatchMemory
from coordinator.tree import association_tree
from sim.evaluate import IdentificationMean, evaluate_tree, identification_counts, present_markers
from sim.frames import Frame, FrameSource, rig_rng
from sim.rig import generate_rig

Table = tuple[np.ndarray, np.ndarray]
# Keys of run_simulation's result that a distributed run does not have.
OFFLINE_ONLY = ("identification", "reconstruction")
@dataclass(frozen=True, eq=False)
class World:
    """The per-run static part: rig, space partition and overlap graph (computed once)."""

    rig: Rig
    partition: np.ndarray   # (N, V) bool, V_j of SPEC §4
    adjacency: np.ndarray   # (N, N) bool overlap graph, False diagonal
    _static: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def static_cost(self) -> np.ndarray:
        """C of the static cost (SPEC §7), assembled as the coordinator would; cached."""
        if "C" not in self._static:
            rows = static_matrix(self.partition, self.rig.optical_axes, self.adjacency)
            self._static["C"] = assemble(rows)
        return self._static["C"]


@dataclass(frozen=True, eq=False)
class FrameResult:
    """One scored frame of an offline run."""

    frame: int
    tree: dict[str, Any]
    evaluation: dict[str, Any]
    C: np.ndarray
    identification: np.ndarray | None = None  # (N, 3) sim.evaluate.identification_counts
    reconstruction: dict[str, Any] | None = None  # sim.reconstruct.reconstruct_frame
    # keep_points: {"truth": (M, 3) m, NaN absent} and, when reconstructed, the tree's points
    # (reconstruct_frame's "frame_points": "points", "assigned", "residual_mm")
    points: dict[str, Any] | None = None


def make_rig(params: RunParams) -> Rig:
    """The rig of the run: ``params.rig`` loaded from file, else generated from the seed."""
    if params.rig is not None:
        return load_rig(params.rig)
    return generate_rig(params.cameras, rig_rng(params.seed), params.world_config())


def make_world(rig: Rig, cap: int | None) -> World:
    """Space partition and overlap graph of ``rig`` (SPEC §4, §7), once per run."""
    partition = space_partition(rig)
    return World(rig, partition, overlap_graph(overlap_counts(partition), cap))


def frame_source(params: RunParams, rig: Rig) -> FrameSource:
    """The frames of the run: world truth, predictions and images, from the seed (and the
    take of ``params.markers_from``, see :mod:`sim.motion`)."""
    if params.markers_from is None:
        return FrameSource(rig, params.markers, params.seed, params.world_config())
    from sim.motion import motion_for
    motion = motion_for(params, rig)
    motion.check_frames(params.frames)
    return FrameSource(rig, motion.n_markers, params.seed, params.world_config(), motion=motion)


def frame_overlaps(rig: Rig, frame: Frame, sigma: float, assign: str = "greedy"
                   ) -> list[OverlapTable]:
    """im_overlap of every camera on one frame (SPEC §6) → full tables indexed by camera."""
    out = []
    for j in range(rig.n_cameras):
        ids = predicted_in_view(rig, j, frame.predictions)
        out.append(im_overlap(rig, j, ids, frame.predictions[ids], sigma, frame.images.blobs(j),
                              assign=assign))
    return out


def frame_tables(rig: Rig, frame: Frame, sigma: float, assign: str = "greedy") -> list[Table]:
    """im_overlap of every camera on one frame (SPEC §6) → [(ids, p)] indexed by camera."""
    return [t.table for t in frame_overlaps(rig, frame, sigma, assign)]


def assemble(rows: np.ndarray) -> np.ndarray:
    """C from the cameras' rows when every camera reported (SPEC §10 step 4)."""
    C, _ = assemble_cost_matrix(rows, np.ones(rows.shape[0], dtype=bool))
    return C


def dynamic_cost(cost: str, tables: list[Table], world: World) -> np.ndarray:
    """C of a per-frame cost (quantity | quality) from the frame's tables."""
    return assemble(cost_matrix(cost, tables, world.rig.optical_axes, world.adjacency))


def combo_frames(params: RunParams, world: World, combos: Sequence[tuple[str, str]],
                 compute_ns: dict[str, int] | None = None, scratch: dict[str, Any] | None = None
                 ) -> Iterator[tuple[Frame, dict[tuple[str, str], tuple[np.ndarray, dict]]]]:
    """Every frame with the cost matrix and tree of each (cost, first_level) in ``combos``.

    One world drives all the combinations: im_overlap runs once per frame, each dynamic C once
    per frame per cost, each static tree once per run. This is what lets the experiment grid
    evaluate 12 variants for the price of one world. ``compute_ns["total"]``, given, adds up
    the wall time of the camera and coordinator work (im_overlap, costs, trees) of the frames.
    ``scratch["overlaps"]``, given, is set to the frame's im_overlap results when it ran them
    (None when it did not), for a caller that scores them.
    """
    static_trees = {(c, f): (world.static_cost(), association_tree(world.static_cost(), f, c))
                    for c, f in combos if c == "static"}
    dynamic = sorted({c for c, _ in combos if c != "static"})
    source = frame_source(params, world.rig)
    last: dict[tuple[str, str], tuple[np.ndarray, dict]] = {}
    for t, frame in zip(range(params.frames), source, strict=False):
        out: dict[tuple[str, str], tuple[np.ndarray, dict]] = {}
        # --rebuild-every K: frames between two builds reuse C and the tree of frame t − t % K
        # and skip im_overlap and the costs (the compute the variant saves).
        rebuild = t % params.rebuild_every == 0
        t0 = time.perf_counter_ns()
        overlaps = None
        if dynamic and rebuild:
            overlaps = frame_overlaps(world.rig, frame, params.sigma, params.assign)
            tables = [o.table for o in overlaps]
            Cs = {c: dynamic_cost(c, tables, world) for c in dynamic}
        for c, f in combos:
            if c == "static":
                out[(c, f)] = static_trees[(c, f)]
            elif not rebuild:
                out[(c, f)] = last[(c, f)]
            else:
                memory = MatchMemory(tables, world.rig.optical_axes, c, params.rays) \
                    if params.memory else None  # --memory: the frame's tables score levels ≥ 1
                out[(c, f)] = (Cs[c], association_tree(Cs[c], f, c, memory=memory))
        if compute_ns is not None:
            compute_ns["total"] = compute_ns.get("total", 0) + time.perf_counter_ns() - t0
        if scratch is not None:
            scratch["overlaps"] = overlaps
        last = out
        yield frame, out


def simulate_frames(params: RunParams, rig: Rig, compute_ns: dict[str, int] | None = None,
                    reconstruct: str | None = None, keep_points: bool = False
                    ) -> Iterator[FrameResult]:
    """The offline run of ``params`` on ``rig``, one scored :class:`FrameResult` per frame
    (``compute_ns``: see :func:`combo_frames`). ``reconstruct`` (``"geometry"`` |
    ``"identity"``): also match rays and triangulate along the tree, beside all pairs and the
    oracle (:func:`sim.reconstruct.reconstruct_frame`), outside the timed pipeline.
    ``keep_points``: each result's ``points`` holds the frame's truth and the tree's points."""
    world = make_world(rig, params.cap)
    key = (params.cost, params.first_level)
    scratch: dict[str, Any] = {}
    for frame, out in combo_frames(params, world, [key], compute_ns, scratch):
        C, tree = out[key]
        # Every frame's blob identities are scored: a frame whose tree was reused (or static)
        # ran no im_overlap, so it runs here, outside the timed pipeline.
        overlaps = scratch["overlaps"]
        if overlaps is None:
            overlaps = frame_overlaps(rig, frame, params.sigma, params.assign)
        ident = identification_counts(overlaps, frame.images)
        rec = None
        if reconstruct is not None:
            from sim.reconstruct import reconstruct_frame
            rec = reconstruct_frame(rig, frame.images, frame.truth, tree, params.rays,
                                    params.pixel_noise, reconstruct, overlaps,
                                    params.world_config().marker_radius, keep_points)
        points = None
        if keep_points:
            points = {"truth": frame.truth, **(rec.pop("frame_points") if rec else {})}
        yield FrameResult(frame.frame, tree, evaluate_tree(
            tree, frame.images.observed, params.rays, present_markers(frame.truth)), C, ident,
            rec, points)


_LEVEL_INT = ("level", "groups", "merges")
_TOP_MEAN = ("reconstructable", "all_pairs_ray_comparisons")


def _add_exact(partials: list[float], x: float) -> None:
    """Add x to the exact sum held as non-overlapping ``partials`` (Shewchuk; math.fsum of the
    partials is the correctly rounded total, whatever the order the values came in)."""
    i = 0
    for y in partials:
        if abs(x) < abs(y):
            x, y = y, x
        hi = x + y
        lo = y - (hi - x)
        if lo:
            partials[i] = lo
            i += 1
        x = hi
    partials[i:] = [x]


class EvaluationMean:
    """The mean of per-frame evaluations, accumulated one frame at a time in fixed memory.

    Ints are summed exactly, floats as exact sums (correctly rounded at the end), so the mean
    does not depend on the order frames are added in: the distributed sim, which scores trees
    as they arrive, and the offline run, which scores them in order, give the same bits.
    """

    def __init__(self) -> None:
        self.n = 0
        self._first: dict[str, Any] | None = None
        self._shape: tuple[tuple[int, int], ...] = ()
        self._top: dict[str, list[float] | int] = {}
        self._levels: list[dict[str, list[float] | int]] = []

    @staticmethod
    def _add(sums: dict[str, list[float] | int], k: str, v: Any) -> None:
        if isinstance(v, int) and not isinstance(v, bool):
            sums[k] = sums.get(k, 0) + v
        else:
            _add_exact(sums.setdefault(k, []), float(v))

    def add(self, e: dict[str, Any]) -> None:
        """One frame's :func:`sim.evaluate.evaluate_tree` result. Raises ValueError if its level
        structure differs from the frames added before."""
        shape = tuple((lv["groups"], lv["merges"]) for lv in e["levels"])
        if self._first is None:
            self._first, self._shape = e, shape
            self._levels = [{} for _ in e["levels"]]
        elif shape != self._shape:
            raise ValueError("frames have trees of different shapes; cannot average levels")
        self.n += 1
        for k in _TOP_MEAN:
            self._add(self._top, k, e[k])
        for sums, lv in zip(self._levels, e["levels"], strict=True):
            for k, v in lv.items():
                if k not in _LEVEL_INT:
                    self._add(sums, k, v)

    def _mean(self, s: list[float] | int) -> float:
        return s / self.n if isinstance(s, int) else math.fsum(s) / self.n

    def mean(self) -> dict[str, Any]:
        """The averaged evaluation (see :func:`average_evaluations`)."""
        if self._first is None:
            raise ValueError("no evaluation to average")
        if self.n == 1:
            return dict(self._first)
        levels = []
        for lv0, sums in zip(self._first["levels"], self._levels, strict=True):
            lv = {k: lv0[k] for k in _LEVEL_INT}
            for k in lv0:
                if k not in _LEVEL_INT:
                    lv[k] = self._mean(sums[k])
            levels.append(lv)
        out: dict[str, Any] = {k: self._mean(self._top[k]) for k in _TOP_MEAN}
        out["levels"] = levels
        out["group_comparisons"] = self._first["group_comparisons"]
        out["all_pairs_group_comparisons"] = self._first["all_pairs_group_comparisons"]
        return out


def average_evaluations(evals: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean over frames of per-frame evaluations (same tree shape, see below).

    One frame: returned unchanged (ints stay ints). Several: every count becomes a float mean,
    rate and share are means of the per-frame values; level, groups and merges are the same in
    every frame (the number of groups per level depends only on N: each level halves, rounding
    up) and stay ints. Raises ValueError if the frames' level structures differ. The sums are
    exact (:class:`EvaluationMean`).
    """
    acc = EvaluationMean()
    for e in evals:
        acc.add(e)
    return acc.mean()


def summarise_run(params: RunParams, n_cameras: int,
                  evaluations: Sequence[dict[str, Any]] | EvaluationMean,
                  frame_ids: Sequence[int] = (), rig: Rig | None = None) -> dict[str, Any]:
    """The result object of a run from its per-frame evaluations (offline and distributed alike).

    ``{"params", "reconstructable", "levels", "all_pairs_ray_comparisons", "group_comparisons",
    "all_pairs_group_comparisons"}`` averaged over the scored frames (:func:`average_evaluations`),
    plus ``"frames"`` = per-frame ``{"frame", **evaluation}`` when ``params.frames > 1`` and the
    evaluations are a list (an :class:`EvaluationMean`, the distributed sim's, has only the mean:
    its per-frame evaluations went to a file). ``n_cameras`` overrides ``params.cameras`` (a
    loaded rig decides N). A run of a take (``params.markers_from``, with its ``rig``) adds
    ``"motion"``: :meth:`sim.motion.Motion.summary`. With no scored frame (a distributed run
    that got no tree back) the levels are empty and the counts 0.
    """
    d = params.as_dict()
    d["cameras"] = int(n_cameras)
    streamed = isinstance(evaluations, EvaluationMean)
    if streamed and evaluations.n:
        avg = evaluations.mean()
    elif not streamed and evaluations:
        avg = average_evaluations(list(evaluations))
    else:
        avg = {"reconstructable": 0, "levels": [], "all_pairs_ray_comparisons": 0,
               "group_comparisons": n_cameras - 1,
               "all_pairs_group_comparisons": n_cameras * (n_cameras - 1) // 2}
    out: dict[str, Any] = {"params": d,
                           "reconstructable": avg["reconstructable"],
                           "levels": avg["levels"],
                           "all_pairs_ray_comparisons": avg["all_pairs_ray_comparisons"],
                           "group_comparisons": avg["group_comparisons"],
                           "all_pairs_group_comparisons": avg["all_pairs_group_comparisons"]}
    if params.markers_from is not None and rig is not None:
        from sim.motion import motion_for
        out["motion"] = motion_for(params, rig).summary(params.frames, params.sigma)
    if params.frames > 1 and not streamed:
        out["frames"] = [{"frame": int(t), **e} for t, e in zip(frame_ids, evaluations,
                                                                 strict=True)]
    return out


def frame_reconstruction(rec: dict[str, Any]) -> dict[str, Any]:
    """One frame's ``reconstruction`` in a run's ``frames``: :func:`sim.reconstruct.reconstruct_frame`'s
    {"tree" (with "by_level"), "all_pairs", "oracle"} scores, without its points."""
    from sim.reconstruct import PARTS
    return {part: rec[part] for part in PARTS}


def run_simulation(params: RunParams, on_frame: Callable[[int], None] | None = None,
                   save_trees: bool = False, compute_ns: dict[str, int] | None = None,
                   reconstruct: str | None = None,
                   on_points: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """One offline run → the :func:`summarise_run` object of its frames (with ``save_trees``,
    also ``trees``: every frame's tree, as `launch --save-trees` gives them); ``on_frame(t)`` is
    called after each frame t is scored (a progress bar); ``compute_ns``: see
    :func:`combo_frames`. Adds ``identification``: blob → marker precision and recall against the
    truth, overall and per camera (:func:`sim.evaluate.identification_summary`). With
    ``reconstruct`` (a mode of :func:`simulate_frames`) adds ``reconstruction``: the per-frame
    means of :class:`sim.reconstruct.ReconstructionMean`, and each entry of ``frames`` its own
    (:func:`frame_reconstruction`). ``on_points(points)``, given, gets
    each frame's :attr:`FrameResult.points` in frame order (a C3D writer); they are not kept."""
    rig = make_rig(params)
    results = []
    for r in simulate_frames(params, rig, compute_ns, reconstruct, on_points is not None):
        if on_points is not None:
            on_points(r.points)
            r = replace(r, points=None)
        results.append(r)
        if on_frame is not None:
            on_frame(r.frame)
    out = summarise_run(params, rig.n_cameras, [r.evaluation for r in results],
                        [r.frame for r in results], rig)
    if results:  # offline only (OFFLINE_ONLY): the cameras' blob choices are not on the wire
        ident = IdentificationMean()
        for r in results:
            ident.add_counts(r.identification)
        out["identification"] = ident.mean()
        if reconstruct is not None:
            from sim.reconstruct import ReconstructionMean
            acc = ReconstructionMean()
            for r in results:
                acc.add(r.reconstruction)
            out["reconstruction"] = acc.mean()
            for entry, r in zip(out.get("frames", ()), results, strict=False):
                entry["reconstruction"] = frame_reconstruction(r.reconstruction)
    if save_trees:
        out["trees"] = [r.tree for r in results]
    return out


def _num(x: float) -> str:
    return f"{x:d}" if isinstance(x, int) else f"{x:.1f}"


def format_levels_table(result: dict[str, Any]) -> str:
    """Human-readable per-level table of a :func:`run_simulation` result plus the baselines."""
    p = result["params"]
    head = (f"camsel simulate: N={p['cameras']} M={p['markers']} cost={p['cost']} "
            f"first-level={p['first_level']} rays={p['rays']} frames={p['frames']} "
            f"seed={p['seed']}")
    rows = [("level", "groups", "merges", "new", "rate", "unmatched", "cum.share", "ray comp.")]
    for lv in result["levels"]:
        rows.append((str(lv["level"]), str(lv["groups"]), str(lv["merges"]), _num(lv["new"]),
                     f"{lv['rate']:.3f}", _num(lv["unmatched"]),
                     f"{lv['cumulative_share']:.3f}", _num(lv["ray_comparisons"])))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [head, ""]
    for i, r in enumerate(rows):
        lines.append("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    tree_rays = sum(lv["ray_comparisons"] for lv in result["levels"])
    allp = result["all_pairs_ray_comparisons"]
    share = tree_rays / allp if allp else 0.0
    lines += textwrap.wrap(
        f"means per frame over {p['frames']} frame(s). groups: the level's camera groups; merges: "
        f"those made of two groups below; new: markers first reconstructable at the level (seen "
        f"by >= {p['rays']} cameras of one group); rate: new / markers unmatched before it; "
        "unmatched: after it; cum.share: share of the reconstructable markers done by the level; "
        "ray comp.: ray-pair comparisons its merges make (SPEC §9)", 100)
    lines += ["",
              f"reconstructable markers (seen by >= {p['rays']} cameras): "
              f"{_num(result['reconstructable'])} of {p['markers']}",
              f"ray-pair comparisons: tree {_num(tree_rays)} vs all-pairs {_num(allp)} "
              f"({100 * share:.1f}%)",
              f"group comparisons: tree {result['group_comparisons']} vs all-pairs "
              f"{result['all_pairs_group_comparisons']}"]
    mo = result.get("motion")
    if mo:
        def mm(x: float | None) -> str:
            return "-" if x is None else f"{1e3 * x:.2f}"
        lines.append(f"take {mo['file']}: {mo['markers']} markers, {mo['frames_per_pass']} frames "
                     f"a pass at {mo['rate_hz']:g} Hz, {mo['gaps']} gap samples; prediction error "
                     f"p50 {mm(mo['prediction_error_p50_m'])} mm, p99 "
                     f"{mm(mo['prediction_error_p99_m'])} mm; sigma used {mm(mo['sigma_used'])} mm")
    return "\n".join(lines)
