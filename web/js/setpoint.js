// Setpoint entry (wall + u, v), the wall map, the 3D view's proposal and the viser iframe;
// "Preview path" (GET /api/plan: the global plan's figures, its tool path on the map).
//
// Nothing here moves the arm except the "Send setpoint" and "Confirm and send" buttons,
// which go through the authenticated API with the lease.

import { PLANNING_TIMEOUT_MS } from "./api.js";
import { api, applyPermission, bus, command, el, num, setAttr, setBlocked, setText, vec, withBusy } from "./app.js";
import * as F from "./frame.js";
import { notify } from "./messages.js";
import { fetchPlan, isNoPlan, markPlanStale, noPlanText, planFigures, showPlan } from "./plan.js";
import { shortId } from "./status.js";

const $ = (id) => document.getElementById(id);
const SCENE_POLL_MS = 500;
const SCENE_RETRY_MS = 10000;

export const tank = { walls: [], byName: new Map() };
let lastFrame = null;
let proposal = null;
let proposalId = null;
let proposalSeenAt = 0;
/** The proposal last sent with "Confirm and send": not sendable again (a new click makes a new one). */
let sentProposal = null;
/** A new proposal cannot be confirmed for this long after it appears [ms]. */
const PROPOSAL_SETTLE_MS = 1500;
let mapDirty = true;
/** The last preview's tool path: {wall, u_m, v_m, points (tank frame [m])}, or null. */
let previewPath = null;

// --- tank and form ---------------------------------------------------------------------

export function wallOptions(select, selected, withSize = true) {
  select.textContent = "";
  for (const w of tank.walls) {
    const text = withSize ? `${w.name} (${w.size_m[0]} × ${w.size_m[1]} m)` : w.name;
    select.append(el("option", { value: w.name, text }));
  }
  if (selected && tank.byName.has(selected)) select.value = selected;
}

async function loadTank() {
  try {
    const data = await api.get("/api/tank");
    tank.walls = data.walls || [];
    tank.byName = new Map(tank.walls.map((w) => [w.name, w]));
    const select = $("sp-wall");
    const prev = select.value;
    wallOptions(select, prev || (tank.byName.has("inner_hull") ? "inner_hull" : undefined));
    showExtent();
    document.dispatchEvent(new Event("tank-loaded"));
  } catch (err) {
    notify("error", `Cannot read the tank (GET /api/tank): ${err.detail || err}; retrying.`, { key: "tank" });
    window.setTimeout(loadTank, 5000);
  }
}

function showExtent() {
  const w = tank.byName.get($("sp-wall").value);
  if (!w) {
    setText($("sp-extent"), "—");
    return;
  }
  const [su, sv] = w.size_m;
  let text = `u 0 – ${su.toFixed(2)} m, v 0 – ${sv.toFixed(2)} m`;
  if (w.openings && w.openings.length) {
    text += "; no setpoint in: " + w.openings
      .map((o) => `${o.name} u ${o.u_m[0].toFixed(2)}–${o.u_m[1].toFixed(2)}, v ${o.v_m[0].toFixed(2)}–${o.v_m[1].toFixed(2)}`)
      .join("; ");
  }
  setText($("sp-extent"), text);
  mapDirty = true;
}

export function formPoint() {
  return {
    wall: $("sp-wall").value,
    u_m: Number.parseFloat($("sp-u").value),
    v_m: Number.parseFloat($("sp-v").value),
  };
}

function checkNumbers(p) {
  const bad = [["u_m", "u"], ["v_m", "v"]].filter(([k]) => !Number.isFinite(p[k])).map(([, w]) => w);
  if (bad.length) {
    result($("sp-result"), "error", `Not sent: ${bad.join(" and ")} must be numbers (metres on the wall).`);
    return false;
  }
  if (!p.wall) {
    result($("sp-result"), "error", "Not sent: pick a wall.");
    return false;
  }
  return true;
}

/** The outcome of the panel's last command, on a line of its own whose height is reserved
 * (the form never moves), and in the header's message line. `refusal` is "no_plan" when
 * the planner found no collision-free path. */
