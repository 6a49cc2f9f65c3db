"use strict";
// The replay page: the take's figures once, then one frame at a time from /replay/frame/<t>
// (the server regenerates its world and caches it); play keeps the take's rate by skipping
// frames when drawing is slower than the take.
const CONFIG = JSON.parse(document.getElementById("camsel-replay-config").textContent);
const $ = (id) => document.getElementById(id);
const PLOT = {responsive: true, displaylogo: false};
let shown = null, wanted = 0, busy = false, playing = null;

for (const [name, f] of Object.entries(CONFIG.figures)) {
  Plotly.newPlot("fig-" + name, f.data, f.layout, PLOT);
  $("fig-" + name).on("plotly_click", (ev) => { if (ev.points.length) go(Math.round(ev.points[0].x)); });
}

function cursor(t) {  // the current frame as a vertical line on the take's figures
  for (const name of Object.keys(CONFIG.figures)) {
    Plotly.relayout("fig-" + name, {shapes: [{type: "line", xref: "x", yref: "paper", x0: t, x1: t,
      y0: 0, y1: 1, line: {color: "#000", width: 1}}]});
  }
}

function row(table, cells, head) {
  const r = table.insertRow();
  cells.forEach((c, i) => {
    const cell = document.createElement(head && i === 0 ? "th" : "td");
    cell.textContent = c;
    r.appendChild(cell);
  });
}

function draw(f) {
  shown = f.frame;
  $("frame").textContent = f.frame;
  $("scrub").value = f.frame;
  $("frame-input").value = f.frame;
  $("frame-info").textContent = `${f.present} of ${f.markers} markers present` +
    (f.reconstructable === null ? "" : `, ${f.reconstructable} seen by enough cameras`) +
    (f.points ? `, ${f.rebuilt} points in markers.c3d: ${f.points.counts.true_positives} true ` +
      `positives, ${f.points.counts.ghosts} ghosts, ${f.points.counts.duplicates} duplicates, ` +
      `${f.points.counts.missed} markers missed` : "");
  const table = $("frame-table");
  while (table.rows.length) table.deleteRow(0);
  row(table, ["outcome", f.outcome.replace("_", " ")], true);
  row(table, ["latency", f.latency_ms === null ? "— (not measured)" : `${f.latency_ms.toFixed(2)} ms`], true);
  row(table, ["cameras missing", f.missing.length ? f.missing.join(", ") : "none"], true);
  row(table, ["rows partial", f.partial.length ? f.partial.join(", ") : "none"], true);
  const lv = $("levels");
  while (lv.rows.length > 1) lv.deleteRow(1);
  for (const e of f.levels) row(lv, [String(e.level), String(e.new), e.share.toFixed(1)]);
  const gd = $("fig-scene");
  const key = (t) => t.uid || t.name;  // a points trace's name carries its count: its uid stays
  const vis = new Map((gd.data || []).map((t) => [key(t), t.visible]));
  const data = f.fig.data.map((t) => (vis.get(key(t)) === undefined ? t : {...t, visible: vis.get(key(t))}));
  Plotly.react(gd, data, f.fig.layout, PLOT);
  $("tree-box").innerHTML = f.tree;  // the server's SVG (an autoescaped template)
  $("tree-info").textContent = `(${f.tree_source})`;
  cursor(f.frame);
}

async function fetchFrame() {  // one request at a time; the latest frame asked for wins
  if (busy) return;
  busy = true;
  try {
    while (wanted !== shown) {
      const t = wanted;
      const r = await fetch(`/replay/frame/${t}`);
      const j = await r.json();
      if (!r.ok) { $("frame-info").textContent = j.error; $("frame-info").className = "bad"; break; }
      $("frame-info").className = "note";
      draw(j);
    }
  } finally { busy = false; }
}

function go(t) {
  wanted = Math.max(0, Math.min(CONFIG.frames - 1, t | 0));
  fetchFrame();
}

function stop() {
  if (playing) clearInterval(playing);
  playing = null;
  $("play").textContent = "play";
}

function play() {
  if (playing) { stop(); return; }
  const start = shown === CONFIG.frames - 1 ? 0 : (shown || 0), t0 = performance.now();
  $("play").textContent = "pause";
  playing = setInterval(() => {
    const t = start + Math.floor((performance.now() - t0) / 1000 * CONFIG.rate);
    if (t >= CONFIG.frames - 1) { go(CONFIG.frames - 1); stop(); return; }
    go(t);
  }, Math.max(15, 1000 / CONFIG.rate));
}

$("play").addEventListener("click", play);
$("back").addEventListener("click", () => { stop(); go((shown || 0) - 1); });
$("next").addEventListener("click", () => { stop(); go((shown || 0) + 1); });
$("scrub").addEventListener("input", (ev) => { stop(); go(Number(ev.target.value)); });
$("frame-input").addEventListener("change", (ev) => { stop(); go(Number(ev.target.value)); });
go(0);
