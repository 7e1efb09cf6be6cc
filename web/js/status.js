// What the page says about the arm, derived from one wire frame in one place.
//
// Every status text on the page (the loop pill, the stage line, the activity line, the
// error readout, the stop banner, the title) comes from `derive(frame)`, and each fact
// comes from one key of the frame:
//
//   loop state ............ frame.loop.state
//   why it stopped ........ frame.loop.reason (only shown while stopped: it is the cause)
//   torque ................ frame.torque_on (false only after a finished park / at stop)
//   magnet ................ frame.magnet_on
//   latched ............... frame.stage === "compliant" && frame.magnet_on
//   stage and its reason .. frame.stage; the last transition's reason only if that
//                           transition entered the stage the frame is in now
//   setpoint .............. frame.setpoint
//   park progress ......... frame.park
//   stall ................. frame.stalled
//   resume blockers ....... frame.resume_blockers
//   planning .............. frame.planning (the planner works, the arm holds)
//   plan followed ......... frame.plan (its figures and progress along the transit)
//
// Older servers may lack torque_on / park / stalled / resume_blockers / planning / plan:
// each has a stated fallback below, never a guess presented as a fact.

import { loopClock, num } from "./app.js";
import * as F from "./frame.js";

export const STAGES = ["hold", "approach", "integrate", "compliant", "stalled"];

const STOPPED_STATES = new Set(["protective_stop", "estop_parking", "estopped", "faulted", "stopped", "lost"]);

/** Torque on, off, or unknown (null) from the frame. */
export function torqueOn(frame) {
  // The loop's process is gone: nothing reads the servos, so the page cannot know.
  if (F.loopState(frame) === "lost") return null;
  const field = F.torqueOnField(frame);
  if (typeof field === "boolean") return field;
  const state = F.loopState(frame);
  const reason = F.loopReason(frame) || "";
  // Before servers sent torque_on: only the states that say it in words.
  if (state === "estopped") {
    if (/torque on/i.test(reason)) return true;
    if (/torque off/i.test(reason)) return false;
    return null;
  }
  if (state === "stopped") return false;
  if (state === "running" || state === "protective_stop" || state === "estop_parking" || state === "faulted") {
    return true;
  }
  return null;
}

export function isLatched(frame) {
  return F.stage(frame) === "compliant" && F.magnetOn(frame);
}

function setpointText(sp) {
  return sp ? `${shortId(sp.id)}: ${sp.wall} (${num(sp.u_m)}, ${num(sp.v_m)}) m` : "";
}

/** The loop pill: {state, label, tone}. */
function loopPill(frame, torque, latched) {
  const state = F.loopState(frame) || "starting";
  let label;
  switch (state) {
    case "running":
      label = "running";
      break;
    case "protective_stop":
      label = latched ? "PROTECTIVE STOP (latched)" : "PROTECTIVE STOP";
      break;
    case "estop_parking":
      label = "E-STOP: parking";
      break;
    case "estopped":
      label = torque === true ? "E-STOPPED (holding, torque on)" : torque === false ? "E-STOPPED (torque off)" : "E-STOPPED";
      break;
    case "faulted":
      label = "FAULTED (holding the joints)";
      break;
    case "lost":
      label = "LOOP LOST: nothing commands the arm";
      break;
    case "stopped":
      label = torque === true ? "stopped" : "stopped (torque off)";
      break;
    default:
      label = state;
  }
  const tone = state === "protective_stop" ? "stop" : STOPPED_STATES.has(state) ? "estop" : "";
  return { state, label, tone };
}

/** The server's stop reason without the latch clause it appended at stop time: the page
 * states the latch from the live frame instead (it may have changed since). */
export function stopCause(reason) {
  return (reason || "").replace(/;\s*(staying latched on the wall|holding)\s*$/i, "").trim();
}

function lastTransition(frame) {
  const ts = F.transitions(frame);
  return ts.length ? ts[ts.length - 1] : null;
}