function result(node, kind, text, refusal = "") {
  node.dataset.kind = kind;
  if (refusal) node.dataset.refusal = refusal;
  else delete node.dataset.refusal;
  setText(node, text);
  node.title = text;
}

const pointWords = (p) => `${p.wall} (${num(p.u_m)}, ${num(p.v_m)}) m`;

async function sendSetpoint(point, label, node) {
  result(node, "info", `${label}: ${point.wall ? "planning and sending…" : "sending…"}`);
  const r = await command(label, "POST", "/api/setpoint", { json: point, lease: true, timeoutMs: PLANNING_TIMEOUT_MS });
  if (r.ok) {
    const b = r.body;
    let text = `${label} accepted as ${b.id}: ${b.wall} (u, v) = (${num(b.u_m)}, ${num(b.v_m)}) m, point ${vec(b.p_world_m)} m.`;
    if (b.plan) text += ` Planned: ${planFigures(b.plan)}.`;
    notify("ok", text, { key: "setpoint" });
    result(node, "ok", text);
    if (b.plan) showPlan(b.plan, "accepted", `${b.id}: ${pointWords(b)}`);
    previewPath = null; // the path followed is drawn from the frames now
    mapDirty = true;
  } else if (isNoPlan(r.error)) {
    const why = noPlanText(r.error.detail);
    result(node, "error", `${label} refused: ${why}. Nothing moves; the arm holds.`, "no_plan");
    if (point.wall) showPlan(null, "refused", pointWords(point), r.error.detail);
  } else {
    result(node, "error", `${label} refused: ${r.error.detail}`);
  }
  return r;
}

async function previewPlan(point) {
  const node = $("sp-result");
  result(node, "info", `Preview: planning a path to ${pointWords(point)} from the arm's pose (nothing moves)…`);
  const r = await fetchPlan(point);
  if (r.ok) {
    const b = r.body;
    previewPath = { wall: b.wall, u_m: b.u_m, v_m: b.v_m, points: b.tool_path_world_m || [] };
    showPlan(b.plan, "preview", pointWords(b));
    result(node, "ok", `Preview ${pointWords(b)}: ${planFigures(b.plan)}. Nothing was sent.`);
  } else {
    previewPath = null;
    const err = r.error;
    if (isNoPlan(err)) {
      showPlan(null, "refused", pointWords(point), err.detail);
      result(node, "error", `Preview: ${noPlanText(err.detail)}.`, "no_plan");
    } else {
      showPlan(null, "refused", pointWords(point), err.detail);
      result(node, "error", `Preview refused: ${err.detail}`);
      // Not a path problem (an invalid point, or no planner): said as the server says it.
      setText($("sp-plan-reason"), err.detail);
      $("sp-plan-title").textContent = err.status === 409 ? "No planner" : "Not a valid point";
    }
  }
  mapDirty = true;
}

// --- wall map --------------------------------------------------------------------------

function project(w, p) {
  const d = [0, 1, 2].map((k) => p[k] - w.origin_m[k]);
  const dot = (a) => a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
  return { u: dot(w.u_axis), v: dot(w.v_axis), n: dot(w.normal) };
}

/** The wall map's colours from the theme (style.css: --map-*). */
function mapColours() {
  const st = getComputedStyle(document.documentElement);
  const v = (name, fallback) => st.getPropertyValue(name).trim() || fallback;
  return {
    wall: v("--map-wall", "#1b2733"),
    edge: v("--map-edge", "#4a5d70"),
    grid: v("--map-grid", "#24323f"),
    hole: v("--map-hole", "#0b1015"),
    holeEdge: v("--map-hole-edge", "#6b7b8c"),
    text: v("--map-text", "#93a1b0"),
    tool: v("--map-tool", "#f0f4f8"),
    followed: v("--map-followed", "#aa82ff"),
    preview: v("--map-preview", "#5ac8ff"),
    setpoint: v("--ok", "#3fb950"),
    proposal: v("--accent", "#4ea1ff"),
    form: v("--map-form", "#e3a82b"),
    outside: v("--crit", "#ff5a4f"),
  };
}

