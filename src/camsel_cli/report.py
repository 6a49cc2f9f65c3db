"""Self-contained HTML pages of a run (parameters, the 3D scene, the association tree, the
per-level reconstruction, the latency profile, drops, skips and faults), of an experiment folder
and of a profile folder.

The pages come from the Jinja2 templates under camsel_cli/templates (autoescaped); this module builds
what they show. :func:`build_html` is pure (data in, HTML string out); :func:`load_run` reads a
run directory and :func:`frame_view` re-generates a frame offline (same seed, same world) for its
markers. The plotly.js bundle under camsel_cli/static is inlined, so a page opens with no network.
Values of results.json are shown for people (:func:`cell_text`): units from the key's suffix,
latency in ms, "—" for none, yes / no, mappings and records as tables, never JSON.
"""

from __future__ import annotations

import functools
import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from jinja2 import Environment, FileSystemBytecodeCache, PackageLoader, StrictUndefined
from markupsafe import Markup

from camsel.errors import InputError

PYRAMID_DEPTH_M = 0.5  # length of a drawn view pyramid: long enough to see, short enough to read
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")
LEVEL_COLOURS = ("#2ca02c", "#1f77b4", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf",
                 "#bcbd22")
MAX_TREE_LABELS = 120  # a level with more groups shows its scores on hover only
FIG_TOP_PX = 78  # room above a plot for its title below plotly's toolbar (the modebar, ~30 px)


def plotly_js() -> str:
    """The vendored plotly.js bundle (package data of app)."""
    return resources.files("camsel_cli").joinpath("static/plotly.min.js").read_text(encoding="utf-8")


# ---- templates and values for people -----------------------------------------------------------

#: Key suffix → (factor, unit): a value under ``*_us`` is shown in ms, and so on.
SUFFIX_UNITS = (("_us", 1e-3, "ms"), ("_ns", 1e-6, "ms"), ("_ms", 1.0, "ms"), ("_s", 1.0, "s"),
                ("_hz", 1.0, "Hz"), ("_mm", 1.0, "mm"), ("_px", 1.0, "px"), ("_mb", 1.0, "MiB"),
                ("_bytes", 1.0, "bytes"))
#: Keys whose unit their name does not carry (RunParams and the run's settings).
KEY_UNITS = {"sigma": "m", "pixel_noise": "px", "voxel": "m", "ms": "ms"}
#: Suffixes a label drops (the value shows the unit); "rx_bytes" stays apart from "rx".
LABEL_DROPS = ("_us", "_ns", "_ms", "_s", "_hz", "_mm", "_px")


def _num_text(x: float) -> str:
    """A number as a person reads it: integers whole, else 3 significant digits (1 decimal from
    100 up, none from 10,000)."""
    if isinstance(x, int):
        return str(x)
    if not math.isfinite(x):
        return "—" if math.isnan(x) else ("∞" if x > 0 else "−∞")
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    a = abs(x)
    return f"{x:.0f}" if a >= 1e4 else f"{x:.1f}" if a >= 100 else f"{x:.3g}"


def _unit(key: str) -> tuple[float, str]:
    for suffix, factor, unit in SUFFIX_UNITS:
        if key.endswith(suffix) and len(key) > len(suffix):
            return factor, unit
    return 1.0, KEY_UNITS.get(key, "")


def cell_text(v: Any, key: str = "") -> str:
    """One scalar of results.json as a page shows it: None "—", booleans yes / no, numbers with the
    unit of ``key`` (``p99_us`` 101071.7 → "101.1 ms", ``sigma`` 0.05 → "0.05 m")."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        factor, unit = _unit(str(key))
        text = _num_text(v * factor if factor != 1.0 else v)
        return f"{text} {unit}" if unit else text
    return str(v)


def label(key: Any) -> str:
    """A results.json key as a column or row name: its time or rate suffix dropped (the value
    carries the unit), underscores as spaces."""
    k = str(key)
    for suffix in LABEL_DROPS:
        if k.endswith(suffix) and len(k) > len(suffix):
            k = k[: -len(suffix)]
            break
    return k.replace("_", " ")


def _columns(rows: list[dict[str, Any]]) -> list[str]:
    """Every key of a list of records, in first-seen order."""
    return list(dict.fromkeys(k for r in rows for k in r))


def asset(name: str) -> Markup:
    """A script or style sheet under camsel_cli/templates, to inline as it is."""
    return Markup(resources.files("camsel_cli").joinpath(f"templates/{name}").read_text(encoding="utf-8"))


def _bytecode_cache() -> FileSystemBytecodeCache | None:
    try:
        return FileSystemBytecodeCache()
    except (OSError, RuntimeError):  # no private temporary directory here: compile each time
        return None


@functools.lru_cache(maxsize=1)
def templates() -> Environment:
    """The pages' Jinja2 environment: autoescaped, strict about undefined names, JSON for the
    embedded figure data kept in order and without NaN. Compiled templates are cached on disk
    (Jinja2's per-user cache directory, checked against each template's source): compiling them
    cost every process that writes a page about 0.1 s of CPU."""
    env = Environment(loader=PackageLoader("camsel_cli", "templates"), autoescape=True,
                      undefined=StrictUndefined, trim_blocks=True, lstrip_blocks=True,
                      bytecode_cache=_bytecode_cache())
    env.filters.update(cell=cell_text, label=label, columns=_columns, unit_key=unit_key)
    env.globals["asset"] = asset
    env.policies["json.dumps_kwargs"] = {"sort_keys": False, "allow_nan": False}
    return env


def render(template: str, js: str | None = None, **context: Any) -> str:
    """Page ``template`` with ``context``; ``js`` the plotly bundle to inline (default the
    vendored one, "" for none)."""
    return templates().get_template(template).render(
        plotly=Markup(js if js is not None else plotly_js()), **context)


def rows_of(section: dict[str, Any] | None, notes: dict[str, str] | None = None,
            skip: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """Key/value rows of one results.json section for the ``kv`` macro, with what a known count
    means (``notes``); keys in ``skip`` are drawn elsewhere."""
    return [{"key": k, "label": label(k), "value": v, "note": (notes or {}).get(k, "")}
            for k, v in (section or {}).items() if k not in skip]

def unit_key(key: Any, parent: Any) -> str:
    """The key whose unit a nested value takes: its own, else its parent's (``cpu_s: {sim: …}``
    is in s)."""
    k = str(key)
    return k if _unit(k)[1] else str(parent)


def load_run(run_dir: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(results, rig dict) of a run directory written by `camsel launch`; the trees come from
    results.json or else DIR/trees.jsonl."""
    d = Path(run_dir)
    if not d.is_dir():
        raise InputError(f"{d} is not a directory")
    try:
        results = json.loads((d / "results.json").read_text())
        rig = json.loads((d / "rig.json").read_text())
    except FileNotFoundError as exc:
        raise InputError(f"{d} is not a run directory: {Path(exc.filename).name} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{d}: unreadable JSON ({exc})") from None
    if not isinstance(results, dict) or not isinstance(rig, dict) or "cameras" not in rig:
        raise InputError(f"{d}: results.json or rig.json is not a camsel run's")
    for key, kind in (*((k, dict) for k in ("params", "run", "latency", "drops", "faults", "raw")),
                      *((k, list) for k in ("levels", "frames", "trees"))):
        if results.get(key) is not None and not isinstance(results[key], kind):
            raise InputError(f"{d}: results.json's {key} is not a {kind.__name__}")
    trees_file = d / "trees.jsonl"
    if "trees" not in results and trees_file.is_file():
        trees: dict[int, Any] = {}
        for line in trees_file.read_text().splitlines():
            try:
                e = json.loads(line)
                trees[int(e["frame"])] = e["tree"]
            except (ValueError, KeyError, TypeError):
                continue  # a torn last line of a cut-short take
        if trees:
            results["trees"] = [trees.get(t) for t in range(max(trees) + 1)]
    return results, rig


def frame_view(results: dict[str, Any], rig_path: str | Path, frame: int) -> dict[str, Any]:
    """Frame ``frame`` of the run re-generated offline: marker positions, how many cameras see
    each, the lowest p im_overlap gave each, and the tree (the run's, else built offline as
    `camsel simulate` would). Raises InputError where the frame cannot be re-generated."""
    from camsel.rigio import load_rig
    from coordinator.tree import association_tree
    from sim.evaluate import present_markers
    from sim.simulate import RunParams, dynamic_cost, frame_source, frame_tables, make_world

    p = dict(results.get("params") or {})
    fields = set(RunParams.__dataclass_fields__)
    p = {k: v for k, v in p.items() if k in fields}
    p["rig"] = str(rig_path)
    try:
        params = RunParams(**p)
        rig = load_rig(rig_path)
        source = frame_source(params, rig)
        fr = None
        for t, f in enumerate(source):
            if t == frame:
                fr = f
                break
    except (TypeError, ValueError, OSError) as exc:
        raise InputError(f"cannot re-generate frame {frame}: {exc}") from None
    assert fr is not None
    tables = frame_tables(rig, fr, params.sigma)
    m = fr.truth.shape[0]
    p_min = np.full(m, np.nan)
    for ids, pr in tables:
        ids = np.asarray(ids, dtype=np.int64)
        if ids.size:
            cur = p_min[ids]
            p_min[ids] = np.where(np.isnan(cur), pr, np.minimum(cur, pr))
    trees = results.get("trees") or []
    tree = trees[frame] if frame < len(trees) else None
    source_of_tree = "run"
    if tree is None:
        world = make_world(rig, params.cap)
        C = world.static_cost() if params.cost == "static" else \
            dynamic_cost(params.cost, tables, world)
        tree = association_tree(C, params.first_level, params.cost)
        source_of_tree = "offline"
    obs = np.asarray(fr.images.observed, dtype=bool)
    return {"frame": frame, "truth": fr.truth.tolist(), "seen_by": obs.sum(axis=0).tolist(),
            "observed": obs, "p_min": [None if math.isnan(x) else float(x) for x in p_min],
            "present": present_markers(fr.truth), "tree": tree, "tree_source": source_of_tree}


