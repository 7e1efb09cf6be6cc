// Stop keys: E-STOP on Escape and STOP on Space, from anywhere on the page.
//
// Escape is never taken by a text field: the listener is on window in the capture
// phase, so it runs before any field, select or dialog sees the key, and it does not
// depend on where the focus is. Space is STOP everywhere except in the controls that use
// it themselves: a text field or area (it types a space), a select (it opens the list), a
// checkbox or radio button (it ticks it); on a focused button it stops instead of
// pressing the button (Enter still presses it).
//
// Who can press them: anyone logged in with the console token, with or without the
// control lease (the same rule as the buttons: observers cannot command the arm). The
// arm's hardwired emergency stop remains the primary one; the page's E-STOP is a
// software stop, and keys typed inside the embedded 3D view (another page, in an
// iframe) stay there: the page takes the focus back as soon as the pointer leaves it.

import { blockReason } from "./app.js";
import { notify } from "./messages.js";

/** The key of each stop button: `key` is KeyboardEvent.key, `aria` its aria-keyshortcuts. */
export const STOP_KEYS = {
  estop: { key: "Escape", aria: "Escape", label: "Esc" },
  stop: { key: " ", aria: "Space", label: "Space" },
};

// Inputs that use Space themselves: typing, and ticking a box or a radio button.
const TYPING = new Set(["text", "search", "password", "email", "url", "tel", "number", "checkbox", "radio"]);

/** Does `target` take a Space for itself (typing, a select's list)? */
function takesSpace(target) {
  if (!(target instanceof HTMLElement)) return false;
  if (target.isContentEditable) return true;
  const tag = target.tagName;
  if (tag === "TEXTAREA" || tag === "SELECT") return true;
  return tag === "INPUT" && TYPING.has((target.type || "text").toLowerCase());
}

function press(id, name) {
  const button = document.getElementById(id);
  const why = blockReason(button);
  if (why) {
    notify("error", `${name} key: nothing sent. ${why}.`, { key: "stop" });
    return;
  }
  button.click();
}

function onKeyDown(ev) {
  if (ev.ctrlKey || ev.altKey || ev.metaKey) return;
  if (ev.key === STOP_KEYS.estop.key) {
    ev.preventDefault();
    if (!ev.repeat) press("estop", "E-STOP");
    return;
  }
  if (ev.key === STOP_KEYS.stop.key && !takesSpace(ev.target)) {
    // preventDefault: no page scroll, and a focused button is not pressed by this Space.
    ev.preventDefault();
    if (!ev.repeat) press("stop", "STOP");
  }
}

function onKeyUp(ev) {
  // A focused button is pressed on Space's keyup: that Space was a STOP.
  if (ev.key === STOP_KEYS.stop.key && !takesSpace(ev.target)) ev.preventDefault();
}

/** Show each key on its button, declare it (aria-keyshortcuts), and listen. */
export function initKeys() {
  for (const [id, k] of Object.entries(STOP_KEYS)) {
    const button = document.getElementById(id);
    button.setAttribute("aria-keyshortcuts", k.aria);
    if (!button.querySelector("kbd")) {
      button.append(" ");
      const kbd = document.createElement("kbd");
      kbd.textContent = k.label;
      button.append(kbd);
    }
  }
  // A click in the 3D view gives its (cross-origin) document the keyboard: take it back
  // when the pointer leaves the view, so that the stop keys work again.
  for (const view of document.querySelectorAll("iframe")) {
    view.addEventListener("mouseleave", () => {
      if (document.activeElement === view) view.blur();
    });
  }
  window.addEventListener("keydown", onKeyDown, { capture: true });
  window.addEventListener("keyup", onKeyUp, { capture: true });
}
