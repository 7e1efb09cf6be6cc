// Servo health table, one row per servo on the bus, as Dynamixel Wizard shows it:
// temperature, load, voltage, torque limit, error bits; out-of-range cells highlighted.

import { applyPermission, command, el, setText, withBusy } from "./app.js";
import { notify } from "./messages.js";
import { TEMP_LIMIT_C, TEMP_WARN_C } from "./plots.js";

const $ = (id) => document.getElementById(id);
// MX-106 operating range 10.0–14.8 V (datasheet); 12 V nominal.
const VOLT_MIN_V = 10.5;
const VOLT_MAX_V = 14.8;
const LOAD_WARN = 0.8;
const LOAD_CRIT = 0.95;

let rows = [];
let names = "";

function build(servos) {
  const body = $("servos").tBodies[0];
  body.textContent = "";
  rows = servos.map((s, i) => {
    const cells = {
      name: el("td", { text: s.name }),
      temp: el("td", { class: "temp" }),
      load: el("td", { class: "load" }),
      volt: el("td", { class: "volt" }),
      limit: el("td", { class: "limit" }),
      errors: el("td", { class: "errors" }),
    };
    const recover = el("button", {
      type: "button",
      class: "recover link small",
      "data-needs": "lease",
      title: `Rewrite ${s.name}'s Torque Limit (only once its cause has cleared)`,
      text: "recover",
      hidden: true,
    });
    recover.addEventListener("click", () =>
      withBusy(recover, async () => {
        const r = await command(`Recover ${s.name}`, "POST", `/api/servos/${i}/recover`, { lease: true });
        if (r.ok) notify("info", `Recover sent for ${s.name}; the loop refuses it while the cause is present.`);
      }),
    );
    applyPermission(recover);
    cells.limit.append(el("span", { class: "v" }), " ", recover);
    const tr = el("tr", { "data-servo": s.name }, ...Object.values(cells));
    body.append(tr);
    return { tr, cells, recover };
  });
}

function mark(cell, level) {
  cell.classList.toggle("cell-warn", level === "warn");
  cell.classList.toggle("cell-crit", level === "crit");
}

export function updateServos(servos) {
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
    setText(cells.load, `${(s.load * 100).toFixed(1)} %`);
    mark(cells.load, has("OVERLOAD") || load >= LOAD_CRIT ? "crit" : load >= LOAD_WARN ? "warn" : "");
    setText(cells.volt, s.voltage_v.toFixed(1));
    mark(cells.volt, has("INPUT_VOLTAGE") ? "crit" : s.voltage_v < VOLT_MIN_V || s.voltage_v > VOLT_MAX_V ? "warn" : "");
    const off = s.torque_limit <= 0;
    setText(cells.limit.firstChild, off ? "0 % (shut down)" : `${(s.torque_limit * 100).toFixed(0)} %`);
    mark(cells.limit, off ? "crit" : s.torque_limit < 1 ? "warn" : "");
    recover.hidden = !off;
    setText(cells.errors, errs.length ? errs.join(", ").toLowerCase() : "—");
    mark(cells.errors, errs.length ? "crit" : "");
  });
}