/** The stage line: the stage now, since when and why — the why only when it belongs to it. */
function stageLine(frame, latched) {
  const stage = F.stage(frame);
  if (!stage) return "stage: —";
  if (F.loopState(frame) === "lost") return `stage: unknown (the loop is gone; it was ${stage})`;
  const last = lastTransition(frame);
  const sp = F.setpoint(frame);
  let line;
  if (stage === "stalled" && F.stalled(frame)) {
    const s = F.stalled(frame);
    line = `stalled since ${loopClock(s.t_s)}: ${[s.cause, s.detail].filter(Boolean).join(": ") || "the setpoint could not be reached"}`;
  } else if (last && last.stage === stage) {
    line = `${stage} since ${loopClock(last.t_s)}: ${last.reason || "no reason given"}`;
    if (/magnet on/i.test(last.reason || "") && !F.magnetOn(frame)) line += " (the magnet is off now)";
  } else if (stage === "hold") {
    line = sp ? "hold" : "hold: no setpoint, holding the pose";
  } else {
    line = stage;
  }
  if ((stage === "approach" || stage === "integrate") && F.withinMargin(frame) && sp) {
    // A released point is not latched again until a new setpoint: say so when the live
    // error is inside the margin, or the stage line would contradict the readout.
    line += " · within the margin now, not latching (after a release only a new setpoint latches)";
  }
  if (latched && stage !== "compliant") line += " · magnet on";
  return `stage: ${line}`;
}

/** A setpoint id short enough for a line: a mission's "<uuid>-sp-2-1" as "…sp-2-1". */
export function shortId(id) {
  const s = String(id ?? "");
  const m = /^[0-9a-f]{8}-[0-9a-f-]{27,}-(sp-[\w-]+)$/i.exec(s);
  return m ? `…${m[1]}` : s;
}

/** Where a planning request or a setpoint is: "inner_hull (0.90, 0.75) m". */
function pointText(p) {
  return p ? `${p.wall} (${num(p.u_m)}, ${num(p.v_m)}) m` : "";
}

/**
 * The global planner's part, from frame.planning and frame.plan:
 * {state: "none" | "planning" | "transit" | "leg" | "wall", text, progress (0..1 or null),
 *  purpose ("setpoint" | "replan" | null)}.
 */
export function planStatus(frame) {
  const pl = F.planning(frame);
  if (pl) {
    const replan = pl.purpose === "replan";
    return {
      state: "planning",
      text: `planning path to ${pointText(pl)}${replan ? " (replan)" : ""} · the arm holds`,
      progress: null,
      purpose: pl.purpose || null,
    };
  }
  const plan = F.plan(frame);
  const sp = F.setpoint(frame);
  if (!plan || !sp) return { state: "none", text: "", progress: null, purpose: null };
  const stage = F.stage(frame);
  const p = Number.isFinite(plan.progress) ? Math.min(Math.max(plan.progress, 0), 1) : null;
  if (stage === "integrate" || stage === "compliant") {
    return { state: "wall", text: `path done: at the wall (${stage})`, progress: 1, purpose: null };
  }
  if (stage === "stalled") {
    return { state: "none", text: "", progress: p, purpose: null };
  }
  if (p === null) {
    return { state: "transit", text: `planned path to ${shortId(sp.id)}: starting`, progress: 0, purpose: null };
  }
  if (p < 1 || plan.in_transit) {
    return { state: "transit", text: `following the planned path to ${shortId(sp.id)}: ${Math.round(p * 100)} %`, progress: p, purpose: null };
  }
  return { state: "leg", text: `path done: straight last leg to the wall`, progress: 1, purpose: null };
}

/** What the arm does now, in one line, from the live facts (not the last reason text). */
function activityLine(frame, pill, torque, latched) {
  const sp = F.setpoint(frame);
  const where = sp ? `${sp.wall} (${num(sp.u_m)}, ${num(sp.v_m)}) m` : "";
  const plan = planStatus(frame);
  switch (pill.state) {
    case "running":
      if (plan.state === "planning") return plan.text;
      if (F.stage(frame) === "stalled") return `gave up on ${sp ? shortId(sp.id) : "the setpoint"}: holding; send a new setpoint`;
      if (latched) return `latched on ${where || "the wall"} (magnet on); Release lets go`;
      if (sp && plan.state === "transit") return `moving to ${shortId(sp.id)} on ${where} along the planned path (${Math.round(plan.progress * 100)} %)`;
      if (sp && plan.state === "leg") return `moving to ${shortId(sp.id)} on ${where}: the straight last leg`;
      if (sp && (F.stage(frame) === "approach" || F.stage(frame) === "integrate")) return `moving to ${shortId(sp.id)} on ${where}`;
      if (sp) return `setpoint ${shortId(sp.id)} on ${where}`;
      return "holding the pose; no setpoint";
    case "starting":
      return "starting";
    case "lost":
      return "no live data: the control loop's process is gone (the last frame is shown)";
    default: {
      const facts = [];
      facts.push(latched ? "latched on the wall (magnet on)" : F.magnetOn(frame) ? "magnet on" : "magnet off");
      if (torque !== null) facts.push(torque ? "torque on" : "torque off");
      facts.push(sp ? `setpoint ${shortId(sp.id)} kept` : "no setpoint");
      return `now: ${facts.join(" · ")}`;
    }
  }
}

