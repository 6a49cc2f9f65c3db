"""A finished take on a timeline: the run folder of `camsel launch` or `camsel simulate --out`
(results.json, rig.json, frames.jsonl, the trees, markers.c3d) as what the replay page draws.

The take's own figures (kept / partial / late over the frames, the latency of each frame) come
from the folder once; a frame's scene is made on request: its world regenerated from the run's
seed (one seed gives one world, as :mod:`camsel_cli.record` and the report's frame view rely on), its
markers coloured by the level of the run's tree that reconstructs them, and the reconstructed
points of markers.c3d where the run wrote them, scored against that truth as the run scores them
(true positives, ghosts, duplicates, missed markers: :func:`camsel_cli.report.mark_points`).
Frames drawn are kept in an LRU cache; the world is walked forward from the nearest checkpoint
(every CHECKPOINT frames), so scrubbing back costs at most CHECKPOINT steps of the random walk.
"""

from __future__ import annotations

import copy
import threading
from collections import Counter, OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
from markupsafe import Markup

from camsel.errors import InputError
from camsel_cli.record import _c3d_points, _frame_lines, frame_latency_ms
from camsel_cli.report import (
    POINT_KINDS,
    TAKE_NOTES,
    camera_name,
    fig_layout,
    mark_points,
    marker_levels,
    point_traces,
    scene_figure,
    tree_svg,
)

CHECKPOINT = 256  # frames between two saved world states
CACHED_FRAMES = 128  # frames' drawings kept (LRU)
MAX_BARS = 300  # the outcome figure groups frames into at most this many bars
MAX_POINTS = 5000  # the latency figure: one point a frame up to this, else mean and max per bin
POINTS_SERIES = {"true_positives": ("true positives", "#2ca02c"), "ghosts": ("ghosts", "#d62728"),
                 "missed": ("missed (seen by enough cameras, no point)", "#7f7f7f")}
OUTCOMES = (("kept", "#2ca02c"), ("partial", "#ff7f0e"), ("late", "#d62728"),
            ("no_tree", "#7f7f7f"), ("skipped", "#bbbbbb"))
SCENE_ROUND = 4  # decimals of a metre sent to the page: 0.1 mm


class World:
    """The run's frames by index (SPEC §5), regenerated from its seed: ``frame(t)`` walks the
    world from the nearest checkpoint at or before t (copies of the frame source taken every
    CHECKPOINT frames as the walk passes them) and renders frame t alone. Not thread-safe."""

    def __init__(self, params: Any, rig: Any) -> None:
        from sim.simulate import frame_source

        self._source = frame_source(params, rig)
        # Shared, never copied: the rig and a take's positions are read-only here.
        self._shared = {id(rig): rig, id(self._source.motion): self._source.motion}
        self._next = 0  # the frame the source's next advance() makes
        self._saved: dict[int, Any] = {0: self._copy()}

    def _copy(self) -> Any:
        return copy.deepcopy(self._source, dict(self._shared))

    def frame(self, t: int) -> Any:
        """Frame ``t`` (a :class:`sim.frames.Frame`), the same as the t-th of a full iteration."""
        from sim.frames import Frame

        if t < self._next:
            start = max(k for k in self._saved if k <= t)
            self._source, self._next = copy.deepcopy(self._saved[start], dict(self._shared)), start
        while True:
            if self._next % CHECKPOINT == 0 and self._next not in self._saved:
                self._saved[self._next] = self._copy()
            k, pred, truth = self._source.advance()
            self._next = k + 1
            if k == t:
                return Frame(frame=k, predictions=pred, images=self._source.render(k, truth), truth=truth)


