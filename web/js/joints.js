// The joint panel: every joint at a glance, from the frame's own fields.
//
// Per joint: its position on a bar spanning its range (GET /api/arm) with the limit zone
// shaded at both ends, its speed, the torque the controller commands against its torque
// limit (and "clipped" when the command was saturated), and per servo (J2's master and
// slave side by side) the temperature and the load against the servo's Torque Limit
// (address 34; 0 means the servo shut itself down).
//
// Frame fields (listed in FRAME_FIELDS): q_rad, dq_rad_s, torques_nm.total, saturated, servos[].

import { api, el, setAttr, setText } from "./app.js";
import * as F from "./frame.js";

const RAD2DEG = 180 / Math.PI;
const TEMP_WARN_C = 70;
const TEMP_LIMIT_C = 80;

/** GET /api/arm, or null until it answered. */
let arm = null;
/** Joint name → its row's elements. */
const rows = new Map();

const clamp01 = (x) => Math.min(1, Math.max(0, x));
const deg = (rad, d = 1) => (Number.isFinite(rad) ? (rad * RAD2DEG).toFixed(d) : "—");

function bar(cls, title) {
  const fill = el("span", { class: "fill" });
  const limit = el("span", { class: "limit" });
  return { node: el("span", { class: `meter ${cls}`, title }, fill, limit), fill, limit };
}

function build() {
  const box = document.getElementById("joints");
  box.replaceChildren();
  rows.clear();
  const range = (j) => j.q_max_rad - j.q_min_rad;
  setText(document.getElementById("joint-zone-deg"), deg(arm.limit_zone_rad, 0));
  for (const j of arm.joints) {
    const zoneShare = clamp01(arm.limit_zone_rad / range(j));
    const lo = el("span", { class: "zone lo", style: `width: ${(zoneShare * 100).toFixed(2)}%` });
    const hi = el("span", { class: "zone hi", style: `width: ${(zoneShare * 100).toFixed(2)}%` });
    const mark = el("span", { class: "mark" });
    const zeroAt = clamp01(-j.q_min_rad / range(j));
    const zero = el("span", { class: "zero", style: `left: ${(zeroAt * 100).toFixed(2)}%` });
    const qbar = el(
      "span",
      {
        class: "qbar",
        title: `${j.name}: ${deg(j.q_min_rad, 0)}° .. ${deg(j.q_max_rad, 0)}°; shaded: within ${deg(arm.limit_zone_rad, 0)}° of a limit (the planner avoids it)`,
        "data-q-min-rad": String(j.q_min_rad),
        "data-q-max-rad": String(j.q_max_rad),
      },
      lo,
      hi,
      zero,
      mark,
    );
    const qval = el("span", { class: "qval mono" });
    const dq = el("span", { class: "dq mono", title: "measured joint speed" });
    const tau = bar("tau", `torque commanded on ${j.name} against the controller's limit (${j.torque_limit_nm.toFixed(2)} N·m)`);
    const tauText = el("span", { class: "tau-text mono" });
    const servoCells = j.servos.map((name) => {
      const spec = arm.servos.find((s) => s.name === name);
      const load = bar("load", `${name} (${spec ? spec.model : "servo"}): present load against its Torque Limit, as shares of the maximum torque (${spec ? spec.stall_torque_nm.toFixed(1) : "?"} N·m)`);
      const temp = el("span", { class: "temp mono", title: `${name} temperature (warning ${TEMP_WARN_C} °C, shutdown ${TEMP_LIMIT_C} °C)` });
      const state = el("span", { class: "tl-state small", title: "present load / Torque Limit, % of the maximum torque (0: the servo shut down)" });
      const cell = el("span", { class: "servo-cell", "data-servo": name }, el("span", { class: "sname small", text: name.replace(/^J\d\s*/, "") || "servo" }), temp, load.node, state);
      return { name, cell, load, temp, state };
    });
    const row = el(
      "div",
      { class: "joint", "data-joint": j.name, "data-servos": String(j.servos.length) },
      el("span", { class: "jname", text: j.name }),
      el("span", { class: "qcell" }, qbar, qval),
      dq,
      el("span", { class: "taucell" }, tau.node, tauText),
      el("span", { class: "servos-cells" }, ...servoCells.map((s) => s.cell)),
    );
    box.append(row);
    rows.set(j.name, { j, row, qbar, mark, qval, dq, tau, tauText, servoCells });
  }
}

