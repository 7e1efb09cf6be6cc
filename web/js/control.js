// Login (token) and the control lease: acquire, take over, heartbeat, re-take, give back.
//
// The heartbeat is sent by a dedicated worker (lease-worker.js) that does the HTTP call
// itself, so a main thread blocked for seconds does not starve it. The lease lasts
// `expires_in_s` (the server's TTL, 10 s by default) after each heartbeat; the worker
// beats every second, so nine heartbeats in a row may be lost or late before the lease
// goes stale. If it does go stale anyway and nobody else has taken it, the page takes it
// again by itself; every loss is shown in a banner that stays until acknowledged.

import { api, applyPermissions, bus, command, fmtClock, session, setText, withBusy } from "./app.js";
import { dismiss, notify, notifyError } from "./messages.js";

const $ = (id) => document.getElementById(id);
const TAB_ID = Math.random().toString(16).slice(2, 6);
const HOLDER = `operator (page ${TAB_ID})`;
/** Heartbeat period [ms]: at most 1 s, at most a quarter of the TTL. */
const heartbeatPeriodMs = () => Math.max(250, Math.min(1000, (session.leaseTtlS * 1000) / 4));

let heartbeatTimer = null;
let leaseInfo = { holder: null, expires_in_s: null, fresh: false };
let leaseEpoch = 0; // bumped when our lease changes: older lease polls are ignored
/** Whether the operator wants control: set by take control / take over, cleared by give
 * back, log out or someone else taking it over. Only then is a lost lease re-taken. */
let wantControl = false;
let retaking = false;

/** Heartbeat figures for the operator's tooltip and for tests (window.roboship.lease). */
export const leaseStats = {
  beats: 0,
  maxGapMs: 0,
  lastGapMs: 0,
  lastRttMs: 0,
  lastOkAt: null,
  gaps: [],
  losses: [],
  retakes: 0,
  worker: false,
};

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
  const beat = leaseStats.lastOkAt
    ? `; last heartbeat ${fmtClock(leaseStats.lastOkAt)}, longest gap ${(leaseStats.maxGapMs / 1000).toFixed(1)} s`
    : "";
  node.title = mine
    ? `you hold the control lease; it expires ${session.leaseTtlS} s after the last heartbeat (sent every ${(heartbeatPeriodMs() / 1000).toFixed(1)} s from a worker)${beat}`
    : held
      ? `held by ${leaseInfo.holder}; expires in ${leaseInfo.expires_in_s ?? "?"} s without heartbeat`
      : "nobody controls the arm";
}

// --- the loud banner for a lost lease --------------------------------------------------

function showLoss(text, tone) {
  const box = $("lease-alert");
  box.dataset.tone = tone;
  setText($("lease-alert-text"), text);
  box.hidden = false;
}

function hideLoss() {
  $("lease-alert").hidden = true;
}

// --- heartbeat -------------------------------------------------------------------------

let worker = null;
try {
  worker = new Worker("/static/js/lease-worker.js");
  worker.onmessage = (ev) => onBeat(ev.data || {});
  worker.onerror = () => {
    // A worker that cannot run (a blocked script, say): fall back to page timers.
    worker = null;
    leaseStats.worker = false;
    if (session.leaseId) startHeartbeat();
  };
  leaseStats.worker = true;
} catch {
  worker = null;
}

function startHeartbeat() {
  stopHeartbeat();
  const periodMs = heartbeatPeriodMs();
  if (worker) {
    worker.postMessage({
      start: {
        url: new URL("/api/lease/heartbeat", window.location.href).href,
        token: session.token,
        leaseId: session.leaseId,
        periodMs,
        timeoutMs: Math.max(1000, Math.min(4000, session.leaseTtlS * 400)),
      },
    });
  } else {
    heartbeatTimer = window.setInterval(pageBeat, periodMs);
  }
}

function stopHeartbeat() {
  if (worker) worker.postMessage({ stop: true });
  if (heartbeatTimer !== null) window.clearInterval(heartbeatTimer);
  heartbeatTimer = null;
}

function onBeat(msg) {
  if (!session.leaseId || msg.leaseId !== session.leaseId) return; // an older lease's
  if (msg.type === "ok") {
    leaseStats.beats += 1;
    leaseStats.lastGapMs = msg.gapMs;
    leaseStats.lastRttMs = msg.rttMs;
    leaseStats.maxGapMs = Math.max(leaseStats.maxGapMs, msg.gapMs);
    leaseStats.lastOkAt = msg.at;
    leaseStats.gaps.push(Math.round(msg.gapMs));
    if (leaseStats.gaps.length > 600) leaseStats.gaps.shift();
    if (msg.expiresInS) session.leaseTtlS = msg.expiresInS;
  } else if (msg.type === "refused") {
    if (msg.status === 401) {
      stopHeartbeat();
      session.clearToken();
      lost(`the token was refused (${msg.detail})`, false);
    } else {
      lost(msg.detail, true);
    }
  }
  // "unreachable": the link pill says so; the worker keeps trying within the TTL.
}

