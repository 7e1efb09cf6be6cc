// A mission's plan by carriage stop (POST /api/missions/plan before it starts,
// GET /api/missions/{id}/plan while it runs): the stops in visiting order, the points
// at each, the moves, the travel and the estimated time; while it runs, the progress.

import { el } from "./app.js";

/** The mission runner's phases in words (also the progress bar's, web/js/progress.js). */
export const PHASES = {
  park: "parking the arm for the carriage",
  move: "moving the carriage",
  send: "sending the point",
  wait: "reaching the point",
  dwell: "latched",
  settle: "released",
  done: "done",
};

/** A duration [s] in words: "42 s", "3 min 5 s". */
export function duration(s) {
  if (!Number.isFinite(s)) return "—";
  return s >= 90 ? `${Math.floor(s / 60)} min ${Math.round(s % 60)} s` : `${Math.round(s)} s`;
}

/** Draw `plan` (MissionPlanInfo) into `node`; an empty node when `plan` is null. */
export function renderStopPlan(node, plan) {
  node.replaceChildren();
  node.hidden = !plan;
  if (!plan) return;
  const p = plan.progress;
  const current = p && p.point !== null && p.point !== undefined ? p.point : null;
  const heading = `${plan.stops.length} carriage stop${plan.stops.length === 1 ? "" : "s"}, ` +
    `${plan.moves} move${plan.moves === 1 ? "" : "s"} (${plan.travel_m.toFixed(2)} m of rail), ` +
    `about ${duration(plan.estimated_s)}`;
  node.append(el("p", { class: "small stop-plan-summary", text: heading }));
  const rows = plan.stops.map((s, k) => {
    const here = current !== null && s.points.includes(current);
    const going = p && p.carriage_target_m === s.carriage_m;
    const tr = el(
      "tr",
      { "data-stop": String(k), class: here || going ? "selected" : "" },
      el("td", { text: String(k + 1) }),
      el("td", { class: "mono", text: `${s.carriage_m.toFixed(2)} m` }),
      el("td", { text: s.points.map((i) => `#${i + 1}`).join(", ") }),
      el("td", { text: duration(s.estimated_s) }),
    );
    return tr;
  });
  const table = el(
    "table",
    { class: "grid compact stop-plan" },
    el("thead", {}, el("tr", {}, el("th", { text: "stop" }), el("th", { text: "carriage" }), el("th", { text: "points" }), el("th", { text: "est." }))),
    el("tbody", {}, ...rows),
  );
  node.append(table);
  if (plan.refused.length) {
    node.append(
      el("p", {
        class: "small warn",
        text: "Not reachable from any stop: " + plan.refused.map((r) => `#${r.index + 1} (${r.reason})`).join("; "),
      }),
    );
  }
  if (p) {
    const what = PHASES[p.phase] || p.phase;
    const where = p.carriage_target_m !== null && p.carriage_target_m !== undefined
      ? ` to ${p.carriage_target_m.toFixed(2)} m`
      : current !== null ? ` (point #${current + 1})` : "";
    node.append(
      el("p", {
        class: "small stop-plan-progress",
        text: `now: ${what}${where} · ${p.moves} move${p.moves === 1 ? "" : "s"} done, ${p.travel_m.toFixed(2)} m travelled`,
      }),
    );
  }
}
