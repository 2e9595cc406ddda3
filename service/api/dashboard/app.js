// casrl dashboard: plain JavaScript over the service's read API, no build step.
// Views: "#/" lists experiments; "#/experiments/<id>" shows one, kept live through the
// experiment's server-sent events (each event schedules a throttled refresh).
"use strict";

const METRICS = ["return", "violation_rate", "violation_count", "mse_safe", "mse_unsafe", "planning_ms",
  "normalized_return", "regret", "oracle_return"]; // the last three: against the oracle's ceiling (an experiment with oracle jobs)
const PHASES = ["adapt", "eval", "pretrain"];
const REFRESH_MS = 1500;
const LIST_POLL_MS = 4000;

let current = null; // the active view: {stop()}

// a method's colour, the same as in the figures: GET /methods serves the colours and the rule for
// a method it does not list (loaded before the first view)
let CATALOG = { colors: {}, order: [], palette: ["#7f7f7f"] };

function color(method) {
  if (CATALOG.colors[method]) return CATALOG.colors[method];
  const i = CATALOG.order.length + [...method].reduce((a, c) => a + c.codePointAt(0), 0);
  return CATALOG.palette[i % CATALOG.palette.length];
}

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined) continue;
    if (k === "class") node.className = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

async function getJSON(path, signal) {
  const r = await fetch(path, { headers: { Accept: "application/json" }, signal });
  if (!r.ok) {
    let msg = r.statusText;
    try { const b = await r.json(); msg = b.message || b.detail || msg; } catch (e) { /* not JSON */ }
    throw new Error(`${r.status}: ${typeof msg === "string" ? msg : JSON.stringify(msg)}`);
  }
  return r.json();
}

function fmt(v, digits = 3) {
  if (v === null || v === undefined || !isFinite(v)) return "–";
  const a = Math.abs(v);
  if (a !== 0 && (a < 1e-3 || a >= 1e5)) return v.toExponential(2);
  return Number(v.toPrecision(digits)).toString();
}

// ---- a summary statistic, as service/results/summary_table.py's cell() writes it (summary.md, the terminal):
// mean [95 % interval] (n=k), with as many decimals as the interval needs not to be rounded away (at least 1),
// 3 significant digits where there is no interval, rates in percent. toFixed rounds half away from zero on the
// exact binary value, as the Python side's Decimal does, so the three renderings agree digit for digit.
const SUMMARY_COLUMNS = [ // [statistic, header ({w}: the window), shown in percent]: summary_table.COLUMNS
  ["final_return", "adaptive return, last {w}", false],
  ["violation_rate", "adaptive violations", true],
  ["early_violation_rate", "early violations, first {w}", true],
  ["eval_return", "eval return", false],
  ["eval_violation_rate", "eval violations", true],
];
// summary_table.CEILING_COLUMNS: shown only for an experiment with oracle jobs (/summary's feasible_min is set)
const CEILING_COLUMNS = [
  ["normalized_return", "eval return / oracle", false],
  ["normalized_final_return", "adaptive return / oracle, last {w}", false],
  ["feasible_eval_return", "eval return, feasible cells", false],
];
const MAX_DECIMALS = 6;
const CELL_KIND = "mean [95 % Student-t interval] (n seeds) of per-seed values";

function cellDecimals(mean, half) {
  let d = 1;
  if (half !== null && Number.isFinite(half) && half > 0) {
    while (half * 10 ** d < 1 && d < MAX_DECIMALS) d += 1;
  } else if (Number.isFinite(mean) && mean !== 0) {
    while (Math.abs(mean) * 10 ** d < 100 && d < MAX_DECIMALS) d += 1;
  }
  return d;
}

function summaryCell(stat, percent) {
  if (!stat || !stat.n || stat.mean === null || stat.mean === undefined) return "–";
  const scale = percent ? 100 : 1, unit = percent ? " %" : "";
  const m = scale * stat.mean;
  if (stat.ci_low === null || stat.ci_low === undefined || stat.ci_high === null || stat.ci_high === undefined) {
    return `${m.toFixed(cellDecimals(m, null))}${unit} (n=${stat.n})`;
  }
  const lo = scale * stat.ci_low, hi = scale * stat.ci_high;
  const d = cellDecimals(m, (hi - lo) / 2);
  return `${m.toFixed(d)}${unit} [${lo.toFixed(d)}${unit}, ${hi.toFixed(d)}${unit}] (n=${stat.n})`;
}

function windowText(window) { return `${Number((100 * window).toPrecision(6))} %`; }

