// Login (token) and the control lease: acquire, take over, heartbeat, give back.

import { api, applyPermissions, bus, command, session, setText, withBusy } from "./app.js";
import { dismiss, notify, notifyError } from "./messages.js";

const $ = (id) => document.getElementById(id);
const TAB_ID = Math.random().toString(16).slice(2, 6);
const HOLDER = `operator (page ${TAB_ID})`;

let heartbeatTimer = null;
let leaseInfo = { holder: null, expires_in_s: null, fresh: false };
let leaseEpoch = 0; // bumped when our lease changes: older lease polls are ignored

function renderSession() {
  const logged = session.hasToken();
  $("login-form").hidden = logged;
  $("auth-box").hidden = !logged;
  $("observer-banner").hidden = logged;
  document.body.dataset.mode = logged ? (session.hasLease() ? "control" : "token") : "observer";
  const mine = session.hasLease();
  $("take-control").hidden = mine;
  $("release-control").hidden = !mine;
  $("take-control").disabled = !logged;
  $("take-control").title = logged ? "Acquire the control lease" : "Log in with the console token first";
  if (mine || !logged) $("take-over").hidden = true;
  renderLease();
  applyPermissions();
}

function renderLease() {
  const node = $("lease");
  const mine = session.hasLease();
  const held = Boolean(leaseInfo.fresh && leaseInfo.holder);
  node.dataset.mine = String(mine);
  node.dataset.held = String(held || mine);
  if (mine) setText(node, `you (${HOLDER})`);
  else if (held) setText(node, `${leaseInfo.holder}`);
  else setText(node, "free");
  node.title = held
    ? `held by ${leaseInfo.holder}; expires in ${leaseInfo.expires_in_s ?? "?"} s without heartbeat`
    : "nobody controls the arm";
}

// The heartbeat ticks come from a worker (see ticker.js); a page timer is the fallback.
let ticker = null;
try {
  ticker = new Worker("/static/js/ticker.js");
  ticker.onmessage = () => heartbeat();
} catch {
  ticker = null;
}

function startHeartbeat() {
  stopHeartbeat();
  const periodMs = Math.max(500, (session.leaseTtlS * 1000) / 3);
  if (ticker) ticker.postMessage({ period_ms: periodMs });
  else heartbeatTimer = window.setInterval(heartbeat, periodMs);
}

function stopHeartbeat() {
  if (ticker) ticker.postMessage({ stop: true });
  if (heartbeatTimer !== null) window.clearInterval(heartbeatTimer);
  heartbeatTimer = null;
}

let beating = false;

async function heartbeat() {
  if (!session.leaseId) return stopHeartbeat();
  if (beating) return; // the previous one is still in flight
  beating = true;
  try {
    await beat();
  } finally {
    beating = false;
  }
}

async function beat() {
  const sent = session.leaseId;
  try {
    const info = await api.request("POST", "/api/lease/heartbeat", { lease: true });
    if (info && info.expires_in_s) session.leaseTtlS = info.expires_in_s;
  } catch (err) {
    if (err.status === 0) return; // network blip: keep trying within the TTL
    if (session.leaseId !== sent) return;
    stopHeartbeat();
    session.clearLease();
    notify("error", `Control lost: ${err.detail}`, { key: "lease" });
  }
}

function gotLease(info, how) {
  leaseEpoch += 1;
  session.setLease(info.lease_id, info.expires_in_s);
  leaseInfo = { holder: info.holder, expires_in_s: info.expires_in_s, fresh: true };
  startHeartbeat();
  dismiss("lease");
  notify("ok", `You ${how} control of the arm (lease held by ${info.holder}).`, { key: "lease" });
}

async function takeControl() {
  if (!session.hasToken()) return;
  try {
    const info = await api.request("POST", "/api/lease", { json: { holder: HOLDER } });
    gotLease(info, "have");
  } catch (err) {
    if (err.status === 409) {
      const who = leaseInfo.holder ? ` from ${leaseInfo.holder}` : "";
      $("take-over").hidden = false;
      $("take-over").textContent = `Take over${who}`;
      notify("warn", `${err.detail}. Press "Take over" to take control explicitly.`, { key: "lease" });
    } else {
      notifyError("Take control", err);
      if (err.status === 401) session.clearToken();
    }
  }
}

async function takeOver() {
  const r = await command("Take over", "POST", "/api/lease/take", { json: { holder: HOLDER } });
  if (r.ok) {
    $("take-over").hidden = true;
    gotLease(r.body, "took over");
  }
}

async function giveBack() {
  stopHeartbeat();
  const r = await command("Give back control", "DELETE", "/api/lease", { lease: true });
  session.clearLease();
  if (r.ok) notify("info", "Control given back.", { key: "lease" });
}

async function pollLease() {
  const epoch = leaseEpoch;
  try {
    const info = await api.get("/api/lease");
    if (epoch !== leaseEpoch) return;
    leaseInfo = info;
    // Someone else holds it now (taken over): our id is dead.
    if (session.leaseId && info.fresh && info.holder && info.holder !== HOLDER) {
      stopHeartbeat();
      session.clearLease();
      notify("error", `Control lost: ${info.holder} took the lease over.`, { key: "lease" });
    }
    if (!info.fresh && !session.leaseId) $("take-over").hidden = true;
    renderLease();
    bus.dispatchEvent(new CustomEvent("lease", { detail: info }));
  } catch {
    /* the connection pill says it */
  }
}

export function initControl() {
  if (session.adoptTokenFromFragment()) {
    notify("info", "Logged in with the token from the link (removed from the address bar).");
  }
  session.addEventListener("change", renderSession);
  bus.addEventListener("lease-suspect", () => heartbeat());

  $("login-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const token = $("token-input").value.trim();
    if (!token) {
      notify("error", "Type the console token (printed by 'roboship serve').");
      return;
    }
    $("token-input").value = "";
    session.setToken(token);
    notify("info", "Token stored for this tab; it is checked by the first command (take control).");
  });
  $("logout").addEventListener("click", async () => {
    if (session.leaseId) await giveBack();
    session.clearToken();
    notify("info", "Logged out: observer mode.");
  });
  $("take-control").addEventListener("click", (ev) => withBusy(ev.currentTarget, takeControl));
  $("take-over").addEventListener("click", (ev) => withBusy(ev.currentTarget, takeOver));
  $("release-control").addEventListener("click", (ev) => withBusy(ev.currentTarget, giveBack));

  // Give the lease back when the tab goes away (best effort; it expires anyway).
  window.addEventListener("pagehide", () => {
    if (!session.leaseId) return;
    api.request("DELETE", "/api/lease", { lease: true, keepalive: true }).catch(() => {});
  });

  renderSession();
  pollLease();
  window.setInterval(pollLease, 1000);
}