def marker_levels(tree: dict[str, Any], observed: np.ndarray, rays: int) -> list[int | None]:
    """The level at which each marker is first reconstructed (SPEC §9), None if never."""
    from sim.evaluate import membership
    obs = np.asarray(observed, dtype=bool)
    out: list[int | None] = [None] * obs.shape[1]
    done = np.zeros(obs.shape[1], dtype=bool)
    for ell, groups in enumerate(tree["levels"]):
        hit = ((membership(groups, obs.shape[0]) @ obs.astype(float)) >= rays - 0.5).any(axis=0)
        for i in np.flatnonzero(hit & ~done):
            out[int(i)] = ell
        done |= hit
    return out


# ---- the figures (plotly figure dicts) ----------------------------------------------------------

def fig_layout(title: str, height: int, **extra: Any) -> dict[str, Any]:
    """A figure's layout: its title at the top left, in a top margin tall enough to hold it
    below plotly's toolbar (plotly centres it there), and a legend always (plotly hides a
    one-trace legend by default)."""
    return {"title": {"text": title, "x": 0.02, "xanchor": "left"},
            "height": height, "margin": {"t": FIG_TOP_PX}, "showlegend": True, **extra}


def _box_lines(origin: list[float], volume: list[float]) -> tuple[list, list, list]:
    o, v = np.asarray(origin, float), np.asarray(volume, float)
    corners = [o + v * np.array([i, j, k]) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    xs: list = []
    ys: list = []
    zs: list = []
    for a in range(8):
        for b in range(a + 1, 8):
            if bin(a ^ b).count("1") == 1:  # corners that differ in one coordinate: an edge
                for c in (corners[a], corners[b]):
                    xs.append(float(c[0]))
                    ys.append(float(c[1]))
                    zs.append(float(c[2]))
                xs.append(None)
                ys.append(None)
                zs.append(None)
    return xs, ys, zs


def camera_pairs(tree: dict[str, Any] | None, n: int) -> list[int | None]:
    """Index of each camera's level-0 group in ``tree`` (None without a tree)."""
    out: list[int | None] = [None] * n
    if tree and tree.get("levels"):
        for g, group in enumerate(tree["levels"][0]):
            for c in group["cameras"]:
                if 0 <= int(c) < n:
                    out[int(c)] = g
    return out


def camera_name(cam: dict[str, Any], j: int) -> str:
    """A camera as people name it: its rig.json ``name`` (a serial) beside its id, else
    "camera <id>"."""
    ident = cam.get("id", j)
    name = cam.get("name")
    return f"{name} (camera {ident})" if name and name != f"cam{ident}" else f"camera {ident}"


def _camera_lines(cams: list[dict[str, Any]], pos: np.ndarray, R: np.ndarray,
                  axis_len: float) -> tuple[list[list], list[list]]:
    """(optical axes, view pyramids) as [xs, ys, zs] polylines, None between cameras."""
    axes: list[list] = [[], [], []]
    pyr: list[list] = [[], [], []]
    for j, c in enumerate(cams):
        e = pos[j] + axis_len * R[j][:, 2]
        for k in range(3):
            axes[k].extend((float(pos[j][k]), float(e[k]), None))
        Kinv = np.linalg.inv(np.asarray(c["K"], float))
        w, h = float(c.get("width", 1024)), float(c.get("height", 1024))
        tips = []
        for u, v in ((0, 0), (w, 0), (w, h), (0, h)):
            ray = Kinv @ np.array([u, v, 1.0])
            tips.append(pos[j] + R[j] @ (ray * PYRAMID_DEPTH_M / ray[2]))
        # Apex to each corner, then the rim: one polyline per camera, None between cameras.
        seq = [pos[j], tips[0], tips[1], pos[j], tips[2], tips[3], pos[j], tips[0], tips[3],
               tips[2], tips[1]]
        for k in range(3):
            pyr[k].extend([float(pt[k]) for pt in seq] + [None])
    return axes, pyr


def _rig_traces(rig: dict[str, Any], tree: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The volume's box, the cameras (coloured by their level-0 group in ``tree``), their
    optical axes and their view pyramids (hidden until asked for), in that order."""
    cams = rig["cameras"]
    volume = rig.get("volume", [5.0, 5.0, 5.0])
    n = len(cams)
    pos = np.array([c["T_wc"] for c in cams], float).reshape(n, 3)
    R = np.array([c["R_wc"] for c in cams], float).reshape(n, 3, 3)
    axes, pyr = _camera_lines(cams, pos, R, 0.08 * float(np.linalg.norm(volume)))
    pairs = camera_pairs(tree, n)
    cam_col = ["#444444" if g is None else PALETTE[g % len(PALETTE)] for g in pairs]
    cam_text = [camera_name(c, j) + ("" if pairs[j] is None else f"<br>level-0 group {pairs[j]}")
                for j, c in enumerate(cams)]
    bx, by, bz = _box_lines(rig.get("origin", [0.0, 0.0, 0.0]), volume)
    return [
        {"type": "scatter3d", "mode": "lines", "x": bx, "y": by, "z": bz, "name": "volume",
         "line": {"color": "#888", "width": 2}, "hoverinfo": "skip"},
        {"type": "scatter3d", "mode": "markers", "name": "cameras",
         "x": pos[:, 0].tolist(), "y": pos[:, 1].tolist(), "z": pos[:, 2].tolist(),
         "marker": {"size": 4, "color": cam_col, "symbol": "square"}, "text": cam_text,
         "hoverinfo": "text"},
        {"type": "scatter3d", "mode": "lines", "name": "optical axes", "x": axes[0], "y": axes[1],
         "z": axes[2], "line": {"color": "#555", "width": 2}, "hoverinfo": "skip"},
        {"type": "scatter3d", "mode": "lines", "name": "view pyramids", "x": pyr[0], "y": pyr[1],
         "z": pyr[2], "line": {"color": "#aa7", "width": 1}, "hoverinfo": "skip",
         "visible": False},
    ]


def _status_key(seen_by: int, level: int | None, rays: int) -> tuple[tuple[int, int], str]:
    """(sort key, legend name) of a marker's status."""
    if seen_by < rays:
        return (2, 0), f"seen by < {rays} cameras"
    if level is None:
        return (1, 0), "not reconstructed"
    return (0, level), f"reconstructed at level {level}"


def _marker_traces(view: dict[str, Any], rays: int) -> list[dict[str, Any]]:
    """One trace per marker status of the frame in ``view`` (reconstructed at each level in
    order, not reconstructed, seen by too few cameras); absent markers are left out."""
    truth = np.asarray(view["truth"], float)
    levels = view["levels"] if "levels" in view else \
        marker_levels(view["tree"], view["observed"], rays)  # the live view sends its own
    groups: dict[tuple[tuple[int, int], str], list[int]] = {}
    for i in np.flatnonzero(~np.isnan(truth).any(axis=1)).tolist():
        groups.setdefault(_status_key(view["seen_by"][i], levels[i], rays), []).append(i)
    traces = []
    for (order, key), idx in sorted(groups.items()):
        col = LEVEL_COLOURS[order[1] % len(LEVEL_COLOURS)] if order[0] == 0 else \
            "#d62728" if order[0] == 1 else "#bbbbbb"
        pm = [view["p_min"][i] for i in idx]
        # Symbol: identified with p = 1 by every camera that saw it (circle) or not (diamond).
        sym = ["diamond" if (v is not None and v < 1.0) else "circle" for v in pm]
        text = [f"marker {i}<br>{key}<br>seen by {view['seen_by'][i]}"
                + ("" if v is None else f"<br>min p {v:.3f}") for i, v in zip(idx, pm, strict=True)]
        traces.append({"type": "scatter3d", "mode": "markers", "name": key,
                       "x": truth[idx, 0].tolist(), "y": truth[idx, 1].tolist(),
                       "z": truth[idx, 2].tolist(), "text": text, "hoverinfo": "text",
                       "marker": {"size": 3, "color": col, "symbol": sym}})
    return traces


def scene_figure(rig: dict[str, Any], tree: dict[str, Any] | None,
                 view: dict[str, Any] | None, rays: int) -> dict[str, Any]:
    """The 3D view: the volume's box, cameras with optical axes and (toggled) view pyramids,
    and the frame's markers coloured by status."""
    traces = _rig_traces(rig, tree) + ([] if view is None else _marker_traces(view, rays))
    n_pyr = 3
    layout = fig_layout("scene" + ("" if view is None else f" — frame {view['frame']}"), 640)
    layout.update({
        "margin": {"l": 0, "r": 0, "t": FIG_TOP_PX, "b": 0},
        "scene": {"aspectmode": "data", "xaxis": {"title": {"text": "x (m)"}},
                  "yaxis": {"title": {"text": "y (m)"}}, "zaxis": {"title": {"text": "z (m)"}}},
        "legend": {"itemsizing": "constant"},
        "updatemenus": [{"type": "buttons", "direction": "right", "x": 0, "y": 1.0,
                         "xanchor": "left", "yanchor": "top", "buttons": [
                             {"label": "show view pyramids", "method": "restyle",
                              "args": [{"visible": True}, [n_pyr]]},
                             {"label": "hide view pyramids", "method": "restyle",
                              "args": [{"visible": False}, [n_pyr]]}]}],
    })
    return {"data": traces, "layout": layout}


# ---- reconstructed points over the truth ------------------------------------------------------

#: Names of what a reconstructed point or a true marker turned out to be, in trace order.
POINT_KINDS = ("true positives", "ghosts", "duplicates", "missed")


def mark_points(points: np.ndarray, truth: np.ndarray, reconstructable: np.ndarray,
                radius: float) -> dict[str, np.ndarray]:
    """Which of a frame's points (P, 3) m are true positives, ghosts or duplicates and which
    true markers (``truth`` (M, 3) m, NaN rows absent) were missed, by the run's own scoring
    (:func:`sim.reconstruct.score_points`, one to one within ``radius`` m). ``reconstructable``
    (M,) bool: the markers a point was owed for. Returns (P,) bool masks "true positives",
    "ghosts", "duplicates", (M,) bool "missed", and (P,) int64 "assigned" (the marker of each
    true positive, negative otherwise)."""
    from sim.reconstruct import DUPLICATE, GHOST, score_points

    pts = np.asarray(points, float).reshape(-1, 3)
    truth = np.asarray(truth, float).reshape(-1, 3)
    assigned = score_points(pts, truth, np.asarray(reconstructable, bool), radius)["assigned"]
    taken = np.zeros(truth.shape[0], dtype=bool)
    taken[assigned[assigned >= 0]] = True
    present = ~np.isnan(truth).any(axis=1)
    return {"true positives": assigned >= 0, "ghosts": assigned == GHOST,
            "duplicates": assigned == DUPLICATE,
            "missed": present & np.asarray(reconstructable, bool) & ~taken, "assigned": assigned}


def _xyz(a: np.ndarray) -> dict[str, list[float]]:
    a = np.round(np.asarray(a, float).reshape(-1, 3), 4)  # 0.1 mm: what a page can show
    return {"x": a[:, 0].tolist(), "y": a[:, 1].tolist(), "z": a[:, 2].tolist()}


def point_traces(points: np.ndarray, truth: np.ndarray, marks: dict[str, np.ndarray],
                 labels: list[str] | None = None, with_truth: bool = True) -> list[dict[str, Any]]:
    """Scatter3d traces of a frame's points over its truth (:func:`mark_points`' ``marks``):
    the present true markers (``with_truth``), true positives (green dots), ghosts (red x),
    duplicates (orange x), missed markers (hollow circles on the truth), each legend name with
    its count. Hover says the distance to the point's marker (true positive, duplicate) or to
    the nearest true marker (ghost), in mm. ``labels``: the markers' names (default their index)."""
    pts = np.asarray(points, float).reshape(-1, 3)
    truth = np.asarray(truth, float).reshape(-1, 3)
    present = np.flatnonzero(~np.isnan(truth).any(axis=1))
    names = np.asarray(labels if labels is not None else [str(i) for i in range(truth.shape[0])],
                       dtype=object)
    near_mm = np.full(pts.shape[0], np.nan)
    near = np.zeros(pts.shape[0], dtype=np.int64)
    if pts.shape[0] and present.size:
        from scipy.spatial import cKDTree

        d, j = cKDTree(truth[present]).query(pts)
        near_mm, near = 1e3 * d, present[j]
    a = marks["assigned"]
    tp = a >= 0
    own = np.where(tp, a, near)  # a true positive's own marker, else the nearest
    dist = near_mm.copy()
    dist[tp] = 1e3 * np.linalg.norm(pts[tp] - truth[a[tp]], axis=1)
    traces = []
    if with_truth:
        traces.append({"type": "scatter3d", "mode": "markers", "uid": "points-truth",
                       "name": f"true markers ({present.size})", **_xyz(truth[present]),
                       "customdata": names[present].tolist(),
                       "hovertemplate": "true marker %{customdata}<extra></extra>",
                       "marker": {"size": 3, "color": "#9a9a9a"}})
    styles = {"true positives": ({"size": 4, "color": "#2ca02c", "symbol": "circle"},
                                 "true positive: marker %{customdata[0]}, %{customdata[1]:.1f} mm"),
              "ghosts": ({"size": 5, "color": "#d62728", "symbol": "x"},
                         "ghost: nearest true marker %{customdata[0]} at %{customdata[1]:.0f} mm"),
              "duplicates": ({"size": 5, "color": "#ff7f0e", "symbol": "x"},
                             "duplicate: near marker %{customdata[0]} (%{customdata[1]:.1f} mm), "
                             "which another point took")}
    for kind, (marker, hover) in styles.items():
        sel = marks[kind]
        if kind == "duplicates" and not sel.any():
            continue  # rare after the tree's last level: no empty legend entry for it
        traces.append({"type": "scatter3d", "mode": "markers", "uid": f"points-{kind.replace(' ', '-')}",
                       "name": f"{kind} ({int(sel.sum())})", **_xyz(pts[sel]),
                       "customdata": np.c_[names[own[sel]], np.round(dist[sel], 1)].tolist(),
                       "hovertemplate": hover + "<extra></extra>", "marker": marker})
    miss = np.flatnonzero(marks["missed"])
    traces.append({"type": "scatter3d", "mode": "markers", "uid": "points-missed",
                   "name": f"missed ({miss.size})", **_xyz(truth[miss]),
                   "customdata": names[miss].tolist(),
                   "hovertemplate": "missed: true marker %{customdata}, no point within the radius"
                                    "<extra></extra>",
                   "marker": {"size": 9, "symbol": "circle-open", "color": "#9467bd",
                              "line": {"width": 2}}})
    return traces


def points_frame(run_dir: str | Path, results: dict[str, Any], rig: dict[str, Any]
                 ) -> dict[str, Any] | None:
    """The frame of DIR/markers.c3d with the most points, against DIR/truth.c3d: {"frame",
    "points" (P, 3) m, "truth" (M, 3) m, "labels", "reconstructable" (M,) bool, "seen" (True when
    reconstructable is the markers seen by ≥ rays cameras of the frame made again from the run's
    seed, False when it is every present marker), "radius" m}. None without both files; InputError
    if one cannot be read."""
    from sim.c3d import MARKERS_FILE, TRUTH_FILE, read_points
    from sim.simulate import RunParams

    d = Path(run_dir)
    if not ((d / MARKERS_FILE).is_file() and (d / TRUTH_FILE).is_file()):
        return None
    try:
        xyz, _, _ = read_points(d / MARKERS_FILE)
        truth, labels, _ = read_points(d / TRUTH_FILE)
    except (RuntimeError, ValueError, KeyError, OSError) as exc:  # ezc3d raises plain errors
        raise InputError(f"{d}: a C3D file is not readable ({exc})") from None
    frames = min(xyz.shape[0], truth.shape[0])
    if frames == 0:
        return None
    valid = ~np.isnan(xyz[:frames]).any(axis=2)
    t = int(np.argmax(valid.sum(axis=1)))  # the first frame with the most points
    params = dict(results.get("params") or {})
    radius = float(params.get("marker_radius", RunParams.marker_radius))
    truth_t = truth[t]
    able, seen = ~np.isnan(truth_t).any(axis=1), False
    observed = _observed_again(params, rig, d, t, truth_t)
    if observed is not None:
        able, seen = observed.sum(axis=0) >= int(params.get("rays", RunParams.rays)), True
    return {"frame": t, "points": xyz[t][valid[t]], "truth": truth_t, "labels": labels,
            "reconstructable": able, "seen": seen, "radius": radius}


def _observed_again(params: dict[str, Any], rig: dict[str, Any], run_dir: Path, t: int,
                    truth: np.ndarray) -> np.ndarray | None:
    """(N, M) bool which camera saw which marker in frame ``t``, the frame made again from the
    run's params and seed (the replay's walk: only frame t is rendered); None if it cannot be
    made or its markers are not those of truth.c3d (then no one knows who saw what)."""
    from camsel.rigio import rig_from_dict
    from camsel_cli.replay import World
    from sim.simulate import RunParams

    fields = set(RunParams.__dataclass_fields__)
    try:
        fr = World(RunParams(**{k: v for k, v in params.items() if k in fields}),
                   rig_from_dict(rig, str(run_dir / "rig.json"))).frame(t)
    except (InputError, TypeError, ValueError, KeyError, OSError, IndexError):
        return None
    if fr.truth.shape != truth.shape or not np.allclose(fr.truth, truth, atol=1e-4, equal_nan=True):
        return None
    return np.asarray(fr.images.observed, dtype=bool)


def points_figure(pf: dict[str, Any]) -> dict[str, Any]:
    """The 3D figure of :func:`points_frame`: its points over its truth, ghosts and misses
    marked (:func:`point_traces`)."""
    marks = mark_points(pf["points"], pf["truth"], pf["reconstructable"], pf["radius"])
    traces = point_traces(pf["points"], pf["truth"], marks, pf["labels"])
    layout = fig_layout(f"reconstructed points over the truth — frame {pf['frame']} "
                        "(the frame with the most points)", 620)
    layout.update({"margin": {"l": 0, "r": 0, "t": FIG_TOP_PX, "b": 0},
                   "scene": {"aspectmode": "data", "xaxis": {"title": {"text": "x (m)"}},
                             "yaxis": {"title": {"text": "y (m)"}},
                             "zaxis": {"title": {"text": "z (m)"}}},
                   "legend": {"itemsizing": "constant"}})
    return {"data": traces, "layout": layout}


def points_caption(pf: dict[str, Any], rays: int) -> str:
    """What :func:`points_figure` shows, in words."""
    r_mm = _num_text(1e3 * float(pf["radius"]))
    owed = (f"missed: markers seen by ≥ {rays} cameras in this frame (the frame made again "
            "from the run's seed) that no point took" if pf["seen"] else
            "missed: true markers present in truth.c3d that no point took — the C3D files do "
            "not say which markers enough cameras saw, so every present marker counts here, "
            "and a marker seen by too few cameras shows as missed too")
    return (f"Frame {pf['frame']} of markers.c3d (the frame with the most points) over "
            f"truth.c3d. A point is a true positive when the one-to-one matching of points to "
            f"true markers within the marker radius ({r_mm} mm) gives it a marker; a ghost when no "
            f"true marker lies that near; a duplicate when one does but another point took it; "
            f"{owed}. Hover a point for its distance.")


RECON_PARTS = (("tree", "tree"), ("all_pairs", "all pairs"), ("oracle", "oracle"))
RECON_COLUMNS = (("points", "points"), ("true_positives", "true positives"), ("ghosts", "ghosts"),
                 ("duplicates", "duplicates"), ("missed", "missed"), ("rms_mm", "RMS"),
                 ("p95_mm", "p95"), ("ray_tests", "ray tests"), ("ms", "time"))


def reconstruction_table(rec: Any, rays: int, distributed: bool,
                         frame: int | None = None) -> dict[str, Any] | None:
    """results.json's ``reconstruction`` (per-frame means) as a grid: the tree after each of its
    levels, the tree, all pairs and the oracle; a part the run did not measure (a distributed
    take's baselines) says so. "rest": its other keys as key/value rows. None without a
    reconstruction. ``frame``: ``rec`` is that frame's own (its entry of ``frames``)."""
    if not isinstance(rec, dict) or not isinstance(rec.get("tree"), dict):
        return None
    unmeasured = "not measured in a distributed take" if distributed else "not measured"
    if frame is not None and distributed:
        unmeasured = "not run on this frame (after the take, on sampled frames only)"
    parts = [(f"tree, after level {lv.get('level')}", lv) for lv in rec["tree"].get("by_level") or []
             if isinstance(lv, dict)]
    parts += [(name, rec.get(k)) for k, name in RECON_PARTS]
    rows = []
    for name, part in parts:
        vals = [(part or {}).get(k) if isinstance(part, dict) else None for k, _ in RECON_COLUMNS]
        if all(v is None for v in vals):
            why = unmeasured
            if isinstance(part, dict) and part.get("skipped_frames"):  # all pairs, too long
                why = f"not run: expected to take ~{cell_text(part.get('estimated_s'))} s a frame"
            rows.append([f"{name} — {why}"] + ["—"] * len(vals))
        else:
            rows.append([name] + [cell_text(v, k) for v, (k, _) in
                                  zip(vals, RECON_COLUMNS, strict=True)])
    frames = rec.get("frames")
    skipped = rec.get("frames_without_points")
    mode = str(rec.get("mode") or "").strip()
    whose = (f"Frame {frame}'s own reconstruction" if frame is not None else
             "The take's reconstruction" + (f" ({mode} matching)" if mode else "") + ", per-frame means")
    note = (whose + (f" over {cell_text(frames)} frames" if isinstance(frames, (int, float)) else "")
            + f". points: built from ≥ {rays} rays; true positives: within the marker radius of "
              "a true marker, one to one; ghosts: no true marker that near; duplicates: a second "
              f"point of one marker; missed: markers seen by ≥ {rays} cameras that no point "
              "took; RMS, p95: the true positives' distances to their markers; ray tests: "
              "ray–ray and ray–point tests made; time: back-projection, matching and "
              "triangulation of a frame.")
    if isinstance(skipped, int) and skipped:
        note += f" {skipped} frames had a tree but no points (the coordinator had no time)."
    ap = rec.get("all_pairs") if isinstance(rec.get("all_pairs"), dict) else {}
    if isinstance(ap.get("skipped_frames"), int) and ap["skipped_frames"]:
        note += (f" All pairs was not run on {ap['skipped_frames']} of the frames: it was "
                 f"expected to take ~{cell_text(ap.get('estimated_s'))} s a frame here (it grows "
                 "as cameras³ × markers).")
    drawn = ("mode", "frames", "frames_without_points", *(k for k, _ in RECON_PARTS))
    return {"columns": [{"name": "", "num": False}] + [{"name": c, "num": True}
                                                        for _, c in RECON_COLUMNS],
            "rows": rows, "note": note.strip(),
            "rest": rows_of({k: v for k, v in rec.items() if k not in drawn})}


def level_figures(results: dict[str, Any], frame_eval: dict[str, Any] | None
                  ) -> list[dict[str, Any]]:
    """Reconstruction rate per level and unmatched markers after each level (as figures 8 and
    9 of the report), the run's mean and the chosen frame."""
    figs = []
    for key, title, axis in (("rate", "reconstruction rate per level", "rate (new / unmatched before)"),
                             ("unmatched", "unmatched markers after level", "markers")):
        data = []
        for name, lv, dash in (("mean over frames", results.get("levels") or [], "solid"),
                               ("chosen frame", (frame_eval or {}).get("levels") or [], "dot")):
            if lv:
                data.append({"type": "scatter", "mode": "lines+markers", "name": name,
                             "x": [e["level"] for e in lv], "y": [e[key] for e in lv],
                             "line": {"dash": dash}})
        figs.append({"data": data, "layout": fig_layout(
            title, 340, xaxis={"title": {"text": "tree level"}, "dtick": 1},
            yaxis={"title": {"text": axis}, "rangemode": "tozero"})})
    return figs


def latency_figures(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Per-stage latency (p50 / p95 / p99 side by side) and the end-to-end CDF with the frame
    period and the budget."""
    lat = results.get("latency") or {}
    figs = []
    if lat.get("stages"):
        figs.append(stage_bars([("", lat)]))
    e2e = ((results.get("raw") or {}).get("samples_ns") or {}).get("end_to_end") or []
    if any(isinstance(v, (int, float)) for v in e2e):
        figs.append(latency_cdf([("end to end", e2e)], _positive(lat.get("rate_hz")),
                                _positive(lat.get("budget_ms"))))
    return figs


def _positive(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 else None


PERCENTILES = ("p50_us", "p95_us", "p99_us")
SHADES = (("#9ecae1", "#4292c6", "#08519c"), ("#fdd0a2", "#fd8d3c", "#d94801"),
          ("#c7e9c0", "#41ab5d", "#006d2c"))  # per run: p50, p95, p99


def stage_order(runs: list[tuple[str, dict[str, Any]]]) -> list[str]:
    """The stages of every run's latency section in pipeline order, then any this version does
    not know; TypeError where a stage is not a mapping."""
    from camsel import profiling

    present: list[str] = []
    for _, lat in runs:
        for s, v in (lat.get("stages") or {}).items():
            if not isinstance(v, dict):
                raise TypeError(f"latency stage {s} is not a mapping")
            if s not in present:
                present.append(s)
    return [s for s in profiling.STAGE_ORDER if s in present] + \
        [s for s in present if s not in profiling.STAGE_ORDER]


def _ms_of(section: dict[str, Any] | None, q: str) -> float | None:
    v = (section or {}).get(q)
    return round(float(v) / 1e3, 3) if isinstance(v, (int, float)) else None


def stage_bars(runs: list[tuple[str, dict[str, Any]]], end_to_end: bool = True) -> dict[str, Any]:
    """Per stage, in pipeline order, its p50 / p95 / p99 side by side (percentiles of stages do
    not add up, so nothing is stacked), one bar per percentile and run (``runs``: (tag, latency
    section)), and the measured end to end as the last group."""
    names = stage_order(runs)
    xs = names + (["end to end (measured)"] if end_to_end else [])
    data = []
    for r, (tag, lat) in enumerate(runs):
        for i, q in enumerate(PERCENTILES):
            ys = [_ms_of((lat.get("stages") or {}).get(s), q) for s in names]
            if end_to_end:
                ys.append(_ms_of(lat.get("end_to_end"), q))
            data.append({"type": "bar", "name": f"{q[:3]} {tag}".strip(), "x": xs, "y": ys,
                         "legendgroup": tag, "marker": {"color": SHADES[r % len(SHADES)][i]},
                         "hovertemplate": "%{x}: %{y:.3g} ms<extra>%{fullData.name}</extra>"})
    return {"data": data, "layout": fig_layout(
        "latency per stage, pipeline order (p50, p95, p99 side by side)", 440, barmode="group",
        yaxis={"title": {"text": "ms"}}, xaxis={"tickangle": -30})}


def _vline(x_ms: float, name: str, colour: str, dash: str) -> dict[str, Any]:
    return {"type": "scatter", "mode": "lines", "name": name, "x": [x_ms, x_ms], "y": [0, 1],
            "line": {"color": colour, "dash": dash, "width": 1.5}, "hoverinfo": "name"}


def latency_cdf(runs: list[tuple[str, list[Any]]], rate_hz: float | None = None,
                budget_ms: float | None = None) -> dict[str, Any]:
    """End-to-end latency CDF of each run (``runs``: (tag, samples in ns)), log time axis, with
    the frame period and the budget (a tree by due + budget keeps its frame) as vertical lines."""
    data = []
    for tag, samples in runs:
        xs = sorted(float(v) / 1e6 for v in samples if isinstance(v, (int, float)))
        if xs:
            data.append({"type": "scatter", "mode": "lines", "name": f"{tag} (n={len(xs)})",
                         "x": xs, "y": [(i + 1) / len(xs) for i in range(len(xs))],
                         "line": {"shape": "hv"}})
    if rate_hz:
        data.append(_vline(1e3 / rate_hz, f"frame period {1e3 / rate_hz:.3g} ms", "#d62728", "dash"))
    if budget_ms:
        data.append(_vline(budget_ms, f"budget {budget_ms:.3g} ms (kept: tree by due + budget)",
                           "#2ca02c", "dot"))
    return {"data": data, "layout": fig_layout(
        "end-to-end latency CDF", 440, xaxis={"title": {"text": "ms (log)"}, "type": "log"},
        yaxis={"title": {"text": "share of frames ≤ latency"}, "range": [0, 1.02]},
        legend={"orientation": "h", "y": -0.2, "yanchor": "top"})}


# ---- the tree as SVG ---------------------------------------------------------------------------

def _leaf_order(levels: list[list[dict[str, Any]]], n: int) -> list[int]:
    """Cameras depth first from the top of the tree, so that no edges cross; cameras in no group
    last."""
    order: list[int] = []

    def walk(ell: int, g: int) -> None:
        group = levels[ell][g]
        if ell == 0:
            order.extend(int(c) for c in group["cameras"])
        else:
            for ch in group["children"]:
                walk(ell - 1, int(ch))

    for g in range(len(levels[-1])):
        walk(len(levels) - 1, g)
    seen = set(order)
    return order + [c for c in range(n) if c not in seen]


def tree_geometry(tree: dict[str, Any] | None, names: list[str] | None = None) -> dict[str, Any] | None:
    """Where tree.svg.j2 draws ``tree``: cameras as leaves at the bottom, each level a row above,
    every group at the mean position of its cameras with its score; ``names`` the cameras' names
    for their tooltips. None without a tree."""
    if not tree or not tree.get("levels"):
        return None
    levels = tree["levels"]
    order = _leaf_order(levels, int(tree.get("n_cameras", 0)))
    dx, dy, pad = 22.0, 70.0, 30.0
    xcam = {c: pad + i * dx for i, c in enumerate(order)}
    width = pad * 2 + max(len(order) - 1, 1) * dx
    height = pad * 2 + len(levels) * dy

    def y_of(ell: int) -> float:
        return round(height - pad - (ell + 1) * dy, 1)

    edges, groups, gx = [], [], []
    for ell, lv in enumerate(levels):
        xs = [round(float(np.mean([xcam[int(c)] for c in g["cameras"]])), 1) for g in lv]
        gx.append(xs)
        for g, group in enumerate(lv):
            kids = [(xcam[int(c)], height - pad) for c in group["children"]] if ell == 0 else \
                [(gx[ell - 1][int(c)], y_of(ell - 1)) for c in group["children"]]
            edges += [(xs[g], y_of(ell), kx, ky) for kx, ky in kids]
            score = group.get("score")
            s = "" if score is None else f"{float(score):.3g}"
            cams = ", ".join(str(c) for c in group["cameras"])
            groups.append({"x": xs[g], "y": y_of(ell), "label": s if len(lv) <= MAX_TREE_LABELS else "",
                           "colour": LEVEL_COLOURS[ell % len(LEVEL_COLOURS)],
                           "tip": f"level {ell} group {g}: cameras {cams}" + (f"; score {s}" if s else "")})
    cameras = [{"x": x, "label": str(c), "tip": names[c] if names and c < len(names) else f"camera {c}"}
               for c, x in xcam.items()]
    return {"width": f"{width:.0f}", "height": f"{height:.0f}", "leaf_y": height - pad, "edges": edges,
            "groups": groups, "cameras": cameras, "label_cameras": len(order) <= 200,
            "levels": [{"level": ell, "y": y_of(ell)} for ell in range(len(levels))]}


def tree_svg(tree: dict[str, Any] | None, names: list[str] | None = None) -> str:
    """The association tree as an SVG element (see :func:`tree_geometry`)."""
    return templates().get_template("tree.svg.j2").render(t=tree_geometry(tree, names))


# ---- the run page ------------------------------------------------------------------------------

TAKE_NOTES = {
    "total": "frames of the take (each is one of the five below)",
    "kept": "a whole tree (every camera) back by its due time + the budget",
    "partial": "a tree by then, with some camera missing",
    "late": "a tree after the budget",
    "no_tree": "sent, but no tree came",
    "skipped": "never sent: the sim was behind or the previous tree still in flight",
    "skipped_by_reason": "why frames were skipped",
    "partial_by_cause": "what the partial trees lacked",
    "late_by_cause": "what the late trees lacked",
}
DROP_NOTES = {
    "total": "payloads dropped by their receiver: invalid ones (undecodable or failing their "
             "checks: 0 is right) and valid ones that came too late or twice for their frame "
             "(after a restart, a stall or a deadline); who dropped what is listed below when any",
    "trees_with_missing_cameras": "trees built without some camera's row (absent or late)",
    "trees_with_partial_rows": "trees whose rows lacked some neighbour's table",
    "missing_cameras": "cameras missing from at least one tree",
    "row_disagreements": "camera pairs whose two rows gave different costs, summed over the "
                         "trees; cameras compute bit-identical costs, so 0 is right",
    "reports_received": "end-of-take reports that reached the sim (one per process)",
    "absent_cameras": "cameras left out of the take on purpose (--absent)",
}
FAULT_NOTES = {
    "events": "restarts and losses in the order they happened",
    "coordinator_lost": "the coordinator went down and never came back",
    "frames_without_coordinator": "frames not played while the coordinator was down",
    "trees_stopped": "lock-step ended early: no tree came back for several tree timeouts in a row, "
                     "the coordinator up",
    "frames_after_trees_stopped": "frames not played after the trees stopped coming",
    "exits": "processes that exited during the take",
    "restarts": "restarts per process",
}
SCORE_NOTES = {
    "reconstructable": "markers seen by enough cameras to be reconstructed, mean per frame",
    "all_pairs_ray_comparisons": "ray pairs compared if every camera were matched with every other "
                                 "(the baseline the tree's ray comparisons beat), mean per frame",
    "group_comparisons": "group merges the tree makes (N − 1)",
    "all_pairs_group_comparisons": "camera pairs, N(N − 1)/2",
}
#: Sections of results.json the run page draws in its own way, or not at all (raw samples,
#: per-process counters: in results.json for tools).
OWN_SECTIONS = ("params", "run", "latency", "drops", "faults", "levels", "frames", "trees", "raw",
                "processes", "status", "reason")
STRIP_WIDTH_PX = 900
MISSING_COLOURS = (("ready token down (absent)", "#d62728"), ("rows late", "#ff7f0e"),
                   ("absent, then late", "#9467bd"))


def _frame_eval(results: dict[str, Any], frame: int) -> dict[str, Any] | None:
    for e in results.get("frames") or []:
        if isinstance(e, dict) and e.get("frame") == frame:
            return e
    return None


def _grid_section(title: str, columns: list[tuple[str, bool]], rows: list[list[str]]) -> dict[str, Any]:
    return {"title": title, "columns": [{"name": c, "num": num} for c, num in columns], "rows": rows}


def _drops_section(drops: dict[str, Any]) -> dict[str, Any]:
    """The drops table and, where any process dropped payloads, who dropped what."""
    by = drops.get("by_process") or {}
    rows = [[str(p), label(reason), cell_text(n)] for p, d in sorted(by.items())
            for reason, n in (d.items() if isinstance(d, dict) else [("total", d)])]
    grids = [_grid_section("dropped, by process and reason", [("process", False), ("reason", False),
                                                              ("payloads", True)], rows)] if rows else []
    return {"id": "drops", "title": "drops", "rows": rows_of(drops, DROP_NOTES, ("by_process",)),
            "grids": grids, "note": ""}


def _missing_by_camera(gaps: list[dict[str, Any]], names: list[str]) -> list[list[str]]:
    """One row per camera of faults.cameras_missing: frames missing, first–last, runs, why."""
    per: dict[int, list[dict[str, Any]]] = {}
    for g in gaps:
        per.setdefault(int(g["camera"]), []).append(g)
    rows = []
    for cam, gs in sorted(per.items()):
        frames, absent = sum(int(g["frames"]) for g in gs), sum(int(g.get("absent", 0)) for g in gs)
        why = "absent" if absent == frames else "rows late" if absent == 0 else \
            f"absent in {absent}, rows late in {frames - absent}"
        rows.append([names[cam] if cam < len(names) else f"camera {cam}", str(frames),
                     f"{min(int(g['first']) for g in gs)}–{max(int(g['last']) for g in gs)}",
                     str(len(gs)), why])
    return rows


def missing_strip(gaps: list[dict[str, Any]], frames: int, names: list[str]) -> dict[str, Any] | None:
    """faults.cameras_missing as a camera × frame strip (strip.svg.j2): one row per camera that
    missed a tree, one bar per run of consecutive frames (coloured by why), and a table of the
    same per camera. Its size follows the cameras and the runs, not the frames."""
    if not gaps:
        return None
    frames = max(frames, max(int(g["last"]) for g in gaps) + 1, 1)
    cams = sorted({int(g["camera"]) for g in gaps})
    x0, row_h = 150, 16
    scale = STRIP_WIDTH_PX / frames
    rows = []
    for i, cam in enumerate(cams):
        bars = []
        for g in (g for g in gaps if int(g["camera"]) == cam):
            n, a = int(g["frames"]), int(g.get("absent", 0))
            colour = MISSING_COLOURS[0 if a == n else 1 if a == 0 else 2][1]
            bars.append({"x": round(x0 + int(g["first"]) * scale, 2),
                         "w": round(max((int(g["last"]) - int(g["first"]) + 1) * scale, 1.5), 2),
                         "colour": colour, "tip": f"{names[cam] if cam < len(names) else cam}: "
                                                  f"frames {g['first']}–{g['last']}, missing from {n} "
                                                  f"tree(s), absent in {a}"})
        rows.append({"label": names[cam] if cam < len(names) else f"camera {cam}", "y": i * row_h,
                     "gaps": bars})
    ticks = np.unique(np.linspace(0, frames - 1, min(frames, 6)).round().astype(int)).tolist()
    return {"x0": x0, "plot_width": STRIP_WIDTH_PX, "width": x0 + STRIP_WIDTH_PX + 20,
            "rows_height": row_h * len(cams), "height": row_h * len(cams) + 56, "cameras": rows,
            "ticks": [{"x": round(x0 + (t + 0.5) * scale, 1), "label": str(t)} for t in ticks],
            "legend": MISSING_COLOURS,
            "note": f"Cameras missing from the trees, frame by frame ({len(cams)} of the rig's "
                    f"{len(names)} cameras missed at least one tree; hover a bar for its frames).",
            "columns": [{"name": c, "num": num} for c, num in (
                ("camera", False), ("frames missing", True), ("first–last", True),
                ("runs", True), ("why", False))],
            "rows": _missing_by_camera(gaps, names)}


def _latency_table(lat: dict[str, Any]) -> dict[str, Any] | None:
    """Per stage, end to end and the sim's round trip: p50 / p95 / p99 / max in ms and n."""
    names = stage_order([("", lat)])
    parts = [(s, (lat.get("stages") or {}).get(s)) for s in names] + \
        [("end to end", lat.get("end_to_end")), ("sim round trip", lat.get("sim_round_trip"))]
    rows = [[label(s)] + [cell_text(sec.get(q), q) for q in (*PERCENTILES, "max_us")]
            + [cell_text(sec.get("n"))] for s, sec in parts if isinstance(sec, dict)]
    if not rows:
        return None
    return {"columns": [{"name": c, "num": c != "stage"} for c in
                        ("stage", "p50", "p95", "p99", "max", "samples")], "rows": rows,
            "note": "Latency in ms: per stage (docs/latency.md), end to end = frame sent by the sim "
                    "→ tree at the last camera node."}


def _level_table(results: dict[str, Any]) -> dict[str, Any] | None:
    """The per-level table of results.json: means over the frames scored."""
    levels = [e for e in results.get("levels") or [] if isinstance(e, dict)]
    if not levels:
        return None
    cols = _columns(levels)
    n = len(results.get("frames") or []) or (results.get("params") or {}).get("frames")
    return {"columns": [{"name": label(c), "num": True} for c in cols],
            "rows": [[cell_text(e.get(c), c) for c in cols] for e in levels],
            "note": "Every column is a per-frame mean" + (f" over the {n} frames scored" if n else "")
                    + ": groups and merges at the level, markers newly reconstructed there (new), "
                      "rate = new / unmatched before the level, unmatched after it, cumulative share "
                      "of the reconstructable markers, ray comparisons made."}


def _headline(lat: dict[str, Any]) -> dict[str, Any] | None:
    e2e = lat.get("end_to_end") or {}
    parts = [(q[:3], cell_text(e2e[q], q)) for q in ("p50_us", "p99_us")
             if isinstance(e2e.get(q), (int, float))]
    if not parts:
        return None
    take = lat.get("take") or {}
    budget = cell_text(lat.get("budget_ms"), "budget_ms")
    counted = isinstance(take.get("kept"), int) and isinstance(take.get("total"), int)
    note = f"{take['kept']} of {take['total']} frames kept within the {budget} budget" if counted else ""
    return {"label": "system latency, frame sent → tree at the last camera", "parts": parts, "note": note}


def _extra_sections(results: dict[str, Any], frame: int, skip: tuple[str, ...] = ()
                    ) -> list[dict[str, Any]]:
    """Every other section of results.json (rebuild, deliveries, …; scalars together) but those
    in ``skip`` (drawn elsewhere), drawn generically, and the chosen frame's own scores."""
    own = OWN_SECTIONS + skip
    scalars = {k: v for k, v in results.items() if k not in own
               and not isinstance(v, (dict, list))}
    out = [{"title": "scores", "note": "", "rows": rows_of(scalars, SCORE_NOTES)}] if scalars else []
    for k, v in results.items():
        if k not in own and isinstance(v, (dict, list)) and v:
            out.append({"title": label(k), "note": "", "rows": rows_of(v) if isinstance(v, dict)
                        else [{"key": k, "label": label(k), "value": v, "note": ""}]})
    ev = _frame_eval(results, frame)
    if ev:
        out.append({"title": f"frame {frame}", "note": "this frame's own scores (its levels in the "
                                                       "plots above, its 3D points' under theirs)",
                    "rows": rows_of(ev, skip=("levels", "reconstruction"))})
    return out


def _run_notes(note: str | None, view: dict[str, Any] | None) -> list[str]:
    notes = [note] if note else []
    if view is None:
        notes.append("markers: not shown (the frame could not be re-generated from the params)")
    else:
        notes.append(f"markers of frame {view['frame']} re-generated offline from the run's params "
                     f"(same seed, same world); tree of that frame from the "
                     f"{'run' if view['tree_source'] == 'run' else 'offline run (the run saved none)'}; "
                     "marker symbol: diamond = identified with p < 1 by some camera that saw it, "
                     "circle = p = 1 (or seen by none)")
    return notes


def _run_sections(results: dict[str, Any]) -> list[dict[str, Any]]:
    lat = results.get("latency") or {}
    run = {**(results.get("run") or {}), "status": results.get("status"), "reason": results.get("reason")}
    return [{"id": "params", "title": "parameters", "rows": rows_of(results.get("params")), "grids": [],
             "note": ""},
            {"id": "run", "title": "run", "rows": rows_of(run), "grids": [], "note": ""},
            {"id": "take", "title": "take", "rows": rows_of(lat.get("take"), TAKE_NOTES), "grids": [],
             "note": f"against the budget of {cell_text(lat.get('budget_ms'), 'budget_ms')}"
             if lat.get("budget_ms") is not None else ""},
            _drops_section(results.get("drops") or {})]


def build_html(results: dict[str, Any], rig: dict[str, Any], view: dict[str, Any] | None = None,
               note: str | None = None, js: str | None = None,
               points: dict[str, Any] | None = None) -> str:
    """The report page of a run (``results`` as results.json, ``rig`` as rig.json, ``view`` the
    chosen frame from :func:`frame_view` or None, ``points`` a frame of the C3D files from
    :func:`points_frame` or None); ``js`` the plotly bundle (default the vendored one)."""
    params = results.get("params") or {}
    trees = results.get("trees") or []
    frame = view["frame"] if view else 0
    tree = view["tree"] if view else (trees[0] if trees else None)
    rays = int(params.get("rays", 2))
    figs = {"scene": scene_figure(rig, tree, view, rays)}
    distributed = isinstance(results.get("run"), dict)
    recon = reconstruction_table(results.get("reconstruction"), rays, distributed)
    frame_recon = reconstruction_table((_frame_eval(results, frame) or {}).get("reconstruction"),
                                       rays, distributed, frame=frame)
    if points is not None:
        figs["points"] = points_figure(points)
    lat = results.get("latency") or {}
    level_figs = {f"levels{i}": f for i, f in enumerate(level_figures(results, _frame_eval(results, frame)))}
    latency_figs = {f"latency{i}": f for i, f in enumerate(latency_figures(results))}
    figs.update(level_figs)
    figs.update(latency_figs)
    faults = dict(results.get("faults") or {})
    names = [camera_name(c, j) for j, c in enumerate(rig["cameras"])]
    played = (lat.get("take") or {}).get("total") or params.get("frames") or 0
    strip = missing_strip(faults.pop("cameras_missing", None) or [], int(played), names)
    return render(
        "run.html.j2", js, title=f"camsel report {(results.get('run') or {}).get('id', '')}".strip(),
        notes=_run_notes(note, view), headline=_headline(lat), sections=_run_sections(results),
        strip=strip, faults=rows_of(faults, FAULT_NOTES), latency=_latency_table(lat),
        levels=_level_table(results), frame=frame,
        tree_source="" if view is None else f" ({view['tree_source']})",
        tree=Markup(tree_svg(tree, names)), level_figs=list(level_figs), latency_figs=list(latency_figs),
        latency_wide=bool(lat.get("stages")), figs=figs, recon=recon, frame_recon=frame_recon,
        points_caption=None if points is None else points_caption(points, rays),
        extra=_extra_sections(results, frame, ("reconstruction",) if recon else ()))


# ---- an experiment folder (camsel experiment: runs.csv) ----------------------------------------

WORLD_DIMS = ("markers", "cameras")  # the world's size: figures 8 and 9 vary one, fix the other
REPLICATE_COLUMNS = ("repeat", "seed")  # which repeat: averaged over, never a variant
RUN_METRICS = ("reconstructable", "all_pairs_ray_comparisons", "zero_rate_levels",
               "zero_rate_chances", "precision", "recall", "compute_ms")  # per run, not a variant
LEVEL_METRICS = ("groups", "merges", "new", "rate", "unmatched", "cumulative_share",
                 "ray_comparisons")  # per level, whatever a run's depth
REQUIRED_COLUMNS = ("markers", "cameras", "level", "unmatched", "cumulative_share")
MAX_DIM_VALUES = 16  # an unknown integer column with more distinct values is a metric
SHARE_LEVELS = (0, 1, 2)


def _number(text: str) -> int | float | str | None:
    if text == "":
        return None  # a value the run does not have
    try:
        return int(text)
    except ValueError:
        pass
    try:
        x = float(text)
    except ValueError:
        return text
    return x if math.isfinite(x) else text


def read_runs_csv(path: str | Path) -> tuple[list[str], list[dict[str, Any]]]:
    """(columns, rows) of an experiment's runs.csv, numbers parsed (int where the text is one)."""
    import csv

    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if not header:
                raise InputError(f"{path} is empty")
            rows = []
            for i, rec in enumerate(reader, start=2):
                if not rec:
                    continue
                if len(rec) != len(header):
                    raise InputError(f"{path}:{i}: {len(rec)} fields, the header has {len(header)}")
                rows.append({k: _number(v) for k, v in zip(header, rec, strict=True)})
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise InputError(f"{path} is not a camsel experiment's runs.csv (no {', '.join(missing)})")
    if not rows:
        raise InputError(f"{path} has no runs")
    for c in ("level", "markers", "cameras"):
        if any(not isinstance(r[c], int) for r in rows):
            raise InputError(f"{path}: column {c} is not integral everywhere")
    for c in ("unmatched", "cumulative_share"):
        if any(not isinstance(r[c], (int, float)) for r in rows):
            raise InputError(f"{path}: column {c} is not numeric everywhere")
    return header, rows


def split_runs(columns: list[str], rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The runs of runs.csv and what each column is.

    A run is the rows from one level 0 to the next (runs.csv writes each run's levels in order).
    A column that varies within a run is a level metric. A column constant within every run is
    a variant dimension (its own row in the table, a selector in the figures) unless it names
    the repeat or a known per-run metric, holds non-integral numbers, or does not take the same
    values in every world (markers, cameras, repeat): those are per-run metrics (or, text, a
    label of the world, dropped). So a column added to the experiment (memory, assign, ...)
    becomes a dimension with no change here."""
    runs: list[list[dict[str, Any]]] = []
    for r in rows:
        if r["level"] == 0 or not runs:
            runs.append([])
        elif r["level"] != runs[-1][-1]["level"] + 1:
            raise InputError(f"runs.csv: level {r['level']} follows level {runs[-1][-1]['level']}")
        runs[-1].append(r)
    if runs[0][0]["level"] != 0:
        raise InputError("runs.csv: the first run does not start at level 0")
    others = [c for c in columns if c != "level"]
    run_cols = [c for c in others if c not in LEVEL_METRICS
                and all(len({lv[c] for lv in run}) == 1 for run in runs)]

    def numeric(v: Any) -> bool:
        return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))

    level_metrics = [c for c in others if c not in run_cols and all(numeric(r[c]) for r in rows)]
    world_of = [tuple(run[0].get(c) for c in (*WORLD_DIMS, *REPLICATE_COLUMNS)) for run in runs]
    size_of = [tuple(run[0].get(c) for c in WORLD_DIMS) for run in runs]
    dims: list[str] = []
    run_metrics: list[str] = []
    for c in run_cols:
        vals = [run[0][c] for run in runs]
        distinct = set(vals)
        is_num = all(numeric(v) for v in distinct)
        per_world: dict[tuple, set] = {}
        per_size: dict[tuple, set] = {}
        for w, z, v in zip(world_of, size_of, vals, strict=True):
            per_world.setdefault(w, set()).add(v)
            per_size.setdefault(z, set()).add(v)
        factorial = all(vs == distinct for vs in per_world.values())
        world_label = len(distinct) > 1 and all(len(vs) == 1 for vs in per_size.values())
        if c in WORLD_DIMS:
            dims.append(c)
        elif c in REPLICATE_COLUMNS:
            continue
        elif c in RUN_METRICS or (is_num and (any(isinstance(v, float) for v in distinct)
                                              or len(distinct) > MAX_DIM_VALUES
                                              or not factorial)):
            if is_num:
                run_metrics.append(c)
        elif factorial and not world_label:
            dims.append(c)
    out = [{"key": tuple(run[0][c] for c in dims), "run": {c: run[0][c] for c in run_cols},
            "levels": {m: [lv[m] for lv in run] for m in level_metrics}} for run in runs]
    return {"dims": dims, "level_metrics": level_metrics, "run_metrics": run_metrics, "runs": out}


def _sorted_values(vals: set) -> list:
    """Numbers in order, then text (and None) by its spelling."""
    return sorted(vals, key=lambda v: (0, v, "") if isinstance(v, (int, float)) else (1, 0, str(v)))


def _mean_sd(xs: list[Any]) -> tuple[float | None, float | None]:
    """Mean and sample sd (0 for one value) of the numbers in ``xs``; None where there are none."""
    a = np.asarray([x for x in xs if isinstance(x, (int, float))], dtype=float)
    if not a.size:
        return None, None
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def zero_rate(run: dict[str, Any]) -> tuple[int, int] | None:
    """(levels >= 1 that reconstructed nothing while reconstructable markers were left, levels
    >= 1 with some left) of one run of runs.csv: its own columns where it has them (counted per
    frame), else from its levels; None without the new/reconstructable columns."""
    own = run["run"].get("zero_rate_levels"), run["run"].get("zero_rate_chances")
    if all(isinstance(x, int) for x in own):
        return own  # type: ignore[return-value]
    new = run["levels"].get("new")
    left = run["run"].get("reconstructable")
    if new is None or not isinstance(left, (int, float)):
        return None
    zero = chances = 0
    for ell, k in enumerate(new):
        if ell >= 1 and left > 0:
            chances += 1
            zero += k == 0
        left -= k
    return zero, chances


def experiment_data(columns: list[str], rows: list[dict[str, Any]]) -> dict[str, Any]:
    """What the experiment page draws: per cell (every dimension fixed) the mean and sd over
    repeats of each level metric, and per variant (every dimension but markers and cameras) the
    cumulative share after levels 0, 1, 2, the area (Σ unmatched over levels), the zero-rate
    levels and the means of the other run metrics, over every world and repeat."""
    sp = split_runs(columns, rows)
    dims, runs = sp["dims"], sp["runs"]
    values = {d: _sorted_values({r["run"][d] for r in runs}) for d in dims}
    cells: dict[tuple, list[dict[str, Any]]] = {}
    for r in runs:
        cells.setdefault(r["key"], []).append(r)
    cell_out = []
    for key, rs in cells.items():
        lv: dict[str, dict[str, list]] = {}
        for m in sp["level_metrics"]:
            depth = max(len(r["levels"][m]) for r in rs)
            stats = [_mean_sd([r["levels"][m][ell] for r in rs if ell < len(r["levels"][m])])
                     for ell in range(depth)]
            lv[m] = {"mean": [s[0] for s in stats], "sd": [s[1] for s in stats]}
        cell_out.append({"key": dict(zip(dims, key, strict=True)), "n": len(rs), "levels": lv})
    variant_dims = [d for d in dims if d not in WORLD_DIMS and len(values[d]) > 1]
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault(tuple(r["run"][d] for d in variant_dims), []).append(r)
    variants = []
    for key, rs in groups.items():
        row: dict[str, Any] = {"key": dict(zip(variant_dims, key, strict=True)), "runs": len(rs)}
        for ell in SHARE_LEVELS:
            row[f"share_L{ell}"] = float(np.mean([
                r["levels"]["cumulative_share"][min(ell, len(r["levels"]["cumulative_share"]) - 1)]
                for r in rs]))
        row["area"] = float(np.mean([sum(r["levels"]["unmatched"]) for r in rs]))
        zr = [zero_rate(r) for r in rs]
        if all(z is not None for z in zr):
            row["zero_rate_levels"] = int(sum(z[0] for z in zr))  # type: ignore[index]
            row["zero_rate_chances"] = int(sum(z[1] for z in zr))  # type: ignore[index]
        for m in sp["run_metrics"]:
            if m not in row:
                row[m] = _mean_sd([r["run"][m] for r in rs])[0]
        variants.append(row)
    ms, ns = values.get("markers", []), values.get("cameras", [])
    fixed = {"markers": 300 if 300 in ms else ms[len(ms) // 2] if ms else None,
             "cameras": 50 if 50 in ns else ns[len(ns) // 2] if ns else None}
    repeats = {r["run"].get("repeat") for r in runs}
    return {"dims": dims, "variant_dims": variant_dims, "values": values,
            "level_metrics": sp["level_metrics"], "run_metrics": sp["run_metrics"],
            "cells": cell_out, "variants": variants, "fixed": fixed, "runs": len(runs),
            "repeats": len(repeats) if None not in repeats else None, "rows": len(rows)}


def load_experiment(exp_dir: str | Path) -> tuple[dict[str, Any], str | None]:
    """(experiment_data of DIR/runs.csv, the grid's header line from DIR/summary.md or None)."""
    d = Path(exp_dir)
    columns, rows = read_runs_csv(d / "runs.csv")
    try:
        data = experiment_data(columns, rows)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"{d}/runs.csv is not a camsel experiment's ({exc!r})") from None
    header = None
    try:
        for line in (d / "summary.md").read_text(encoding="utf-8").splitlines():
            if line.startswith("Grid "):
                header = line.strip()
                break
    except (OSError, UnicodeDecodeError):
        pass
    return data, header


def build_experiment_html(data: dict[str, Any], header: str | None = None,
                          js: str | None = None) -> str:
    """The page of an experiment folder (``data`` from :func:`experiment_data`)."""
    params: list[tuple[str, Any]] = [("runs", data["runs"]), ("repeats", data["repeats"]),
                                     ("rows of runs.csv", data["rows"])]
    params += [(d, data["values"][d]) for d in data["dims"]]
    params += [("level metrics", data["level_metrics"]), ("run metrics", data["run_metrics"])]
    rows = [{"key": "", "label": k, "value": v, "note": ""} for k, v in params]
    return render("experiment.html.j2", js, title="camsel experiment report",
                  header=None if header is None else _plain_header(header), params=rows, data=data)


def _plain_header(line: str) -> str:
    """summary.md's grid line for the page: without its Markdown backticks and without a
    Python repr of the grid's values (the grid table shows them)."""
    import re

    return re.sub(r"\s*\(\{.*?\}\)", "", line).replace("`", "")


def write_experiment_report(exp_dir: str | Path, out: str | Path | None = None) -> Path:
    """Build the page of an experiment folder and write it (default DIR/report.html)."""
    data, header = load_experiment(exp_dir)
    try:
        page = build_experiment_html(data, header)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{exp_dir}/runs.csv is not a camsel experiment's ({exc!r})") from None
    return _write(page, out or Path(exp_dir) / "report.html")


def _write(page: str, path: str | Path) -> Path:
    p = Path(path)
    try:
        p.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write {p}: {exc.strerror}") from None
    return p


# ---- a profile folder (camsel profile: profile.json) -------------------------------------------

def load_profile(prof_dir: str | Path) -> dict[str, Any]:
    """DIR/profile.json of `camsel profile`, checked for the parts the page draws."""
    d = Path(prof_dir)
    try:
        doc = json.loads((d / "profile.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{d} is not a profile directory: profile.json is missing") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{d}/profile.json: unreadable ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("runs"), dict) \
            or not isinstance((doc["runs"].get("real") or {}).get("latency"), dict):
        raise InputError(f"{d}/profile.json is not a camsel profile's (no runs.real.latency)")
    for tag, run in doc["runs"].items():
        lat = (run or {}).get("latency") if isinstance(run, dict) else None
        if not isinstance(lat, dict) or not isinstance(lat.get("stages", {}), dict) \
                or not all(isinstance(v, dict) for v in lat.get("stages", {}).values()):
            raise InputError(f"{d}/profile.json: runs.{tag}.latency is not a latency section")
    return doc




def _profile_tags(doc: dict[str, Any]) -> list[str]:
    return [t for t in ("real", "floor") if isinstance(doc["runs"].get(t), dict)]


def profile_figures(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The profile page's figures: stages per percentile (real and floor side by side), the
    end-to-end CDF of each with the frame period and the budget, and CPU seconds per role after
    start-up."""
    tags = _profile_tags(doc)
    lats = [(t, doc["runs"][t]["latency"]) for t in tags]
    raw = doc.get("raw") if isinstance(doc.get("raw"), dict) else {}
    samples = [(t, ((raw.get(t) or {}).get("samples_ns") or {}).get("end_to_end") or []) for t in tags]
    real = doc["runs"]["real"]["latency"]
    rate = _positive((doc.get("params") or {}).get("rate_hz") or real.get("rate_hz"))
    figs = {"stages": stage_bars(lats), "cdf": latency_cdf(samples, rate, _positive(real.get("budget_ms")))}
    roles = []
    for _, lat in lats:
        roles += [r for r in (lat.get("cpu_run_s") or lat.get("cpu_s") or {}) if r not in roles]
    figs["cpu"] = {"data": [{"type": "bar", "name": t, "x": roles,
                             "y": [float((lat.get("cpu_run_s") or lat.get("cpu_s") or {}).get(r, 0.0))
                                   for r in roles]} for t, lat in lats],
                   "layout": fig_layout("CPU s per role after start-up", 380, barmode="group",
                                        yaxis={"title": {"text": "CPU s"}})}
    return figs


def _profile_e2e(doc: dict[str, Any]) -> dict[str, Any]:
    """Per run: end to end p50 / p95 / p99 / max in ms and what became of its frames."""
    cols = ("run", "p50", "p95", "p99", "max", "frames", "on time", "late", "dropped")
    rows = []
    for t in _profile_tags(doc):
        lat = doc["runs"][t]["latency"]
        e2e, fr = lat.get("end_to_end") or {}, lat.get("frames") or {}
        rows.append([t] + [cell_text(e2e.get(q), q) for q in (*PERCENTILES, "max_us")]
                    + [cell_text(fr.get(k)) for k in ("total", "on_time", "late", "dropped")])
    return {"columns": [{"name": c, "num": c != "run"} for c in cols], "rows": rows}


def build_profile_html(doc: dict[str, Any], links: dict[str, str] | None = None,
                       js: str | None = None) -> str:
    """The page of a profile folder (``doc`` = profile.json; ``links``: tag → the run's own
    report, relative to the page)."""
    figs = profile_figures(doc)
    cpu = {f"{k}_ms" if not str(k).endswith("_ms") else k: v
           for k, v in (doc.get("cpu_ms_per_frame") or {}).items()}
    return render("profile.html.j2", js, title="camsel profile report",
                  links=[{"tag": t, "href": href} for t, href in (links or {}).items()],
                  params=rows_of(doc.get("params")), e2e=_profile_e2e(doc),
                  e2e_note="ms, frame sent by the sim → tree at the last camera node; frames on time "
                           "within one frame period",
                  cpu=rows_of(cpu), take=rows_of(doc.get("take"), TAKE_NOTES), fig_names=list(figs),
                  wide=("stages",), figs=figs)


def write_profile_report(prof_dir: str | Path, out: str | Path | None = None) -> Path:
    """Build the page of a profile folder and write it (default DIR/report.html)."""
    d = Path(prof_dir)
    page_dir = (Path(out).parent if out is not None else d).resolve()
    links = {}
    for t in ("real", "floor"):
        if (d / t / "report.html").is_file():
            links[t] = os.path.relpath((d / t / "report.html").resolve(), page_dir)
    try:
        page = build_profile_html(load_profile(d), links)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"{d}/profile.json is not a camsel profile's ({exc!r})") from None
    return _write(page, out or d / "report.html")
