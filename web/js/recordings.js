// Recordings panel: the MCAP files the console wrote (runs and alarm dumps) with size
// and duration, a download link each (Foxglove opens them and shows the arm in 3D), and
// the report's figures of one (POST /api/recordings/{name}/report). Watching only: no
// token needed. The whole panel is built here inside <section id="recordings-panel">.

import { api, el, setText } from "./app.js";

const REFRESH_MS = 10000;
let panel = null;
let timer = null;
let busy = false;

function fmtBytes(n) {
  if (!Number.isFinite(n)) return "—";
  if (n < 1024) return `${n} B`;
  if (n < 1024 * 1024) return `${(n / 1024).toFixed(1)} KiB`;
  return `${(n / 1024 / 1024).toFixed(1)} MiB`;
}

function fmtDuration(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return "—";
  if (s < 60) return `${s.toFixed(1)} s`;
  const m = Math.floor(s / 60);
  return `${m} min ${Math.round(s - 60 * m)} s`;
}

function fmtStart(unixS) {
  if (!Number.isFinite(unixS)) return "—";
  return new Date(unixS * 1000).toISOString().replace("T", " ").slice(0, 19) + " UTC";
}

function kindCell(rec) {
  return rec.kind === "alarm"
    ? el("span", { class: "rec-alarm", title: rec.alarm_message || "", text: `alarm ${rec.alarm_id || ""}`.trim() })
    : el("span", { text: rec.live ? "run (recording)" : rec.complete ? "run" : "run (unclosed)" });
}

function row(rec) {
  const url = `/api/recordings/${encodeURIComponent(rec.name)}`;
  const download = el("a", { href: url, download: rec.name, class: "rec-download", text: "download" });
  const figures = el("button", { type: "button", class: "link rec-figures", text: "figures" });
  figures.addEventListener("click", () => showFigures(rec.name, figures));
  const tr = el(
    "tr",
    { "data-name": rec.name },
    el("td", { class: "mono small rec-start" }),
    el("td", { class: "rec-kind" }),
    el("td", { class: "mono rec-duration" }),
    el("td", { class: "mono rec-size" }),
    el("td", {}, download, " ", figures),
  );
  tr.title = rec.name;
  return tr;
}

/** Fill a row's cells (in place: a refresh must not replace a button being clicked). */
function fill(tr, rec) {
  setText(tr.querySelector(".rec-start"), fmtStart(rec.start_unix_s));
  const kind = kindCell(rec);
  const cell = tr.querySelector(".rec-kind");
  if (cell.textContent !== kind.textContent) cell.replaceChildren(kind);
  setText(tr.querySelector(".rec-duration"), fmtDuration(rec.duration_s));
  setText(tr.querySelector(".rec-size"), fmtBytes(rec.size_bytes));
}

/** The table as the list says, newest first, reusing the rows already there. */
function render(list) {
  const body = panel.querySelector("#recordings tbody");
  const have = new Map([...body.rows].map((tr) => [tr.dataset.name, tr]));
  const rows = list.map((rec) => {
    const tr = have.get(rec.name) || row(rec);
    fill(tr, rec);
    have.delete(rec.name);
    return tr;
  });
  for (const gone of have.values()) gone.remove();
  const same = rows.length === body.rows.length && rows.every((tr, i) => body.rows[i] === tr);
  if (!same) body.replaceChildren(...rows);
}

async function showFigures(name, button) {
  const out = panel.querySelector("#recording-figures");
  out.replaceChildren(el("p", { class: "muted small", text: `Making the figures of ${name}…` }));
  out.hidden = false;
  button.disabled = true;
  try {
    const r = await api.request("POST", `/api/recordings/${encodeURIComponent(name)}/report`, { auth: false, timeoutMs: 120000 });
    const items = r.figures.map((src) => el("a", { href: src, target: "_blank" }, el("img", { src, alt: src.split("/").pop(), class: "rec-figure", loading: "lazy", style: "max-width: 100%; display: block" })));
    const notes = r.notes.map((n) => el("li", { text: n }));
    out.replaceChildren(
      el("p", { class: "small", text: `${name}: ${r.snapshots} snapshots${r.complete ? "" : " (file not closed cleanly)"}` }),
      ...items,
      notes.length ? el("ul", { class: "muted small" }, ...notes) : "",
    );
  } catch (err) {
    out.replaceChildren(el("p", { class: "error", role: "alert", text: `Figures of ${name}: ${err.message}` }));
  } finally {
    button.disabled = false;
  }
}

export async function refreshRecordings() {
  if (!panel || busy) return;
  busy = true;
  const status = panel.querySelector("#recordings-status");
  try {
    const list = await api.request("GET", "/api/recordings", { auth: false, timeoutMs: 30000 });
    render(list);
    const dumps = list.filter((r) => r.kind === "alarm").length;
    setText(status, list.length ? `${list.length} files, ${dumps} alarm dump${dumps === 1 ? "" : "s"}` : "No recordings yet.");
  } catch (err) {
    // The rows of the last answer stay; the status says this refresh failed.
    setText(status, `Recordings: refresh failed (${err.message})`);
  } finally {
    busy = false;
  }
}

export function initRecordings() {
  panel = document.getElementById("recordings-panel");
  if (!panel) return;
  panel.replaceChildren(
    el("h2", { text: "Recordings" }),
    el("p", { class: "muted small", text: "MCAP files of this console: open one in Foxglove to see the arm in 3D (no setup)." }),
    el("p", { id: "recordings-status", class: "small", role: "status", text: "…" }),
    el(
      "table",
      { id: "recordings", class: "grid compact" },
      el("thead", {}, el("tr", {}, ...["start", "kind", "duration", "size", ""].map((t) => el("th", { text: t })))),
      el("tbody"),
    ),
    el("button", { type: "button", id: "recordings-refresh", class: "link", text: "refresh" }),
    el("div", { id: "recording-figures", class: "rec-figures-box", hidden: true }),
  );
  panel.querySelector("#recordings-refresh").addEventListener("click", refreshRecordings);
  refreshRecordings();
  if (timer === null) timer = window.setInterval(refreshRecordings, REFRESH_MS);
}
