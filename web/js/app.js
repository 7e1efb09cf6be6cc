// Shared page context: the API client, the session, command helpers and the
// permission rules that enable or disable every command button.
//
// A button declares what it needs with data-needs="token" (stop, e-stop, alarm
// acknowledge) or data-needs="lease" (motion commands); a panel may add its own
// reason with data-blocked="why". applyPermissions() sets disabled + title.

import { Api, Session } from "./api.js";
import * as F from "./frame.js";
import { notify, notifyError } from "./messages.js";

export const session = new Session();
export const api = new Api(session);

/** Events: "frame" (detail = snapshot), "permissions", "lease" (detail = lease info). */
export const bus = new EventTarget();

export const NO_TOKEN = "Observer mode: log in with the console token to command the arm";
export const NO_LEASE = "Take control first (the control lease): motion commands need it";

/** Why `el` may not be used now, or "" if it may. */
export function blockReason(el) {
  const needs = el.dataset.needs;
  if (needs && !session.hasToken()) return NO_TOKEN;
  if (needs === "lease" && !session.hasLease()) return NO_LEASE;
  return el.dataset.blocked || "";
}

/** Enable or disable one element by its needs; keeps its own tooltip in data-tip. */
export function applyPermission(el) {
  if (el.dataset.tip === undefined) el.dataset.tip = el.getAttribute("title") || "";
  if (el.dataset.busy === "true") {
    el.disabled = true;
    return;
  }
  const why = blockReason(el);
  el.disabled = Boolean(why);
  el.title = why || el.dataset.tip;
}

export function applyPermissions(root = document) {
  root.querySelectorAll("[data-needs]").forEach(applyPermission);
  bus.dispatchEvent(new Event("permissions"));
}

/** Set or clear a panel-specific reason on a button and re-apply. */
export function setBlocked(el, reason) {
  if (reason) el.dataset.blocked = reason;
  else delete el.dataset.blocked;
  applyPermission(el);
}

/**
 * Send a command; show the server's reason on failure.
 * @returns {Promise<{ok: true, body: any} | {ok: false, error: any}>}
 */
export async function command(label, method, path, opts = {}) {
  try {
    const body = await api.request(method, path, opts);
    return { ok: true, body };
  } catch (error) {
    notifyError(label, error);
    if (error.status === 401 && session.hasToken()) {
      // A wrong token: forget it so the operator can type the right one.
      session.clearToken();
      notify("warn", "The token was refused: back to observer mode; log in again.");
    }
    if (error.status === 409 && /lease/i.test(error.detail || "") && session.leaseId) {
      bus.dispatchEvent(new Event("lease-suspect"));
    }
    return { ok: false, error };
  }
}

/** Run `fn` with `button` marked busy (disabled) so a double click sends once. */
export async function withBusy(button, fn) {
  button.dataset.busy = "true";
  button.disabled = true;
  try {
    return await fn();
  } finally {
    delete button.dataset.busy;
    applyPermission(button);
  }
}

// --- one time format for the whole page (messages, alarms, timeline, history) -------------

let clockOffsetS = null; // wall_time − t_s of the latest frame: loop clock → Unix time

/** Remember how the loop's clock maps to wall-clock time (every frame carries both). */
export function noteFrameClock(frame) {
  if (frame && Number.isFinite(F.wallTime(frame)) && Number.isFinite(F.loopTime(frame))) {
    clockOffsetS = F.wallTime(frame) - F.loopTime(frame);
  }
}

/** Local clock time "HH:MM:SS" of a Unix time in milliseconds (default: now). */
export function fmtClock(ms = Date.now()) {
  const d = new Date(ms);
  const p = (n) => String(n).padStart(2, "0");
  return `${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
}

/** Clock time of a loop time [s] (alarms, transitions and events are stamped with it). */
export function loopClock(tS) {
  if (tS === null || tS === undefined || !Number.isFinite(tS) || clockOffsetS === null) return "—";
  return fmtClock((tS + clockOffsetS) * 1000);
}

/** Format a number or a dash. */
export function num(value, decimals = 2) {
  return value === null || value === undefined || !Number.isFinite(value) ? "—" : value.toFixed(decimals);
}

export function vec(values, decimals = 3) {
  if (!Array.isArray(values)) return "—";
  return `[${values.map((v) => num(v, decimals)).join(", ")}]`;
}

/** Create an element with text and attributes. */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("data-")) node.setAttribute(k, v);
    else if (k in node && typeof v !== "string") node[k] = v;
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) {
    if (c === null || c === undefined) continue;
    node.append(typeof c === "string" ? document.createTextNode(c) : c);
  }
  return node;
}

/** Set text only when it changed (frames come at 30 Hz). */
export function setText(node, text) {
  if (node.textContent !== text) node.textContent = text;
}

export function setAttr(node, name, value) {
  if (node.getAttribute(name) !== value) node.setAttribute(name, value);
}
