// The always-visible header: connection, loop state, stage, magnet, errors, the stop
// banner (cause, live facts, park progress, servos blocking resume with their recover
// buttons), and the stop / e-stop / resume / release buttons. Also the loop panel.
// Every text comes from status.js's derive(frame): one fact, one key of the frame.

import { applyPermission, command, el, num, setAttr, setBlocked, setText, withBusy } from "./app.js";
import { notify } from "./messages.js";
import { groupKey, groupOf, indexOfServo, recoverButton, showOutcome } from "./recovery.js";
import * as F from "./frame.js";
import { derive, isLatched } from "./status.js";

const $ = (id) => document.getElementById(id);

let lastFrame = null;
let bannerSig = "";
/** Set when Resume is sent: what the frame showed then, to check what resume kept. */
let resumeCheck = null;

export function setConnection(connected, text) {
  const conn = $("conn");
  setAttr(conn, "data-state", connected ? "connected" : "disconnected");
  setText(conn, connected ? "connected" : text.startsWith("disconnected") ? "disconnected" : text);
  conn.title = text;
  if (!connected) setAttr($("topbar"), "data-link", "down");
  else $("topbar").removeAttribute("data-link");
}

function renderBanner(s) {
  const box = $("stop-banner");
  const b = s.banner;
  if (!b) {
    box.hidden = true;
    bannerSig = "";
    return;
  }
  box.hidden = false;
  setAttr(box, "data-tone", b.tone);
  setText($("stop-title"), b.title);
  setText($("stop-cause"), b.lines.join(" · "));
  setText($("stop-facts"), s.activity);
  setText($("stop-next"), b.next);
  const park = $("park-progress");
  const p = b.parkProgress;
  park.hidden = !(p && Number.isFinite(p.progress));
  if (!park.hidden) {
    park.value = Math.min(Math.max(p.progress, 0), 1);
    park.title = s.readout.text;
    setText($("park-text"), s.readout.text);
  } else {
    setText($("park-text"), s.pill.state === "estop_parking" ? s.readout.text : "");
  }
  const blockers = $("stop-blockers");
  const sig = JSON.stringify(b.blockers);
  if (sig !== bannerSig) {
    bannerSig = sig;
    blockers.textContent = "";
    const seen = new Set();
    for (const x of b.blockers) {
      const index = Number.isInteger(x.index) ? x.index : indexOfServo(x.servo, -1);
      const key = index >= 0 ? groupKey(groupOf(index)) : x.servo;
      const li = el(
        "li",
        { "data-servo": x.servo, "data-group": key },
        el("strong", { text: x.servo }),
        `: ${x.reason || "blocks resume"}${x.action ? ` — ${x.action}` : ""} `,
      );
      if (index >= 0 && !seen.has(key)) {
        seen.add(key);
        li.append(recoverButton(index, "small"), el("span", { class: "recover-status", "data-group": key }));
      }
      blockers.append(li);
    }
  }
  blockers.hidden = !b.blockers.length;
  blockers.querySelectorAll(".recover-status").forEach((node) => showOutcome(node, node.dataset.group));
}

const J2_TITLES = {
  relief: "J2 servo warm: moving to a pose one servo holds",
  fold: "J2 on one servo: arm free",
  latched: "J2 on one servo: latched",
  limp: "J2 limp: both servos lost",
};

/** Joint 2's degraded mode (frame.joint2): what is held, what is not, what to do. */
function renderJoint2(frame) {
  const box = $("joint2-banner");
  const j = F.joint2(frame);
  box.hidden = !j;
  if (!j) {
    box.removeAttribute("data-mode");
    return;
  }
  setAttr(box, "data-mode", j.mode);
  const who = j.lost_servo ? ` (${j.lost_servo} lost${j.cause ? `: ${j.cause}` : ""}; ${j.live_servo || "none"} carries joint 2)` : "";
  setText($("joint2-title"), (J2_TITLES[j.mode] || `J2 pair: ${j.mode}`) + who);
  setText(
    $("joint2-load"),
    `joint 2 load ${num(j.load_nm, 1)} N·m; one servo: ${num(j.hold_nm, 1)} for good, ${num(j.peak_nm, 1)} peak`,
  );
  setText($("joint2-held"), j.held);
  setText($("joint2-not-held"), j.not_held);
  setText($("joint2-action"), j.action);
}