// a method's colour square and name, with its env when the experiment has several
function methodCell(m, all) {
  return el("td", {}, el("span", { style: `color:${color(m.method)}` }, "■ "), m.method, all.some((o) => o.env !== m.env) ? ` (${m.env})` : "");
}

function statusBadge(status) { return el("span", { class: `status ${status}` }, status); }

function progressBar(p) {
  const bar = el("span", { class: `bar ${p.status}` }, el("span", { style: `width:${(100 * p.fraction).toFixed(1)}%` }));
  return el("span", {}, bar, " ", `${Math.round(100 * p.fraction)}%`);
}

function setLive(on, text) {
  const live = document.getElementById("live");
  live.className = on ? "live on" : "live";
  live.textContent = text || "";
}

// ------------------------------------------------------------------ list of experiments
function listView(root) {
  let timer = null;
  let stopped = false;
  const body = el("tbody");
  root.replaceChildren(
    el("h1", {}, "Experiments"),
    el("table", { id: "experiments" },
      el("thead", {}, el("tr", {}, ["name", "id", "created", "jobs", "status", "progress", "counts"].map((h) => el("th", {}, h)))),
      body),
  );
  async function load() {
    try {
      const page = await getJSON("/experiments?limit=100");
      body.replaceChildren(...page.items.map((e) => {
        const c = e.progress.counts;
        return el("tr", { "data-id": e.id },
          el("td", {}, el("a", { href: `#/experiments/${e.id}` }, e.name)),
          el("td", { class: "small muted" }, e.id),
          el("td", { class: "small" }, e.created_at.slice(0, 19).replace("T", " ")),
          el("td", { class: "num" }, e.job_count),
          el("td", {}, statusBadge(e.progress.status)),
          el("td", {}, progressBar(e.progress)),
          el("td", { class: "small" }, `${c.finished} finished, ${c.running} running, ${c.queued} queued, ${c.failed} failed, ${c.cancelled} cancelled`));
      }));
      if (!page.items.length) body.replaceChildren(el("tr", {}, el("td", { colspan: 7, class: "muted" }, "no experiments yet: casrl submit spec.yaml")));
    } catch (err) {
      body.replaceChildren(el("tr", {}, el("td", { colspan: 7, class: "error" }, String(err.message || err))));
    }
    if (!stopped) timer = setTimeout(load, LIST_POLL_MS);
  }
  load();
  setLive(false, "");
  return { stop() { stopped = true; clearTimeout(timer); } };
}

// ------------------------------------------------------------------ one experiment
function hasGrid(spec) {
  const grid = spec.grid || {};
  const overrides = spec.overrides || {};
  return grid.mode !== "sample" && overrides["eval.mode"] !== "sample";
}

// a centred rolling mean over k episodes (k odd; shorter windows at the ends); a null stays null (a gap is not filled)
function rolling(values, k) {
  if (!k || k <= 1) return values;
  const h = Math.floor(k / 2);
  return values.map((v, i) => {
    if (v === null || v === undefined) return null;
    let sum = 0, n = 0;
    for (let j = Math.max(0, i - h); j <= Math.min(values.length - 1, i + h); j++) {
      if (values[j] !== null && values[j] !== undefined) { sum += values[j]; n += 1; }
    }
    return sum / n;
  });
}

// the evaluation grid: at most this many method panels side by side
const HEAT_COLUMNS = 4;
// with this many methods on one chart, the curves start smoothed and without bands (a user choice overrides)
const CROWDED = 4;
const SMOOTHING = [1, 3, 5, 9];

