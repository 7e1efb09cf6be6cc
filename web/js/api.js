// REST client: the bearer token, the X-Lease header, and readable errors.
//
// Every failed call throws an ApiError whose message is the server's error in words.
// Errors are RFC 9457 problem details (application/problem+json): `detail` is a
// sentence; a 422 of validation also lists its problems in `errors`
// ([{loc, msg, type}]), which is flattened into "field: reason; ..." with the field
// names in words. `field` and `extra` stay on the ApiError's `body`.

const TOKEN_KEY = "roboship.token";

/**
 * How long a call that the server answers only after planning may take [ms]: a setpoint,
 * a path preview, a mission (every point checked, by carriage stop), where to stand. The
 * planner spends a CPU budget, so on a busy machine its answer comes late but right; a
 * page that gave up sooner would say "not confirmed" of a setpoint the server then
 * accepts. The server's answer, not the page's patience, decides (docs/server.md).
 */
export const PLANNING_TIMEOUT_MS = 60000;

export class ApiError extends Error {
  /**
   * @param {number} status HTTP status (0 for a network failure).
   * @param {string} detail Text for the operator.
   * @param {any} body Parsed response body, if any.
   */
  constructor(status, detail, body = null) {
    super(detail);
    this.name = "ApiError";
    this.status = status;
    this.detail = detail;
    this.body = body;
  }
}

/** Words for the request fields the server may name (its schemas use unit suffixes). */
const FIELD_WORDS = {
  u_m: "u",
  v_m: "v",
  wall: "wall",
  p_world_m: "point",
  normal: "normal",
  proposal_id: "proposal",
  dwell_s: "dwell time",
  torque_limit_nm: "torque limit",
  holder: "holder name",
};
const JOINTS = ["J1", "J2", "J3", "J4", "J5", "J6", "J7"];

/** One field path of a validation error in words: ["body", "u_m"] → "u". */
export function fieldWords(loc) {
  const parts = (Array.isArray(loc) ? loc : [loc]).filter((p) => p !== "body" && p !== "query");
  const words = [];
  for (let i = 0; i < parts.length; i++) {
    const p = parts[i];
    if (typeof p === "number") {
      const prev = parts[i - 1];
      words.push(prev === "points" ? `point ${p + 1}` : /torque|limit|gain|_nm$/.test(String(prev)) ? `(${JOINTS[p] || p + 1})` : `#${p + 1}`);
      continue;
    }
    words.push(FIELD_WORDS[p] ?? String(p).replace(/_(m|nm|rad|s|n|deg|hz|c|v)$/, "").replaceAll("_", " "));
  }
  return words.join(" ").replace(/\s+\(/g, " (");
}

/** Field names written inside a message ("needs u_m and v_m") in words. */
export function inWords(text) {
  return String(text)
    .replace(/^Value error, /, "")
    .replace(/\b(u_m|v_m|p_world_m|proposal_id|dwell_s|torque_limit_nm)\b/g, (name) => FIELD_WORDS[name]);
}

/** A list of validation problems ([{loc, msg}]) in words: "u: should be a finite number". */
function problemsInWords(list) {
  return list
    .map((e) => {
      const loc = Array.isArray(e.loc) ? fieldWords(e.loc) : "";
      const msg = inWords(e.msg || JSON.stringify(e)).replace(/^Input should be /, "should be ");
      return loc ? `${loc}: ${msg}` : msg;
    })
    .join("; ");
}

/** The operator-readable text of an error body (a problem: `errors` if listed, else `detail`). */
export function formatDetail(body, status, statusText = "") {
  if (body && typeof body === "object" && Array.isArray(body.errors) && body.errors.length) {
    return problemsInWords(body.errors);
  }
  if (body && typeof body === "object" && "detail" in body) {
    const d = body.detail;
    if (typeof d === "string") return inWords(d);
    if (Array.isArray(d)) return problemsInWords(d); // an older console's 422
    return JSON.stringify(d);
  }
  if (typeof body === "string" && body) return body;
  return status ? `the server answered ${status}${statusText ? " " + statusText : ""}` : "no answer";
}

/** Session state: the token (sessionStorage) and the control lease (memory only). */
export class Session extends EventTarget {
  constructor() {
    super();
    this.token = null;
    this.leaseId = null;
    this.leaseTtlS = 10;
    try {
      this.token = sessionStorage.getItem(TOKEN_KEY);
    } catch {
      this.token = null;
    }
  }

  /** Read `#token=...` from the address bar, keep it, and strip it from the URL. */
  adoptTokenFromFragment() {
    const hash = window.location.hash.replace(/^#/, "");
    if (!hash) return false;
    const params = new URLSearchParams(hash);
    const token = params.get("token");
    if (token === null) return false;
    params.delete("token");
    const rest = params.toString();
    const url = window.location.pathname + window.location.search + (rest ? "#" + rest : "");
    window.history.replaceState(null, "", url);
    if (token) this.setToken(token);
    return Boolean(token);
  }

  hasToken() {
    return Boolean(this.token);
  }

  hasLease() {
    return Boolean(this.token && this.leaseId);
  }

  setToken(token) {
    this.token = token;
    try {
      sessionStorage.setItem(TOKEN_KEY, token);
    } catch {
      /* private mode: keep it in memory */
    }
    this._changed();
  }

  clearToken() {
    this.token = null;
    this.leaseId = null;
    try {
      sessionStorage.removeItem(TOKEN_KEY);
    } catch {
      /* ignore */
    }
    this._changed();
  }

  setLease(leaseId, ttlS) {
    this.leaseId = leaseId;
    if (typeof ttlS === "number" && ttlS > 0) this.leaseTtlS = ttlS;
    this._changed();
  }

  clearLease() {
    if (this.leaseId === null) return;
    this.leaseId = null;
    this._changed();
  }

  _changed() {
    this.dispatchEvent(new Event("change"));
  }
}

export class Api {
  /** @param {Session} session */
  constructor(session) {
    this.session = session;
  }

  /**
   * One call. Returns the parsed JSON body (or null).
   * @param {string} method
   * @param {string} path e.g. "/api/setpoint"
   * @param {{json?: any, lease?: boolean, auth?: boolean, keepalive?: boolean}} [opts]
   */
  async request(method, path, opts = {}) {
    const { json, lease = false, auth = true, keepalive = false, timeoutMs = 10000 } = opts;
    const headers = { Accept: "application/json" };
    if (auth && this.session.token) headers.Authorization = `Bearer ${this.session.token}`;
    if (lease && this.session.leaseId) headers["X-Lease"] = this.session.leaseId;
    // No request waits forever: a stalled server or network is reported, not hidden.
    const init = { method, headers, cache: "no-store", keepalive, signal: AbortSignal.timeout(timeoutMs) };
    if (json !== undefined) {
      headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(json);
    }
    let response;
    try {
      response = await fetch(path, init);
    } catch (err) {
      if (err && err.name === "TimeoutError") {
        throw new ApiError(0, `${method} ${path}: no answer within ${timeoutMs / 1000} s; not confirmed, try again`);
      }
      throw new ApiError(0, `${method} ${path}: the server is unreachable (${err.message || err})`);
    }
    const text = await response.text();
    let body = null;
    if (text) {
      try {
        body = JSON.parse(text);
      } catch {
        body = text;
      }
    }
    if (!response.ok) {
      throw new ApiError(response.status, formatDetail(body, response.status, response.statusText), body);
    }
    return body;
  }

  get(path) {
    return this.request("GET", path, { auth: false });
  }
}
