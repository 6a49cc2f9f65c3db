"""A self-contained HTML report of one run: parameters, the 3D scene, the association tree, the
per-level reconstruction, the latency profile, drops, skips and faults.

:func:`build_html` is pure (data in, HTML string out); :func:`load_run` reads a run directory and
:func:`frame_view` re-generates a frame offline (same seed, same world) for its markers. The
plotly.js bundle under app/static is inlined, so the page opens with no network.
"""

from __future__ import annotations

import html
import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from camsel.errors import InputError

PYRAMID_DEPTH_M = 0.5  # length of a drawn view pyramid: long enough to see, short enough to read
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")
LEVEL_COLOURS = ("#2ca02c", "#1f77b4", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf",
                 "#bcbd22")
MAX_TREE_LABELS = 120  # a level with more groups shows its scores on hover only


def plotly_js() -> str:
    """The vendored plotly.js bundle (package data of app)."""
    return resources.files("app").joinpath("static/plotly.min.js").read_text(encoding="utf-8")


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


def scene_figure(rig: dict[str, Any], tree: dict[str, Any] | None,
                 view: dict[str, Any] | None, rays: int) -> dict[str, Any]:
    """The 3D view: the volume's box, cameras with optical axes and (toggled) view pyramids,
    and the frame's markers coloured by status."""
    cams = rig["cameras"]
    volume = rig.get("volume", [5.0, 5.0, 5.0])
    origin = rig.get("origin", [0.0, 0.0, 0.0])
    n = len(cams)
    pos = np.array([c["T_wc"] for c in cams], float).reshape(n, 3)
    R = np.array([c["R_wc"] for c in cams], float).reshape(n, 3, 3)
    axis = R[:, :, 2]
    diag = float(np.linalg.norm(volume))
    alen = 0.08 * diag
    ax_x: list = []
    ax_y: list = []
    ax_z: list = []
    pyr: list[list] = [[], [], []]
    for j, c in enumerate(cams):
        e = pos[j] + alen * axis[j]
        for lst, a, b in zip((ax_x, ax_y, ax_z), pos[j], e, strict=True):
            lst.extend((float(a), float(b), None))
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
    pairs = camera_pairs(tree, n)
    cam_col = ["#444444" if g is None else PALETTE[g % len(PALETTE)] for g in pairs]
    cam_text = [f"camera {c.get('id', j)}" + ("" if pairs[j] is None else f"<br>level-0 group {pairs[j]}")
                for j, c in enumerate(cams)]
    bx, by, bz = _box_lines(origin, volume)
    traces: list[dict[str, Any]] = [
        {"type": "scatter3d", "mode": "lines", "x": bx, "y": by, "z": bz, "name": "volume",
         "line": {"color": "#888", "width": 2}, "hoverinfo": "skip"},
        {"type": "scatter3d", "mode": "markers", "name": "cameras",
         "x": pos[:, 0].tolist(), "y": pos[:, 1].tolist(), "z": pos[:, 2].tolist(),
         "marker": {"size": 4, "color": cam_col, "symbol": "square"}, "text": cam_text,
         "hoverinfo": "text"},
        {"type": "scatter3d", "mode": "lines", "name": "optical axes", "x": ax_x, "y": ax_y,
         "z": ax_z, "line": {"color": "#555", "width": 2}, "hoverinfo": "skip"},
        {"type": "scatter3d", "mode": "lines", "name": "view pyramids", "x": pyr[0], "y": pyr[1],
         "z": pyr[2], "line": {"color": "#aa7", "width": 1}, "hoverinfo": "skip",
         "visible": False},
    ]
    if view is not None:
        truth = np.asarray(view["truth"], float)
        levels = view["levels"] if "levels" in view else \
            marker_levels(view["tree"], view["observed"], rays)  # the live view sends its own
        groups: dict[str, list[int]] = {}
        for i in range(truth.shape[0]):
            if np.isnan(truth[i]).any():
                continue
            if view["seen_by"][i] < rays:
                key = f"seen by < {rays} cameras"
            elif levels[i] is None:
                key = "not reconstructed"
            else:
                key = f"reconstructed at level {levels[i]}"
            groups.setdefault(key, []).append(i)

        def order(k: str) -> tuple[int, str]:
            return (0, f"{int(k.rsplit(' ', 1)[1]):04d}") if k.startswith("recon") else (1, k)

        for key in sorted(groups, key=order):
            idx = groups[key]
            if key.startswith("recon"):
                col = LEVEL_COLOURS[int(key.rsplit(" ", 1)[1]) % len(LEVEL_COLOURS)]
            else:
                col = "#bbbbbb" if key.startswith("seen") else "#d62728"
            pm = [view["p_min"][i] for i in idx]
            # Symbol: identified with p = 1 by every camera that saw it (circle) or not (diamond).
            sym = ["diamond" if (v is not None and v < 1.0) else "circle" for v in pm]
            text = [f"marker {i}<br>{key}<br>seen by {view['seen_by'][i]}"
                    + ("" if v is None else f"<br>min p {v:.3f}") for i, v in zip(idx, pm, strict=True)]
            traces.append({"type": "scatter3d", "mode": "markers", "name": key,
                           "x": truth[idx, 0].tolist(), "y": truth[idx, 1].tolist(),
                           "z": truth[idx, 2].tolist(), "text": text, "hoverinfo": "text",
                           "marker": {"size": 3, "color": col, "symbol": sym}})
    n_pyr = 3
    layout = {
        "title": {"text": "scene" + ("" if view is None else f" — frame {view['frame']}")},
        "height": 640, "margin": {"l": 0, "r": 0, "t": 40, "b": 0},
        "scene": {"aspectmode": "data", "xaxis": {"title": {"text": "x (m)"}},
                  "yaxis": {"title": {"text": "y (m)"}}, "zaxis": {"title": {"text": "z (m)"}}},
        "legend": {"itemsizing": "constant"},
        "updatemenus": [{"type": "buttons", "direction": "right", "x": 0, "y": 1.06,
                         "xanchor": "left", "buttons": [
                             {"label": "show view pyramids", "method": "restyle",
                              "args": [{"visible": True}, [n_pyr]]},
                             {"label": "hide view pyramids", "method": "restyle",
                              "args": [{"visible": False}, [n_pyr]]}]}],
    }
    return {"data": traces, "layout": layout}


