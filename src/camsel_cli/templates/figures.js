// Every figure of the page's embedded data into its div (fig-<name>).
const FIGS = JSON.parse(document.getElementById("camsel-figures").textContent);
for (const [k, f] of Object.entries(FIGS)) {
  Plotly.newPlot("fig-" + k, f.data, f.layout, {responsive: true, displaylogo: false});
}
