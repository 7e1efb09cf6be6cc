// The page's colours: a dark control-room theme and a light high-contrast one for
// daylight. "auto" (the default) follows the system's setting (prefers-color-scheme)
// and changes with it; the header's theme button cycles auto → light → dark, and the
// choice is kept in this browser (localStorage). <html data-theme> is the theme in use.

import { bus } from "./app.js";

const KEY = "roboship.theme";
const CHOICES = ["auto", "light", "dark"];
const media = window.matchMedia("(prefers-color-scheme: light)");

function choice() {
  let c = null;
  try {
    c = window.localStorage.getItem(KEY);
  } catch {
    /* storage off: auto */
  }
  return CHOICES.includes(c) ? c : "auto";
}

/** The theme in use now: "light" or "dark". */
export function currentTheme() {
  return document.documentElement.dataset.theme === "light" ? "light" : "dark";
}

function apply() {
  const c = choice();
  const theme = c === "auto" ? (media.matches ? "light" : "dark") : c;
  const root = document.documentElement;
  const changed = root.dataset.theme !== theme;
  root.dataset.theme = theme;
  root.dataset.themeChoice = c;
  const b = document.getElementById("theme-toggle");
  if (b) {
    b.textContent = c === "auto" ? `theme: auto (${theme})` : `theme: ${theme}`;
    b.title = "Page colours: auto follows the system setting; light is high-contrast for daylight. Click to switch (kept in this browser)";
    b.dataset.choice = c;
  }
  if (changed) bus.dispatchEvent(new CustomEvent("theme", { detail: theme }));
}

function next() {
  const c = CHOICES[(CHOICES.indexOf(choice()) + 1) % CHOICES.length];
  try {
    window.localStorage.setItem(KEY, c);
  } catch {
    /* not kept */
  }
  apply();
}

export function initTheme() {
  apply();
  media.addEventListener("change", apply);
  document.getElementById("theme-toggle").addEventListener("click", next);
  window.addEventListener("storage", (ev) => {
    if (ev.key === KEY) apply();
  });
}