function drawMap() {
  mapDirty = false;
  const canvas = $("sp-map");
  const w = tank.byName.get($("sp-wall").value);
  const dpr = window.devicePixelRatio || 1;
  const cssW = canvas.clientWidth;
  const cssH = canvas.clientHeight;
  if (!cssW || !cssH) return;
  if (canvas.width !== Math.round(cssW * dpr)) canvas.width = Math.round(cssW * dpr);
  if (canvas.height !== Math.round(cssH * dpr)) canvas.height = Math.round(cssH * dpr);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, cssW, cssH);
  if (!w) return;
  const [su, sv] = w.size_m;
  const pad = 16;
  const scale = Math.min((cssW - 2 * pad) / su, (cssH - 2 * pad) / sv);
  const ox = (cssW - su * scale) / 2;
  const oy = (cssH + sv * scale) / 2;
  const X = (u) => ox + u * scale;
  const Y = (v) => oy - v * scale;
  canvas._map = { ox, oy, scale, su, sv };
  const c = mapColours();

  ctx.fillStyle = c.wall;
  ctx.fillRect(X(0), Y(sv), su * scale, sv * scale);
  ctx.strokeStyle = c.edge;
  ctx.lineWidth = 1;
  ctx.strokeRect(X(0) + 0.5, Y(sv) + 0.5, su * scale - 1, sv * scale - 1);
  // grid every 0.5 m
  ctx.strokeStyle = c.grid;
  for (let u = 0.5; u < su; u += 0.5) {
    ctx.beginPath();
    ctx.moveTo(X(u) + 0.5, Y(0));
    ctx.lineTo(X(u) + 0.5, Y(sv));
    ctx.stroke();
  }
  for (let v = 0.5; v < sv; v += 0.5) {
    ctx.beginPath();
    ctx.moveTo(X(0), Y(v) + 0.5);
    ctx.lineTo(X(su), Y(v) + 0.5);
    ctx.stroke();
  }
  for (const o of w.openings || []) {
    ctx.fillStyle = c.hole;
    ctx.fillRect(X(o.u_m[0]), Y(o.v_m[1]), (o.u_m[1] - o.u_m[0]) * scale, (o.v_m[1] - o.v_m[0]) * scale);
    ctx.strokeStyle = c.holeEdge;
    ctx.strokeRect(X(o.u_m[0]), Y(o.v_m[1]), (o.u_m[1] - o.u_m[0]) * scale, (o.v_m[1] - o.v_m[0]) * scale);
    ctx.fillStyle = c.text;
    ctx.font = "10px system-ui, sans-serif";
    ctx.fillText(o.name, X(o.u_m[0]) + 3, Y(o.v_m[1]) + 11);
  }
  ctx.fillStyle = c.text;
  ctx.font = "10px system-ui, sans-serif";
  ctx.fillText("u →", X(su) - 22, oy + 12);
  ctx.fillText("v ↑", X(0) - 14, Y(sv) - 4);
  ctx.fillText("0", X(0) - 9, oy + 10);

  // the end effector, projected on this wall when it is near it
  const tool = lastFrame && F.toolPoint(lastFrame);
  if (tool) {
    const p = project(w, tool);
    if (p.n > -0.05 && p.n < 0.6) {
      ctx.fillStyle = c.tool;
      ctx.beginPath();
      ctx.arc(X(p.u), Y(p.v), 3, 0, 2 * Math.PI);
      ctx.fill();
    }
  }
  // the planned tool paths, projected on this wall: the one followed, the preview
  const sp = lastFrame && F.setpoint(lastFrame);
  const followed = lastFrame && F.plan(lastFrame);
  if (followed && sp && sp.wall === w.name) drawPath(ctx, w, followed.tool_path_world_m, X, Y, c.followed, []);
  if (previewPath && previewPath.wall === w.name) drawPath(ctx, w, previewPath.points, X, Y, c.preview, [5, 3]);
  // the setpoint being pursued
  if (sp && sp.wall === w.name) {
    ctx.strokeStyle = c.setpoint;
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.arc(X(sp.u_m), Y(sp.v_m), 7, 0, 2 * Math.PI);
    ctx.stroke();
  }
  // the 3D view's proposal
  if (proposal && proposal.wall === w.name) {
    ctx.strokeStyle = c.proposal;
    ctx.lineWidth = 2;
    const x = X(proposal.u_m);
    const y = Y(proposal.v_m);
    ctx.beginPath();
    ctx.moveTo(x, y - 7);
    ctx.lineTo(x + 7, y);
    ctx.lineTo(x, y + 7);
    ctx.lineTo(x - 7, y);
    ctx.closePath();
    ctx.stroke();
  }
  // the form's point
  const f = formPoint();
  if (Number.isFinite(f.u_m) && Number.isFinite(f.v_m)) {
    const inside = f.u_m >= 0 && f.u_m <= su && f.v_m >= 0 && f.v_m <= sv;
    ctx.strokeStyle = inside ? c.form : c.outside;
    ctx.lineWidth = 1.5;
    const x = X(Math.min(Math.max(f.u_m, 0), su));
    const y = Y(Math.min(Math.max(f.v_m, 0), sv));
    ctx.beginPath();
    ctx.moveTo(x - 8, y);
    ctx.lineTo(x + 8, y);
    ctx.moveTo(x, y - 8);
    ctx.lineTo(x, y + 8);
    ctx.stroke();
  }
}

