// Entry point: wires the modules to the state WebSocket.

import { bus } from "./app.js";
import { initAlarms, resetAlarms, updateAlarms } from "./alarms.js";
import { initControl } from "./control.js";
import { initGains } from "./gains.js";
import { initHeader, setConnection, updateHeader } from "./header.js";
import { initMessages } from "./messages.js";
import { initMissions } from "./missions.js";
import { initPlots, pushFrame } from "./plots.js";
import { updateServos } from "./servos.js";
import { initSetpoint, updateSetpointFrame } from "./setpoint.js";
import { StateSocket } from "./socket.js";
import { updateTimeline } from "./timeline.js";

// Frames come at the WebSocket rate (30 Hz): every one feeds the plots, but the DOM is
// refreshed from the latest frame at most every RENDER_MS (timers, not animation
// frames, so alarms still sound in a background tab).
const RENDER_MS = 100;
let latest = null;
let renderTimer = null;
let lastRender = 0;
let lastSeq = -1;

function onFrame(frame) {
  if (!frame || frame.type !== "state") return;
  if (frame.seq < lastSeq) resetAlarms(); // a restarted console counts from 0 again
  lastSeq = frame.seq;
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
  document.getElementById("conn").dataset.seq = String(frame.seq);
  // Each panel is isolated: one failing must not freeze the others (or the e-stop state).
  for (const update of [updateHeader, updateTimeline, updateSetpointFrame]) {
    try {
      update(frame);
    } catch (err) {
      console.warn("panel update failed", err);
    }
  }
  try {
    updateAlarms(frame.alarms || []);
    updateServos(frame.servos);
  } catch (err) {
    console.warn("alarm/servo update failed", err);
  }
  bus.dispatchEvent(new CustomEvent("frame", { detail: frame }));
}

function start() {
  initMessages(document.getElementById("messages"));
  initHeader();
  initControl();
  initPlots();
  initAlarms();
  initSetpoint();
  initGains();
  initMissions();

  const socket = new StateSocket("/ws/state");
  socket.addEventListener("status", (ev) => setConnection(ev.detail.connected, ev.detail.text));
  socket.addEventListener("frame", (ev) => onFrame(ev.detail));
  socket.start();
  window.roboship = { socket, bus }; // for debugging from the devtools console
}

start();
