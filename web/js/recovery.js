// Recovering shut-down servos from the page, with the outcome stated in words.
//
// J2 is two servos on one joint (master and slave, bus indices 1 and 2): they are
// recovered as a pair, never one alone. A recover goes through three steps, each said:
// sent → accepted by the server (202) or refused with its reason → done (the servos have
// their Torque Limit back) or refused by the loop with its reason. The loop's verdict is
// taken from its event ({type: "recover", outcome, reason}; older servers: "recovered" /
// "rejected") when the page receives events, else read off the frames: the Torque Limit
// comes back (done), or it does not within a few seconds (refused, with the blocker's
// reason or the servo's own readings).

import { applyPermission, bus, command, el, fmtClock, setText, withBusy } from "./app.js";
import * as F from "./frame.js";
import { notify } from "./messages.js";

/** Servos recovered together (bus indices). */
const PAIRS = [[1, 2]];
const VERDICT_WAIT_MS = 3000;

let lastFrame = null;
/** Per group key: {text, tone, at} of the last recover, shown in the panel and the banner. */
export const outcomes = new Map();
const pending = new Map(); // key → {indices, names, sentAt, tried: Set, resolve}

export function groupOf(index) {
  for (const pair of PAIRS) if (pair.includes(index)) return [...pair];
  return [index];
}

export function groupKey(indices) {
  return indices.join("+");
}

function servoNames(indices) {
  const servos = (lastFrame && F.servos(lastFrame)) || [];
  return indices.map((i) => (servos[i] ? servos[i].name : `servo ${i}`));
}

export function groupLabel(indices) {
  const names = servoNames(indices);
  if (indices.length === 2 && indices[0] === 1 && indices[1] === 2) return "J2 pair (J2 master + J2 slave)";
  return names.join(" + ");
}

function buttonText(indices) {
  return indices.length > 1 && indices[0] === 1 ? "Recover J2 pair" : `Recover ${servoNames(indices)[0]}`;
}

/** Index of a servo by name in the latest frame (blockers name servos). */
export function indexOfServo(name, fallback) {
  const servos = (lastFrame && F.servos(lastFrame)) || [];
  const i = servos.findIndex((s) => s.name === name);
  return i >= 0 ? i : fallback;
}

/** A button that recovers the group of servo `index`. */
export function recoverButton(index, extraClass = "") {
  const indices = groupOf(index);
  const button = el("button", {
    type: "button",
    class: `recover ${extraClass}`.trim(),
    "data-needs": "lease",
    "data-group": groupKey(indices),
    title: `Give ${groupLabel(indices)} the Torque Limit back (refused by the loop while the cause is present)`,
    text: buttonText(indices),
  });
  button.addEventListener("click", () => withBusy(button, () => recover(indices)));
  applyPermission(button);
  return button;
}

function setOutcome(key, text, tone) {
  outcomes.set(key, { text, tone, at: Date.now() });
  bus.dispatchEvent(new CustomEvent("recover-outcome", { detail: { key, text, tone } }));
}

function limits(indices) {
  const servos = (lastFrame && F.servos(lastFrame)) || [];
  return indices.map((i) => (servos[i] ? servos[i].torque_limit : null));
}

function whyStillDown(indices) {
  const servos = (lastFrame && F.servos(lastFrame)) || [];
  const blockers = lastFrame ? F.resumeBlockers(lastFrame) : [];
  const parts = [];
  for (const i of indices) {
    const s = servos[i];
    if (!s || s.torque_limit > 0) continue;
    const mine = blockers.filter((x) => x.servo === s.name || x.index === i);
    const errs = (s.errors || []).map((e) => e.toLowerCase()).join(", ");
    if (mine.length) {
      const why = mine.map((b) => [b.reason, b.action].filter(Boolean).join(" — ")).join("; ");
      parts.push(`${s.name} (${s.temperature_c.toFixed(0)} °C${errs ? `, ${errs}` : ""}): ${why}`);
    } else {
      parts.push(
        `${s.name} still has Torque Limit 0 (${s.temperature_c.toFixed(0)} °C${errs ? `, ${errs}` : ""}); the loop refuses while the cause is present (hot over 75 °C, overheating or voltage error): wait and try again`,
      );
    }
  }
  return parts.join("; ");
}