// Fallback without a worker: the same call from the page (throttled when the page is busy).
let beating = false;
async function pageBeat() {
  if (!session.leaseId || beating) return;
  beating = true;
  const sent = session.leaseId;
  try {
    const info = await api.request("POST", "/api/lease/heartbeat", { lease: true, timeoutMs: 4000 });
    onBeat({ type: "ok", leaseId: sent, gapMs: 0, rttMs: 0, expiresInS: info && info.expires_in_s, at: Date.now() });
  } catch (err) {
    if (err.status !== 0) onBeat({ type: "refused", leaseId: sent, status: err.status, detail: err.detail });
  } finally {
    beating = false;
  }
}

// --- losing and re-taking --------------------------------------------------------------

/** Our lease is dead. Re-take it when nobody else holds one and the operator wants control. */
async function lost(why, mayRetake) {
  const at = Date.now();
  stopHeartbeat();
  session.clearLease();
  leaseStats.losses.push({ at, why });
  document.body.dataset.lease = "lost";
  if (!(mayRetake && wantControl)) {
    wantControl = false;
    showLoss(`CONTROL LOST at ${fmtClock(at)}: ${why}. Motion commands are refused until you take control again.`, "error");
    return;
  }
  showLoss(`CONTROL LOST at ${fmtClock(at)}: ${why}. Taking it back…`, "error");
  await retake(at, why);
}

async function retake(lostAt, why) {
  if (retaking) return;
  retaking = true;
  try {
    let info;
    try {
      info = await api.get("/api/lease");
    } catch {
      info = null;
    }
    if (info && info.fresh && info.holder && info.holder !== HOLDER) {
      wantControl = false;
      leaseInfo = info;
      offerTakeOver(info.holder);
      showLoss(`CONTROL LOST at ${fmtClock(lostAt)}: ${why}; ${info.holder} holds it now. Press "Take over" to take it back.`, "error");
      return;
    }
    try {
      const got = await api.request("POST", "/api/lease", { json: { holder: HOLDER }, timeoutMs: 4000 });
      leaseStats.retakes += 1;
      gotLease(got, null);
      const gap = ((Date.now() - lostAt) / 1000).toFixed(1);
      showLoss(
        `Control was lost at ${fmtClock(lostAt)} (${why}) and taken back automatically ${gap} s later; nobody else held it. Check the arm before the next command.`,
        "warn",
      );
    } catch (err) {
      wantControl = false;
      if (err.status === 409) offerTakeOver(leaseInfo.holder);
      showLoss(`CONTROL LOST at ${fmtClock(lostAt)}: ${why}; taking it back failed: ${err.detail}`, "error");
    }
  } finally {
    retaking = false;
  }
}

function offerTakeOver(holder) {
  const who = holder ? ` from ${holder}` : "";
  $("take-over").hidden = false;
  $("take-over").textContent = `Take over${who}`;
}

function gotLease(info, how) {
  leaseEpoch += 1;
  wantControl = true;
  session.setLease(info.lease_id, info.expires_in_s);
  leaseInfo = { holder: info.holder, expires_in_s: info.expires_in_s, fresh: true };
  delete document.body.dataset.lease;
  startHeartbeat();
  if (how) {
    hideLoss();
    dismiss("lease");
    notify("ok", `You ${how} control of the arm (lease held by ${info.holder}).`, { key: "lease" });
  }
  renderLease();
}

async function takeControl() {
  if (!session.hasToken()) return;
  try {
    const info = await api.request("POST", "/api/lease", { json: { holder: HOLDER } });
    gotLease(info, "have");
  } catch (err) {
    if (err.status === 409) {
      offerTakeOver(leaseInfo.holder);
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
  wantControl = false;
  stopHeartbeat();
  const r = await command("Give back control", "DELETE", "/api/lease", { lease: true });
  session.clearLease();
  hideLoss();
  if (r.ok) notify("info", "Control given back.", { key: "lease" });
}

async function pollLease() {
  const epoch = leaseEpoch;
  try {
    const info = await api.get("/api/lease");
    if (epoch !== leaseEpoch) return;
    leaseInfo = info;
    // Someone else holds it now (taken over): our id is dead, and we do not fight for it.
    if (session.leaseId && info.fresh && info.holder && info.holder !== HOLDER) {
      wantControl = false;
      lost(`${info.holder} took the lease over`, false);
      offerTakeOver(info.holder);
    }
    // A stale lease of ours is found by the worker's next heartbeat (refused: re-take).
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
  bus.addEventListener("lease-suspect", () => pollLease());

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
    wantControl = false;
    session.clearToken();
    notify("info", "Logged out: observer mode.");
  });
  $("take-control").addEventListener("click", (ev) => withBusy(ev.currentTarget, takeControl));
  $("take-over").addEventListener("click", (ev) => withBusy(ev.currentTarget, takeOver));
  $("release-control").addEventListener("click", (ev) => withBusy(ev.currentTarget, giveBack));
  $("lease-alert-close").addEventListener("click", hideLoss);

  // Give the lease back when the tab goes away (best effort; it expires anyway).
  window.addEventListener("pagehide", () => {
    if (!session.leaseId) return;
    stopHeartbeat();
    api.request("DELETE", "/api/lease", { lease: true, keepalive: true }).catch(() => {});
  });

  renderSession();
  pollLease();
  window.setInterval(pollLease, 1000);
}
