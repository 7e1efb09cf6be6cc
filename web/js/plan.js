// The global planner on the page (issue 16): the plan's figures (a preview from
// GET /api/plan, or the plan a setpoint was accepted with), the live state from the frame
// (planning: the arm holds; following the path: its progress), and the loop's plan events
// and "no collision-free path" refusals in the timeline and the message line.
//
// Nothing here moves the arm: the preview is a GET (token, no lease).

import { PLANNING_TIMEOUT_MS } from "./api.js";
import { api, bus, num, setAttr, setText } from "./app.js";
import { notify } from "./messages.js";
import { planStatus, shortId } from "./status.js";
import { addTimelineEvent } from "./timeline.js";

const $ = (id) => document.getElementById(id);

/** A plan's figures in one line: branch, smallest clearance, estimated time, planner. */
export function planFigures(p) {
  if (!p) return "";
  return `branch ${p.branch}, clearance ${num(p.min_clearance_m * 100, 1)} cm, about ${num(p.estimated_time_s, 1)} s (${p.planner})`;
}

/** A refusal for want of a path, said the same way wherever it comes from. */
export function noPlanText(reason) {
  const r = String(reason || "no reason given").trim();
  return /^no collision-free path/i.test(r) ? r : `no collision-free path: ${r}`;
}

/**
 * A refusal that is the planner's (a 422 of POST /api/setpoint or GET /api/plan): an
 * unreachable target whose best pose is exact (residual 0: every goal branch collides, or
 * no collision-free path joins them), as opposed to one out of reach (residual > 0).
 */
export function isNoPlan(error) {
  if (!error || error.status !== 422) return false;
  const body = error.body && typeof error.body === "object" ? error.body : {};
  const unreachable = String(body.type || "").endsWith("unreachable-target");
  const exact = body.extra && body.extra.residual_m === 0;
  return (unreachable && exact) || /collision-free path/i.test(error.detail || "");
}

/**
 * Show a plan's figures in the setpoint panel's plan box.
 * @param {object|null} plan PlanSummary (null: clear the box)
 * @param {"preview"|"accepted"|"refused"} source
 * @param {string} where the point, in words
 * @param {string} [reason] with "refused": why
 */
export function showPlan(plan, source, where, reason = "") {
  const box = $("sp-plan");
  if (!plan && source !== "refused") {
    box.hidden = true;
    setAttr(box, "data-source", "none");
    return;
  }
  box.hidden = false;
  setAttr(box, "data-source", source);
  box.dataset.stale = "false";
  const title = { preview: "Preview", accepted: "Accepted with the plan", refused: "No plan" }[source];
  setText($("sp-plan-title"), title);
  setText($("sp-plan-where"), where);
  $("sp-plan-figures").hidden = !plan;
  const why = $("sp-plan-reason");
  why.hidden = source !== "refused";
  setText(why, source === "refused" ? noPlanText(reason) : "");
  if (!plan) return;
  setText($("plan-branch"), plan.branch);
  const alts = Array.isArray(plan.alternatives) && plan.alternatives.length ? ` (also: ${plan.alternatives.join(", ")})` : "";
  $("plan-branch").title = `Other collision-free goal branches${alts || ": none"}`;
  setText($("plan-clearance"), `${num(plan.min_clearance_m * 100, 1)} cm`);
  setText($("plan-time"), `${num(plan.estimated_time_s, 1)} s (transit ${num(plan.transit_duration_s, 1)} s)`);
  setText($("plan-planner"), `${plan.planner}${plan.park_path ? "" : " · no park path: an e-stop at the wall holds"}`);
}

/** The plan box describes a point the form no longer shows. */
export function markPlanStale() {
  const box = $("sp-plan");
  if (!box.hidden && box.dataset.source === "preview") box.dataset.stale = "true";
}

/** GET /api/plan for a form point: {ok, body} or {ok: false, error}. */
export async function fetchPlan(point) {
  const q = new URLSearchParams({ wall: point.wall, u_m: String(point.u_m), v_m: String(point.v_m) });
  try {
    // The planner serves one request at a time, with a 1 s budget each: allow a queue.
    const body = await api.request("GET", `/api/plan?${q}`, { timeoutMs: PLANNING_TIMEOUT_MS });
    return { ok: true, body };
  } catch (error) {
    return { ok: false, error };
  }
}

// --- the live state from the frame ---------------------------------------------------------

/** The header's planner field and the setpoint panel's progress bar. */
export function updatePlanFrame(frame) {
  const s = planStatus(frame);
  const field = $("plan-field");
  const badge = $("planning");
  field.hidden = s.state === "none";
  setAttr(badge, "data-state", s.state);
  const short = {
    none: "—",
    planning: s.purpose === "replan" ? "planning… (replan)" : "planning…",
    transit: `path ${Math.round((s.progress ?? 0) * 100)} %`,
    leg: "last leg",
    wall: "at the wall",
  }[s.state];
  setText(badge, short);
  badge.title = s.text;

  const live = $("plan-live");
  live.hidden = s.state === "none";
  setAttr(live, "data-state", s.state);
  setText($("plan-live-text"), s.text);
  const bar = $("plan-progress");
  bar.hidden = s.state === "planning";
  const value = s.progress ?? 0;
  if (Math.abs(Number(bar.value) - value) > 1e-4) bar.value = value;
}

// --- loop events ---------------------------------------------------------------------------

const OUTCOME_WORDS = { planning: "planning", planned: "planned", failed: "no path", dropped: "plan dropped" };

function onEvent(ev) {
  const e = ev.detail;
  if (!e || typeof e !== "object") return;
  if (e.type === "plan") {
    const where = `${shortId(e.setpoint_id)} on ${e.wall} (${num(e.u_m)}, ${num(e.v_m)}) m`;
    const replan = e.purpose === "replan" ? " (replan)" : "";
    let text = `${where}${replan}: ${e.reason || ""}`;
    if (e.outcome === "planned" && e.plan) text = `${where}${replan}: ${planFigures(e.plan)}`;
    if (e.outcome === "failed") text = `${where}${replan}: ${noPlanText(e.reason)}`;
    addTimelineEvent({ t_s: e.t_s, type: "plan", outcome: e.outcome, label: OUTCOME_WORDS[e.outcome] || e.outcome, text });
    if (e.outcome === "failed" && e.purpose === "replan") {
      notify("warn", `Replan for ${shortId(e.setpoint_id)} found no path: ${e.reason || ""}`, { key: "plan" });
    }
    return;
  }
  if (e.type === "rejected" && e.command === "setpoint") {
    const noPlan = e.kind === "no_plan";
    const text = noPlan ? noPlanText(e.reason) : e.reason || "refused";
    const id = e.setpoint_id ? shortId(e.setpoint_id) : "setpoint";
    addTimelineEvent({ t_s: e.t_s, type: "rejected", outcome: noPlan ? "no_plan" : "refused", label: "refused", text: `${id}: ${text}` });
    notify("error", `Setpoint ${id} refused: ${text}. Nothing moves for it; the arm holds.`, { key: "plan" });
  }
}

export function initPlan() {
  bus.addEventListener("event", onEvent);
}
