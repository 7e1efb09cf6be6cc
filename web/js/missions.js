// Mission editor (a list of wall points with dwell), the mission list, and the live
// per-point results of the selected mission.

import { PLANNING_TIMEOUT_MS } from "./api.js";
import { api, applyPermission, command, el, num, withBusy } from "./app.js";
import { notify } from "./messages.js";
import { showFindings } from "./results.js";
import { formPoint, tank, wallOptions } from "./setpoint.js";
import { showMission, showMissionPlan } from "./progress.js";
import { renderStopPlan } from "./stops.js";

const $ = (id) => document.getElementById(id);
const TERMINAL = new Set(["done", "cancelled", "interrupted", "failed"]);

let selectedId = null;
let selectedTerminalSeen = false;

function renumber() {
  [...$("mission-points").tBodies[0].rows].forEach((tr, i) => {
    tr.cells[0].textContent = String(i + 1);
  });
}

function addPoint(p) {
  const body = $("mission-points").tBodies[0];
  const wall = el("select", { class: "mp-wall", "aria-label": "wall" });
  wallOptions(wall, p.wall, false);
  const u = el("input", { type: "number", step: "0.01", class: "mp-u", value: String(p.u_m), "aria-label": "u [m]" });
  const v = el("input", { type: "number", step: "0.01", class: "mp-v", value: String(p.v_m), "aria-label": "v [m]" });
  const dwell = el("input", {
    type: "number",
    step: "0.5",
    class: "mp-dwell",
    value: String(p.dwell_s ?? 5),
    "aria-label": "dwell [s]",
  });
  const remove = el("button", { type: "button", class: "link mp-remove", title: "remove this point", text: "×" });
  const tr = el("tr", {}, el("td"), el("td", {}, wall), el("td", {}, u), el("td", {}, v), el("td", {}, dwell), el("td", {}, remove));
  remove.addEventListener("click", () => {
    tr.remove();
    renumber();
  });
  body.append(tr);
  renumber();
}

function editorPoints() {
  return [...$("mission-points").tBodies[0].rows].map((tr) => {
    const f = (cls) => Number.parseFloat(tr.querySelector(cls).value);
    const finite = (x) => (Number.isFinite(x) ? x : null);
    return {
      wall: tr.querySelector(".mp-wall").value,
      u_m: finite(f(".mp-u")),
      v_m: finite(f(".mp-v")),
      dwell_s: finite(f(".mp-dwell")),
    };
  });
}

function progress(m) {
  const n = m.points.length;
  const reached = m.results.filter((r) => r.state === "reached").length;
  const failed = m.results.filter((r) => r.state === "failed").length;
  return `${reached}/${n} reached${failed ? `, ${failed} failed` : ""}`;
}

let listKey = "";

function renderList(missions) {
  // Rebuilt only when something shown changed: a row is not replaced under the pointer.
  const key = JSON.stringify([selectedId, missions.slice(0, 20).map((m) => [m.id, m.name, m.state, progress(m)])]);
  if (key === listKey) return;
  listKey = key;
  const body = $("mission-list").tBodies[0];
  body.textContent = "";
  if (!missions.length) {
    body.append(el("tr", {}, el("td", { colspan: "4", class: "muted", text: "no missions yet" })));
    return;
  }
  for (const m of missions.slice(0, 20)) {
    const cancel = el("button", {
      type: "button",
      class: "mission-cancel link small",
      "data-needs": "lease",
      title: "Cancel: the arm holds where it is",
      text: "cancel",
    });
    cancel.hidden = TERMINAL.has(m.state);
    cancel.addEventListener("click", (ev) => {
      ev.stopPropagation();
      withBusy(cancel, async () => {
        const r = await command(`Cancel mission ${m.name}`, "POST", `/api/missions/${m.id}/cancel`, { lease: true });
        if (r.ok) notify("info", `Mission ${m.name} cancelled; the arm holds where it is.`);
        refreshList();
      });
    });
    applyPermission(cancel);
    const tr = el(
      "tr",
      { "data-mission-id": m.id, class: m.id === selectedId ? "selected" : "" },
      el("td", { title: m.id, text: `${m.name} · ${m.id.slice(0, 8)}` }),
      el("td", {}, el("span", { class: "mission-state", "data-state": m.state, text: m.state })),
      el("td", { text: progress(m) }),
      el("td", {}, cancel),
    );
    tr.addEventListener("click", () => select(m.id));
    body.append(tr);
  }
}

/** The 2 cm position margin [m] (the controller's; the page's plots draw the same line). */
const MARGIN_M = 0.02;

/** The final error; a point called reached with an error over the margin is flagged, not
 * shown as a plain success (the state and the number would contradict each other). */
function residualCell(r) {
  if (r.residual_m == null) return el("td", { class: "mono residual", text: "—" });
  const mm = `${num(r.residual_m * 1000, 1)} mm`;
  if (r.state === "reached" && r.residual_m > MARGIN_M) {
    return el("td", {
      class: "mono residual cell-crit",
      "data-over-margin": "true",
      title: "Reported as reached, but the final error is over the 2 cm margin",
      text: `${mm} > ${MARGIN_M * 1000} mm margin`,
    });
  }
  return el("td", { class: "mono residual", text: mm });
}

