// The live plots fed by /ws/state frames, drawn with uPlot (web/vendor/uplot, MIT).
//
// Every frame goes into one buffer of columns (the last BUFFER_S seconds, the x column
// the frame's Unix time); the five charts are views of it. What an operator can do:
// * hover: the readout under each plot shows the values at the cursor and its clock time;
//   the cursors of all five plots move together (uPlot's cursor sync);
// * pause / resume: the plots freeze (the buffer still fills) and go live again;
// * zoom: drag across a plot to zoom every plot to that span (it pauses them: the
//   zoomed span stays put); double-click or "Reset zoom" goes back to the live 60 s;
// * CSV: every column of the last 60 s (EXPORT_S) as one file.

import uPlot from "../vendor/uplot/uPlot.esm.js";
import { bus, setAttr, setText } from "./app.js";
import * as F from "./frame.js";

const $ = (id) => document.getElementById(id);
const legendOf = (id) => document.querySelector(`.legend[data-for="${id}"]`);

/** The live window shown [s]. */
export const WINDOW_S = 60;
/** What the CSV export holds [s] (the last 60 s up to the newest frame). */
export const EXPORT_S = 60;
/** What the buffer keeps [s]: the window and a margin, so the export is never short. */
const BUFFER_S = WINDOW_S + 5;
const PLOT_HEIGHT_PX = 130;
const SYNC_KEY = "roboship-plots";

const RAD2DEG = 180 / Math.PI;
export const TEMP_WARN_C = 70;
export const TEMP_LIMIT_C = 80;
const TERMS = [
  { key: "spring", label: "spring", color: 1 },
  { key: "damping", label: "damping", color: 5 },
  { key: "gravity", label: "gravity", color: 4 },
  { key: "integral", label: "integral", color: 3 },
  { key: "total", label: "total", color: 7, dash: [5, 3] },
];
const JOINTS = ["J1", "J2", "J3", "J4", "J5", "J6"];

// --- the buffer -----------------------------------------------------------------------------

/** Column name → {header (CSV, with its unit), values}. `wall` (Unix s) is the x column. */
const buf = { wall: [], t: [], cols: new Map() };
let servoNames = [];

function column(name) {
  let c = buf.cols.get(name);
  if (!c) {
    // A column that appears late (a servo list that changed) is padded with gaps.
    c = new Array(buf.wall.length).fill(null);
    buf.cols.set(name, c);
  }
  return c;
}

function finite(v, scale = 1) {
  return v === null || v === undefined || !Number.isFinite(v) ? null : v * scale;
}

/** One frame's values by column name. */
function frameValues(frame) {
  const out = {};
  out.position_error_cm = finite(F.positionError(frame), 100);
  const e = F.errorVector(frame);
  ["x", "y", "z"].forEach((a, i) => {
    out[`e_${a}_world_cm`] = e ? finite(e[i], 100) : null;
  });
  out.orientation_error_deg = finite(F.orientationError(frame), RAD2DEG);
  const tq = F.torques(frame);
  for (const term of TERMS) {
    JOINTS.forEach((j, i) => {
      out[`tau_${term.key}_${j}_nm`] = tq && tq[term.key] ? finite(tq[term.key][i]) : null;
    });
  }
  const servos = F.servos(frame);
  if (servos) {
    servoNames = servos.map((s) => s.name);
    for (const s of servos) out[tempColumn(s.name)] = finite(s.temperature_c);
  }
  return out;
}

const tempColumn = (name) => `temperature_${name.replace(/\s+/g, "_")}_c`;