/** A tool path (tank frame) projected on wall `w`'s (u, v), as a polyline. */
function drawPath(ctx, w, points, X, Y, colour, dash) {
  if (!Array.isArray(points) || points.length < 2) return;
  ctx.save();
  ctx.strokeStyle = colour;
  ctx.lineWidth = 2;
  ctx.setLineDash(dash);
  ctx.beginPath();
  points.forEach((pt, i) => {
    const p = project(w, pt);
    if (i === 0) ctx.moveTo(X(p.u), Y(p.v));
    else ctx.lineTo(X(p.u), Y(p.v));
  });
  ctx.stroke();
  // where it starts: a small open circle
  const p0 = project(w, points[0]);
  ctx.setLineDash([]);
  ctx.beginPath();
  ctx.arc(X(p0.u), Y(p0.v), 3, 0, 2 * Math.PI);
  ctx.stroke();
  ctx.restore();
}

function mapClick(ev) {
  const canvas = $("sp-map");
  const m = canvas._map;
  if (!m) return;
  const rect = canvas.getBoundingClientRect();
  const u = (ev.clientX - rect.left - m.ox) / m.scale;
  const v = (m.oy - (ev.clientY - rect.top)) / m.scale;
  if (u < 0 || v < 0 || u > m.su || v > m.sv) return;
  $("sp-u").value = u.toFixed(2);
  $("sp-v").value = v.toFixed(2);
  formChanged();
}

/** The form shows another point: the preview describes the old one. */
function formChanged() {
  mapDirty = true;
  if (previewPath) {
    const f = formPoint();
    const same = previewPath.wall === f.wall && Math.abs(previewPath.u_m - f.u_m) < 1e-3 && Math.abs(previewPath.v_m - f.v_m) < 1e-3;
    if (!same) {
      previewPath = null;
      markPlanStale();
    }
  }
}

// --- proposal and viser ----------------------------------------------------------------

