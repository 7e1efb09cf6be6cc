// The alarm panel (latched alarms from the frames, acknowledge one or all, sound), the
// alarm summary in the header (count and the newest critical alarm), and the history.
//
// The list is stable: rows are keyed by alarm id, newest first, and updated in place
// (acknowledging changes a row's look, not its place or size). While the pointer is over
// the list nothing is inserted or removed — a note says what is waiting — so an Ack button
// never moves under the cursor.

import { api, applyPermission, command, el, loopClock, setAttr, setBlocked, setText } from "./app.js";
import { notify } from "./messages.js";
import { initSound, isMuted, playAlarm, setMuted, soundReady } from "./sound.js";

const $ = (id) => document.getElementById(id);
const RANK = { info: 0, warning: 1, critical: 2 };

let seen = null; // alarm ids already known (no sound for them)
const acking = new Set();
let historyTimer = null;
/** id → {row, parts} of the rows on screen. */
const rows = new Map();
let latest = [];
let hovering = false;

const kindText = (a) => (a.kind || "").replaceAll("_", " ");

function alarmRow(a) {
  const parts = {
    sev: el("span", { class: "sev" }),
    kind: el("span", { class: "kind" }),
    src: el("span", { class: "src" }),
    text: el("div", { class: "msg-text" }),
    raised: el("span", { class: "raised" }),
    state: el("span", { class: "state" }),
    acked: el("span", { class: "acked" }),
    count: el("span", { class: "times" }),
  };
  const row = el("div", { class: "alarm", "data-alarm-id": String(a.id) });
  const ack = el("button", {
    type: "button",
    class: "ack",
    "data-needs": "token",
    "data-alarm-id": String(a.id),
    title: "Acknowledge this alarm",
    text: "Ack",
  });
  ack.addEventListener("click", () => acknowledge(a.id, ack));
  parts.ack = ack;
  row.append(
    el("div", { class: "head" }, parts.sev, parts.kind, parts.src),
    parts.text,
    el("div", { class: "tags" }, el("span", { text: `#${a.id}` }), parts.raised, parts.state, parts.acked, parts.count),
    el("div", { class: "actions" }, ack),
  );
  return { row, parts };
}

function fillRow(entry, a) {
  const { row, parts } = entry;
  setAttr(row, "data-severity", a.severity);
  setAttr(row, "data-active", String(a.active));
  setAttr(row, "data-acked", String(a.acknowledged));
  setAttr(row, "data-kind", a.kind);
  row.removeAttribute("data-gone");
  setText(parts.sev, a.severity);
  setText(parts.kind, kindText(a));
  setText(parts.src, a.source || "");
  setText(parts.text, a.message || "");
  setText(parts.raised, `raised ${loopClock(a.raised_at_s)}`);
  setText(parts.state, a.active ? "active" : `cleared ${loopClock(a.cleared_at_s)}`);
  setText(parts.acked, a.acknowledged ? "acked" : "not acked");
  setText(parts.count, a.count > 1 ? `×${a.count}` : "");
  const ack = parts.ack;
  setText(ack, a.acknowledged ? "acked" : "Ack");
  if (a.acknowledged) ack.dataset.blocked = "Already acknowledged; it leaves the list once its condition is gone";
  else if (acking.has(a.id)) ack.dataset.blocked = "Acknowledging…";
  else delete ack.dataset.blocked;
  applyPermission(ack);
}

async function acknowledge(id, button) {
  acking.add(id);
  setBlocked(button, "Acknowledging…");
  const r = await command(`Acknowledge alarm ${id}`, "POST", `/api/alarms/${id}/ack`);
  if (!r.ok) {
    acking.delete(id);
    setBlocked(button, "");
  } else {
    window.setTimeout(() => acking.delete(id), 3000);
    scheduleHistory();
  }
}

async function acknowledgeAll() {
  const open = latest.filter((a) => !a.acknowledged);
  const button = $("alarm-ack-all");
  open.forEach((a) => acking.add(a.id));
  setBlocked(button, "Acknowledging…");
  const r = await command("Acknowledge all alarms", "POST", "/api/alarms/ack");
  if (r.ok) {
    notify("ok", `Acknowledged ${open.length} alarm${open.length === 1 ? "" : "s"}; each leaves the list once its condition is gone.`, { key: "ack-all" });
    window.setTimeout(() => open.forEach((a) => acking.delete(a.id)), 3000);
    scheduleHistory();
  } else {
    open.forEach((a) => acking.delete(a.id));
  }
  setBlocked(button, "");
  render();
}

/** Forget what was seen (the console restarted: alarm ids start again). */
export function resetAlarms() {
  seen = null;
  for (const { row } of rows.values()) row.remove();
  rows.clear();
}