def level_figures(results: dict[str, Any], frame_eval: dict[str, Any] | None
                  ) -> list[dict[str, Any]]:
    """Reconstruction rate per level and unmatched markers after each level (as figures 8 and
    9 of the report), the run's mean and the chosen frame."""
    figs = []
    for key, title in (("rate", "reconstruction rate per level"),
                       ("unmatched", "unmatched markers after level")):
        data = []
        for name, lv, dash in (("mean over frames", results.get("levels") or [], "solid"),
                               ("chosen frame", (frame_eval or {}).get("levels") or [], "dot")):
            if lv:
                data.append({"type": "scatter", "mode": "lines+markers", "name": name,
                             "x": [e["level"] for e in lv], "y": [e[key] for e in lv],
                             "line": {"dash": dash}})
        figs.append({"data": data, "layout": {
            "title": {"text": title, "x": 0.02, "xanchor": "left"}, "height": 340, "margin": {"t": 40},
            "xaxis": {"title": {"text": "tree level"}, "dtick": 1},
            "yaxis": {"title": {"text": key}}}})
    return figs


def latency_figures(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Per-stage latency as stacked bars (p50 / p95 / p99) and the end-to-end CDF."""
    lat = results.get("latency") or {}
    figs = []
    if lat.get("stages"):
        figs.append(stage_bars([("", lat)]))
    e2e = ((results.get("raw") or {}).get("samples_ns") or {}).get("end_to_end") or []
    if any(isinstance(v, (int, float)) for v in e2e):
        rate = lat.get("rate_hz")
        figs.append(latency_cdf([("end to end", e2e)],
                                float(rate) if isinstance(rate, (int, float)) and rate > 0 else None))
    return figs


# ---- the tree as SVG ---------------------------------------------------------------------------

def tree_svg(tree: dict[str, Any] | None) -> str:
    """The association tree as an SVG: cameras as leaves at the bottom, each level a row above,
    every group at the mean position of its cameras with its score."""
    if not tree or not tree.get("levels"):
        return '<svg id="tree-svg" width="400" height="40"><text x="4" y="24">no tree</text></svg>'
    levels = tree["levels"]
    n = int(tree.get("n_cameras", 0))
    # Leaf order: depth first from the top, so that no edges cross.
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
    order += [c for c in range(n) if c not in set(order)]
    dx, dy, pad = 22.0, 70.0, 30.0
    xcam = {c: pad + i * dx for i, c in enumerate(order)}
    width = pad * 2 + max(len(order) - 1, 1) * dx
    height = pad * 2 + len(levels) * dy
    y_of = lambda ell: height - pad - (ell + 1) * dy  # noqa: E731
    parts: list[str] = []
    gx: list[list[float]] = []
    for ell, groups in enumerate(levels):
        xs = [float(np.mean([xcam[int(c)] for c in g["cameras"]])) for g in groups]
        gx.append(xs)
        for g, group in enumerate(groups):
            x0, y0 = xs[g], y_of(ell)
            kids = [(xcam[int(c)], height - pad) for c in group["children"]] if ell == 0 else \
                [(gx[ell - 1][int(c)], y_of(ell - 1)) for c in group["children"]]
            for kx, ky in kids:
                parts.append(f'<line x1="{x0:.1f}" y1="{y0:.1f}" x2="{kx:.1f}" y2="{ky:.1f}"/>')
    for ell, groups in enumerate(levels):
        label = len(groups) <= MAX_TREE_LABELS
        for g, group in enumerate(groups):
            score = group.get("score")
            s = "" if score is None else f"{float(score):.3g}"
            tip = html.escape(f"level {ell} group {g}: cameras {group['cameras']} score {s}")
            x0, y0 = gx[ell][g], y_of(ell)
            parts.append(f'<g class="group"><title>{tip}</title><circle cx="{x0:.1f}" '
                         f'cy="{y0:.1f}" r="5" fill="{LEVEL_COLOURS[ell % len(LEVEL_COLOURS)]}"/>'
                         + (f'<text x="{x0 + 6:.1f}" y="{y0 - 6:.1f}">{s}</text>' if label and s
                            else "") + "</g>")
    label_cams = len(order) <= 200
    for c, x in xcam.items():
        parts.append(f'<g class="camera"><title>camera {c}</title><rect x="{x - 4:.1f}" '
                     f'y="{height - pad - 4:.1f}" width="8" height="8" fill="#444"/>'
                     + (f'<text x="{x:.1f}" y="{height - pad + 18:.1f}" '
                        f'text-anchor="middle">{c}</text>' if label_cams else "") + "</g>")
    for ell in range(len(levels)):
        parts.append(f'<text x="2" y="{y_of(ell) + 4:.1f}" class="lvl">L{ell}</text>')
    return (f'<svg id="tree-svg" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width:.0f} '
            f'{height:.0f}" width="{width:.0f}" height="{height:.0f}" '
            f'style="stroke:#666;font:10px sans-serif">' + "".join(parts) + "</svg>")


# ---- the page ----------------------------------------------------------------------------------

def _table(rows: list[tuple[str, Any]]) -> str:
    if not rows:
        return '<p class="note">not in this run</p>'
    body = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt(v))}</td></tr>"
                   for k, v in rows)
    return f"<table>{body}</table>"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (dict, list)):
        return json.dumps(v)
    return str(v)


def _script_json(obj: Any) -> str:
    """JSON safe inside a <script> element."""
    return json.dumps(obj, allow_nan=False).replace("</", "<\\/")


def build_html(results: dict[str, Any], rig: dict[str, Any], view: dict[str, Any] | None = None,
               note: str | None = None, js: str | None = None) -> str:
    """The report page of a run (``results`` as results.json, ``rig`` as rig.json, ``view`` the
    chosen frame from :func:`frame_view` or None); ``js`` the plotly bundle (default the vendored
    one)."""
    params = results.get("params") or {}
    rays = int(params.get("rays", 2))
    trees = results.get("trees") or []
    frame = view["frame"] if view else 0
    tree = view["tree"] if view else (trees[0] if trees else None)
    frame_eval = None
    for e in results.get("frames") or []:
        if e.get("frame") == frame:
            frame_eval = e
    figs = {"scene": scene_figure(rig, tree, view, rays)}
    for i, f in enumerate(level_figures(results, frame_eval)):
        figs[f"levels{i}"] = f
    for i, f in enumerate(latency_figures(results)):
        figs[f"latency{i}"] = f
    lat = results.get("latency") or {}
    take = lat.get("take") or {}
    drops = results.get("drops") or {}
    faults = results.get("faults") or {}
    notes = [note] if note else []
    if view is None:
        notes.append("markers: not shown (the frame could not be re-generated from the params)")
    else:
        notes.append(f"markers of frame {frame} re-generated offline from the run's params "
                     f"(same seed, same world); tree of that frame from the "
                     f"{'run' if view['tree_source'] == 'run' else 'offline run (the run saved none)'}; "
                     "marker symbol: diamond = identified with p < 1 by some camera that saw it, "
                     "circle = p = 1 (or seen by none)")
    run_rows = list((results.get("run") or {}).items()) + [("status", results.get("status")),
                                                           ("reason", results.get("reason"))]
    divs = "".join(f'<div id="fig-{k}" class="fig {"wide" if k == "scene" else ""}"></div>'
                   for k in figs if k != "scene")
    tree_source = "" if view is None else f" ({view['tree_source']})"
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>camsel report {html.escape(str(
        (results.get('run') or {}).get('id', '')))}</title>
<style>
body {{ font: 14px sans-serif; margin: 16px; }} table {{ border-collapse: collapse; margin: 8px 0; }}
th, td {{ border: 1px solid #ccc; padding: 2px 8px; text-align: left; vertical-align: top; }}
th {{ background: #f4f4f4; }} .figs {{ display: flex; flex-wrap: wrap; }}
.fig {{ width: 48%; min-width: 420px; }} #tree-box {{ overflow-x: auto; border: 1px solid #ddd; }}
.note {{ color: #555; }} .grid {{ display: flex; flex-wrap: wrap; gap: 24px; }}
</style>
<script>{js if js is not None else plotly_js()}</script>
</head><body>
<h1>camsel run report</h1>
{"".join(f'<p class="note">{html.escape(n)}</p>' for n in notes)}
<div class="grid"><div><h2>parameters</h2>{_table(list(params.items()))}</div>
<div><h2>run</h2>{_table(run_rows)}</div>
<div><h2>take</h2>{_table([(k, v) for k, v in take.items()])}</div>
<div><h2>drops</h2>{_table([(k, v) for k, v in drops.items()])}</div>
<div><h2>faults</h2>{_table([(k, v) for k, v in faults.items()])}</div></div>
<h2>scene</h2><div id="fig-scene"></div>
<h2>association tree, frame {frame}{tree_source}</h2><div id="tree-box">{tree_svg(tree)}</div>
<h2>reconstruction and latency</h2><div class="figs">{divs}</div>
<script type="application/json" id="camsel-figures">{_script_json(figs)}</script>
<script>
const FIGS = JSON.parse(document.getElementById("camsel-figures").textContent);
for (const [k, f] of Object.entries(FIGS)) {{
  Plotly.newPlot("fig-" + k, f.data, f.layout, {{responsive: true, displaylogo: false}});
}}
</script>
</body></html>
"""
    return page


# ---- the page's common frame -------------------------------------------------------------------

_STYLE = """body { font: 14px sans-serif; margin: 16px; } table { border-collapse: collapse; margin: 8px 0; }
th, td { border: 1px solid #ccc; padding: 2px 8px; text-align: left; vertical-align: top; }
th { background: #f4f4f4; } .figs { display: flex; flex-wrap: wrap; }
.fig { width: 48%; min-width: 420px; } .note { color: #555; }
.grid { display: flex; flex-wrap: wrap; gap: 24px; } .controls label { margin-right: 14px; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }"""

_RENDER_FIGS = """const FIGS = JSON.parse(document.getElementById("camsel-figures").textContent);
for (const [k, f] of Object.entries(FIGS)) {
  Plotly.newPlot("fig-" + k, f.data, f.layout, {responsive: true, displaylogo: false});
}"""


def _page(title: str, body: str, script: str, js: str | None) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>'
            f'{html.escape(title)}</title>\n<style>\n{_STYLE}\n</style>\n'
            f"<script>{js if js is not None else plotly_js()}</script>\n</head><body>\n{body}\n"
            f"<script>\n{script}\n</script>\n</body></html>\n")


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