def _bin_means(ys: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """A per-frame series ``ys`` (F,) in bins of ``width`` frames: each bin's centre (frame) and
    the mean of its values, NaN ones left out (NaN for a bin with none)."""
    starts = np.arange(0, ys.size, width)
    has = ~np.isnan(ys)
    n = np.add.reduceat(has.astype(np.int64), starts)
    total = np.add.reduceat(np.where(has, ys, 0.0), starts)
    return starts + (width - 1) / 2, np.where(n > 0, total / np.maximum(n, 1), np.nan)


class Replay:
    """One run folder, read once; ``frame(t)`` what the page draws of frame t (cached)."""

    def __init__(self, run_dir: str | Path) -> None:
        from camsel.rigio import rig_from_dict
        from camsel_cli.report import load_run
        from sim.simulate import RunParams

        self.dir = Path(run_dir)
        self.results, self.rig_dict = load_run(self.dir)
        params = self.results.get("params")
        if not isinstance(params, dict) or not self.results.get("levels"):
            raise InputError(f"{self.dir}: results.json holds no finished take (status "
                             f"{self.results.get('status') or 'unknown'})")
        self.rig = rig_from_dict(self.rig_dict, str(self.dir / "rig.json"))
        fields = set(RunParams.__dataclass_fields__)
        try:
            self.params = RunParams(**{k: v for k, v in params.items() if k in fields})
        except (TypeError, ValueError) as exc:
            raise InputError(f"{self.dir}: results.json's params are not a run's ({exc})") from None
        lat = self.results.get("latency") or {}
        self.lines = _frame_lines(self.dir, self.results)
        played = (lat.get("take") or {}).get("total")
        self.frames = int(played if isinstance(played, int) and played > 0 else self.params.frames)
        self.timed = any("outcome" in e for e in self.lines.values())  # a launch take, not offline
        self.rate = float(lat.get("rate_hz") or 10.0)
        self.budget_ms = lat.get("budget_ms")
        self.latency = frame_latency_ms(self.results, self.frames)
        self.trees = self.results.get("trees") or []
        self.names = [camera_name(c, j) for j, c in enumerate(self.rig_dict["cameras"])]
        self.points = _c3d_points(self.dir / "markers.c3d")
        self.labels = self._marker_labels()
        self._world = World(self.params, self.rig)
        self._static: Any = None  # the world's static part, for trees built here
        self._lock = threading.Lock()
        self._cache: OrderedDict[int, dict[str, Any]] = OrderedDict()

    def _marker_labels(self) -> list[str]:
        """The true markers' names: markers.c3d's first slots (one per true marker, in
        truth.c3d's order, :mod:`sim.c3d`), else M000, M001, …"""
        from sim.c3d import marker_labels

        m = int(self.params.markers)
        have = self.points[1] if self.points is not None else []
        return have[:m] if len(have) >= m else marker_labels(m)

    # ---- the take as a whole --------------------------------------------------------------

    def outcomes(self) -> list[str | None]:
        """Each frame's outcome (frames.jsonl; None where the run has no line of it)."""
        return [self.lines.get(t, {}).get("outcome") for t in range(self.frames)]

    def counts(self) -> list[dict[str, Any]]:
        """Frames per outcome over the take, with what each means (offline: every frame has
        its tree, no clock)."""
        if not self.timed:
            return [{"key": "frames", "label": "frames", "value": self.frames,
                     "note": "an offline run (camsel simulate): every frame has its tree, no clock"}]
        got = Counter(self.outcomes())
        return [{"key": name, "label": name.replace("_", " "), "value": got.get(name, 0),
                 "note": TAKE_NOTES[name]} for name, _ in OUTCOMES]

    def points_series(self) -> dict[str, np.ndarray] | None:
        """Each frame's 3D points as its line scored them (frames.jsonl, or an offline run's
        ``frames``): (F,) true positives, ghosts and missed markers of the tree's points, NaN
        where a frame has no points' scores (they never came, or it has no line); None for a run
        without reconstruction."""
        recs = [self.lines.get(t, {}).get("reconstruction") for t in range(self.frames)]
        trees = [r.get("tree") if isinstance(r, dict) else None for r in recs]
        if not any(isinstance(tr, dict) for tr in trees):
            return None

        def value(tr: Any, key: str) -> float:
            v = tr.get(key) if isinstance(tr, dict) else None
            return float(v) if isinstance(v, int | float) else np.nan

        return {key: np.array([value(tr, key) for tr in trees], dtype=float)
                for key in POINTS_SERIES}

    def points_figure(self, xaxis: dict[str, Any]) -> dict[str, Any] | None:
        """The tree's 3D points of every frame (:meth:`points_series`), a gap where a frame got
        none; a longer take as the mean of each bin of frames."""
        series = self.points_series()
        if series is None:
            return None
        width = max(1, -(-self.frames // MAX_POINTS))
        data = []
        for key, (name, colour) in POINTS_SERIES.items():
            xs, ys = _bin_means(series[key], width)
            label = name if width == 1 else f"{name}, mean of {width} frames"
            data.append({"type": "scatter", "mode": "lines", "name": label, "x": xs.tolist(),
                         "y": [None if np.isnan(y) else int(y) if width == 1 else round(float(y), 2)
                               for y in ys],
                         "line": {"color": colour}, "connectgaps": False,
                         "hovertemplate": f"frame %{{x}}: %{{y}} {name}<extra></extra>"})
        return {"data": data, "layout": fig_layout(
            "3D points of each frame: the tree's, scored against the truth (a gap: no points "
            "came)", 260, xaxis=xaxis, yaxis={"title": {"text": "markers"}, "rangemode": "tozero"})}

    def summary_figures(self) -> dict[str, dict[str, Any]]:
        """The outcome of the frames (stacked bars, ``MAX_BARS`` at most), each frame's 3D points
        (with reconstruction) and each frame's latency with the budget, on the frame axis."""
        figs: dict[str, dict[str, Any]] = {}
        xaxis = {"title": {"text": "frame"}, "range": [-0.5, self.frames - 0.5]}
        if self.timed:
            width = max(1, -(-self.frames // MAX_BARS))
            out = self.outcomes()
            starts = list(range(0, self.frames, width))
            data = []
            for name, colour in OUTCOMES:
                hits = np.array([o == name for o in out], dtype=np.int64)
                ys = np.add.reduceat(hits, starts).tolist() if hits.size else []
                if any(ys):
                    data.append({"type": "bar", "name": name.replace("_", " "), "x": [s + (width - 1) / 2
                                                                                    for s in starts],
                                 "y": ys, "width": width, "marker": {"color": colour},
                                 "hovertemplate": f"frames %{{x}}: %{{y}} {name}<extra></extra>"})
            figs["outcomes"] = {"data": data, "layout": fig_layout(
                "frames kept / partial / late over the take" + (f" ({width} frames a bar)" if width > 1
                                                                 else ""), 260, barmode="stack",
                xaxis=xaxis, yaxis={"title": {"text": "frames"}}, bargap=0)}
        points = self.points_figure(xaxis)
        if points is not None:
            figs["points"] = points
        ok = ~np.isnan(self.latency)
        if ok.any():
            data = self._latency_traces(ok)
            if self.budget_ms:
                data.append({"type": "scatter", "mode": "lines", "name": f"budget {self.budget_ms:g} ms",
                             "x": [0, self.frames - 1], "y": [self.budget_ms] * 2,
                             "line": {"color": "#2ca02c", "dash": "dot"}, "hoverinfo": "name"})
            figs["latency"] = {"data": data, "layout": fig_layout(
                "latency of each frame (ms)", 260, xaxis=xaxis,
                yaxis={"title": {"text": "ms"}, "rangemode": "tozero"})}
        return figs

    def _latency_traces(self, ok: np.ndarray) -> list[dict[str, Any]]:
        """Each frame's latency (ms, frame due → tree at the sim) as points; a longer take as the
        mean and the max of each bin of frames (a page cannot draw millions of points)."""
        name = "frame due → tree at the sim"
        if ok.sum() <= MAX_POINTS:
            xs = np.flatnonzero(ok)
            return [{"type": "scattergl", "mode": "markers", "name": name, "x": xs.tolist(),
                     "y": np.round(self.latency[ok], 3).tolist(), "marker": {"size": 4, "color": "#1f77b4"},
                     "hovertemplate": "frame %{x}: %{y:.2f} ms<extra></extra>"}]
        width = -(-self.frames // MAX_POINTS)
        centres, mean = _bin_means(self.latency, width)
        top = np.fmax.reduceat(self.latency, np.arange(0, self.frames, width))  # fmax: NaN left out
        has = ~np.isnan(mean)
        xs = centres[has].tolist()
        return [{"type": "scattergl", "mode": "lines", "name": f"{name}, max of {width} frames",
                 "x": xs, "y": np.round(top[has], 3).tolist(), "line": {"color": "#d62728", "width": 1}},
                {"type": "scattergl", "mode": "lines", "name": f"{name}, mean of {width} frames",
                 "x": xs, "y": np.round(mean[has], 3).tolist(), "line": {"color": "#1f77b4"}}]

    def page_config(self) -> dict[str, Any]:
        """What the replay page embeds: the take's length and rate, its figures and counts."""
        run = self.results.get("run") or {}
        return {"run": run.get("id") or self.dir.name, "dir": str(self.dir), "frames": self.frames,
                "rate": self.rate, "timed": self.timed, "figures": self.summary_figures(),
                "cameras": len(self.names), "markers": int(self.params.markers),
                "status": self.results.get("status") or "complete"}

    # ---- one frame ------------------------------------------------------------------------

    def frame(self, t: int) -> dict[str, Any]:
        """Frame ``t`` as the page draws it (cached, LRU); InputError outside the take."""
        if not 0 <= t < self.frames:
            raise InputError(f"frame {t} is not in the take (0..{self.frames - 1})")
        with self._lock:
            if t in self._cache:
                self._cache.move_to_end(t)
                return self._cache[t]
            fr = self._world.frame(t)
        shown = self._draw(t, fr)
        with self._lock:
            self._cache[t] = shown
            while len(self._cache) > CACHED_FRAMES:
                self._cache.popitem(last=False)
        return shown

    def _offline_tree(self, fr: Any) -> dict[str, Any]:
        """The tree `camsel simulate` builds of frame ``fr`` (SPEC §8), for a run that saved none."""
        from coordinator.tree import association_tree
        from sim.simulate import dynamic_cost, frame_tables, make_world

        p = self.params
        if self._static is None:
            self._static = make_world(self.rig, p.cap)
        C = self._static.static_cost() if p.cost == "static" else \
            dynamic_cost(p.cost, frame_tables(self.rig, fr, p.sigma, p.assign), self._static)
        return association_tree(C, p.first_level, p.cost)

    def _draw(self, t: int, fr: Any) -> dict[str, Any]:
        rays = int(self.params.rays)
        tree = self.trees[t] if t < len(self.trees) else None
        tree_source = "the run's"
        if tree is None:
            tree = self._offline_tree(fr)
            tree_source = "built here as camsel simulate would (the run saved none)"
        observed = np.asarray(fr.images.observed, dtype=bool)
        truth = np.round(fr.truth, SCENE_ROUND)
        m = truth.shape[0]
        levels = marker_levels(tree, observed, rays)
        view = {"frame": t, "truth": truth.tolist(), "seen_by": observed.sum(axis=0).tolist(),
                "p_min": [None] * m, "levels": levels}
        fig = scene_figure(self.rig_dict, tree, view, rays)
        fig["layout"].update(height=560, uirevision=str(self.dir))  # the user's camera stays
        rebuilt = self._rebuilt(t)
        points = None
        if rebuilt is not None:
            traces, points = point_overlay(rebuilt, fr.truth, observed.sum(axis=0) >= rays,
                                           float(self.params.marker_radius), self.labels)
            fig["data"] += traces
        line = self.lines.get(t, {})
        lat = self.latency[t]
        present = int((~np.isnan(fr.truth).any(axis=1)).sum())
        return {"frame": t, "fig": fig, "tree": Markup(tree_svg(tree, self.names)),
                "tree_source": tree_source,
                "outcome": line.get("outcome") or ("offline" if not self.timed else "not recorded"),
                "missing": [self.names[c] for c in line.get("missing") or [] if 0 <= c < len(self.names)],
                "partial": [self.names[c] for c in line.get("partial") or [] if 0 <= c < len(self.names)],
                "latency_ms": None if np.isnan(lat) else round(float(lat), 3),
                "markers": m, "present": present, "reconstructable": line.get("reconstructable"),
                "rebuilt": 0 if rebuilt is None else int(rebuilt.shape[0]), "points": points,
                "levels": [{"level": e["level"], "new": e["new"],
                            "share": round(100 * float(e.get("cumulative_share", 0.0)), 1)}
                           for e in line.get("levels") or []]}

    def _rebuilt(self, t: int) -> np.ndarray | None:
        """Frame t's reconstructed points (P, 3) m, from markers.c3d; None without."""
        if self.points is None or t >= self.points[0].shape[0]:
            return None
        xyz = self.points[0][t]
        return xyz[~np.isnan(xyz).any(axis=1)]


def point_overlay(points: np.ndarray, truth: np.ndarray, able: np.ndarray, radius: float,
                  labels: list[str]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """A frame's reconstructed points (P, 3) m over its ``truth`` (M, 3) m, marked by the run's
    scoring (:func:`camsel_cli.report.mark_points` within ``radius`` m; ``able`` (M,) the
    markers owed a point; ``labels`` their names): the scatter traces to add to the scene (the
    truth itself is already drawn) and the points as the frame JSON carries them
    (:func:`points_json`)."""
    marks = mark_points(points, truth, able, radius)
    return (point_traces(points, truth, marks, labels, with_truth=False),
            points_json(points, marks))


def points_json(points: np.ndarray, marks: dict[str, np.ndarray]) -> dict[str, Any]:
    """A frame's reconstructed points as the replay's frame JSON carries them: "xyz" (P, 3) m,
    the indices of its "ghosts" and "duplicates" among them, the "missed" true markers'
    indices, and the "counts" of each kind (:data:`camsel_cli.report.POINT_KINDS`)."""
    return {"xyz": np.round(points, SCENE_ROUND).tolist(),
            "ghosts": np.flatnonzero(marks["ghosts"]).tolist(),
            "duplicates": np.flatnonzero(marks["duplicates"]).tolist(),
            "missed": np.flatnonzero(marks["missed"]).tolist(),
            "counts": {k.replace(" ", "_"): int(marks[k].sum()) for k in POINT_KINDS}}