function push(frame) {
  const wall = F.wallTime(frame);
  const t = F.loopTime(frame);
  if (!Number.isFinite(wall)) return;
  const n = buf.wall.length;
  if (n && wall < buf.wall[n - 1]) clearBuffer(); // the clock went back (a restart)
  const values = frameValues(frame);
  // New columns first (padded to the rows before this frame), then the row.
  for (const name of Object.keys(values)) column(name);
  buf.wall.push(wall);
  buf.t.push(Number.isFinite(t) ? t : null);
  for (const [name, c] of buf.cols) c.push(name in values ? values[name] : null);
  // Drop what is older than the buffer, in batches (shift() per frame is O(n)).
  const cut = buf.wall[buf.wall.length - 1] - BUFFER_S;
  if (buf.wall[0] < cut - 2) {
    let k = 0;
    while (k < buf.wall.length && buf.wall[k] < cut) k++;
    buf.wall.splice(0, k);
    buf.t.splice(0, k);
    for (const c of buf.cols.values()) c.splice(0, k);
  }
}

function clearBuffer() {
  buf.wall.length = 0;
  buf.t.length = 0;
  buf.cols.clear();
}

/** The last EXPORT_S seconds of every column as CSV text (header line first). */
export function csvText() {
  const n = buf.wall.length;
  if (!n) return "";
  const from = buf.wall[n - 1] - EXPORT_S;
  let k = 0;
  while (k < n && buf.wall[k] < from) k++;
  const names = [...buf.cols.keys()];
  const lines = [["wall_time_s", "loop_t_s", ...names].join(",")];
  for (let i = k; i < n; i++) {
    const row = [buf.wall[i].toFixed(4), buf.t[i] === null ? "" : buf.t[i].toFixed(4)];
    for (const name of names) {
      const v = buf.cols.get(name)[i];
      row.push(v === null ? "" : String(Math.round(v * 1e5) / 1e5));
    }
    lines.push(row.join(","));
  }
  return lines.join("\n") + "\n";
}

function downloadCsv() {
  const text = csvText();
  if (!text) return;
  const stamp = new Date().toISOString().replace(/[:]/g, "-").replace(/\..*/, "");
  const a = document.createElement("a");
  a.href = URL.createObjectURL(new Blob([text], { type: "text/csv" }));
  a.download = `roboship-plots-${stamp}.csv`;
  document.body.append(a);
  a.click();
  a.remove();
  window.setTimeout(() => URL.revokeObjectURL(a.href), 10_000);
}

// --- the charts -------------------------------------------------------------------------------

/** A colour of the theme (CSS custom property), read when a chart is built. */
function css(name, fallback) {
  const v = getComputedStyle(document.documentElement).getPropertyValue(name).trim();
  return v || fallback;
}
const seriesColor = (k) => css(`--series-${k}`, "#4ea1ff");

function fmt(v, decimals) {
  return v === null || v === undefined || !Number.isFinite(v) ? "—" : v.toFixed(decimals);
}

function clockOf(wall) {
  const d = new Date(wall * 1000);
  const p = (n) => String(n).padStart(2, "0");
  return `${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}.${Math.floor(d.getMilliseconds() / 100)}`;
}

let paused = false;
/** The zoomed x span {min, max} [Unix s] shared by every chart, or null (live window). */
let zoom = null;

class Chart {
  /**
   * @param {string} id the container's id (a div; uPlot puts its canvas in it)
   * @param {{columns: () => {col: string, label: string, color: number, dash?: number[]}[],
   *   thresholds?: {value: number, label: string, color: string}[], unit: string,
   *   decimals: number, minSpan: number, includeZero?: boolean}} spec
   */
  constructor(id, spec) {
    this.id = id;
    this.box = $(id);
    this.legend = legendOf(id);
    this.spec = spec;
    this.u = null;
    this.series = [];
    this.build();
    new ResizeObserver(() => this.resize()).observe(this.box);
  }

  width() {
    return Math.max(120, Math.floor(this.box.clientWidth || 300));
  }

  resize() {
    if (this.u && Math.abs(this.u.width - this.width()) > 1) {
      this.u.setSize({ width: this.width(), height: PLOT_HEIGHT_PX });
    }
  }

  data() {
    return [buf.wall.slice(), ...this.series.map((s) => (buf.cols.get(s.col) || new Array(buf.wall.length).fill(null)).slice())];
  }

