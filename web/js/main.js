// Entry point: wires the modules to the state WebSocket.

import { bus, noteFrameClock, session, setText } from "./app.js";
import { initAlarms, resetAlarms, updateAlarms } from "./alarms.js";
import { initControl, leaseStats } from "./control.js";
import { initGains } from "./gains.js";
import { initHeader, setConnection, updateHeader } from "./header.js";
import { initJoints, updateJoints } from "./joints.js";
import { initKeys } from "./keys.js";
import { initProgress, updateProgressFrame } from "./progress.js";
import { initTheme } from "./theme.js";
import { initMessages } from "./messages.js";
import { initMissions } from "./missions.js";
import { initPlan, updatePlanFrame } from "./plan.js";
import { initPlots, pushFrame } from "./plots.js";
import { initRecordings } from "./recordings.js";
import { initRecovery, updateRecovery } from "./recovery.js";
import { updateServos } from "./servos.js";
import { initSetpoint, updateSetpointFrame } from "./setpoint.js";
import { StateSocket } from "./socket.js";
import { updateTimeline } from "./timeline.js";
import * as F from "./frame.js";

// Frames come at the WebSocket rate (30 Hz): every one feeds the plots, but the DOM is
// refreshed from the latest frame at most every RENDER_MS (timers, not animation
// frames, so alarms still sound in a background tab).
const RENDER_MS = 100;
let latest = null;
let renderTimer = null;
let lastRender = 0;
let lastSeq = -1;

/** Loop events (recover verdicts, rejections, alarms, stage changes), however the server
 * sends them: as WebSocket messages of their own ({type: "event", event}, or the event's
 * own type from an older server). Each goes out once on the bus as "event". */
const EVENT_TYPES = new Set(["recover", "recovered", "rejected", "alarm", "stage", "loop", "verdict", "plan"]);

function emitEvent(e) {
  if (!e || typeof e !== "object") return;
  bus.dispatchEvent(new CustomEvent("event", { detail: e }));
}

function onFrame(msg) {
  if (!msg) return;
  if (msg.type === "event") return emitEvent(msg.event || msg);
  if (EVENT_TYPES.has(msg.type)) return emitEvent(msg);
  if (!F.isStateFrame(msg)) return;
  const frame = msg;
  noteFrameClock(frame);
  if (F.seq(frame) < lastSeq) resetAlarms(); // a restarted console counts from 0 again
  lastSeq = F.seq(frame);
  try {
    pushFrame(frame);
  } catch (err) {
    console.warn("plot update failed", err);
  }
  latest = frame;
  if (renderTimer === null) {
    const wait = Math.max(0, RENDER_MS - (performance.now() - lastRender));
    renderTimer = window.setTimeout(render, wait);
  }
}

function render() {
  renderTimer = null;
  lastRender = performance.now();
  const frame = latest;
  document.getElementById("conn").dataset.seq = String(F.seq(frame));
  // Each panel is isolated: one failing must not freeze the others (or the e-stop state).
  for (const update of [updateHeader, updateTimeline, updateSetpointFrame, updatePlanFrame, updateJoints, updateProgressFrame]) {
    try {
      update(frame);
    } catch (err) {
      console.warn("panel update failed", err);
    }
  }
  try {
    updateAlarms(F.alarms(frame));
  } catch (err) {
    console.warn("alarm update failed", err);
  }
  try {
    updateRecovery(frame);
    updateServos(F.servos(frame), frame);
  } catch (err) {
    console.warn("servo update failed", err);
  }
  plotsNote(frame);
  bus.dispatchEvent(new CustomEvent("frame", { detail: frame }));
}

/** Why the error plots have no new points (the e-stop park moves in joint space). */
function plotsNote(frame) {
  const note = document.getElementById("plots-note");
  const state = F.loopState(frame);
  const p = F.park(frame);
  let text = "";
  if (state === "estop_parking") {
    text = p && Number.isFinite(p.progress)
      ? `E-stop park ${Math.round(p.progress * 100)} %: ${((p.remaining_rad * 180) / Math.PI).toFixed(0)}° to go${p.worst_joint ? ` (${p.worst_joint} the farthest)` : ""}. The park moves the joints, not the tool: the error plots pause; temperatures go on.`
      : "E-stop park in progress: the park moves the joints, not the tool, so the error plots pause; temperatures go on.";
  } else if (state === "estopped") {
    text = "E-stopped: no tool error while stopped; temperatures go on.";
  }
  setText(note, text);
  note.hidden = !text;
}

function start() {
  initTheme();
  initMessages(document.getElementById("messages"));
  initHeader();
  initKeys();
  initJoints();
  initProgress();
  initControl();
  initPlots();
  initAlarms();
  initRecovery();
  initSetpoint();
  initPlan();
  initGains();
  initMissions();
  initRecordings();

  const socket = new StateSocket("/ws/state?events=true");
  socket.addEventListener("status", (ev) => setConnection(ev.detail.connected, ev.detail.text));
  socket.addEventListener("frame", (ev) => onFrame(ev.detail));
  socket.start();
  // For the devtools console and the browser tests (heartbeat gaps, the lease id).
  window.roboship = { socket, bus, session, lease: leaseStats };
}

start();
