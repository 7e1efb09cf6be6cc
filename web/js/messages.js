// The operator's message area (#messages): API errors with the server's reason,
// confirmations, lease changes. Newest on top; errors stay longer than notes.

const MAX_MESSAGES = 6;
const LIFETIME_MS = { ok: 8000, info: 10000, warn: 30000, error: 60000 };

let area = null;

export function initMessages(element) {
  area = element;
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
  if (opts.key) {
    const old = area.querySelector(`.msg[data-key="${CSS.escape(opts.key)}"]`);
    if (old) old.remove();
  }
  const el = document.createElement("div");
  el.className = "msg";
  el.dataset.kind = kind;
  if (opts.key) el.dataset.key = opts.key;
  el.setAttribute("role", kind === "error" ? "alert" : "status");
  const time = document.createElement("span");
  time.className = "time";
  time.textContent = new Date().toLocaleTimeString([], { hour12: false });
  const body = document.createElement("span");
  body.className = "text";
  body.textContent = text;
  const close = document.createElement("button");
  close.type = "button";
  close.className = "close";
  close.title = "dismiss";
  close.setAttribute("aria-label", "dismiss");
  close.textContent = "×";
  close.addEventListener("click", () => el.remove());
  el.append(time, body, close);
  area.prepend(el);
  while (area.children.length > MAX_MESSAGES) area.lastElementChild.remove();
  if (!opts.sticky) {
    window.setTimeout(() => el.remove(), LIFETIME_MS[kind] ?? 10000);
  }
  return el;
}

/** Remove the message with this key, if shown. */
export function dismiss(key) {
  if (!area) return;
  const old = area.querySelector(`.msg[data-key="${CSS.escape(key)}"]`);
  if (old) old.remove();
}

/** Show an ApiError (or any error) with what was being done. */
export function notifyError(what, err) {
  const detail = err && err.detail !== undefined ? err.detail : String(err && err.message ? err.message : err);
  const status = err && err.status ? ` (${err.status})` : "";
  return notify("error", `${what} refused${status}: ${detail}`);
}
