const D = JSON.parse(document.getElementById("camsel-experiment").textContent);
const VIRIDIS = [[68,1,84],[65,68,135],[42,120,142],[34,168,132],[122,209,81],[253,231,37]];
const DASHES = ["solid", "dash", "dot", "dashdot", "longdash", "longdashdot"];
const LABEL = {markers: "M", cameras: "N"};
// Distinct hues for the lines of one world (a single varied value: the variants are the lines).
const HUES = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
              "#7f7f7f", "#bcbd22", "#17becf"];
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
// the first dashed value, as the matplotlib figures draw them. Where the varied dimension has
// one value (an experiment on one rig, or a take's one marker count) what varies is the
// variant: each gets a hue of its own and the figure is titled so; where neither dimension
// varies, figure 9 would repeat figure 8 and says so instead.
function levelFigure(id, vary, fixedDim) {
  const box = document.getElementById(id), ctl = el("div", {class: "controls"});
  const plot = el("div", {class: "plot"});
  const single = D.values[vary].length === 1, head = box.previousElementSibling;
  if (single && D.values[fixedDim].length === 1 && id === "fig9") {
    head.textContent = "figure 9: per level, markers varied — not drawn";
    box.appendChild(el("p", {class: "note"}, `One world (${fixedDim} = ${D.values[fixedDim][0]}, ` +
      `${vary} = ${D.values[vary][0]}): nothing here varies the ${vary}; figure 8 draws each variant.`));
    return;
  }
  if (single) head.textContent = head.textContent.replace(/, \w+ varied$/, `, each variant (${vary} = ${D.values[vary][0]})`);
  box.appendChild(ctl); box.appendChild(plot);
  const vd = D.variant_dims;
  const pick = (want, avoid) => vd.includes(want) && !avoid.includes(want) ? want : "(none)";
  // one world: the share rebuilt by each level tells the variants apart more than the markers
  // left (which all variants start and end alike)
  const first = single && D.level_metrics.includes("cumulative_share") ? "cumulative_share" : "unmatched";
  const st = {metric: D.level_metrics.includes(first) ? first : D.level_metrics[0],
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
        const t = vv.length > 1 ? 0.85 * vi / (vv.length - 1) : 0;
        const col = single ? HUES[di % HUES.length] : colour(t);
        const name = single && dsh !== null ? String(dsh)
          : `${LABEL[vary] || vary}=${v}` + (dsh === null ? "" : ` ${dsh}`);
        if (di === 0 && cell.n > 1 && !single) {
          data.push({type: "scatter", mode: "lines", x: x.concat(x.slice().reverse()),
            y: m.mean.map((u, l) => u + m.sd[l]).concat(m.mean.map((u, l) => u - m.sd[l]).reverse()),
            fill: "toself", fillcolor: colour(t, 0.15), line: {width: 0}, hoverinfo: "skip",
            showlegend: false, xaxis: "x" + ax, yaxis: "y" + ax});
        }
        data.push({type: "scatter", mode: "lines+markers", name: name, legendgroup: name,
          showlegend: k === 1, x: x, y: m.mean, customdata: m.sd,
          hovertemplate: `${name}<br>level %{x}: %{y:.4g} ± %{customdata:.3g} (n=${cell.n})<extra></extra>`,
          line: {color: col, dash: single ? "solid" : DASHES[di % DASHES.length], width: 1.8},
          marker: {size: 5, color: col}, xaxis: "x" + ax, yaxis: "y" + ax});
      }));
      const t = [c === null ? "" : `${st.cols} ${c}`, rw === null ? "" : `${st.rows} ${rw}`]
        .filter((s) => s).join(", ");
      ann.push({text: t, showarrow: false, xref: `x${ax} domain`, yref: `y${ax} domain`,
                x: 0.5, y: 1.0, yanchor: "bottom", font: {size: 12}});
    }));
    const layout = {grid: {rows: rv.length, columns: cv.length, pattern: "independent"},
      height: 120 + 300 * rv.length, margin: {t: 60, b: 50}, annotations: ann,
      title: {text: single
        ? `${st.metric} per level of each ${st.dash} (one world: ${vary} = ${vv[0]}, ${fixedDim} = ` +
          `${st.fixed}; ±1 sd on hover)`
        : `${st.metric} per level, ${vary} varied (${fixedDim} = ${st.fixed}; band ±1 sd)`,
              x: 0.02, xanchor: "left"},
      legend: {orientation: "h", y: -0.1, yanchor: "top"}};
    for (let n = 1; n <= k; n++) {
      const s = n === 1 ? "" : String(n);
      layout["xaxis" + s] = {dtick: 1, title: {text: n > k - cv.length ? "tree level" : ""}};
      layout["yaxis" + s] = {rangemode: single ? "normal" : "tozero",  // one world: zoom on the spread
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
  const fmt = (c, v) => v === undefined || v === null ? "—" : c === "zero_rate_levels" ? v :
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