async function loadArm() {
  try {
    const next = await api.get("/api/arm");
    const changed = JSON.stringify(next) !== JSON.stringify(arm);
    arm = next;
    if (changed) build();
  } catch {
    /* an older server has no /api/arm: the panel says so below */
    if (!arm) setText(document.getElementById("joints"), "The console does not say its joint limits (GET /api/arm).");
  }
}

/** Refresh the panel from a frame. */
export function updateJoints(frame) {
  if (!arm) return;
  const q = F.jointAngles(frame);
  const dq = F.jointSpeeds(frame);
  const tq = F.torques(frame);
  const sat = F.saturated(frame);
  const servos = F.servos(frame);
  arm.joints.forEach((j, i) => {
    const r = rows.get(j.name);
    if (!r) return;
    const qi = q ? q[i] : null;
    if (Number.isFinite(qi)) {
      const share = (qi - j.q_min_rad) / (j.q_max_rad - j.q_min_rad);
      r.mark.style.left = `${(clamp01(share) * 100).toFixed(2)}%`;
      r.mark.hidden = false;
      const toLimit = Math.min(qi - j.q_min_rad, j.q_max_rad - qi);
      setAttr(r.row, "data-zone", toLimit <= arm.at_limit_rad ? "at-limit" : toLimit <= arm.limit_zone_rad ? "near" : "free");
      setAttr(r.qbar, "data-q-rad", qi.toFixed(5));
      setText(r.qval, `${deg(qi)}°`);
      r.qval.title = `${deg(toLimit)}° to the nearer limit`;
    } else {
      r.mark.hidden = true;
      setAttr(r.row, "data-zone", "unknown");
      setAttr(r.qbar, "data-q-rad", "");
      setText(r.qval, "—");
    }
    setText(r.dq, dq && Number.isFinite(dq[i]) ? `${deg(dq[i])}°/s` : "—");
    const t = tq && tq.total ? tq.total[i] : null;
    if (Number.isFinite(t)) {
      r.tau.fill.style.width = `${(clamp01(Math.abs(t) / j.torque_limit_nm) * 100).toFixed(1)}%`;
      setText(r.tauText, `${t.toFixed(2)} / ${j.torque_limit_nm.toFixed(1)}`);
    } else {
      r.tau.fill.style.width = "0%";
      setText(r.tauText, "—");
    }
    setAttr(r.row, "data-clipped", String(Boolean(sat && sat[i])));
    for (const s of r.servoCells) {
      const h = servos ? servos.find((x) => x.name === s.name) : null;
      if (!h) {
        setText(s.temp, "—");
        setText(s.state, "no reading");
        setAttr(s.cell, "data-state", "unknown");
        continue;
      }
      setText(s.temp, `${h.temperature_c.toFixed(0)}°`);
      setAttr(s.temp, "data-level", h.temperature_c >= TEMP_LIMIT_C ? "crit" : h.temperature_c >= TEMP_WARN_C ? "warn" : "ok");
      s.load.fill.style.width = `${(clamp01(Math.abs(h.load)) * 100).toFixed(1)}%`;
      s.load.limit.style.left = `${(clamp01(h.torque_limit) * 100).toFixed(1)}%`;
      const state = h.torque_limit <= 0 ? "shutdown" : h.torque_limit < 0.999 ? "limited" : Math.abs(h.load) >= h.torque_limit * 0.98 ? "at-limit" : "ok";
      setAttr(s.cell, "data-state", state);
      setAttr(s.cell, "data-load", h.load.toFixed(4));
      setText(
        s.state,
        state === "shutdown"
          ? "shut down (limit 0)"
          : state === "limited"
            ? `${(Math.abs(h.load) * 100).toFixed(0)} % (limit ${(h.torque_limit * 100).toFixed(0)} %)`
            : `${(Math.abs(h.load) * 100).toFixed(0)} %${state === "at-limit" ? " at limit" : ""}`,
      );
    }
  });
}

export function initJoints() {
  loadArm();
  // The torque limits follow PUT /api/gains: ask again now and then (a small GET).
  window.setInterval(loadArm, 10_000);
}
