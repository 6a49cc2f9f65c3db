"use strict";
const CONFIG = JSON.parse(document.getElementById("camsel-view-config").textContent);
const SVG = "http://www.w3.org/2000/svg";
const $ = (id) => document.getElementById(id);

function el(parent, name, attrs, text) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  parent.appendChild(e);
  return e;
}

function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }

// The tree: cameras as leaves on the bottom row, each level's groups above, at the mean x of
// their cameras; missing cameras red, absent grey.
function drawTree(t) {
  const svg = $("tree");
  clear(svg);
  if (!t) return;
  const n = t.n_cameras, L = t.levels.length;
  const w = Math.max(900, 18 * n), h = 60 + 55 * L;
  svg.setAttribute("width", w); svg.setAttribute("height", h);
  // Leaves in the root's camera order, so that every group's cameras sit side by side.
  const slot = new Map(t.levels[L - 1][0].cameras.map((c, i) => [c, i]));
  const xs = (cam) => 20 + (w - 40) * (n === 1 ? 0.5 : slot.get(cam) / (n - 1));
  const y = (level) => h - 30 - 55 * (level + 1);
  const missing = new Set(t.missing), absent = new Set(t.absent);
  let below = [];
  for (let c = 0; c < n; c++) below.push({x: xs(c), y: h - 30});
  t.levels.forEach((groups, l) => {
    const here = groups.map((g) => {
      const x = g.cameras.reduce((s, c) => s + xs(c), 0) / g.cameras.length;
      return {x, y: y(l), g};
    });
    here.forEach((p) => {
      for (const ch of p.g.children) {
        const q = below[ch];
        el(svg, "line", {x1: p.x, y1: p.y, x2: q.x, y2: q.y, stroke: "#999"});
      }
      el(svg, "circle", {cx: p.x, cy: p.y, r: 4, fill: "#36c"});
      if (p.g.children.length === 2) el(svg, "text", {x: p.x + 5, y: p.y - 5}, p.g.score.toFixed(1));
    });
    below = here;
  });
  for (let c = 0; c < n; c++) {
    const colour = absent.has(c) ? "#aaa" : missing.has(c) ? "#d22" : "#2a2";
    el(svg, "rect", {x: xs(c) - 5, y: h - 35, width: 10, height: 10, fill: colour, "data-cam": c});
    if (n <= 60) el(svg, "text", {x: xs(c) - 4, y: h - 12}, String(c));
  }
}

function drawLevels(t) {
  const table = $("levels");
  while (table.rows.length > 1) table.deleteRow(1);
  if (!t) return;
  const sums = t.levels.map((gs) => gs.reduce((s, g) => s + g.score, 0));
  const top = Math.max(1e-9, ...sums);
  t.levels.forEach((gs, l) => {
    const r = table.insertRow();
    r.insertCell().textContent = l;
    r.insertCell().textContent = gs.length;
    r.insertCell().textContent = sums[l].toFixed(1);
    const bar = el(document.createElementNS(SVG, "svg"), "rect",
      {x: 0, y: 2, height: 10, width: Math.round(150 * sums[l] / top), fill: "#36c"}).parentNode;
    bar.setAttribute("width", 152); bar.setAttribute("height", 14);
    r.insertCell().appendChild(bar);
  });
}

// One bar per stage: its median over the recent trees, a tick at this frame's value.
function drawLatency(stages) {
  const svg = $("latency");
  clear(svg);
  const vals = stages.flatMap((s) => [s.p50_ms, s.now_ms]).filter((v) => v !== null);
  const top = Math.max(1e-3, ...vals);
  stages.forEach((s, i) => {
    const y = 6 + 28 * i, scale = (v) => 200 * Math.max(0, v) / top;
    el(svg, "text", {x: 0, y: y + 10}, s.stage);
    if (s.p50_ms === null) { el(svg, "text", {x: 180, y: y + 10, fill: "#777"}, "not in the tree"); return; }
    el(svg, "rect", {x: 180, y: y, width: scale(s.p50_ms), height: 12, fill: "#8ab"});
    if (s.now_ms !== null) el(svg, "rect", {x: 180 + scale(s.now_ms), y: y - 2, width: 2, height: 16, fill: "#222"});
    el(svg, "text", {x: 390, y: y + 10},
       `p50 ${s.p50_ms.toFixed(2)} ms · now ${s.now_ms === null ? "—" : s.now_ms.toFixed(2) + " ms"}`);
  });
}

// Plotly.react redraws in place (the 3D camera is kept by layout.uirevision); the visibility a
// user gave a trace (legend click, the pyramids button) is carried over by its uid, else its name
// (a points trace's name carries its count, as on the replay page).
function react(id, fig) {
  const gd = $(id);
  const key = (t) => t.uid || t.name;
  const shown = new Map((gd.data || []).map((t) => [key(t), t.visible]));
  const data = fig.data.map((t) => (shown.get(key(t)) === undefined ? t : {...t, visible: shown.get(key(t))}));
  Plotly.react(gd, data, fig.layout, {displaylogo: false, responsive: true});
}