/** The error readout: the live error, or the park's progress, or what stands instead. */
function readout(frame, pill, torque) {
  if (pill.state === "estop_parking") {
    const p = F.park(frame);
    if (p && Number.isFinite(p.progress)) {
      const pct = Math.round(Math.min(Math.max(p.progress, 0), 1) * 100);
      const rest = Number.isFinite(p.remaining_rad) ? ` · ${num((p.remaining_rad * 180) / Math.PI, 0)}° to go` : "";
      return { kind: "park", text: `park ${pct} %${rest}${p.worst_joint ? ` (${p.worst_joint})` : ""}`, progress: p.progress };
    }
    return { kind: "park", text: "parking… (joint-space move: no tool error)", progress: null };
  }
  if (pill.state === "estopped") {
    return { kind: "none", text: torque === false ? "torque off" : "holding (joint space)", progress: null };
  }
  if (pill.state === "lost") return { kind: "none", text: "— (no live data)", progress: null };
  const pos = F.positionError(frame);
  const ori = F.orientationError(frame);
  if (pos === null || pos === undefined || !Number.isFinite(pos)) {
    return { kind: "none", text: pill.state === "faulted" ? "— (controller faulted)" : "—", progress: null };
  }
  // With no setpoint the error is to the pose held, not to a wall point: no margin tick
  // (after a stall verdict a "✓" beside "17.8 cm short" would contradict the banner).
  const toHold = !(F.setpoint(frame) || isLatched(frame));
  const mark = toHold ? " (hold)" : F.withinMargin(frame) ? " ✓" : "";
  const text = `${num(pos * 100, 1)} cm · ${num((ori * 180) / Math.PI, 1)}°${mark}`;
  return { kind: "error", text, progress: null, toHold };
}

/** The stop banner, or null while running without blockers or a stall. */
function banner(frame, pill, torque, latched) {
  const blockers = F.resumeBlockers(frame);
  const stalled = F.stage(frame) === "stalled" ? F.stalled(frame) : null;
  if (pill.state === "running" || pill.state === "starting") {
    if (!blockers.length && !stalled) return null;
  }
  const loop = F.loopOf(frame);
  const lines = [];
  let title = pill.label;
  let next = "";
  if (pill.state === "running" || pill.state === "starting") {
    title = stalled ? "SETPOINT GIVEN UP" : "SERVO NEEDS RECOVERY";
    if (stalled) lines.push(`${[stalled.cause, stalled.detail].filter(Boolean).join(": ")}`);
  } else {
    const cause = stopCause(loop.reason);
    if (cause) lines.push(cause);
  }
  if (pill.state !== "running" && pill.state !== "starting") {
    if (pill.state === "protective_stop") {
      next = latched
        ? "Resume continues latched: the magnet stays on and the setpoint is kept; Release lets go of the wall."
        : "Resume holds the measured pose; send a setpoint to move.";
    } else if (pill.state === "estop_parking") {
      next = "Parking slowly, then torque off. Resume after the park to re-enable.";
    } else if (pill.state === "estopped") {
      next = torque === false ? "Resume turns the torque on and holds the parked pose." : "Resume holds the pose reached.";
    } else if (pill.state === "faulted") {
      next = "Resume re-seeds the controller from the measured pose (hold).";
    } else if (pill.state === "lost") {
      next = "Resume cannot help: nothing takes commands. Use the hardwired e-stop, then restart the console.";
    }
  }
  if (blockers.length) {
    next = `Resume and setpoints are refused until ${blockers.map((b) => b.servo).join(", ")} ${blockers.length > 1 ? "are" : "is"} recovered.`;
  }
  return { tone: pill.tone || "stop", title, lines, blockers, next, parkProgress: F.park(frame) };
}

/** Everything the page says about the arm's state, from one frame. */
export function derive(frame) {
  const torque = torqueOn(frame);
  const latched = isLatched(frame);
  const pill = loopPill(frame, torque, latched);
  return {
    pill,
    torque,
    latched,
    magnet: F.magnetOn(frame),
    stage: F.stage(frame),
    stageLine: stageLine(frame, latched),
    activity: activityLine(frame, pill, torque, latched),
    readout: readout(frame, pill, torque),
    banner: banner(frame, pill, torque, latched),
    setpoint: setpointText(F.setpoint(frame)),
    plan: planStatus(frame),
    title: `RoboShip · ${F.stage(frame) || "?"} · ${pill.label}`,
  };
}
