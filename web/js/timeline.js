// Stage timeline: each transition with its reason (frame.transitions, newest last), the
// global planner's events and the loop's setpoint refusals among them (addTimelineEvent,
// from plan.js), and a ribbon of the stages over the last two minutes.

import { el, loopClock } from "./app.js";
import * as F from "./frame.js";

const $ = (id) => document.getElementById(id);
const RIBBON_S = 120;
/** Planner events and refusals kept in the list (the newest). */
const MAX_EVENTS = 30;

let signature = "";
let lastRibbonAt = 0;
let lastTransitions = [];
/** {t_s, type, outcome, label, text} — newest last. */
const events = [];
let eventsChanged = false;

/**
 * Put a loop event in the list, in loop-time order with the transitions.
 * @param {{t_s: number, type: string, outcome: string, label: string, text: string}} entry
 */
export function addTimelineEvent(entry) {
  events.push(entry);
  if (events.length > MAX_EVENTS) events.splice(0, events.length - MAX_EVENTS);
  eventsChanged = true;
  render();
}

function render() {
  eventsChanged = false;
  const list = $("timeline");
  if (!list) return;
  const rows = [
    ...lastTransitions.map((t) => ({ t_s: t.t_s, transition: t })),
    ...events.map((e) => ({ t_s: e.t_s, event: e })),
  ];
  // Newest first; a transition and an event at the same time keep their arrival order.
  rows.sort((a, b) => (b.t_s ?? 0) - (a.t_s ?? 0));
  list.textContent = "";
  if (!rows.length) {
    list.append(el("li", { class: "empty", text: "No stage change yet: the arm holds its pose." }));
  }
  for (const row of rows) {
    if (row.transition) {
      const t = row.transition;
      list.append(
        el(
          "li",
          { class: "transition", "data-stage": t.stage },
          el("span", { class: "t", text: loopClock(t.t_s) }),
          el("span", { class: "st", text: t.stage }),
          el("span", { class: "why", text: t.reason }),
        ),
      );
    } else {
      const e = row.event;
      list.append(
        el(
          "li",
          { class: "event", "data-type": e.type, "data-outcome": e.outcome },
          el("span", { class: "t", text: loopClock(e.t_s) }),
          el("span", { class: "st", text: e.label }),
          el("span", { class: "why", text: e.text }),
        ),
      );
    }
  }
}

export function updateTimeline(frame) {
  const transitions = F.transitions(frame);
  const last = transitions[transitions.length - 1];
  const sig = `${transitions.length}:${last ? `${last.t_s}:${last.stage}` : ""}`;
  if (sig !== signature || eventsChanged) {
    signature = sig;
    lastTransitions = transitions;
    render();
    lastRibbonAt = 0;
  }
  const now = performance.now();
  if (now - lastRibbonAt > 1000) {
    lastRibbonAt = now;
    drawRibbon(transitions, F.loopTime(frame), F.stage(frame));
  }
}

function drawRibbon(transitions, tNow, stageNow) {
  const ribbon = $("stage-ribbon");
  ribbon.textContent = "";
  const t0 = tNow - RIBBON_S;
  // The stage before the first known transition is unknown: "hold" is where the loop starts.
  const points = [{ stage: transitions.length ? "hold" : stageNow, t_s: -Infinity }, ...transitions];
  for (let i = 0; i < points.length; i++) {
    const start = Math.max(points[i].t_s, t0);
    const end = i + 1 < points.length ? points[i + 1].t_s : tNow;
    if (end <= t0 || end <= start) continue;
    const seg = el("div", {
      class: "seg",
      "data-stage": points[i].stage,
      title: `${points[i].stage}: ${Number.isFinite(start) ? loopClock(start) : "?"}–${loopClock(end)}`,
    });
    seg.style.flexGrow = String(end - start);
    ribbon.append(seg);
  }
}
