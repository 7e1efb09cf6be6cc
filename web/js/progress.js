// The mission progress bar (issue 19): for the selected mission, the share of its points
// done, the point in flight with its stage (the mission runner's phase and, while the arm
// reaches it, the controller's stage from the frame) and an ETA.
//
// The ETA is the pace so far (time since the first point started / points done, times
// the points left) once a point is done; before that, the plan's estimate
// (POST/GET /api/missions/{id}/plan: transits, latches, dwells, carriage moves) less the
// time spent, or none without a plan. The page says which.

import { setAttr, setText } from "./app.js";
import * as F from "./frame.js";
import { PHASES, duration } from "./stops.js";

const $ = (id) => document.getElementById(id);
const FINISHED = new Set(["reached", "failed", "stalled", "skipped"]);
const TERMINAL = new Set(["done", "cancelled", "interrupted", "failed"]);

let mission = null;
let plan = null;
let stage = "";
let planningNow = false;

function startedAt(m) {
  const t = m.results.map((r) => (r.started_at ? Date.parse(r.started_at) : NaN)).filter(Number.isFinite);
  return t.length ? Math.min(...t) : null;
}

function finishedAt(m) {
  const t = m.results.map((r) => (r.finished_at ? Date.parse(r.finished_at) : NaN)).filter(Number.isFinite);
  return t.length ? Math.max(...t) : null;
}

/** {text, source} of the time left, from the pace so far or the plan's estimate. */
export function eta(m, p, nowMs = Date.now()) {
  const total = m.points.length;
  const done = m.results.filter((r) => FINISHED.has(r.state)).length;
  const t0 = startedAt(m);
  const elapsedS = t0 === null ? 0 : Math.max(0, (nowMs - t0) / 1000);
  if (done >= 1 && t0 !== null) {
    return { s: (elapsedS / done) * (total - done), source: "pace" };
  }
  if (p && Number.isFinite(p.estimated_s)) return { s: Math.max(0, p.estimated_s - elapsedS), source: "plan" };
  return { s: null, source: "none" };
}

function render() {
  const box = $("mission-progress");
  if (!mission) {
    box.hidden = true;
    return;
  }
  box.hidden = false;
  const m = mission;
  const total = m.points.length;
  const done = m.results.filter((r) => FINISHED.has(r.state)).length;
  const reached = m.results.filter((r) => r.state === "reached").length;
  const bar = $("mission-progress-bar");
  bar.max = Math.max(total, 1);
  bar.value = done;
  setAttr(box, "data-state", m.state);
  setAttr(box, "data-done", String(done));
  setAttr(box, "data-total", String(total));
  setText($("mission-progress-title"), `${m.name}: ${done} of ${total} point${total === 1 ? "" : "s"} done (${reached} reached)`);

  const point = $("mission-progress-point");
  const etaNode = $("mission-eta");
  if (TERMINAL.has(m.state)) {
    const t0 = startedAt(m);
    const t1 = finishedAt(m);
    setText(point, `mission ${m.state}` + (t0 !== null && t1 !== null ? ` after ${duration((t1 - t0) / 1000)}` : ""));
    setAttr(point, "data-point", "");
    setText(etaNode, "");
    return;
  }
  if (m.state === "pending") {
    setText(point, "queued: waiting to start");
    setAttr(point, "data-point", "");
  } else {
    const phaseIndex = plan && plan.progress && Number.isInteger(plan.progress.point) ? plan.progress.point : null;
    const i = phaseIndex !== null ? phaseIndex : m.current_index;
    const pt = m.points[i];
    const phase = plan && plan.progress ? plan.progress.phase : null;
    const between = phase === "park" || phase === "move";
    let what = phase ? PHASES[phase] || phase : "in progress";
    if (between && plan.progress.carriage_target_m !== null && plan.progress.carriage_target_m !== undefined) {
      what += ` to ${plan.progress.carriage_target_m.toFixed(2)} m`;
    }
    if ((!phase || phase === "wait") && planningNow) what += " — planning the path (the arm holds)";
    else if ((!phase || phase === "wait") && stage) what += ` — stage ${stage}`;
    const where = pt && !between ? `point #${i + 1} (${pt.wall}, u ${pt.u_m.toFixed(2)} m, v ${pt.v_m.toFixed(2)} m): ` : between ? "" : "";
    setText(point, `${where}${what}`);
    setAttr(point, "data-point", pt && !between ? String(i) : "");
    setAttr(point, "data-phase", phase || "");
  }
  const e = eta(m, plan);
  setAttr(etaNode, "data-source", e.source);
  setText(
    etaNode,
    e.s === null
      ? "ETA after the first point"
      : `ETA ${duration(e.s)} (${e.source === "pace" ? "at the pace so far" : "from the plan's estimate"})`,
  );
}

/** The selected mission (MissionInfo) changed, or null: none selected. */
export function showMission(m) {
  if (!m || !mission || m.id !== mission.id) plan = null;
  mission = m;
  render();
}

/** The selected mission's plan by carriage stop (MissionPlanInfo), or null. */
export function showMissionPlan(id, p) {
  if (mission && mission.id === id) {
    plan = p;
    render();
  }
}

/** Per frame (at most 10 Hz): the controller's stage, and the ETA ticks. */
export function updateProgressFrame(frame) {
  stage = F.stage(frame);
  planningNow = F.planning(frame) !== null;
  if (mission && !TERMINAL.has(mission.state)) render();
}

export function initProgress() {
  render();
}
