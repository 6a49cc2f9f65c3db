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
        levels = marker_levels(view["tree"], view["observed"], rays)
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
    stages = lat.get("stages") or {}
    figs = []
    if stages:
        qs = ("p50_us", "p95_us", "p99_us")
        data = [{"type": "bar", "name": s, "x": [q[:3] for q in qs],
                 "y": [round(float(v.get(q) or 0) / 1000.0, 3) for q in qs]} for s, v in stages.items()]
        figs.append({"data": data, "layout": {
            "title": {"text": "latency per stage (stacked)", "x": 0.02, "xanchor": "left"},
            "barmode": "stack", "height": 380, "margin": {"t": 40}, "yaxis": {"title": {"text": "ms"}}}})
    e2e = ((results.get("raw") or {}).get("samples_ns") or {}).get("end_to_end") or []
    xs = sorted(float(v) / 1e6 for v in e2e if isinstance(v, (int, float)))
    if xs:
        ys = [(i + 1) / len(xs) for i in range(len(xs))]
        figs.append({"data": [{"type": "scatter", "mode": "lines", "name": "end to end",
                               "x": xs, "y": ys, "line": {"shape": "hv"}}],
                     "layout": {"title": {"text": f"end-to-end latency CDF ({len(xs)} frames)",
                                          "x": 0.02, "xanchor": "left"},
                                "height": 380, "margin": {"t": 40},
                                "xaxis": {"title": {"text": "ms"}},
                                "yaxis": {"title": {"text": "share of frames"}, "range": [0, 1]}}})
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