_EXPERIMENT_JS = r"""
const D = JSON.parse(document.getElementById("camsel-experiment").textContent);
const VIRIDIS = [[68,1,84],[65,68,135],[42,120,142],[34,168,132],[122,209,81],[253,231,37]];
const DASHES = ["solid", "dash", "dot", "dashdot", "longdash", "longdashdot"];
const LABEL = {markers: "M", cameras: "N"};
function colour(t, a) {  // viridis at t in [0, 1]
  const s = t * (VIRIDIS.length - 1), i = Math.min(Math.floor(s), VIRIDIS.length - 2), f = s - i;
  const c = VIRIDIS[i].map((v, k) => Math.round(v + f * (VIRIDIS[i + 1][k] - v)));
  return a === undefined ? `rgb(${c})` : `rgba(${c},${a})`;
}
function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}
function select(parent, name, options, value, onchange, labels) {
  const lab = el("label", {}, name + " ");
  const s = el("select", {"data-control": name});
  options.forEach((o, i) => {
    const opt = el("option", {value: String(o)}, labels ? labels[i] : String(o));
    if (String(o) === String(value)) opt.selected = true;
    s.appendChild(opt);
  });
  s.addEventListener("change", onchange);
  lab.appendChild(s);
  parent.appendChild(lab);
  return s;
}
function same(a, b) { return String(a) === String(b); }

// Figures 8 and 9: lines = the varied world dimension (colour) x one variant (dash), panels =
// rows x columns of two variants; the other variants not implied by the dashed one are fixed
// together by one selector of the combinations that exist. Mean over repeats, +-1 sd band on
// the first dashed value, as the matplotlib figures draw them.
function levelFigure(id, vary, fixedDim) {
  const box = document.getElementById(id), ctl = el("div", {class: "controls"});
  const plot = el("div", {class: "plot"});
  box.appendChild(ctl); box.appendChild(plot);
  const vd = D.variant_dims;
  const pick = (want, avoid) => vd.includes(want) && !avoid.includes(want) ? want : "(none)";
  const st = {metric: D.level_metrics.includes("unmatched") ? "unmatched" : D.level_metrics[0],
              fixed: D.fixed[fixedDim], combo: 0};
  st.rows = pick("rays", []); st.cols = pick("cost", [st.rows]);
  const free = vd.filter((d) => d !== st.rows && d !== st.cols);
  st.dash = free.length ? free.reduce((a, d) => D.values[d].length > D.values[a].length ? d : a)
    : "(none)";
  const dimOpts = ["(none)", ...vd];
  function implied(d, by) {  // every value of `by` goes with one value of d
    if (by === "(none)") return false;
    const seen = new Map();
    return D.cells.every((c) => {
      const k = String(c.key[by]), v = String(c.key[d]);
      if (!seen.has(k)) seen.set(k, v);
      return seen.get(k) === v;
    });
  }
  function rest() {
    const ds = vd.filter((d) => ![st.rows, st.cols, st.dash].includes(d) && !implied(d, st.dash));
    const combos = [], keys = new Set();
    for (const c of D.cells) {
      const k = JSON.stringify(ds.map((d) => c.key[d]));
      if (!keys.has(k)) { keys.add(k); combos.push(Object.fromEntries(ds.map((d) => [d, c.key[d]]))); }
    }
    return {dims: ds, combos: combos};
  }
  function controls() {
    ctl.innerHTML = "";
    const upd = (k) => (e) => { st[k] = e.target.value; st.combo = 0; controls(); draw(); };
    select(ctl, "metric", D.level_metrics, st.metric, upd("metric"));
    select(ctl, fixedDim, D.values[fixedDim], st.fixed, upd("fixed"));
    select(ctl, "rows", dimOpts, st.rows, upd("rows"));
    select(ctl, "columns", dimOpts, st.cols, upd("cols"));
    select(ctl, "dash", dimOpts, st.dash, upd("dash"));
    const r = rest();
    if (r.dims.length) {
      select(ctl, r.dims.join(", "), r.combos.map((_, i) => i), st.combo,
             (e) => { st.combo = Number(e.target.value); draw(); },
             r.combos.map((c) => r.dims.map((d) => `${d}=${c[d]}`).join(", ")));
    }
  }
  function draw() {
    const rv = st.rows === "(none)" ? [null] : D.values[st.rows];
    const cv = st.cols === "(none)" ? [null] : D.values[st.cols];
    const dv = st.dash === "(none)" ? [null] : D.values[st.dash];
    const vv = D.values[vary], r = rest(), combo = r.combos[st.combo] || {};
    const data = [], ann = [];
    let k = 0;
    rv.forEach((rw, i) => cv.forEach((c, j) => {
      k += 1;
      const ax = k === 1 ? "" : String(k);
      vv.forEach((v, vi) => dv.forEach((dsh, di) => {
        const cell = D.cells.find((cl) => same(cl.key[vary], v) && same(cl.key[fixedDim], st.fixed)
          && (rw === null || same(cl.key[st.rows], rw)) && (c === null || same(cl.key[st.cols], c))
          && (dsh === null || same(cl.key[st.dash], dsh))
          && r.dims.every((d) => same(cl.key[d], combo[d])));
        if (!cell || !cell.levels[st.metric]) return;
        const m = cell.levels[st.metric], x = m.mean.map((_, l) => l);
        const t = vv.length > 1 ? 0.85 * vi / (vv.length - 1) : 0, col = colour(t);
        const name = `${LABEL[vary] || vary}=${v}` + (dsh === null ? "" : ` ${dsh}`);
        if (di === 0 && cell.n > 1) {
          data.push({type: "scatter", mode: "lines", x: x.concat(x.slice().reverse()),
            y: m.mean.map((u, l) => u + m.sd[l]).concat(m.mean.map((u, l) => u - m.sd[l]).reverse()),
            fill: "toself", fillcolor: colour(t, 0.15), line: {width: 0}, hoverinfo: "skip",
            showlegend: false, xaxis: "x" + ax, yaxis: "y" + ax});
        }
        data.push({type: "scatter", mode: "lines+markers", name: name, legendgroup: name,
          showlegend: k === 1, x: x, y: m.mean, customdata: m.sd,
          hovertemplate: `${name}<br>level %{x}: %{y:.4g} ± %{customdata:.3g} (n=${cell.n})<extra></extra>`,
          line: {color: col, dash: DASHES[di % DASHES.length], width: 1.8},
          marker: {size: 5, color: col}, xaxis: "x" + ax, yaxis: "y" + ax});
      }));
      const t = [c === null ? "" : `${st.cols} ${c}`, rw === null ? "" : `${st.rows} ${rw}`]
        .filter((s) => s).join(", ");
      ann.push({text: t, showarrow: false, xref: `x${ax} domain`, yref: `y${ax} domain`,
                x: 0.5, y: 1.0, yanchor: "bottom", font: {size: 12}});
    }));
    const layout = {grid: {rows: rv.length, columns: cv.length, pattern: "independent"},
      height: 120 + 300 * rv.length, margin: {t: 60, b: 50}, annotations: ann,
      title: {text: `${st.metric} per level, ${vary} varied (${fixedDim} = ${st.fixed}; band ±1 sd)`,
              x: 0.02, xanchor: "left"},
      legend: {orientation: "h", y: -0.1, yanchor: "top"}};
    for (let n = 1; n <= k; n++) {
      const s = n === 1 ? "" : String(n);
      layout["xaxis" + s] = {dtick: 1, title: {text: n > k - cv.length ? "tree level" : ""}};
      layout["yaxis" + s] = {rangemode: "tozero",
                             title: {text: (n - 1) % cv.length === 0 ? st.metric : ""}};
    }
    Plotly.react(plot, data, layout, {responsive: true, displaylogo: false});
  }
  controls(); draw();
}

// The per-variant table: a selector per variant dimension (all or one value) and a sort key.
function variantTable() {
  const box = document.getElementById("variants"), ctl = el("div", {class: "controls"});
  const tbl = el("table", {id: "variant-table"});
  box.appendChild(ctl); box.appendChild(tbl);
  const vd = D.variant_dims, filt = {};
  const cols = ["runs", "share_L0", "share_L1", "share_L2", "area"]
    .concat(D.variants.some((v) => "zero_rate_levels" in v) ? ["zero_rate_levels"] : [])
    .concat(D.run_metrics.filter((m) => !m.startsWith("zero_rate_")));
  let sortBy = "area";
  for (const d of vd) {
    select(ctl, d, ["(all)", ...D.values[d]], "(all)", (e) => { filt[d] = e.target.value; draw(); });
  }
  select(ctl, "sort by", [...vd, ...cols], sortBy, (e) => { sortBy = e.target.value; draw(); });
  const fmt = (c, v) => v === undefined || v === null ? "" : c === "zero_rate_levels" ? v :
    typeof v === "number" && !Number.isInteger(v) ? v.toFixed(c === "area" ? 1 : 3) : String(v);
  function draw() {
    const rows = D.variants.filter(
      (r) => vd.every((d) => !filt[d] || filt[d] === "(all)" || same(r.key[d], filt[d])));
    const val = (r) => vd.includes(sortBy) ? r.key[sortBy] : r[sortBy];
    rows.sort((a, b) => (val(a) < val(b) ? -1 : val(a) > val(b) ? 1 : 0));
    tbl.innerHTML = "";
    const head = el("tr");
    for (const c of [...vd, ...cols]) head.appendChild(el("th", {}, c));
    tbl.appendChild(head);
    for (const r of rows) {
      const tr = el("tr", {class: "variant"});
      for (const d of vd) tr.appendChild(el("td", {}, String(r.key[d])));
      for (const c of cols) {
        const td = el("td", {class: "num"}, c === "zero_rate_levels" && r.zero_rate_chances !== undefined
          ? `${r[c]} of ${r.zero_rate_chances}` : fmt(c, r[c]));
        tr.appendChild(td);
      }
      tbl.appendChild(tr);
    }
  }
  draw();
}
variantTable();
levelFigure("fig8", "cameras", "markers");
levelFigure("fig9", "markers", "cameras");
"""


