// Servo health table, one row per servo on the bus, as Dynamixel Wizard shows it:
// temperature, load, voltage, torque limit, error bits; out-of-range cells highlighted.
// Above it, the recovery guide: which servos are shut down or block resume, why, and the
// button to press (J2 master and slave as a pair), with the last recover's outcome.

import { el, setText } from "./app.js";
import * as F from "./frame.js";
import { groupKey, groupLabel, groupOf, indexOfServo, latestOutcome, recoverButton, showOutcome } from "./recovery.js";
import { TEMP_LIMIT_C, TEMP_WARN_C } from "./plots.js";

const $ = (id) => document.getElementById(id);
// MX-106 operating range 10.0–14.8 V (datasheet); 12 V nominal.
const VOLT_MIN_V = 10.5;
const VOLT_MAX_V = 14.8;
const LOAD_WARN = 0.8;
const LOAD_CRIT = 0.95;

let rows = [];
let names = "";
let guideSig = "";

function build(servos) {
  const body = $("servos").tBodies[0];
  body.textContent = "";
  rows = servos.map((s, i) => {
    const recover = recoverButton(i, "small");
    recover.hidden = true;
    const cells = {
      name: el("td", { class: "name" }, el("span", { class: "n", text: s.name }), recover),
      temp: el("td", { class: "temp" }),
      load: el("td", { class: "load" }),
      volt: el("td", { class: "volt" }),
      limit: el("td", { class: "limit" }),
      errors: el("td", { class: "errors" }),
    };
    const tr = el("tr", { "data-servo": s.name, "data-index": String(i) }, ...Object.values(cells));
    body.append(tr);
    return { tr, cells, recover };
  });
}

function mark(cell, level) {
  cell.classList.toggle("cell-warn", level === "warn");
  cell.classList.toggle("cell-crit", level === "crit");
}

/** The groups (by key) that need a recover: shut down, or named as resume blockers. */
function groupsToRecover(servos, blockers) {
  const groups = new Map();
  const add = (index, why, action) => {
    const indices = groupOf(index);
    const key = groupKey(indices);
    if (!groups.has(key)) groups.set(key, { indices, key, reasons: [], action: "" });
    const g = groups.get(key);
    if (why && !g.reasons.includes(why)) g.reasons.push(why);
    if (action && !g.action) g.action = action;
  };
  const named = new Set();
  for (const b of blockers) {
    const i = Number.isInteger(b.index) ? b.index : indexOfServo(b.servo, -1);
    if (i < 0) continue;
    named.add(i);
    add(i, `${b.servo}: ${b.reason || "blocks resume"}`, b.action || "");
  }
  // Servos shut down that the server does not name (an older server has no blockers).
  servos.forEach((s, i) => {
    if (s.torque_limit <= 0 && !named.has(i)) {
      const errs = (s.errors || []).map((e) => e.toLowerCase()).join(", ");
      add(i, `${s.name}: shut down (Torque Limit 0${errs ? `; ${errs}` : ""}, ${s.temperature_c.toFixed(0)} °C)`, "");
    }
  });
  return [...groups.values()];
}

function renderGuide(servos, blockers) {
  const box = $("recovery");
  const groups = groupsToRecover(servos, blockers);
  const sig = JSON.stringify(groups.map((g) => [g.key, g.reasons, g.action]));
  if (sig !== guideSig) {
    guideSig = sig;
    box.textContent = "";
    for (const g of groups) {
      const status = el("div", { class: "recover-status", "data-group": g.key });
      box.append(
        el(
          "div",
          { class: "recover-item", "data-group": g.key },
          el("div", { class: "what" }, el("strong", { text: groupLabel(g.indices) }), ` — ${g.reasons.join("; ")}`),
          el(
            "div",
            { class: "how" },
            g.action || "Clear the cause (let it cool, check the load and the supply), then",
            " ",
            recoverButton(g.indices[0]),
          ),
          status,
        ),
      );
    }
  }
  // The last outcome stays in view (also once the servo is back and its item is gone).
  box.querySelectorAll(".recover-status").forEach((node) => showOutcome(node, node.dataset.group));
  const last = latestOutcome();
  const lastNode = $("recover-last");
  if (last && !groups.some((g) => g.key === last.key)) showOutcome(lastNode, last.key);
  else lastNode.hidden = true;
  box.hidden = !groups.length;
}

export function updateServos(servos, frame = {}) {
  if (!servos) {
    for (const r of rows) r.tr.classList.add("stale");
    return;
  }
  const key = servos.map((s) => s.name).join("|");
  if (key !== names) {
    names = key;
    build(servos);
  }
  servos.forEach((s, i) => {
    const { tr, cells, recover } = rows[i];
    tr.classList.remove("stale");
    const errs = s.errors || [];
    const has = (bit) => errs.includes(bit);
    setText(cells.temp, s.temperature_c.toFixed(1));
    mark(cells.temp, has("OVERHEATING") || s.temperature_c >= TEMP_LIMIT_C ? "crit" : s.temperature_c >= TEMP_WARN_C ? "warn" : "");
    const load = Math.abs(s.load);
    setText(cells.load, `${(s.load * 100).toFixed(0)} %`);
    mark(cells.load, has("OVERLOAD") || load >= LOAD_CRIT ? "crit" : load >= LOAD_WARN ? "warn" : "");
    setText(cells.volt, s.voltage_v.toFixed(1));
    mark(cells.volt, has("INPUT_VOLTAGE") ? "crit" : s.voltage_v < VOLT_MIN_V || s.voltage_v > VOLT_MAX_V ? "warn" : "");
    const off = s.torque_limit <= 0;
    setText(cells.limit, off ? "0 % off" : `${(s.torque_limit * 100).toFixed(0)} %`);
    mark(cells.limit, off ? "crit" : s.torque_limit < 1 ? "warn" : "");
    // The pair's button shows on both rows when either is down.
    const groupDown = groupOf(i).some((j) => servos[j] && servos[j].torque_limit <= 0);
    recover.hidden = !groupDown;
    tr.dataset.down = String(off);
    setText(cells.errors, errs.length ? errs.join(", ").toLowerCase() : "—");
    mark(cells.errors, errs.length ? "crit" : "");
  });
  renderGuide(servos, F.resumeBlockers(frame));
}