/** Recover a group: send, then wait for the loop's verdict; resolves with the outcome. */
export async function recover(indices) {
  const key = groupKey(indices);
  if (pending.has(key)) return null;
  const label = groupLabel(indices);
  // The shut-down one first; an older server recovers one servo per request.
  const order = [...indices].sort((a, b) => Number(limits([a])[0] > 0) - Number(limits([b])[0] > 0));
  const first = order[0];
  setOutcome(key, `Recover ${label}: sent at ${fmtClock()}…`, "info");
  const r = await command(`Recover ${label}`, "POST", `/api/servos/${first}/recover`, { lease: true });
  if (!r.ok) {
    const text = `Recover ${label}: refused by the server: ${r.error.detail}`;
    setOutcome(key, text, "error");
    return "refused";
  }
  setOutcome(key, `Recover ${label}: accepted at ${fmtClock()}; waiting for the loop's verdict…`, "info");
  return new Promise((resolve) => {
    pending.set(key, { indices, label, sentAt: performance.now(), tried: new Set([first]), resolve, reason: "" });
  });
}

function finish(key, outcome, text) {
  const p = pending.get(key);
  if (!p) return;
  pending.delete(key);
  setOutcome(key, text, outcome === "done" ? "ok" : "error");
  notify(outcome === "done" ? "ok" : "error", text, { key: `recover-${key}` });
  p.resolve(outcome);
}

/** The loop's own verdict, when the page receives its events. */
function onEvent(ev) {
  const e = ev.detail || {};
  const isRecover = e.type === "recover" || e.type === "recovered" || (e.type === "rejected" && e.command === "recover");
  if (!isRecover) return;
  for (const [key, p] of pending) {
    const names = servoNames(p.indices);
    const reason = e.reason || "";
    // e.servo names one servo ("J2 slave") or the pair ("J2 master and J2 slave").
    const concerns = e.servo ? names.some((n) => String(e.servo).includes(n)) : names.some((n) => reason.startsWith(`${n}:`));
    if (!concerns) continue;
    const refused = e.outcome === "refused" || e.type === "rejected";
    if (refused) finish(key, "refused", `Recover ${p.label}: refused by the loop: ${reason || "no reason given"}`);
    else p.doneByEvent = true; // confirmed by the frames below (both servos back)
  }
}

/** Verdicts read off the frames. */
export function updateRecovery(frame) {
  lastFrame = frame;
  for (const [key, p] of pending) {
    const lim = limits(p.indices);
    if (lim.every((x) => x !== null && x > 0)) {
      finish(key, "done", `Recover ${p.label}: done at ${fmtClock()}: ${servoNames(p.indices).join(" and ")} ${p.indices.length > 1 ? "have" : "has"} torque again. Resume when ready.`);
      continue;
    }
    const waited = performance.now() - p.sentAt;
    if (waited < VERDICT_WAIT_MS) continue;
    // An older server recovers only the servo named: send the pair's other one too.
    const next = p.indices.find((i) => !p.tried.has(i) && (limits([i])[0] ?? 1) <= 0);
    if (next !== undefined && (limits([[...p.tried][0]])[0] ?? 0) > 0) {
      p.tried.add(next);
      p.sentAt = performance.now();
      command(`Recover ${p.label}`, "POST", `/api/servos/${next}/recover`, { lease: true }).then((r) => {
        if (!r.ok) finish(key, "refused", `Recover ${p.label}: refused by the server: ${r.error.detail}`);
      });
      continue;
    }
    finish(key, "refused", `Recover ${p.label}: refused by the loop: ${whyStillDown(p.indices) || "no reason given"}`);
  }
}

export function initRecovery() {
  bus.addEventListener("event", onEvent);
}

/** The most recent outcome of any group: {key, text, tone, at} or null. */
export function latestOutcome() {
  let best = null;
  for (const [key, o] of outcomes) if (!best || o.at >= best.at) best = { key, ...o };
  return best;
}

/** Render the last outcome of `key` into `node` (text + data-tone). */
export function showOutcome(node, key) {
  const o = outcomes.get(key);
  setText(node, o ? o.text : "");
  node.dataset.tone = o ? o.tone : "";
  node.hidden = !o;
}