def build_experiment_html(data: dict[str, Any], header: str | None = None,
                          js: str | None = None) -> str:
    """The page of an experiment folder (``data`` from :func:`experiment_data`)."""
    params = [("runs", data["runs"]), ("repeats", data["repeats"]), ("rows of runs.csv", data["rows"])]
    params += [(d, ", ".join(str(v) for v in data["values"][d])) for d in data["dims"]]
    params += [("level metrics", ", ".join(data["level_metrics"])),
               ("run metrics", ", ".join(data["run_metrics"]) or "-")]
    body = f"""<h1>camsel experiment report</h1>
{'' if header is None else f'<p class="note">{html.escape(header)}</p>'}
<h2>grid</h2>{_table(params)}
<h2>variants</h2>
<p class="note">Per variant, over every world (markers × cameras) and repeat: the cumulative share
of the reconstructable markers after levels 0, 1 and 2; the area, Σ over levels of the unmatched
markers (lower: reconstructed earlier in the tree); levels ≥ 1 that reconstructed nothing while
reconstructable markers were left (from runs.csv's levels, which are means over the frames of a
world: with --frames &gt; 1 a level counts only where every frame reconstructed nothing), and
the mean of every other per-run column.</p>
<div id="variants"></div>
<h2>figure 8: per level, cameras varied</h2><div id="fig8" class="level-fig"></div>
<h2>figure 9: per level, markers varied</h2><div id="fig9" class="level-fig"></div>
<script type="application/json" id="camsel-experiment">{_script_json(data)}</script>"""
    return _page("camsel experiment report", body, _EXPERIMENT_JS, js)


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