export function updateHeader(frame) {
  lastFrame = frame;
  const s = derive(frame);
  const loop = F.loopOf(frame);
  const loopNode = $("loop-state");
  setAttr(loopNode, "data-state", s.pill.state);
  setAttr(loopNode, "data-torque", s.torque === null ? "unknown" : String(s.torque));
  setText(loopNode, s.pill.label);
  loopNode.title = loop.reason || "";
  // While the stop banner is up it states the facts; the line below the header is for running.
  setText($("loop-reason"), s.banner ? "" : s.activity);
  setText($("backend"), F.backend(frame) || "—");
  const car = F.carriage(frame);
  const mounted = F.carriageM(frame);
  const carNode = $("carriage");
  let carText = mounted === null ? "—" : `${mounted.toFixed(2)} m`;
  if (car && car.moving) {
    carText = `${car.position_m.toFixed(2)} → ${car.target_m.toFixed(2)} m`;
    if (car.awaiting) carText += " (confirm)";
  }
  setText(carNode, carText);
  setAttr(carNode, "data-moving", String(Boolean(car && car.moving)));
  carNode.title = car && car.awaiting
    ? car.awaiting
    : "Where the carriage stands on the rail (the arm is mounted there)" +
      (car ? (car.parked ? "; the arm is parked: the carriage may move" : "") : "");

  const stage = $("stage");
  setAttr(stage, "data-stage", s.stage);
  setText(stage, s.stage || "—");
  setText($("stage-reason"), s.stageLine);

  const magnet = $("magnet");
  setAttr(magnet, "data-on", String(s.magnet));
  setText(magnet, s.magnet ? "ON" : "off");

  const readout = $("err-readout");
  setAttr(readout, "data-kind", s.readout.kind);
  setText(readout, s.readout.text);
  readout.parentElement.title = s.readout.toHold
    ? "No setpoint: the error to the pose the arm holds"
    : "Position error norm / tool-axis orientation error; the park's progress during an e-stop";
  setText($("err-label"), s.readout.kind === "park" ? "e-stop park" : "error");

  setAttr($("topbar"), "data-alert", s.pill.tone);
  renderBanner(s);
  renderJoint2(frame);
  // Draw the eye to Resume when the loop waits for it — unless a servo blocks it.
  const blockers = F.resumeBlockers(frame);
  const resume = $("resume");
  const blockedBy =
    s.pill.state === "lost"
      ? "The control loop's process is gone: restart the console"
      : blockers.length
        ? `Refused until ${blockers.map((b) => b.servo).join(", ")} ${blockers.length > 1 ? "are" : "is"} recovered (see the banner)`
        : "";
  if ((resume.dataset.blocked || "") !== blockedBy) setBlocked(resume, blockedBy);
  resume.classList.toggle("primary", !blockedBy && s.pill.state !== "running" && s.pill.state !== "starting");
  if (document.title !== s.title) document.title = s.title;
  checkResume(frame);

  setText(
    $("loop-period"),
    `${num(loop.period_p50_s * 1000, 1)} / ${num(loop.period_p99_s * 1000, 1)} / ${num(loop.period_max_s * 1000, 1)} ms`,
  );
  const lag = loop.sim_lag_s ?? 0;
  setText(
    $("loop-overruns"),
    `${loop.overruns ?? "—"} of ${loop.cycles ?? "—"} ticks` +
      (lag >= 0.05 ? `; the simulator waited ${num(lag, 1)} s for the loop (it runs behind real time)` : ""),
  );
  setText($("loop-comm"), String(loop.comm_failures ?? "—"));
  // Live contacts only (the simulator's): latched collision alarms are in the alarm list.
  const coll = F.collisions(frame);
  setText(
    $("loop-collisions"),
    coll.length
      ? coll.map((c) => `${c.link}/${c.obstacle} ${num(c.depth_m * 1000, 0)} mm`).join(", ")
      : "none now (past ones: see the alarms)",
  );
}

/** After a resume: say what it kept, from the frames (a dropped latch is said loudly). */
function checkResume(frame) {
  if (!resumeCheck) return;
  const state = F.loopState(frame);
  if (state !== "running") {
    if (performance.now() - resumeCheck.at > 5000) resumeCheck = null;
    return;
  }
  const before = resumeCheck;
  resumeCheck = null;
  if (before.latched && !isLatched(frame)) {
    notify("error", "Resumed, but the latch is gone: the magnet is off or the arm left the compliant stage. Check the tool on the wall.", { key: "resume" });
  } else if (before.latched) {
    notify("ok", "Resumed: still latched on the wall (magnet on, setpoint kept). Release lets go.", { key: "resume" });
  } else {
    notify("ok", "Resumed: the arm holds the measured pose; send a setpoint to move.", { key: "resume" });
  }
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
    () => notify("warn", "E-STOP sent: the arm holds, parks slowly, then torque goes off. Resume to re-enable.", { key: "stop" }),
    { stop: true },
  );
  bind(
    "stop",
    "token",
    "Stop",
    "POST",
    "/api/stop",
    { json: { reason: "operator (page)" } },
    () => {
      const latched = lastFrame && isLatched(lastFrame);
      notify(
        "warn",
        latched
          ? "Protective stop sent: the arm holds, still latched on the wall. Resume to continue."
          : "Protective stop sent: the arm holds its pose. Resume to continue.",
        { key: "stop" },
      );
    },
    { stop: true },
  );
  bind("resume", "lease", "Resume", "POST", "/api/resume", { lease: true }, () => {
    resumeCheck = { latched: Boolean(lastFrame && isLatched(lastFrame)), at: performance.now() };
    notify("info", "Resume accepted; waiting for the loop…", { key: "resume" });
  });
  bind("release", "lease", "Release latch", "POST", "/api/release", { lease: true }, () =>
    notify("info", "Release sent: the magnet lets go of the wall.", { key: "release" }),
  );
}