  /** (Re)build the uPlot: new series, or a new theme. Keeps a frozen snapshot when paused. */
  build() {
    const frozen = this.u && paused ? this.u.data : null;
    if (this.u) this.u.destroy();
    this.series = this.spec.columns();
    const spec = this.spec;
    const axis = css("--plot-axis", "#93a1b0");
    const grid = css("--plot-grid", "#223040");
    const chart = this;
    const opts = {
      width: this.width(),
      height: PLOT_HEIGHT_PX,
      legend: { show: false },
      cursor: {
        sync: { key: SYNC_KEY },
        drag: { x: true, y: false, setScale: false },
        points: { size: 6 },
      },
      select: { show: true },
      scales: {
        x: {
          time: true,
          range: (u, min, max) => (zoom ? [zoom.min, zoom.max] : [max - WINDOW_S, max]),
        },
        y: { range: (u, min, max) => yRange(spec, min, max) },
      },
      axes: [
        { stroke: axis, grid: { stroke: grid, width: 1 }, ticks: { stroke: grid }, size: 28, font: "11px system-ui, sans-serif" },
        {
          stroke: axis,
          grid: { stroke: grid, width: 1 },
          ticks: { stroke: grid },
          size: 44,
          font: "11px system-ui, sans-serif",
          values: (u, vals) => vals.map((v) => +v.toFixed(3)),
        },
      ],
      series: [
        {},
        ...this.series.map((s) => ({
          label: s.label,
          stroke: seriesColor(s.color),
          width: 1.5,
          dash: s.dash,
          spanGaps: false,
          points: { show: false },
        })),
      ],
      hooks: {
        draw: [(u) => chart.drawThresholds(u)],
        setCursor: [(u) => chart.readout(u.cursor.idx)],
        setSelect: [(u) => chart.selected(u)],
        ready: [
          (u) => {
            u.over.addEventListener("dblclick", () => resetZoom());
            u.over.addEventListener("mouseleave", () => chart.readout(null));
          },
        ],
      },
    };
    this.u = new uPlot(opts, frozen || this.data(), this.box);
    this.u.root.dataset.plot = this.id;
    this.buildLegend();
  }

  drawThresholds(u) {
    const { ctx } = u;
    const { left, top, width, height } = u.bbox;
    for (const th of this.spec.thresholds || []) {
      const y = u.valToPos(th.value, "y", true);
      if (!(y >= top && y <= top + height)) continue;
      ctx.save();
      ctx.strokeStyle = css(th.color, "#e3a82b");
      ctx.setLineDash([4, 4]);
      ctx.lineWidth = 1;
      ctx.beginPath();
      ctx.moveTo(left, y);
      ctx.lineTo(left + width, y);
      ctx.stroke();
      ctx.restore();
    }
  }

  /** A drag across the plot: zoom every plot to that span (and pause them). */
  selected(u) {
    if (u.select.width < 4) return;
    const min = u.posToVal(u.select.left, "x");
    const max = u.posToVal(u.select.left + u.select.width, "x");
    u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
    if (max - min > 0.05) setZoom(min, max);
  }

  buildLegend() {
    const node = this.legend;
    node.replaceChildren();
    const at = document.createElement("span");
    at.className = "at mono";
    node.append(at);
    this.series.forEach((s, i) => {
      const item = document.createElement("button");
      item.type = "button";
      item.className = "item";
      item.dataset.series = s.label;
      item.title = "Click to hide or show this line";
      const sw = document.createElement("span");
      sw.className = "sw";
      sw.style.background = seriesColor(s.color);
      const val = document.createElement("b");
      val.className = "val mono";
      item.append(sw, `${s.label} `, val);
      item.addEventListener("click", () => {
        const show = !this.u.series[i + 1].show;
        this.u.setSeries(i + 1, { show });
        item.dataset.hidden = String(!show);
      });
      node.append(item);
    });
    for (const th of this.spec.thresholds || []) {
      const t = document.createElement("span");
      t.className = "item threshold";
      t.style.setProperty("--c", css(th.color, "#e3a82b"));
      t.textContent = th.label;
      node.append(t);
    }
    this.readout(null);
  }

