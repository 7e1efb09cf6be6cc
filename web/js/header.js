// The always-visible header: connection, loop state, stage, magnet, errors, and the
// stop / e-stop / resume / release buttons. Also the loop statistics panel.

import { applyPermission, command, num, setAttr, setText, withBusy } from "./app.js";
import { notify } from "./messages.js";

const $ = (id) => document.getElementById(id);

const LOOP_LABELS = {
  starting: "starting",
  running: "running",
  protective_stop: "PROTECTIVE STOP",
  estop_parking: "E-STOP: parking",
  estopped: "E-STOPPED (torque off)",
  faulted: "FAULTED",
  stopped: "stopped",
};

export function setConnection(connected, text) {
  const conn = $("conn");
  setAttr(conn, "data-state", connected ? "connected" : "disconnected");
  setText(conn, connected ? "connected" : text.startsWith("disconnected") ? "disconnected" : text);
  conn.title = text;
  if (!connected) setAttr($("topbar"), "data-link", "down");
  else $("topbar").removeAttribute("data-link");
}

export function updateHeader(frame) {
  const loop = frame.loop || {};
  const state = loop.state || "starting";
  const loopNode = $("loop-state");
  setAttr(loopNode, "data-state", state);
  setText(loopNode, LOOP_LABELS[state] || state);
  loopNode.title = loop.reason || "";
  setText($("loop-reason"), loop.reason ? `loop: ${loop.reason}` : "");
  setText($("backend"), frame.backend || "—");

  const stage = $("stage");
  setAttr(stage, "data-stage", frame.stage || "");
  setText(stage, frame.stage || "—");
  setText($("stage-reason"), frame.stage_reason ? `stage: ${frame.stage_reason}` : "stage: no change yet");

  const magnet = $("magnet");
  setAttr(magnet, "data-on", String(Boolean(frame.magnet_on)));
  setText(magnet, frame.magnet_on ? "ON" : "off");

  const pos = frame.position_error_m;
  const ori = frame.orientation_error_rad;
  const readout =
    pos === null || pos === undefined
      ? "—"
      : `${num(pos * 100, 1)} cm · ${num((ori * 180) / Math.PI, 1)}°${frame.within_margin ? " ✓" : ""}`;
  setText($("err-readout"), readout);

  const alert =
    state === "estop_parking" || state === "estopped" || state === "faulted" || state === "stopped"
      ? "estop"
      : state === "protective_stop"
        ? "stop"
        : "";
  setAttr($("topbar"), "data-alert", alert);
  // Draw the eye to Resume when the loop waits for it.
  $("resume").classList.toggle("primary", state !== "running" && state !== "starting");
  const title = `RoboShip · ${frame.stage || "?"} · ${LOOP_LABELS[state] || state}`;
  if (document.title !== title) document.title = title;

  setText(
    $("loop-period"),
    `${num(loop.period_p50_s * 1000, 1)} / ${num(loop.period_p99_s * 1000, 1)} / ${num(loop.period_max_s * 1000, 1)} ms`,
  );
  setText($("loop-overruns"), `${loop.overruns ?? "—"} of ${loop.cycles ?? "—"} ticks`);
  setText($("loop-comm"), String(loop.comm_failures ?? "—"));
  const coll = frame.collisions || [];
  setText(
    $("loop-collisions"),
    coll.length ? coll.map((c) => `${c.link}/${c.obstacle} ${num(c.depth_m * 1000, 0)} mm`).join(", ") : "none",
  );
}

function bind(id, needs, label, method, path, opts, after, { stop = false } = {}) {
  const button = $(id);
  button.dataset.needs = needs;
  applyPermission(button);
  if (stop) {
    // A stop is never blocked behind an earlier one still in flight: every press sends
    // (the server latches stops, so repeats are harmless), and gives up after 2 s.
    button.addEventListener("click", async () => {
      const r = await command(label, method, path, { ...opts, timeoutMs: 2000 });
      if (r.ok && after) after(r.body);
    });
    return;
  }
  button.addEventListener("click", () =>
    withBusy(button, async () => {
      const r = await command(label, method, path, opts);
      if (r.ok && after) after(r.body);
    }),
  );
}

export function initHeader() {
  // E-stop and stop need only the token (anyone may stop); the rest need the lease too.
  bind(
    "estop",
    "token",
    "E-stop",
    "POST",
    "/api/estop",
    { json: { reason: "operator (page)" } },
    () => notify("warn", "E-STOP sent: the arm holds, parks slowly, then torque goes off. Resume to re-enable."),
    { stop: true },
  );
  bind(
    "stop",
    "token",
    "Stop",
    "POST",
    "/api/stop",
    { json: { reason: "operator (page)" } },
    () => notify("warn", "Protective stop sent: the arm holds its pose. Resume to continue."),
    { stop: true },
  );
  bind("resume", "lease", "Resume", "POST", "/api/resume", { lease: true }, () =>
    notify("info", "Resume sent: the arm holds the measured pose; send a setpoint to move."),
  );
  bind("release", "lease", "Release latch", "POST", "/api/release", { lease: true }, () =>
    notify("info", "Release sent: the magnet lets go of the wall."),
  );
}