def stage_bars(runs: list[tuple[str, dict[str, Any]]], end_to_end: bool = True) -> dict[str, Any]:
    """Per-stage p50 / p95 / p99 stacked in pipeline order, one bar per percentile and run
    (``runs``: (tag, latency section)), with the measured end to end as a tick on each bar."""
    from camsel import profiling

    qs = ("p50_us", "p95_us", "p99_us")
    xs = [f"{q[:3]} {tag}".strip() for q in qs for tag, _ in runs]
    present: list[str] = []
    for _, lat in runs:
        for s, v in (lat.get("stages") or {}).items():
            if not isinstance(v, dict):
                raise TypeError(f"latency stage {s} is not a mapping")
            if s not in present:
                present.append(s)
    # Pipeline order, then any stage this version does not know.
    names = [s for s in profiling.STAGE_ORDER if s in present] + \
        [s for s in present if s not in profiling.STAGE_ORDER]
    data: list[dict[str, Any]] = []
    for s in names:
        data.append({"type": "bar", "name": s, "x": xs,
                     "y": [round(float(((lat.get("stages") or {}).get(s) or {}).get(q) or 0) / 1e3, 3)
                           for q in qs for _, lat in runs]})
    if end_to_end:
        data.append({"type": "scatter", "mode": "markers", "name": "end to end (measured)", "x": xs,
                     "y": [round(float((lat.get("end_to_end") or {}).get(q) or 0) / 1e3, 3)
                           for q in qs for _, lat in runs],
                     "marker": {"symbol": "line-ew-open", "size": 40, "color": "black",
                                "line": {"width": 3}}})
    return {"data": data, "layout": {
        "title": {"text": "latency per stage (stacked, pipeline order)", "x": 0.02, "xanchor": "left"},
        "barmode": "stack", "height": 420, "margin": {"t": 40}, "yaxis": {"title": {"text": "ms"}}}}


