// The live plots fed by /ws/state frames.

import { setAttr, setText } from "./app.js";
import * as F from "./frame.js";
import { StripChart } from "./stripchart.js";

const $ = (id) => document.getElementById(id);
const legendOf = (id) => document.querySelector(`.legend[data-for="${id}"]`);

const RAD2DEG = 180 / Math.PI;
const WARN = "#e3a82b";
const CRIT = "#ff5a4f";
const TERMS = [
  { key: "spring", label: "spring", color: "#4ea1ff" },
  { key: "damping", label: "damping", color: "#c58af9" },
  { key: "gravity", label: "gravity", color: "#e3a82b" },
  { key: "integral", label: "integral", color: "#3fb950" },
  { key: "total", label: "total", color: "#f0f4f8", dash: [5, 3] },
];
const JOINT_COLORS = ["#4ea1ff", "#ff7b72", "#3fb950", "#e3a82b", "#c58af9", "#39c0d8", "#f0f4f8"];
export const TEMP_WARN_C = 70;
export const TEMP_LIMIT_C = 80;

let charts = null;
let torqueJoint = "1";
let servoNames = [];

function torqueSeries() {
  if (torqueJoint === "total") {
    return [0, 1, 2, 3, 4, 5].map((j) => ({ label: `J${j + 1}`, color: JOINT_COLORS[j] }));
  }
  return TERMS.map((t) => ({ label: t.label, color: t.color, dash: t.dash }));
}

export function initPlots() {
  charts = {
    position: new StripChart($("plot-position"), {
      series: [{ label: "‖e_p‖", color: "#4ea1ff" }],
      thresholds: [{ value: 2, label: "2 cm margin", color: WARN }],
      unit: "cm",
      decimals: 2,
      minSpan: 1,
      includeZero: true,
      legend: legendOf("plot-position"),
    }),
    xyz: new StripChart($("plot-xyz"), {
      series: [
        { label: "x", color: "#ff7b72" },
        { label: "y", color: "#3fb950" },
        { label: "z", color: "#4ea1ff" },
      ],
      unit: "cm",
      decimals: 2,
      minSpan: 1,
      includeZero: true,
      legend: legendOf("plot-xyz"),
    }),
    orientation: new StripChart($("plot-orientation"), {
      series: [{ label: "tool axis", color: "#c58af9" }],
      thresholds: [{ value: 10, label: "10° margin", color: WARN }],
      unit: "°",
      decimals: 1,
      minSpan: 2,
      includeZero: true,
      legend: legendOf("plot-orientation"),
    }),
    torques: new StripChart($("plot-torques"), {
      series: torqueSeries(),
      unit: "N·m",
      decimals: 2,
      minSpan: 0.2,
      includeZero: true,
      legend: legendOf("plot-torques"),
    }),
    temps: new StripChart($("plot-temps"), {
      series: [],
      thresholds: [
        { value: TEMP_WARN_C, label: `${TEMP_WARN_C} °C warning`, color: WARN },
        { value: TEMP_LIMIT_C, label: `${TEMP_LIMIT_C} °C shutdown`, color: CRIT },
      ],
      unit: "°C",
      decimals: 1,
      minSpan: 10,
      legend: legendOf("plot-temps"),
    }),
  };
  $("torque-joint").addEventListener("change", (ev) => {
    torqueJoint = ev.target.value;
    charts.torques.setSeries(torqueSeries());
  });

  // A timer rather than a requestAnimationFrame loop: an endless rAF loop makes the
  // browser produce 60 frames a second even when nothing changed. 10 redraws a second
  // are plenty for a 60 s window.
  window.setInterval(() => {
    if (document.hidden) return;
    for (const c of Object.values(charts)) c.draw();
  }, 100);
}

export function pushFrame(frame) {
  if (!charts) return;
  const t = F.loopTime(frame);
  const pos = F.positionError(frame);
  charts.position.push(t, [pos === null || pos === undefined ? null : pos * 100]);
  const e = F.errorVector(frame);
  charts.xyz.push(t, e ? e.map((v) => v * 100) : [null, null, null]);
  const ori = F.orientationError(frame);
  charts.orientation.push(t, [ori === null || ori === undefined ? null : ori * RAD2DEG]);

  const tq = F.torques(frame);
  if (torqueJoint === "total") {
    charts.torques.push(t, tq ? tq.total : [null, null, null, null, null, null]);
  } else {
    const j = Number(torqueJoint);
    charts.torques.push(t, TERMS.map((term) => (tq && tq[term.key] ? tq[term.key][j] : null)));
  }

  const servos = F.servos(frame);
  if (servos) {
    const names = servos.map((s) => s.name);
    if (names.join("|") !== servoNames.join("|")) {
      servoNames = names;
      charts.temps.setSeries(names.map((n, i) => ({ label: n, color: JOINT_COLORS[i % JOINT_COLORS.length] })));
    }
    charts.temps.push(t, servos.map((s) => s.temperature_c));
    updateTempWarning(servos, F.alarms(frame));
  } else {
    charts.temps.push(t, servoNames.map(() => null));
  }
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
