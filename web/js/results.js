// Inspection results of the selected mission (issue 17): one row per point with a
// verdict, coloured by result (latched, refused, stalled, faulted: the 3D view's marker
// colours); a click on a row shows its whole record; the report buttons export the
// mission's self-contained report (HTML with inline figures) and its points as CSV.

import { api, el, num } from "./app.js";

const $ = (id) => document.getElementById(id);
const DEG = 180 / Math.PI;

let shownFor = null;
let selectedPoint = null;
let lastRecords = [];

function mm(x, decimals = 1) {
  return x == null ? "—" : `${num(x * 1000, decimals)} mm`;
}

function stages(r) {
  return Object.entries(r.stage_s || {})
    .filter(([, t]) => t > 0)
    .map(([k, t]) => `${k} ${num(t, 1)} s`)
    .join(", ");
}

/** The record in words, one fact a line (as the 3D view's panel and the report say it). */
function recordLines(r) {
  const q = Array.isArray(r.q_rad) ? r.q_rad.map((x) => num(x * DEG, 1)).join(", ") : "—";
  const xyz = Array.isArray(r.p_world_m) ? r.p_world_m.map((x) => num(x, 3)).join(", ") : "—";
  const small = r.within_small_stroke === true ? "yes" : r.within_small_stroke === false ? "NO" : "—";
  return [
    `point ${r.index + 1}: ${r.wall} u ${num(r.u_m, 3)} m, v ${num(r.v_m, 3)} m`,
    `result: ${r.result}${r.detail ? ` — ${r.detail}` : ""}`,
    `tank frame: (${xyz}) m`,
    `carriage: ${r.carriage_m == null ? "—" : `${num(r.carriage_m, 3)} m`}`,
    `joints at the ${r.q_at} [deg]: (${q})`,
    `residual at the latch: ${mm(r.residual_m)}${r.orientation_error_deg == null ? "" : `, ${num(r.orientation_error_deg, 1)}° off the normal`}`,
    `latch offset after the dwell: ${mm(r.latch_offset_m, 0)} (within the small stroke: ${small})`,
    `time: ${num(r.duration_s, 1)} s${stages(r) ? ` (${stages(r)})` : ""}`,
    `alarms: ${(r.alarms || []).length ? r.alarms.join("; ") : "none"}`,
  ];
}

function showRecord(r) {
  selectedPoint = r ? r.index : null;
  const box = $("finding-detail");
  box.textContent = "";
  box.hidden = !r;
  if (!r) return;
  box.dataset.point = String(r.index);
  box.append(el("ul", {}, ...recordLines(r).map((line) => el("li", { text: line }))));
  document.querySelectorAll("#mission-findings tr[data-point]").forEach((tr) => {
    tr.classList.toggle("selected", tr.dataset.point === String(r.index));
  });
}

function render(records) {
  lastRecords = records;
  const body = $("mission-findings").tBodies[0];
  body.textContent = "";
  const counts = { latched: 0, refused: 0, stalled: 0, faulted: 0 };
  for (const r of records) counts[r.result] = (counts[r.result] || 0) + 1;
  $("findings-summary").textContent = records.length
    ? Object.entries(counts)
        .filter(([, n]) => n)
        .map(([k, n]) => `${n} ${k}`)
        .join(" · ")
    : "no point has a verdict yet";
  for (const r of records) {
    const tr = el(
      "tr",
      { "data-point": String(r.index), "data-result": r.result, class: r.index === selectedPoint ? "selected" : "" },
      el("td", { text: String(r.index + 1) }),
      el("td", { class: "mono", text: `${r.wall} ${num(r.u_m)}, ${num(r.v_m)}` }),
      el("td", {}, el("span", { class: "finding", "data-result": r.result, text: r.result })),
      el("td", { class: "mono", text: mm(r.residual_m) }),
      el("td", { class: "mono", text: r.carriage_m == null ? "—" : `${num(r.carriage_m, 2)} m` }),
      el("td", { class: "mono", text: `${num(r.duration_s, 1)} s` }),
    );
    tr.title = "Show the whole record";
    tr.addEventListener("click", () => showRecord(r));
    body.append(tr);
  }
  const again = records.find((r) => r.index === selectedPoint);
  showRecord(again || null);
}

/** Show the inspection results of mission `m` (called with every refresh of its detail). */
export async function showFindings(m) {
  const id = m.id;
  const base = `/api/missions/${encodeURIComponent(id)}`;
  const report = $("mission-report");
  const csvLink = $("mission-report-csv");
  report.href = `${base}/report`;
  report.setAttribute("download", `mission-${id}.html`);
  csvLink.href = `${base}/report.csv`;
  csvLink.setAttribute("download", `mission-${id}.csv`);
  if (shownFor !== id) {
    shownFor = id;
    selectedPoint = null;
    lastRecords = [];
  }
  const done = m.results.filter((r) => !["pending", "running"].includes(r.state)).length;
  if (done === lastRecords.length && lastRecords.length && id === shownFor) return;
  try {
    const records = await api.get(`${base}/inspections`);
    if (shownFor === id) render(records);
  } catch {
    /* the connection state says why */
  }
}