  /** Values at data index `idx` (the cursor), or the newest when `idx` is null. */
  readout(idx) {
    const u = this.u;
    if (!u || !this.legend) return;
    const n = u.data[0].length;
    const hover = idx !== null && idx !== undefined && idx >= 0 && idx < n;
    const i = hover ? idx : n - 1;
    const at = this.legend.querySelector(".at");
    at.dataset.mode = hover ? "cursor" : "latest";
    setText(at, i < 0 ? "no data" : hover ? `at ${clockOf(u.data[0][i])}` : paused ? "paused" : "latest");
    this.legend.dataset.idx = String(i);
    this.legend.querySelectorAll(".item[data-series]").forEach((item, k) => {
      const v = i >= 0 ? u.data[k + 1][i] : null;
      setText(item.querySelector(".val"), `${fmt(v, this.spec.decimals)} ${this.spec.unit}`);
    });
  }

  /** Live: the buffer's newest data. */
  update() {
    this.u.setData(this.data());
    if (this.u.cursor.idx === null || this.u.cursor.left < 0) this.readout(null);
  }

  /** Re-apply the x range (zoom, or back to live). */
  rescale() {
    const x = this.u.data[0];
    if (!x.length) return;
    if (zoom) this.u.setScale("x", { min: zoom.min, max: zoom.max });
    else this.u.setScale("x", { min: x[x.length - 1] - WINDOW_S, max: x[x.length - 1] });
  }
}

function yRange(spec, min, max) {
  let lo = Number.isFinite(min) ? min : 0;
  let hi = Number.isFinite(max) ? max : spec.minSpan;
  if (spec.includeZero) {
    lo = Math.min(lo, 0);
    hi = Math.max(hi, 0);
  }
  if (hi - lo < spec.minSpan) {
    const mid = (hi + lo) / 2;
    lo = spec.includeZero && lo >= 0 ? 0 : mid - spec.minSpan / 2;
    hi = lo + spec.minSpan;
  }
  const pad = (hi - lo) * 0.06;
  return [lo - (spec.includeZero && lo === 0 ? 0 : pad), hi + pad];
}

let charts = null;
let torqueJoint = "1";

function torqueColumns() {
  if (torqueJoint === "total") {
    return JOINTS.map((j, i) => ({ col: `tau_total_${j}_nm`, label: j, color: i + 1 }));
  }
  const j = JOINTS[Number(torqueJoint)];
  return TERMS.map((t) => ({ col: `tau_${t.key}_${j}_nm`, label: t.label, color: t.color, dash: t.dash }));
}

function setPaused(value) {
  paused = value;
  const b = $("plots-pause");
  b.dataset.paused = String(paused);
  b.textContent = paused ? "Resume" : "Pause";
  b.title = paused ? "Back to the live plots" : "Freeze the plots (the data keeps coming; the CSV has it)";
  $("plots").dataset.paused = String(paused);
  if (!paused) {
    zoom = null;
    $("plots-zoom-reset").hidden = true;
    redraw();
    for (const c of Object.values(charts)) c.rescale();
  }
  for (const c of Object.values(charts)) c.readout(null);
}

function setZoom(min, max) {
  zoom = { min, max };
  if (!paused) setPaused(true);
  $("plots-zoom-reset").hidden = false;
  $("plots").dataset.zoomed = "true";
  for (const c of Object.values(charts)) c.rescale();
}

function resetZoom() {
  $("plots").dataset.zoomed = "false";
  setPaused(false);
}

function redraw() {
  if (paused || document.hidden || !charts) return;
  for (const c of Object.values(charts)) c.update();
}