function renderDetail(m) {
  $("mission-detail").hidden = false;
  $("mission-detail").dataset.missionId = m.id;
  $("mission-detail-title").textContent = `${m.name} — ${m.state} (point ${Math.min(m.current_index + 1, m.points.length)} of ${m.points.length})`;
  const body = $("mission-results").tBodies[0];
  body.textContent = "";
  m.points.forEach((p, i) => {
    const r = m.results[i] || { state: "pending" };
    const alarms = (r.alarms || []).map((a) => (typeof a === "string" ? a : JSON.stringify(a)));
    const within =
      r.within_small_stroke === true ? " (within the small stroke)" : r.within_small_stroke === false ? " (outside the small stroke!)" : "";
    const detail = [
      r.orientation_error_deg == null ? "" : `orientation ${num(r.orientation_error_deg, 1)}°`,
      r.latch_offset_m == null ? "" : `latch offset ${num(r.latch_offset_m * 1000, 0)} mm${within}`,
      r.detail,
      alarms.length ? `alarms: ${alarms.join("; ")}` : "",
    ]
      .filter(Boolean)
      .join(" · ");
    body.append(
      el(
        "tr",
        { "data-point": String(i), "data-state": r.state },
        el("td", { text: String(i + 1) }),
        el("td", { class: "mono", title: `dwell ${num(p.dwell_s, 1)} s`, text: `${p.wall} ${num(p.u_m)}, ${num(p.v_m)}` }),
        el("td", {}, el("span", { class: "point-state", "data-state": r.state, text: r.state })),
        el("td", { class: "mono", text: r.time_to_margin_s == null ? "—" : `${num(r.time_to_margin_s, 1)} s` }),
        residualCell(r),
      ),
    );
    if (detail) {
      body.append(
        el("tr", { class: "point-detail", "data-point-detail": String(i) }, el("td"), el("td", { colspan: "4", text: detail })),
      );
    }
  });
}

function select(id) {
  selectedId = id;
  selectedTerminalSeen = false;
  document.querySelectorAll("#mission-list tr[data-mission-id]").forEach((tr) => {
    tr.classList.toggle("selected", tr.dataset.missionId === id);
  });
  refreshSelected();
}

async function refreshList() {
  try {
    const missions = await api.get("/api/missions");
    renderList(missions);
    // A mission started elsewhere (the CLI, another page) shows its progress here too,
    // as long as the operator has not picked one.
    const running = missions.find((m) => m.state === "running" || m.state === "pending");
    if (!selectedId && running) select(running.id);
  } catch {
    /* shown by the connection state */
  }
}

async function refreshSelected() {
  if (!selectedId) return;
  const id = selectedId;
  try {
    const m = await api.get(`/api/missions/${encodeURIComponent(id)}`);
    if (id !== selectedId) return;
    renderDetail(m);
    showMission(m);
    showFindings(m);
    refreshRunPlan(id);
    selectedTerminalSeen = TERMINAL.has(m.state);
  } catch (err) {
    if (err.status === 404) {
      selectedId = null;
      $("mission-detail").hidden = true;
      showMission(null);
    }
  }
}

async function refreshRunPlan(id) {
  try {
    const plan = await api.get(`/api/missions/${encodeURIComponent(id)}/plan`);
    if (id === selectedId) {
      renderStopPlan($("mission-run-plan"), plan);
      showMissionPlan(id, plan);
    }
  } catch {
    renderStopPlan($("mission-run-plan"), null); // no carriage, or planned before a restart
  }
}

export function initMissions() {
  const planButton = $("mission-plan-stops");
  planButton.dataset.needs = "token";
  applyPermission(planButton);
  planButton.addEventListener("click", () =>
    withBusy(planButton, async () => {
      const points = editorPoints();
      if (!points.length) {
        notify("error", "No plan: add at least one point.");
        return;
      }
      const r = await command("Mission plan", "POST", "/api/missions/plan", { json: { points }, timeoutMs: PLANNING_TIMEOUT_MS });
      renderStopPlan($("mission-plan"), r.ok ? r.body : null);
    }),
  );
  const send = $("mission-send");
  send.dataset.needs = "lease";
  applyPermission(send);
  $("mission-add").addEventListener("click", () => {
    const p = formPoint();
    addPoint({ wall: p.wall, u_m: Number.isFinite(p.u_m) ? p.u_m : 0, v_m: Number.isFinite(p.v_m) ? p.v_m : 0, dwell_s: 5 });
  });
  send.addEventListener("click", () =>
    withBusy(send, async () => {
      const points = editorPoints();
      if (!points.length) {
        notify("error", "Mission not sent: add at least one point.");
        return;
      }
      const name = $("mission-name").value.trim() || "inspection";
      const r = await command("Mission", "POST", "/api/missions", { json: { name, points }, lease: true, timeoutMs: PLANNING_TIMEOUT_MS });
      if (r.ok) {
        notify("ok", `Mission ${r.body.name} queued (${r.body.points.length} points).`);
        select(r.body.id);
        refreshList();
      }
    }),
  );
  document.addEventListener("tank-loaded", () => {
    const body = $("mission-points").tBodies[0];
    if (!body.rows.length && tank.walls.length) addPoint({ ...formPoint(), dwell_s: 5 });
    else {
      for (const s of body.querySelectorAll(".mp-wall")) wallOptions(s, s.value, false);
    }
  });
  refreshList();
  window.setInterval(refreshList, 2000);
  window.setInterval(() => {
    if (selectedId && !selectedTerminalSeen) refreshSelected();
  }, 1000);
}