def latency_cdf(runs: list[tuple[str, list[Any]]], rate_hz: float | None = None) -> dict[str, Any]:
    """End-to-end latency CDF of each run (``runs``: (tag, samples in ns)), log time axis, and
    the frame period as a vertical line."""
    data = []
    for tag, samples in runs:
        xs = sorted(float(v) / 1e6 for v in samples if isinstance(v, (int, float)))
        if xs:
            data.append({"type": "scatter", "mode": "lines", "name": f"{tag} (n={len(xs)})",
                         "x": xs, "y": [(i + 1) / len(xs) for i in range(len(xs))],
                         "line": {"shape": "hv"}})
    layout: dict[str, Any] = {
        "title": {"text": "end-to-end latency CDF",
                  "x": 0.02, "xanchor": "left"},
        "height": 420, "margin": {"t": 40}, "xaxis": {"title": {"text": "ms"}, "type": "log"},
        "yaxis": {"title": {"text": "share of frames ≤ latency"}, "range": [0, 1.02]}}
    if rate_hz:
        layout["shapes"] = [{"type": "line", "xref": "x", "yref": "paper", "x0": 1e3 / rate_hz,
                             "x1": 1e3 / rate_hz, "y0": 0, "y1": 1,
                             "line": {"color": "#d62728", "dash": "dash"}}]
        layout["annotations"] = [{"x": math.log10(1e3 / rate_hz), "xref": "x", "y": 1.0,
                                  "yref": "paper", "text": f"frame period {1e3 / rate_hz:.3g} ms",
                                  "showarrow": False, "xanchor": "left", "font": {"color": "#d62728"}}]
    return {"data": data, "layout": layout}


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