function renderProposal() {
  const box = $("proposal");
  const confirm = $("proposal-confirm");
  const edit = $("proposal-edit");
  if (!proposal) {
    setAttr(box, "data-state", "none");
    $("proposal-empty").hidden = false;
    $("proposal-body").hidden = true;
    setBlocked(confirm, "No proposal: click a wall in the 3D view");
    edit.disabled = true;
    return;
  }
  $("proposal-empty").hidden = true;
  $("proposal-body").hidden = false;
  setText($("proposal-wall"), `${proposal.wall}  (#${proposal.id})`);
  setText($("proposal-uv"), `(${num(proposal.u_m)}, ${num(proposal.v_m)}) m`);
  setText($("proposal-p"), `${vec(proposal.p_world_m)} m`);
  setText($("proposal-n"), vec(proposal.normal_world, 2));
  const verdict = $("proposal-verdict");
  let state;
  if (sentProposal !== null && proposal.id === sentProposal) {
    state = proposal.reachable === true ? "reachable" : proposal.reachable === false ? "unreachable" : "pending";
    setText(verdict, proposal.reachable === true ? "reachable (sent)" : proposal.reachable === false ? `not reachable: ${proposal.detail || ""}` : "computing reachability…");
    setBlocked(confirm, `Proposal #${proposal.id} was sent; click the wall in the 3D view for a new one`);
  } else if (proposal.reachable === true) {
    state = "reachable";
    const extra = proposal.detail && proposal.detail.trim().toLowerCase() !== "reachable";
    setText(verdict, `reachable${extra ? ": " + proposal.detail : ""}`);
    const settling = PROPOSAL_SETTLE_MS - (Date.now() - proposalSeenAt);
    if (settling > 0) {
      // A proposal that just changed under the operator's pointer is not confirmed by the
      // click that was meant for the previous one.
      setBlocked(confirm, "A new proposal arrived: check it first");
      setTimeout(renderProposal, settling + 20);
    } else {
      setBlocked(confirm, "");
    }
  } else if (proposal.reachable === false) {
    state = "unreachable";
    setText(verdict, `not reachable: ${proposal.detail || "no reason given"}`);
    setBlocked(confirm, `Not reachable: ${proposal.detail || ""}`);
  } else {
    state = "pending";
    setText(verdict, `computing reachability…${proposal.detail ? " " + proposal.detail : ""}`);
    setBlocked(confirm, "The reachability check is still running");
  }
  setAttr(verdict, "data-verdict", state);
  setAttr(box, "data-state", state);
  edit.disabled = false;
}

const VISER_KEY = "roboship.viser";
let viserUrl = null;

function viserWanted() {
  try {
    return localStorage.getItem(VISER_KEY) !== "off";
  } catch {
    return true;
  }
}

function toggleViser() {
  const on = !viserWanted();
  try {
    localStorage.setItem(VISER_KEY, on ? "on" : "off");
  } catch {
    /* ignore */
  }
  showViser(viserUrl);
}

function showViser(url) {
  viserUrl = url;
  const iframe = $("viser");
  const note = $("viser-note");
  const wanted = viserWanted();
  const open = $("viser-open");
  open.hidden = !url;
  if (url) open.href = url;
  $("viser-toggle").textContent = wanted ? "hide" : "show";
  $("viser-toggle").hidden = !url;
  $("viser").parentElement.dataset.off = String(!(url && wanted));
  if (url && !wanted) {
    iframe.hidden = true;
    if (iframe.dataset.src) {
      delete iframe.dataset.src;
      iframe.removeAttribute("src");
    }
    note.textContent = "3D view hidden in this browser (press show to load it).";
    note.hidden = false;
    return;
  }
  if (url) {
    if (iframe.dataset.src !== url) {
      iframe.dataset.src = url;
      iframe.src = url;
    }
    iframe.hidden = false;
    note.hidden = true;
  } else {
    iframe.hidden = true;
    if (iframe.dataset.src) {
      delete iframe.dataset.src;
      iframe.removeAttribute("src");
    }
    if (!note.dataset.custom) note.textContent = "The 3D view is not running on this server.";
    note.hidden = false;
  }
}