function sound(alarms) {
  if (seen === null) {
    seen = new Set(alarms.map((a) => a.id)); // present at page load: no sound
    return;
  }
  const fresh = alarms.filter((a) => !seen.has(a.id) && !a.acknowledged);
  for (const a of alarms) seen.add(a.id);
  const worst = fresh.reduce((w, a) => (RANK[a.severity] > RANK[w] ? a.severity : w), "info");
  if (fresh.length && RANK[worst] >= RANK.warning) {
    if (soundReady()) playAlarm(worst);
    else if (!isMuted()) {
      notify("warn", "New alarm: click anywhere on the page once to enable the alarm sound.", { key: "sound" });
    }
  }
}

export function updateAlarms(alarms) {
  sound(alarms);
  latest = alarms;
  render();
  renderSummary(alarms);
}

function render() {
  const alarms = latest;
  const box = $("alarms");
  const byId = new Map(alarms.map((a) => [a.id, a]));
  // In place: the rows already there.
  for (const [id, entry] of rows) {
    const a = byId.get(id);
    if (a) fillRow(entry, a);
    else setAttr(entry.row, "data-gone", "true");
  }
  const added = alarms.filter((a) => !rows.has(a.id));
  const gone = [...rows.keys()].filter((id) => !byId.has(id));
  const pending = $("alarms-pending");
  if (hovering && (added.length || gone.length)) {
    const parts = [];
    if (added.length) parts.push(`${added.length} new alarm${added.length > 1 ? "s" : ""} (newest: ${kindText(added[added.length - 1])})`);
    if (gone.length) parts.push(`${gone.length} gone`);
    setText(pending, `${parts.join(", ")}: shown when the pointer leaves the list`);
    pending.hidden = false;
  } else {
    pending.hidden = true;
    for (const id of gone) {
      rows.get(id).row.remove();
      rows.delete(id);
    }
    for (const a of added) {
      const entry = alarmRow(a);
      fillRow(entry, a);
      rows.set(a.id, entry);
    }
    if (added.length) {
      // Newest first, by id (raise order): a row's place never depends on its state.
      const order = [...rows.keys()].sort((x, y) => y - x);
      order.forEach((id, k) => {
        const row = rows.get(id).row;
        if (box.children[k + 1] !== row) box.insertBefore(row, box.children[k + 1] || null);
      });
    }
  }
  $("alarms-empty").hidden = rows.size > 0;
  const count = $("alarm-count");
  setText(count, String(alarms.length));
  const open = alarms.filter((a) => !a.acknowledged);
  const level = open.reduce((w, a) => (RANK[a.severity] > RANK[w] ? a.severity : w), "info");
  setAttr(count, "data-level", open.length ? level : "none");
  setBlocked($("alarm-ack-all"), open.length ? "" : "No unacknowledged alarm");
  $("alarm-ack-all").textContent = open.length > 1 ? `Ack all (${open.length})` : "Ack all";
}

/** The header: how many alarms, how many not acknowledged, and the newest critical one. */
function renderSummary(alarms) {
  const box = $("header-alarms");
  const open = alarms.filter((a) => !a.acknowledged);
  const level = open.reduce((w, a) => (RANK[a.severity] > RANK[w] ? a.severity : w), "info");
  setAttr(box, "data-level", alarms.length ? (open.length ? level : "acked") : "none");
  setText($("header-alarm-count"), open.length && open.length !== alarms.length ? `${alarms.length} (${open.length} new)` : String(alarms.length));
  const newest = (list) => list.reduce((n, a) => (!n || a.id > n.id ? a : n), null);
  const critical = alarms.filter((a) => a.severity === "critical");
  const pick = newest(critical.filter((a) => a.active)) || newest(critical) || newest(open.filter((a) => a.severity === "warning"));
  const node = $("header-alarm-newest");
  setAttr(node, "data-severity", pick ? pick.severity : "");
  setText(node, pick ? `${loopClock(pick.raised_at_s)} ${kindText(pick)} (${pick.source}): ${pick.message}` : alarms.length ? "" : "none");
  node.title = pick ? `${pick.severity} alarm #${pick.id}${pick.active ? "" : ", cleared"}${pick.acknowledged ? ", acknowledged" : ""}` : "";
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
  const list = (data.history || []).slice(0, 200);
  if (!list.length) {
    body.append(el("tr", {}, el("td", { colspan: "6", class: "muted", text: "no alarms yet" })));
    return;
  }
  for (const h of list) {
    const state = [h.active ? "active" : "cleared", h.acknowledged ? "acked" : ""].filter(Boolean).join(", ");
    body.append(
      el(
        "tr",
        { "data-alarm-id": String(h.id) },
        el("td", { class: "mono", text: loopClock(h.t_s) }),
        el("td", { class: `sev-${h.severity}`, text: h.severity }),
        el("td", { text: kindText(h) }),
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
  const ackAll = $("alarm-ack-all");
  ackAll.dataset.needs = "token";
  applyPermission(ackAll);
  ackAll.addEventListener("click", acknowledgeAll);
  const box = $("alarms");
  box.addEventListener("pointerenter", () => (hovering = true));
  box.addEventListener("pointerleave", () => {
    hovering = false;
    render();
  });
  $("header-alarms").addEventListener("click", (ev) => {
    ev.preventDefault();
    $("alarms-panel").scrollIntoView({ block: "start", behavior: "smooth" });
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
