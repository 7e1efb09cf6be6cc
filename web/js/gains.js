// Gains panel: GET /api/gains into a form, PUT /api/gains with the server's validation.

import { api, applyPermission, command, el, withBusy } from "./app.js";
import { notify } from "./messages.js";

const $ = (id) => document.getElementById(id);
const STAGES = [
  ["free", "free (approach / integrate)"],
  ["compliant", "compliant (latched)"],
];

function numInput(path, value, title) {
  return el("input", {
    type: "number",
    step: "any",
    "data-path": path,
    value: String(value),
    title,
    "aria-label": title,
  });
}

function vectorRow(label, path, values, unit) {
  return el(
    "tr",
    {},
    el("th", { text: label, title: unit }),
    ...values.map((v, i) => el("td", {}, numInput(`${path}.${i}`, v, `${label} ${i + 1} [${unit}]`))),
  );
}

function scalarRow(label, path, value, unit) {
  return el(
    "tr",
    {},
    el("th", { text: `${label} [${unit}]` }),
    el("td", { colspan: "6" }, numInput(path, value, `${label} [${unit}]`)),
  );
}

function render(g) {
  const form = $("gains");
  form.textContent = "";
  const mode = el("select", { "data-path": "mode", "aria-label": "controller mode" });
  for (const m of ["improved", "seed"]) mode.append(el("option", { value: m, text: m }));
  mode.value = g.mode;
  const check = (path, label, on) => {
    const box = el("input", { type: "checkbox", "data-path": path });
    box.checked = Boolean(on);
    return el("label", {}, box, label);
  };
  form.append(
    el(
      "div",
      { class: "flags" },
      el("label", {}, "mode ", mode),
      check("integral_enabled", "integral", g.integral_enabled),
      check("gravity_compensation", "gravity compensation", g.gravity_compensation),
    ),
  );
  const table = el("table", { class: "grid compact" });
  const head = el("tr", {}, el("th", { text: "" }), ...[1, 2, 3, 4, 5, 6].map((i) => el("th", { text: String(i) })));
  table.append(el("thead", {}, head));
  const body = el("tbody");
  for (const [key, label] of STAGES) {
    const s = g[key];
    body.append(el("tr", {}, el("th", { colspan: "7", class: "stage-head", text: label })));
    body.append(scalarRow("K_t", `${key}.k_t_n_m`, s.k_t_n_m, "N/m"));
    body.append(scalarRow("K_o", `${key}.k_o_nm_rad`, s.k_o_nm_rad, "N·m/rad"));
    body.append(vectorRow("damping", `${key}.damping_nm_s_rad`, s.damping_nm_s_rad, "N·m·s/rad"));
    body.append(vectorRow("integral", `${key}.integral`, s.integral, "integral gain"));
  }
  body.append(el("tr", {}, el("th", { colspan: "7", class: "stage-head", text: "limits" })));
  body.append(vectorRow("torque limit", "torque_limit_nm", g.torque_limit_nm, "N·m"));
  table.append(body);
  form.append(table);
}

/** The form as a GainsModel body (numbers that do not parse are sent as null: the server names them). */
function collect() {
  const out = { free: {}, compliant: {} };
  const set = (path, value) => {
    const parts = path.split(".");
    let node = out;
    for (let i = 0; i < parts.length - 1; i++) {
      const key = parts[i];
      const nextIsIndex = /^\d+$/.test(parts[i + 1]);
      if (node[key] === undefined) node[key] = nextIsIndex ? [] : {};
      node = node[key];
    }
    const last = parts[parts.length - 1];
    node[/^\d+$/.test(last) ? Number(last) : last] = value;
  };
  $("gains")
    .querySelectorAll("[data-path]")
    .forEach((input) => {
      let value;
      if (input.type === "checkbox") value = input.checked;
      else if (input.tagName === "SELECT") value = input.value;
      else {
        const v = Number.parseFloat(input.value);
        value = Number.isFinite(v) ? v : null;
      }
      set(input.dataset.path, value);
    });
  return out;
}

async function load(quiet = false) {
  try {
    const g = await api.get("/api/gains");
    render(g);
    $("gains-error").hidden = true;
    if (!quiet) notify("info", "Gains reloaded from the console.");
  } catch (err) {
    notify("error", `Cannot read the gains: ${err.detail || err}`);
  }
}

export function initGains() {
  const apply = $("gains-apply");
  apply.dataset.needs = "lease";
  applyPermission(apply);
  $("gains-reload").addEventListener("click", () => load());
  apply.addEventListener("click", () =>
    withBusy(apply, async () => {
      const r = await command("Gains", "PUT", "/api/gains", { json: collect(), lease: true });
      const box = $("gains-error");
      if (r.ok) {
        render(r.body);
        box.hidden = true;
        notify("ok", "Gains applied between two control ticks.");
      } else {
        box.textContent = r.error.detail;
        box.hidden = false;
      }
    }),
  );
  load(true);
}
