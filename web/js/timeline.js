// Stage timeline: each transition with its reason (frame.transitions, newest last),
// and a ribbon of the stages over the last two minutes.

import { el, loopClock } from "./app.js";
import * as F from "./frame.js";

const $ = (id) => document.getElementById(id);
const RIBBON_S = 120;

let signature = "";
let lastRibbonAt = 0;

export function updateTimeline(frame) {
  const transitions = F.transitions(frame);
  const last = transitions[transitions.length - 1];
  const sig = `${transitions.length}:${last ? `${last.t_s}:${last.stage}` : ""}`;
  if (sig !== signature) {
    signature = sig;
    const list = $("timeline");
    list.textContent = "";
    if (!transitions.length) {
      list.append(el("li", { class: "empty", text: "No stage change yet: the arm holds its pose." }));
    }
    for (let i = transitions.length - 1; i >= 0; i--) {
      const t = transitions[i];
      list.append(
        el(
          "li",
          { class: "transition", "data-stage": t.stage },
          el("span", { class: "t", text: loopClock(t.t_s) }),
          el("span", { class: "st", text: t.stage }),
          el("span", { class: "why", text: t.reason }),
        ),
      );
    }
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