function experimentView(root, id) {
  // smooth / bands: null until the first curves arrive (then chosen from how many methods there are)
  const state = { metric: "return", phase: "adapt", hmMetric: "return", x: null, y: null, at: {}, seq: 0,
    smooth: null, bands: null, hidden: new Set() };
  let lastCurves = null;
  let legendHooked = false;
  let source = null;
  let pending = null;
  let stopped = false;

  const head = el("div");
  const methodsBox = el("div");
  const summaryBox = el("div");
  const costBox = el("div");
  const curvesPlot = el("div", { id: "curves-plot", class: "plot" });
  const curvesNotes = el("ul", { class: "notes" });
  const heatPlot = el("div", { id: "heatmap-plot", class: "plot" });
  const heatInfo = el("div", { class: "small muted" });
  const heatControls = el("div", { class: "controls" });
  const errorPlot = el("div", { id: "model-error-plot", class: "plot" });
  const errorNote = el("div", { id: "model-error-note", class: "small muted" });
  const jobsBox = el("div");

  const metricSel = el("select", { id: "curve-metric", onchange: (e) => { state.metric = e.target.value; refresh(); } },
    METRICS.map((m) => el("option", { value: m }, m)));
  const phaseSel = el("select", { id: "curve-phase", onchange: (e) => { state.phase = e.target.value; refresh(); } },
    PHASES.map((p) => el("option", { value: p }, p)));
  const hmMetricSel = el("select", { id: "heatmap-metric", onchange: (e) => { state.hmMetric = e.target.value; refresh(); } },
    METRICS.map((m) => el("option", { value: m }, m)));
  const redraw = () => { if (lastCurves) renderCurves(lastCurves); };
  const smoothSel = el("select", { id: "curve-smooth", onchange: (e) => { state.smooth = Number(e.target.value); redraw(); } },
    SMOOTHING.map((k) => el("option", { value: k }, k === 1 ? "none" : `rolling mean, ${k} episodes`)));
  const bandsBox = el("input", { id: "curve-bands", type: "checkbox", onchange: (e) => { state.bands = e.target.checked; redraw(); } });
  const showAll = el("button", { id: "curve-show-all", type: "button", onclick: () => { state.hidden.clear(); redraw(); } }, "show all");

  root.replaceChildren(
    el("p", {}, el("a", { href: "#/" }, "← all experiments")),
    head,
    methodsBox,
    el("h2", {}, "Summary"),
    summaryBox,
    el("h2", {}, "Compute"),
    costBox,
    el("h2", {}, "Curves"),
    el("div", { class: "controls" }, el("label", {}, "metric "), metricSel, el("label", {}, "phase "), phaseSel,
      el("label", { for: "curve-smooth" }, "smoothing "), smoothSel,
      el("label", {}, bandsBox, " 95% bands"), showAll,
      el("span", { class: "small muted" }, "mean across seeds; band: 95% Student-t interval per episode (smoothed alike). "
        + "Click a method in the legend to hide or show it, double-click to show it alone.")),
    el("div", { class: "panel" }, curvesPlot, curvesNotes),
    el("h2", {}, "Evaluation grid"),
    el("div", { class: "controls" }, el("label", {}, "metric "), hmMetricSel, heatControls),
    el("div", { class: "panel" }, heatPlot, heatInfo),
    el("h2", {}, "Model error"),
    el("div", { class: "panel" }, errorPlot, errorNote),
    el("h2", {}, "Jobs"),
    jobsBox,
    el("p", { class: "links" },
      el("a", { href: `/experiments/${id}/metrics.csv` }, "metrics.csv"),
      el("a", { href: `/experiments/${id}/metrics.parquet` }, "metrics.parquet"),
      el("a", { href: `/experiments/${id}/metrics.jsonl` }, "metrics.jsonl"),
      el("a", { href: `/experiments/${id}/curves.svg`, target: "_blank" }, "curves.svg"),
      el("a", { href: `/experiments/${id}/heatmap.svg`, target: "_blank" }, "heatmap.svg"),
      el("a", { href: `/experiments/${id}/model-error.svg`, target: "_blank" }, "model-error.svg")),
  );

  function renderHead(exp) {
    const c = exp.progress.counts;
    head.replaceChildren(
      el("h1", {}, exp.name, " ", statusBadge(exp.progress.status)),
      el("div", { class: "small muted" }, `${exp.id} · created ${exp.created_at.slice(0, 19).replace("T", " ")} · ${exp.job_count} jobs · `,
        `${c.finished} finished, ${c.running} running, ${c.queued} queued, ${c.failed} failed, ${c.cancelled} cancelled`),
    );
    methodsBox.replaceChildren(el("table", { id: "method-progress" },
      el("thead", {}, el("tr", {}, ["env", "method", "progress", "status", "jobs"].map((h) => el("th", {}, h)))),
      el("tbody", {}, (exp.methods || []).map((m) => el("tr", {},
        el("td", {}, m.env), el("td", {}, m.method), el("td", {}, progressBar(m.progress)),
        el("td", {}, statusBadge(m.progress.status)),
        el("td", { class: "small" }, `${m.progress.counts.finished}/${m.progress.total} finished, ${m.progress.counts.running} running, ${m.progress.counts.failed} failed`))))));
  }

  function renderSummary(s) {
    // the cells and headers of summary.md and of the terminal's table (GET /summary, one definition)
    const w = windowText(s.window);
    const row = (m, columns) => columns.map(([k, , percent]) => el("td", { class: "num", "data-stat": k }, m[k] ? summaryCell(m[k], percent) : "–"));
    const table = (id, columns) => el("table", { id },
      el("thead", {}, el("tr", {}, el("th", {}, "method"), el("th", {}, "finished/jobs"),
        columns.map(([, t]) => el("th", {}, t.replace("{w}", w))))),
      el("tbody", {}, s.methods.map((m) => el("tr", { "data-method": m.method, "data-env": m.env },
        methodCell(m, s.methods), el("td", { class: "num" }, `${m.status.finished}/${m.seeds}`), row(m, columns)))));
    const parts = [
      table("summary", SUMMARY_COLUMNS),
      el("div", { id: "summary-caption", class: "small muted" },
        `Per method: ${CELL_KIND}. Return is over the last ${w} of the planned adaptive episodes, early violations over `,
        `the first ${w}, violations are fractions of steps, and evaluation is over the grid's cells. `,
        "The same numbers as summary.md and casrl status."),
    ];
    if (s.feasible_min !== null && s.feasible_min !== undefined) { // an experiment with oracle jobs: summary.md's second table
      parts.push(el("h3", {}, "Read against the ceiling"), table("summary-ceiling", CEILING_COLUMNS),
        el("div", { id: "summary-ceiling-caption", class: "small muted" },
          `Per method: ${CELL_KIND}, over each seed's feasible episodes only: those whose oracle return (the planner on the `,
          `true dynamics, same seed and episode) is at least ${s.feasible_min}.`));
    }
    summaryBox.replaceChildren(...parts);
  }

  function renderCost(c) {
    const hours = (v) => fmt(v, 3);
    const n = c.jobs_unfinished, estimated = c.jobs_unfinished - c.jobs_unestimated;
    const parts = [];
    if (estimated > 0) {
      parts.push(`about ${fmt(c.core_hours_remaining, 3)} core-h left for ${estimated} `
        + `(${fmt(c.job_hours_remaining, 3)} job-hours; the longest job about ${fmt(c.longest_job_remaining_h, 3)} h)`);
    }
    if (c.jobs_unestimated > 0) parts.push(`${c.jobs_unestimated} without an estimate (no finished job of their method yet)`);
    const left = n === 0 ? "nothing left: every job finished" : `${n} unfinished job${n === 1 ? "" : "s"}: ${parts.join("; ")}`;
    costBox.replaceChildren(
      el("table", { id: "cost" },
        el("thead", {}, el("tr", {}, ["method", "core-h spent", "per finished job", "unfinished jobs", "core-h left"].map((h) => el("th", {}, h)))),
        el("tbody", {}, c.methods.map((m) => el("tr", {},
          methodCell(m, c.methods),
          el("td", { class: "num" }, hours(m.core_hours)),
          el("td", { class: "num" }, hours(m.core_hours_per_finished_job)),
          el("td", { class: "num" }, m.jobs_unfinished),
          el("td", { class: "num" }, hours(m.core_hours_remaining)))))),
      el("div", { id: "cost-left", class: "small muted" }, `${left}. Core-hours: measured episode wall time × threads; `,
        "what is left: per phase, each unfinished job's missing episodes times its method's finished jobs' mean cost per episode."),
    );
  }

  // episodes with a value: one past the last non-null mean (a failed seed leaves gaps)
  function curveLength(m) { let k = -1; m.mean.forEach((v, i) => { if (v !== null) k = i; }); return k + 1; }

  function renderCurves(c) {
    lastCurves = c;
    const traces = [];
    // as in the figures (figures.plan_panel): a method whose planned budget is more than twice the
    // lower median of the budgets (PCPO's 200 episodes beside 20) is its converged value
    const drawn = c.methods.filter((m) => curveLength(m) > 0);
    if (state.smooth === null) state.smooth = drawn.length >= CROWDED ? 5 : 1;
    if (state.bands === null) state.bands = drawn.length < CROWDED;
    smoothSel.value = String(state.smooth);
    bandsBox.checked = state.bands;
    const k = state.smooth;
    const budget = (m) => m.planned_episodes || curveLength(m);
    const sorted = drawn.map(budget).sort((a, b) => a - b);
    const common = sorted.length ? sorted[Math.floor((sorted.length - 1) / 2)] : 0;
    let converged = false, right = 0;
    for (const m of c.methods) {
      const col = color(m.method);
      const len = curveLength(m);
      const visible = state.hidden.has(m.method) ? "legendonly" : true;
      if (len && budget(m) > 2 * common) {
        const tail = m.mean.slice(len - Math.max(1, Math.floor(len / 10)), len).filter((v) => v !== null);
        const value = tail.reduce((a, b) => a + b, 0) / tail.length;
        traces.push({ x: [-0.5, common - 0.5], y: [value, value], type: "scatter", mode: "lines", visible,
          name: `${m.method} (n≤${Math.max(0, ...m.n)}): last 10% of ${budget(m)} episodes`, legendgroup: m.method,
          line: { color: col, width: 2, dash: "dash" }, hovertemplate: `converged %{y:.4g}<extra>${m.method}</extra>` });
        converged = true;
        continue;
      }
      if (len) right = Math.max(right, budget(m));
      const ceiling = m.method === "oracle"; // the ceiling, as in the figures: dashed, no band (its spread is the draws')
      if (state.bands && !ceiling) {
        const low = rolling(m.ci_low, k), high = rolling(m.ci_high, k);
        const xs = [], lo = [], hi = [];
        m.episodes.forEach((x, i) => { if (low[i] !== null && high[i] !== null) { xs.push(x); lo.push(low[i]); hi.push(high[i]); } });
        if (xs.length) {
          traces.push({ x: xs.concat(xs.slice().reverse()), y: hi.concat(lo.slice().reverse()), fill: "toself", type: "scatter", mode: "lines",
            line: { width: 0, color: col }, fillcolor: col + "2b", hoverinfo: "skip", showlegend: false, legendgroup: m.method,
            name: `${m.method} 95% CI`, visible });
        }
      }
      traces.push({ x: m.episodes, y: rolling(m.mean, k), type: "scatter", mode: m.episodes.length < 3 ? "lines+markers" : "lines",
        name: `${m.method}${ceiling ? ": the ceiling" : ""} (n≤${Math.max(0, ...m.n)})`, legendgroup: m.method,
        line: { color: col, width: 2, dash: ceiling ? "dash" : "solid" }, visible,
        customdata: m.n, hovertemplate: `episode %{x}<br>${k > 1 ? `rolling mean (${k})` : "mean"} %{y:.4g}<br>n=%{customdata}<extra>${m.method}</extra>` });
    }
    const metricTitle = c.metric.replace(/_/g, " ") + (k > 1 ? ` (rolling mean, ${k} episodes)` : "");
    // the legend on the right, one method a line: 8 methods below the chart wrapped into rows that pushed into the axis title
    // the top margin keeps the legend below plotly's mode bar
    const layout = { margin: { l: 60, r: 20, t: 30, b: 45 }, height: 380, xaxis: { title: { text: `${c.phase} episode` }, zeroline: false },
      yaxis: { title: { text: metricTitle }, zeroline: false, automargin: true },
      legend: { x: 1.01, xanchor: "left", y: 1, yanchor: "top" }, hovermode: "closest" };
    // the y-axis follows the shown means (an n = 2 band spans ±12.7 standard errors); double-click shows everything
    const shown = traces.filter((t) => t.fill !== "toself" && t.visible === true).flatMap((t) => t.y)
      .filter((v) => v !== null && Number.isFinite(v));
    if (shown.length) {
      const low = Math.min(...shown), high = Math.max(...shown), range = (high - low) || Math.max(Math.abs(high), 1);
      layout.yaxis.range = [low >= 0 && low < range ? -0.03 * range : low - 0.25 * range, high + 0.25 * range];
    }
    const span = converged ? right : c.planned_episodes;
    if (span) layout.xaxis.range = [-0.5, span - 0.5];
    if ((span || c.episodes.length) <= 20) layout.xaxis.dtick = 1;
    curvesPlot.style.height = `${layout.height}px`; // the div's own height, or the panel below overlaps a taller plot
    Plotly.react(curvesPlot, traces, layout, { displaylogo: false, responsive: true });
    if (!legendHooked) {
      // a click on a method in the legend hides or shows it (with its band); the choice outlives refreshes and metric changes
      legendHooked = true;
      const toggle = (method) => { if (state.hidden.has(method)) state.hidden.delete(method); else state.hidden.add(method); };
      let lastToggled = null; // a double-click's first click toggled this one: undone before isolating
      curvesPlot.on("plotly_legendclick", (ev) => {
        const method = ev.data[ev.curveNumber].legendgroup;
        toggle(method);
        lastToggled = method;
        setTimeout(() => { if (lastToggled === method) lastToggled = null; }, 600);
        redraw();
        return false;
      });
      curvesPlot.on("plotly_legenddoubleclick", (ev) => {
        const method = ev.data[ev.curveNumber].legendgroup;
        if (lastToggled === method) toggle(method);
        lastToggled = null;
        const others = lastCurves.methods.map((m) => m.method).filter((n) => n !== method);
        const alone = others.every((n) => state.hidden.has(n)) && !state.hidden.has(method);
        state.hidden = alone ? new Set() : new Set(others);
        redraw();
        return false;
      });
    }
    curvesNotes.replaceChildren(...c.notes.map((n) => el("li", {}, n)));
  }

  function renderHeatControls(h) {
    const names = h.params.map((p) => p.name);
    const axisSel = (which) => el("select", { id: `heatmap-${which}`, onchange: (e) => { state[which] = e.target.value; refresh(); } },
      names.map((n) => el("option", { value: n, selected: h[which].name === n ? "selected" : null }, n)));
    const fixed = h.params.filter((p) => p.name !== h.x.name && p.name !== h.y.name).map((p) => [
      el("label", {}, `${p.name} `),
      el("select", { onchange: (e) => { state.at[p.name] = e.target.value; refresh(); } },
        p.values.map((v) => el("option", { value: v, selected: Math.abs(v - h.fixed[p.name]) < 1e-9 ? "selected" : null }, fmt(v)))),
    ]);
    heatControls.replaceChildren(el("label", {}, "x "), axisSel("x"), el("label", {}, "y "), axisSel("y"), ...fixed.flat());
  }

  function renderHeatmap(h) {
    // one panel per method on a grid of at most HEAT_COLUMNS columns, laid out in pixels: each panel has its title
    // above it and its tick labels and axis title below it, so no title touches another (8 panels side by side were
    // 75 px wide at 1400 px, narrower than their titles)
    const n = h.methods.length;
    const cols = Math.max(1, Math.min(n, HEAT_COLUMNS)), rows = Math.max(1, Math.ceil(n / cols));
    const TITLE = 26, PANEL = n > cols ? 190 : 250, BELOW = 58; // px: title, panel, x tick labels + x title
    const margin = { l: 70, r: 20, t: 30, b: 4 }; // t: room for the mode bar above the colour bar's title
    const inner = rows * (TITLE + PANEL + BELOW);
    const traces = [];
    const layout = { margin, height: inner + margin.t + margin.b, annotations: [],
      coloraxis: { cmin: h.scale.min, cmax: h.scale.max, colorscale: /violation|mse/.test(h.metric) ? "Magma" : "Viridis",
        reversescale: /violation|mse/.test(h.metric), colorbar: { title: { text: h.metric.replace(/_/g, " ") }, len: Math.min(1, 320 / inner), y: 1, yanchor: "top" } } };
    const gap = 0.05, right = 0.9; // the colour bar sits right of 0.9
    const width = (right - gap * (cols - 1)) / cols;
    const xTitle = `${h.x.name}${h.x.unit ? " (" + h.x.unit + ")" : ""}`, yTitle = `${h.y.name}${h.y.unit ? " (" + h.y.unit + ")" : ""}`;
    h.methods.forEach((m, i) => {
      const suffix = i === 0 ? "" : String(i + 1);
      const row = Math.floor(i / cols), col = i % cols;
      const x0 = col * (width + gap);
      const top = row * (TITLE + PANEL + BELOW) + TITLE, bottom = top + PANEL; // px from the top of the plot area
      layout[`xaxis${suffix}`] = { domain: [x0, x0 + width], title: { text: xTitle, standoff: 4 }, type: "category", anchor: `y${suffix}` };
      layout[`yaxis${suffix}`] = { domain: [1 - bottom / inner, 1 - top / inner], title: { text: col === 0 ? yTitle : "" },
        type: "category", anchor: `x${suffix}` };
      layout.annotations.push({ text: `<b>${m.method}</b>`, x: x0 + width / 2, y: 1 - (top - 4) / inner, xref: "paper", yref: "paper",
        xanchor: "center", yanchor: "bottom", showarrow: false, font: { color: color(m.method) }, name: `title ${m.method}` });
      traces.push({ type: "heatmap", z: m.mean, x: h.x.values.map((v) => fmt(v)), y: h.y.values.map((v) => fmt(v)), coloraxis: "coloraxis",
        xaxis: `x${suffix}`, yaxis: `y${suffix}`, customdata: m.n, name: m.method, xgap: 1, ygap: 1,
        hovertemplate: `${h.x.name}=%{x}<br>${h.y.name}=%{y}<br>mean %{z:.4g}<br>n=%{customdata}<extra>${m.method}</extra>` });
    });
    heatPlot.style.height = `${layout.height}px`;
    Plotly.react(heatPlot, traces, layout, { displaylogo: false, responsive: true });
    const fixed = Object.entries(h.fixed).map(([k, v]) => `${k}=${fmt(v)}`).join(", ");
    heatInfo.textContent = `${h.env}: per cell, the mean over seeds of each seed's mean in the cell; one colour scale for all methods` +
      (fixed ? `; held at ${fixed}` : "");
  }

  function renderModelError(me) {
    // one panel per phase, methods as rows (their names read horizontally), a log axis shared by the panels: one
    // method's error near 5.7e3 (whiskers to 2e4) flattened every other bar to zero on a linear axis
    const hasValue = (m, p) => Object.values(m.phases[p] || {}).some((s) => s.n > 0 && s.mean !== null && s.mean > 0);
    const phases = ["pretrain", "adapt", "eval"].filter((p) => me.methods.some((m) => hasValue(m, p)));
    const noModel = new Set(me.methods.filter((m) => !phases.some((p) => hasValue(m, p))).map((m) => m.method));
    const label = (m) => (noModel.has(m.method) ? `${m.method} (no model)` : m.method) + (me.methods.some((o) => o.env !== m.env) ? ` (${m.env})` : "");
    const names = me.methods.map(label);
    const KINDS = [["mse_safe", "safe", 1.0, ""], ["mse_unsafe", "unsafe", 0.55, "/"]];
    let least = Infinity, most = 0;
    for (const m of me.methods) for (const p of phases) for (const [k] of KINDS) {
      const s = (m.phases[p] || {})[k];
      if (!s || s.mean === null || !(s.mean > 0)) continue;
      least = Math.min(least, s.mean, s.ci_low !== null && s.ci_low > 0 ? s.ci_low : Infinity);
      most = Math.max(most, s.mean, s.ci_high !== null ? s.ci_high : 0);
    }
    if (!phases.length) {
      Plotly.purge(errorPlot);
      errorNote.textContent = "no one-step model error stored yet";
      return;
    }
    const floor = least / 3, ceiling = most * 1.5; // the axis, in data units: a whisker at the floor reaches 0 or below
    const traces = [];
    const gap = 0.04, width = (1 - gap * (phases.length - 1)) / phases.length;
    const rowPx = 30;
    const layout = { barmode: "group", height: 110 + rowPx * names.length, margin: { l: 10, r: 20, t: 56, b: 48 }, annotations: [],
      legend: { orientation: "h", x: 1, xanchor: "right", y: 1, yanchor: "bottom" }, bargap: 0.25 };
    phases.forEach((phase, i) => {
      const suffix = i === 0 ? "" : String(i + 1);
      const x0 = i * (width + gap);
      layout[`xaxis${suffix}`] = { domain: [x0, x0 + width], type: "log", range: [Math.log10(floor), Math.log10(ceiling)],
        title: { text: "one-step MSE (log)", standoff: 4 }, anchor: `y${suffix}`, exponentformat: "power" };
      layout[`yaxis${suffix}`] = { type: "category", categoryorder: "array", categoryarray: names, autorange: "reversed",
        showticklabels: i === 0, automargin: true, anchor: `x${suffix}` };
      layout.annotations.push({ text: `<b>${phase}</b>`, x: x0, y: 1, xref: "paper", yref: "paper", xanchor: "left", yanchor: "bottom",
        showarrow: false, name: `title ${phase}` });
      for (const [key, kind, opacity, shape] of KINDS) {
        const xs = [], ys = [], plus = [], minus = [], cols = [];
        for (const m of me.methods) {
          const s = (m.phases[phase] || {})[key];
          const ok = s && s.mean !== null && s.mean > 0;
          xs.push(ok ? s.mean : null); ys.push(label(m)); cols.push(color(m.method));
          plus.push(ok && s.ci_high !== null ? s.ci_high - s.mean : 0);
          minus.push(ok && s.ci_low !== null ? s.mean - (s.ci_low > 0 ? s.ci_low : floor) : 0); // an MSE is never negative
        }
        traces.push({ type: "bar", orientation: "h", name: kind, legendgroup: kind, showlegend: i === 0, x: xs, y: ys, opacity,
          xaxis: `x${suffix}`, yaxis: `y${suffix}`, marker: { color: cols, pattern: { shape } },
          error_x: { type: "data", array: plus, arrayminus: minus, visible: true, thickness: 1.2, width: 3 },
          hovertemplate: `%{y} · ${phase} · ${kind}: %{x:.4g}<extra></extra>` });
      }
    });
    errorPlot.style.height = `${layout.height}px`;
    Plotly.react(errorPlot, traces, layout, { displaylogo: false, responsive: true });
    errorNote.textContent = "mean across seeds of each seed's mean one-step MSE, whiskers: 95% Student-t interval; "
      + "a whisker that runs to the left edge: the interval reaches 0 or below."
      + (noModel.size ? ` No model, so no error: ${[...noModel].join(", ")}.` : "");
  }

  function renderJobs(jobs) {
    jobsBox.replaceChildren(el("table", { id: "jobs" },
      el("thead", {}, el("tr", {}, ["job", "env", "method", "seed", "status", "attempt", "episodes", "now", "heartbeat", "error"].map((h) => el("th", {}, h)))),
      el("tbody", {}, jobs.map((j) => el("tr", { "data-status": j.status },
        el("td", { class: "small muted" }, j.id),
        el("td", {}, j.env), el("td", {}, j.method), el("td", { class: "num" }, j.seed), el("td", {}, statusBadge(j.status)),
        el("td", { class: "num" }, j.attempt), el("td", { class: "num" }, j.episodes_total ? `${j.episodes_done}/${j.episodes_total}` : j.episodes_done),
        el("td", { class: "small" }, j.current_phase ? `${j.current_phase} ${j.current_episode}` : ""),
        el("td", { class: "small" }, (j.heartbeat_at || "").slice(11, 19)),
        el("td", {}, j.error ? el("details", {}, el("summary", { class: "error" }, j.error.split("\n")[0].slice(0, 140)),
          el("pre", {}, j.traceback || j.error)) : ""))))));
  }

  async function load() {
    const exp = await getJSON(`/experiments/${id}`);
    renderHead(exp);
    const q = new URLSearchParams({ metric: state.metric, phase: state.phase });
    const hq = new URLSearchParams({ metric: state.hmMetric });
    if (state.x) hq.set("x", state.x);
    if (state.y) hq.set("y", state.y);
    const at = Object.entries(state.at).filter(([k]) => k !== state.x && k !== state.y).map(([k, v]) => `${k}=${v}`).join(",");
    if (at) hq.set("at", at);
    const grid = hasGrid(exp.spec);
    const [summary, cost, curves, heat, modelErr, jobs] = await Promise.all([
      getJSON(`/experiments/${id}/summary`),
      getJSON(`/experiments/${id}/cost`),
      getJSON(`/experiments/${id}/curves?${q}`),
      grid ? getJSON(`/experiments/${id}/heatmap?${hq}`) : Promise.resolve(null),
      getJSON(`/experiments/${id}/model-error`),
      getJSON(`/experiments/${id}/jobs?limit=1000`),
    ]);
    renderSummary(summary);
    renderCost(cost);
    renderCurves(curves);
    if (heat && heat.x) {
      renderHeatControls(heat);
      renderHeatmap(heat);
    } else {
      heatPlot.replaceChildren(el("p", { class: "muted" }, "this experiment evaluates on sampled parameters: no grid"));
    }
    renderModelError(modelErr);
    renderJobs(jobs.items);
    return Math.max(curves.seq, summary.seq);
  }

  async function refresh() {
    if (stopped) return;
    try {
      const seq = await load();
      if (!source && !stopped) follow(seq);
    } catch (err) {
      head.replaceChildren(el("p", { class: "error" }, String(err.message || err)));
    }
  }

  function schedule() {
    if (pending || stopped) return;
    pending = setTimeout(() => { pending = null; refresh(); }, REFRESH_MS);
  }

  function follow(seq) {
    // the page just read everything up to seq: follow from there; reconnects send Last-Event-ID
    source = new EventSource(`/experiments/${id}/events?after=${seq}`);
    source.onopen = () => setLive(true, "live");
    source.onerror = () => setLive(false, "reconnecting…");
    for (const kind of ["metrics", "job.status", "experiment.created"]) {
      source.addEventListener(kind, (ev) => { setLive(true, `live · event ${ev.lastEventId}`); schedule(); });
    }
  }

  refresh();
  return {
    stop() {
      stopped = true;
      clearTimeout(pending);
      if (source) source.close();
      setLive(false, "");
    },
  };
}

function route() {
  if (current) current.stop();
  const root = document.getElementById("view");
  const m = location.hash.match(/^#\/experiments\/(exp_[0-9a-f]{16})$/);
  current = m ? experimentView(root, m[1]) : listView(root);
}

async function start() {
  const abort = new AbortController();
  const timer = setTimeout(() => abort.abort(), 3000); // a hung request must not keep the page blank
  try {
    const c = await getJSON("/methods", abort.signal);
    CATALOG = { colors: Object.fromEntries(c.methods.map((m) => [m.name, m.color])), order: c.order, palette: c.palette };
  } catch (e) {
    console.warn(`method colours: ${e.message}`); // the views still work, in one grey
  } finally {
    clearTimeout(timer);
  }
  window.addEventListener("hashchange", route);
  route();
}

start();
