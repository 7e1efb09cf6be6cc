// The alarm panel (latched alarms from the frames, acknowledge, sound) and the history.

import { api, applyPermission, command, el, num, setAttr, setText } from "./app.js";
import { notify } from "./messages.js";
import { initSound, isMuted, playAlarm, setMuted, soundReady } from "./sound.js";

const $ = (id) => document.getElementById(id);
const RANK = { info: 0, warning: 1, critical: 2 };

let signature = null;
let seen = null; // alarm ids already known (no sound for them)
const acking = new Set();
let historyTimer = null;

function alarmRow(a) {
  const row = el("div", {
    class: "alarm",
    "data-alarm-id": String(a.id),
    "data-severity": a.severity,
    "data-active": String(a.active),
    "data-acked": String(a.acknowledged),
    "data-kind": a.kind,
  });
  const head = el(
    "div",
    { class: "head" },
    el("span", { class: "sev", text: a.severity }),
    el("span", { class: "kind", text: a.kind.replaceAll("_", " ") }),
    el("span", { class: "src", text: a.source }),
  );
  const tags = el(
    "div",
    { class: "tags" },
    el("span", { text: `#${a.id}` }),
    el("span", { text: `raised ${num(a.raised_at_s, 1)} s` }),
    el("span", { class: "state", text: a.active ? "active" : `cleared ${num(a.cleared_at_s, 1)} s` }),
    el("span", { class: "acked", text: a.acknowledged ? "acknowledged" : "not acknowledged" }),
    a.count > 1 ? el("span", { text: `×${a.count}` }) : null,
  );
  const ack = el("button", {
    type: "button",
    class: "ack",
    "data-needs": "token",
    "data-alarm-id": String(a.id),
    title: "Acknowledge this alarm",
    text: a.acknowledged ? "acked" : "Ack",
  });
  if (a.acknowledged) ack.dataset.blocked = "Already acknowledged; it leaves the list once its condition is gone";
  else if (acking.has(a.id)) ack.dataset.blocked = "Acknowledging…";
  ack.addEventListener("click", () => acknowledge(a.id, ack));
  applyPermission(ack);
  const actions = el("div", { class: "actions" }, ack);
  row.append(head, el("div", { class: "msg-text", text: a.message }), tags, actions);
  return row;
}

async function acknowledge(id, button) {
  acking.add(id);
  button.dataset.blocked = "Acknowledging…";
  applyPermission(button);
  const r = await command(`Acknowledge alarm ${id}`, "POST", `/api/alarms/${id}/ack`);
  if (!r.ok) {
    acking.delete(id);
    delete button.dataset.blocked;
    applyPermission(button);
  } else {
    window.setTimeout(() => acking.delete(id), 3000);
    scheduleHistory();
  }
}

/** Forget what was seen (the console restarted: alarm ids start again). */
export function resetAlarms() {
  seen = null;
  signature = null;
}

export function updateAlarms(alarms) {
  const sig = alarms
    .map((a) => `${a.id}:${a.active}:${a.acknowledged}:${a.count}:${a.severity}:${a.message}`)
    .join("|");
  if (seen === null) {
    seen = new Set(alarms.map((a) => a.id)); // present at page load: no sound
  } else {
    const fresh = alarms.filter((a) => !seen.has(a.id) && !a.acknowledged);
    for (const a of alarms) seen.add(a.id);
    const worst = fresh.reduce((w, a) => (RANK[a.severity] > RANK[w] ? a.severity : w), "info");
    if (fresh.length && RANK[worst] >= RANK.warning) {
      if (soundReady()) playAlarm(worst);
      else if (!isMuted()) {
        notify("warn", "New alarm: click anywhere on the page once to enable the alarm sound.", {
          key: "sound",
        });
      }
    }
  }
  if (sig === signature) return;
  signature = sig;

  const box = $("alarms");
  box.textContent = "";
  // Unacknowledged first, then by severity, newest first.
  const sorted = [...alarms].sort(
    (a, b) =>
      Number(a.acknowledged) - Number(b.acknowledged) ||
      RANK[b.severity] - RANK[a.severity] ||
      b.id - a.id,
  );
  if (!sorted.length) box.append(el("p", { class: "muted empty", text: "No latched alarms." }));
  for (const a of sorted) box.append(alarmRow(a));

  const count = $("alarm-count");
  setText(count, String(alarms.length));
  const open = alarms.filter((a) => !a.acknowledged);
  const level = open.reduce((w, a) => (RANK[a.severity] > RANK[w] ? a.severity : w), "info");
  setAttr(count, "data-level", open.length ? level : "none");
  scheduleHistory();
}

function scheduleHistory() {
  if (historyTimer !== null) return;
  historyTimer = window.setTimeout(() => {
    historyTimer = null;
    loadHistory();
  }, 800);
}

async function loadHistory() {
  let data;
  try {
    data = await api.get("/api/alarms");
  } catch {
    return;
  }
  const body = $("alarm-history").tBodies[0];
  body.textContent = "";
  const rows = (data.history || []).slice(0, 200);
  if (!rows.length) {
    body.append(el("tr", {}, el("td", { colspan: "6", class: "muted", text: "no alarms yet" })));
    return;
  }
  for (const h of rows) {
    const state = [h.active ? "active" : "cleared", h.acknowledged ? "acked" : ""].filter(Boolean).join(", ");
    body.append(
      el(
        "tr",
        { "data-alarm-id": String(h.id) },
        el("td", { class: "mono", text: num(h.t_s, 1) }),
        el("td", { class: `sev-${h.severity}`, text: h.severity }),
        el("td", { text: (h.kind || "").replaceAll("_", " ") }),
        el("td", { text: h.source || "" }),
        el("td", { text: h.message || "" }),
        el("td", { text: state }),
      ),
    );
  }
}

export function initAlarms() {
  initSound();
  const mute = $("mute");
  mute.addEventListener("click", () => {
    setMuted(!isMuted());
    mute.dataset.muted = String(isMuted());
    mute.textContent = isMuted() ? "sound off" : "sound on";
  });
  // The history table lives in a scroll box.
  const table = $("alarm-history");
  const scroll = el("div", { class: "scroll" });
  table.replaceWith(scroll);
  scroll.append(table);
  loadHistory();
  window.setInterval(loadHistory, 10000);
  window.setInterval(() => document.body.classList.toggle("blink"), 700);
}