def profile_figures(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The profile page's figures: stages per percentile (real and floor side by side), the
    end-to-end CDF of each, and CPU seconds per role after start-up."""
    tags = [t for t in ("real", "floor") if isinstance(doc["runs"].get(t), dict)]
    lats = [(t, doc["runs"][t]["latency"]) for t in tags]
    raw = doc.get("raw") if isinstance(doc.get("raw"), dict) else {}
    samples = [(t, ((raw.get(t) or {}).get("samples_ns") or {}).get("end_to_end") or []) for t in tags]
    rate = (doc.get("params") or {}).get("rate_hz") or doc["runs"]["real"]["latency"].get("rate_hz")
    rate = float(rate) if isinstance(rate, (int, float)) and rate > 0 else None
    figs = {"stages": stage_bars(lats), "cdf": latency_cdf(samples, rate)}
    roles = []
    for _, lat in lats:
        roles += [r for r in (lat.get("cpu_run_s") or lat.get("cpu_s") or {}) if r not in roles]
    figs["cpu"] = {"data": [{"type": "bar", "name": t, "x": roles,
                             "y": [float((lat.get("cpu_run_s") or lat.get("cpu_s") or {}).get(r, 0.0))
                                   for r in roles]} for t, lat in lats],
                   "layout": {"title": {"text": "CPU s per role after start-up", "x": 0.02,
                                        "xanchor": "left"},
                              "barmode": "group", "height": 380, "margin": {"t": 40},
                              "yaxis": {"title": {"text": "CPU s"}}}}
    return figs


def build_profile_html(doc: dict[str, Any], links: dict[str, str] | None = None,
                       js: str | None = None) -> str:
    """The page of a profile folder (``doc`` = profile.json; ``links``: tag → the run's own
    report, relative to the page)."""
    figs = profile_figures(doc)
    tags = [t for t in ("real", "floor") if isinstance(doc["runs"].get(t), dict)]
    pct_rows = []
    for t in tags:
        lat = doc["runs"][t]["latency"]
        e2e = lat.get("end_to_end") or {}
        fr = lat.get("frames") or {}
        pct_rows.append((t, ", ".join(f"{k[:3]} {float(e2e[k]) / 1e3:.3g} ms" for k in
                                      ("p50_us", "p95_us", "p99_us", "max_us")
                                      if isinstance(e2e.get(k), (int, float)))
                         + f"; frames {fr.get('total', '?')}, on time {fr.get('on_time', '?')}, "
                           f"late {fr.get('late', '?')}, dropped {fr.get('dropped', '?')}"))
    cpu = doc.get("cpu_ms_per_frame") or {}
    link_html = " ".join(f'<a href="{html.escape(href)}">{html.escape(t)} run report</a>'
                         for t, href in (links or {}).items())
    divs = "".join(f'<div id="fig-{k}" class="fig"></div>' for k in figs)
    body = f"""<h1>camsel profile report</h1>
<p class="note">{link_html or "no per-run reports beside profile.json"}</p>
<div class="grid"><div><h2>parameters</h2>{_table(list((doc.get("params") or {}).items()))}</div>
<div><h2>end to end</h2>{_table(pct_rows)}
<h2>CPU, real run, ms per frame</h2>{_table(list(cpu.items()))}
<h2>take</h2>{_table(list((doc.get("take") or {}).items()))}</div></div>
<h2>latency and CPU</h2><div class="figs">{divs}</div>
<script type="application/json" id="camsel-figures">{_script_json(figs)}</script>"""
    return _page("camsel profile report", body, _RENDER_FIGS, js)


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