export function initPlots() {
  charts = {
    position: new Chart("plot-position", {
      columns: () => [{ col: "position_error_cm", label: "‖e_p‖", color: 1 }],
      thresholds: [{ value: 2, label: "2 cm margin", color: "--warn" }],
      unit: "cm",
      decimals: 2,
      minSpan: 1,
      includeZero: true,
    }),
    xyz: new Chart("plot-xyz", {
      columns: () => [
        { col: "e_x_world_cm", label: "x", color: 2 },
        { col: "e_y_world_cm", label: "y", color: 3 },
        { col: "e_z_world_cm", label: "z", color: 1 },
      ],
      unit: "cm",
      decimals: 2,
      minSpan: 1,
      includeZero: true,
    }),
    orientation: new Chart("plot-orientation", {
      columns: () => [{ col: "orientation_error_deg", label: "tool axis", color: 5 }],
      thresholds: [{ value: 10, label: "10° margin", color: "--warn" }],
      unit: "°",
      decimals: 1,
      minSpan: 2,
      includeZero: true,
    }),
    torques: new Chart("plot-torques", {
      columns: torqueColumns,
      unit: "N·m",
      decimals: 2,
      minSpan: 0.2,
      includeZero: true,
    }),
    temps: new Chart("plot-temps", {
      columns: () => servoNames.map((n, i) => ({ col: tempColumn(n), label: n, color: (i % 7) + 1 })),
      thresholds: [
        { value: TEMP_WARN_C, label: `${TEMP_WARN_C} °C warning`, color: "--warn" },
        { value: TEMP_LIMIT_C, label: `${TEMP_LIMIT_C} °C shutdown`, color: "--crit" },
      ],
      unit: "°C",
      decimals: 1,
      minSpan: 10,
    }),
  };
  $("torque-joint").addEventListener("change", (ev) => {
    torqueJoint = ev.target.value;
    charts.torques.build();
  });
  $("plots-pause").addEventListener("click", () => setPaused(!paused));
  $("plots-zoom-reset").addEventListener("click", resetZoom);
  $("plots-csv").addEventListener("click", downloadCsv);
  bus.addEventListener("theme", () => {
    for (const c of Object.values(charts)) c.build();
  });

  // A timer rather than a requestAnimationFrame loop: an endless rAF loop makes the
  // browser produce 60 frames a second even when nothing changed. 10 redraws a second
  // are plenty for a 60 s window.
  window.setInterval(redraw, 100);
  // For the browser tests and the devtools console: the uPlot instances and the export.
  window.roboshipPlots = { charts, csvText, get paused() { return paused; }, get zoom() { return zoom; } };
}

export function pushFrame(frame) {
  if (!charts) return;
  const before = servoNames.join("|");
  push(frame);
  if (servoNames.join("|") !== before) charts.temps.build();
  const servos = F.servos(frame);
  if (servos) updateTempWarning(servos, F.alarms(frame));
}

function updateTempWarning(servos, alarms) {
  const node = $("temp-warning");
  const hot = servos.filter((s) => s.temperature_c >= TEMP_WARN_C);
  const trend = alarms.filter((a) => a.kind === "overheat_warning" && a.active);
  if (!hot.length && !trend.length) {
    node.hidden = true;
    return;
  }
  const parts = hot.map((s) => `${s.name} ${s.temperature_c.toFixed(0)} °C`);
  for (const a of trend) {
    const ttl = a.details && a.details.time_to_limit_s;
    if (ttl !== null && ttl !== undefined && !hot.some((s) => s.name === a.source)) {
      parts.push(`${a.source}: ${TEMP_LIMIT_C} °C in ~${Math.round(ttl)} s`);
    }
  }
  const crit = servos.some((s) => s.temperature_c >= TEMP_LIMIT_C);
  setAttr(node, "data-level", crit ? "crit" : "warn");
  setText(node, `⚠ ${parts.join(" · ")}`);
  node.hidden = false;
}
