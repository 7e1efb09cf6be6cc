// The operator's message line (#messages): API refusals with the server's reason in
// words, confirmations, lease changes. It is one line of fixed height in the header —
// the newest message — so a message never pushes the page down; "+N" opens the older
// ones as an overlay. A repeated message replaces the earlier one with a count.

import { fmtClock } from "./app.js";

const MAX_MESSAGES = 8;
const LIFETIME_MS = { ok: 8000, info: 10000, warn: 30000, error: 60000 };

let area = null;
let list = null;
let more = null;

export function initMessages(element) {
  area = element;
  list = document.createElement("div");
  list.className = "msg-list";
  more = document.createElement("button");
  more.type = "button";
  more.className = "msg-more link small";
  more.hidden = true;
  more.title = "Show the earlier messages";
  more.addEventListener("click", () => {
    area.dataset.open = String(area.dataset.open !== "true");
    refresh();
  });
  area.append(list, more);
  document.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape") area.dataset.open = "false";
  });
}

function refresh() {
  const n = list.children.length;
  more.hidden = n < 2;
  more.textContent = area.dataset.open === "true" ? "fewer" : `+${n - 1} earlier`;
  area.dataset.count = String(n);
}

/**
 * Show a message.
 * @param {"error"|"warn"|"info"|"ok"} kind
 * @param {string} text
 * @param {{sticky?: boolean, key?: string}} [opts] key replaces an earlier message with the same key.
 * @returns {HTMLElement|null}
 */
export function notify(kind, text, opts = {}) {
  if (!area) return null;
  let repeats = 1;
  for (const old of [...list.children]) {
    const sameKey = opts.key && old.dataset.key === opts.key;
    const sameText = old.dataset.kind === kind && old.querySelector(".text").textContent === text;
    if (sameKey || sameText) {
      if (sameText) repeats = Number(old.dataset.repeats || 1) + 1;
      old.remove();
    }
  }
  const el = document.createElement("div");
  el.className = "msg";
  el.dataset.kind = kind;
  el.dataset.repeats = String(repeats);
  if (opts.key) el.dataset.key = opts.key;
  el.setAttribute("role", kind === "error" ? "alert" : "status");
  const time = document.createElement("span");
  time.className = "time";
  time.textContent = fmtClock();
  const body = document.createElement("span");
  body.className = "text";
  body.textContent = text;
  body.title = text;
  const count = document.createElement("span");
  count.className = "repeats";
  count.textContent = repeats > 1 ? `×${repeats}` : "";
  const close = document.createElement("button");
  close.type = "button";
  close.className = "close";
  close.title = "dismiss";
  close.setAttribute("aria-label", "dismiss");
  close.textContent = "×";
  close.addEventListener("click", () => {
    el.remove();
    refresh();
  });
  el.append(time, body, count, close);
  list.prepend(el);
  while (list.children.length > MAX_MESSAGES) list.lastElementChild.remove();
  if (!opts.sticky) {
    window.setTimeout(() => {
      el.remove();
      refresh();
    }, LIFETIME_MS[kind] ?? 10000);
  }
  refresh();
  return el;
}

/** Remove the message with this key, if shown. */
export function dismiss(key) {
  if (!list) return;
  for (const old of [...list.children]) if (old.dataset.key === key) old.remove();
  refresh();
}

/** Show an ApiError (or any error) with what was being done, in words (no status code). */
export function notifyError(what, err) {
  const detail = err && err.detail !== undefined ? err.detail : String(err && err.message ? err.message : err);
  const verb = err && err.status === 0 ? "not confirmed" : "refused";
  return notify("error", `${what} ${verb}: ${detail}`);
}