async function pollScene() {
  let delay = SCENE_POLL_MS;
  try {
    const scene = await api.get("/api/scene");
    showViser(scene.viser_url);
    const p = scene.proposal || null;
    const changed = JSON.stringify(p) !== JSON.stringify(proposal);
    proposal = p;
    if (changed) {
      if (p && p.id !== proposalId) {
        proposalId = p.id;
        proposalSeenAt = Date.now();
        const box = $("proposal");
        box.dataset.fresh = "false";
        void box.offsetWidth; // restart the highlight animation
        box.dataset.fresh = "true";
      }
      renderProposal();
      mapDirty = true;
    }
  } catch (err) {
    if (err.status === 404) {
      $("viser-note").textContent = "This server has no 3D view (GET /api/scene is missing).";
      $("viser-note").dataset.custom = "true";
      showViser(null);
      delay = SCENE_RETRY_MS;
    } else {
      delay = 2000;
    }
  }
  window.setTimeout(pollScene, delay);
}

// --- wiring ----------------------------------------------------------------------------

export function updateSetpointFrame(frame) {
  lastFrame = frame;
  const sp = F.setpoint(frame);
  const now = $("current-setpoint");
  setText(now, sp ? `${shortId(sp.id)}: ${sp.wall} (${num(sp.u_m)}, ${num(sp.v_m)}) m` : "none (holding)");
  now.title = sp ? sp.id : "";
}

export function initSetpoint() {
  const send = $("sp-send");
  const clear = $("sp-clear");
  const confirm = $("proposal-confirm");
  const preview = $("sp-preview");
  send.dataset.needs = "lease";
  clear.dataset.needs = "lease";
  confirm.dataset.needs = "lease";
  preview.dataset.needs = "token"; // a GET: nothing moves, no lease
  [send, clear, confirm, preview].forEach(applyPermission);

  $("sp-wall").addEventListener("change", () => {
    showExtent();
    formChanged();
  });
  $("sp-u").addEventListener("input", formChanged);
  $("sp-v").addEventListener("input", formChanged);
  preview.addEventListener("click", () => {
    const point = formPoint();
    if (preview.disabled || !checkNumbers(point)) return;
    withBusy(preview, () => previewPlan(point));
  });
  $("sp-map").addEventListener("click", mapClick);
  $("setpoint-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const point = formPoint();
    if (send.disabled || !checkNumbers(point)) return;
    withBusy(send, () => sendSetpoint(point, "Setpoint", $("sp-result")));
  });
  clear.addEventListener("click", () =>
    withBusy(clear, async () => {
      const r = await command("Clear setpoint", "DELETE", "/api/setpoint", { lease: true });
      if (r.ok) {
        notify("info", "Setpoint cleared: the arm holds its pose.", { key: "setpoint" });
        result($("sp-result"), "ok", "Setpoint cleared: the arm holds its pose.");
      } else {
        result($("sp-result"), "error", `Clear refused: ${r.error.detail}`);
      }
    }),
  );
  confirm.addEventListener("click", () => {
    if (!proposal || proposal.reachable !== true || Date.now() - proposalSeenAt < PROPOSAL_SETTLE_MS) return;
    // The server refuses it unless this is still the latest proposal (409 otherwise).
    const point = { wall: proposal.wall, u_m: proposal.u_m, v_m: proposal.v_m, proposal_id: proposal.id };
    const id = proposal.id;
    withBusy(confirm, async () => {
      const r = await sendSetpoint(point, `Proposal #${id}`, $("proposal-result"));
      // Sent, or refused because it is no longer the latest: not the same point twice.
      if (r.ok || (r.error && r.error.status === 409)) sentProposal = id;
    }).then(renderProposal);
  });
  bus.addEventListener("theme", () => {
    mapDirty = true;
  });
  $("proposal-edit").addEventListener("click", () => {
    if (!proposal) return;
    $("sp-wall").value = proposal.wall;
    showExtent();
    $("sp-u").value = proposal.u_m.toFixed(3);
    $("sp-v").value = proposal.v_m.toFixed(3);
    formChanged();
  });
  $("viser-toggle").addEventListener("click", toggleViser);
  renderProposal();
  // Redraw the map on changes, and 4 times a second for the moving end effector.
  let ticks = 0;
  window.setInterval(() => {
    ticks += 1;
    if (ticks % 5 === 0) mapDirty = true;
    if (mapDirty && !document.hidden) drawMap();
  }, 50);
  loadTank();
  pollScene();
}