// The rig's traces (volume, axes, pyramids) come once per rig from /scene/base; each scene
// brings the cameras (coloured by the tree) and the markers, in the report's trace order.
let sceneShown = null, base = null, baseAsked = null, lastScene = null;
function drawScene(run, sc, pointsIn) {
  if (!sc) return;
  lastScene = [run, sc, pointsIn];
  // A page nobody sees (a background tab) draws nothing: a WebGL redraw per update costs a
  // core's worth of CPU where there is no GPU. The latest scene is drawn when it is shown again.
  if (document.hidden) return;
  if (!base || base.rev !== sc.base_rev) {
    if (baseAsked !== sc.base_rev) {
      baseAsked = sc.base_rev;
      fetch("/scene/base").then((r) => r.json()).then((b) => {
        base = b;
        drawScene(...lastScene);
      }).catch(() => { baseAsked = null; });
    }
    return;
  }
  const drawn = `${run}/${sc.frame}/${sc.points ? "points" : ""}/${pointsIn ? "reconstructs" : ""}`;
  if (drawn === sceneShown) return;
  sceneShown = drawn;
  const p = sc.points;
  $("scene-frame").textContent = sc.frame;
  $("scene-info").textContent = `${sc.present} of ${sc.markers} markers present, ` +
    `${sc.reconstructable} seen by enough cameras; cameras coloured by the level-0 pairs of ` +
    (sc.tree_frame === sc.frame ? "this frame's tree" : `the tree of frame ${sc.tree_frame}`) +
    ` (${sc.level0_groups} groups)` +
    (p ? `; ${p.xyz.length} reconstructed points: ${p.counts.true_positives} true positives, ` +
      `${p.counts.ghosts} ghosts, ${p.counts.duplicates} duplicates, ${p.counts.missed} markers ` +
      `missed (within ${p.radius_mm} mm)` : pointsIn ? "; this frame's points are not in" : "");
  const [cams, ...markers] = sc.fig.data;
  react("fig-scene", {data: [base.data[0], cams, base.data[1], base.data[2], ...markers],
                      layout: sc.fig.layout});
  react("fig-rate", sc.rates[0]);
  react("fig-unmatched", sc.rates[1]);
}

function showTake(take) {
  if (!take) return;
  const state = take.running ? "running" : `exited with code ${take.exit}`;
  $("take").textContent = `take ${take.run}: ${state}, pid ${take.pid}, results in ${take.out}`;
}

let replaySeen;  // the replay served when this page loaded (it may be opened from one, at /live)
function render(s) {
  if (s.replay !== replaySeen) {
    // a take followed here ended: its replay is the page now
    if (s.replay && replaySeen !== undefined) { location.assign("/"); return; }
    replaySeen = s.replay;
  }
  $("ended").textContent = s.ended || "";
  $("endpoint").textContent = s.endpoint || "—";
  showTake(s.take);
  const live = s.live;
  if (!live) return;
  $("run").textContent = live.run;
  $("trees").textContent = live.trees;
  $("rate").textContent = live.trees_per_s;
  $("with-missing").textContent = live.trees_with_missing;
  $("drops").textContent = Object.values(live.drops).reduce((a, b) => a + b, 0);
  const nd = live.nodes;
  $("nodes").textContent = `${nd.camnodes.length} camnodes` +
    (nd.camnodes.length ? ` (cameras ${nd.camnodes.join(", ")})` : "") +
    (nd.coordinator ? " + coordinator" : ", no coordinator");
  const t = live.tree;
  if (t) {
    $("frame").textContent = t.frame;
    $("tree-info").textContent = `${t.n_cameras} cameras, cost ${t.cost}, first level ${t.first_level}` +
      (t.missing.length ? `, missing cameras ${t.missing.join(", ")}` : ", no camera missing") +
      (t.absent.length ? ` (absent: ${t.absent.join(", ")})` : "") +
      `, ${t.disagreements} row disagreements (camera pairs whose rows differ; 0 is right)`;
    $("budget").textContent = `budget ${t.budget_ms} ms` +
      (t.built_after_due_ms === null ? "" : `, this tree built ${t.built_after_due_ms.toFixed(2)} ms after due`);
  }
  drawTree(t);
  drawLevels(t);
  drawLatency(live.stages);
  drawScene(live.run, live.scene, live.points_in > 0);
}

function setUpForm() {
  const form = $("take-form");
  for (const [name, v] of Object.entries(CONFIG.defaults)) {
    const input = form.elements[name];
    if (CONFIG.choices[name]) {
      for (const c of CONFIG.choices[name]) input.add(new Option(String(c), String(c)));
    }
    input.value = String(v);
  }
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const body = {};
    for (const name of Object.keys(CONFIG.defaults)) body[name] = form.elements[name].value;
    $("take").textContent = "starting…";
    const r = await fetch("/take", {method: "POST", headers: {"Content-Type": "application/json"},
                                    body: JSON.stringify(body)});
    const j = await r.json();
    if (!r.ok) { $("take").textContent = j.error; $("take").className = "bad"; return; }
    $("take").className = "";
    showTake(j);
  });
  $("stop").addEventListener("click", async () => {
    $("take").textContent = "stopping…";
    const j = await (await fetch("/take/stop", {method: "POST"})).json();
    if (j.take) showTake(j.take); else $("take").textContent = "no take started here";
  });
}

document.addEventListener("visibilitychange", () => {
  if (!document.hidden && lastScene) drawScene(...lastScene);
});
$("live-note").textContent = CONFIG.note;
setUpForm();
const source = new EventSource("/events");
source.onmessage = (ev) => render(JSON.parse(ev.data));
