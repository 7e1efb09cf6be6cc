// REST client: the bearer token, the X-Lease header, and readable errors.
//
// Every failed call throws an ApiError whose message is the server's `detail`
// (a string for the console's own errors, a list for pydantic's 422 validation
// errors, which is flattened into "field: reason; ...").

const TOKEN_KEY = "roboship.token";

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

/** The operator-readable text of an error body. */
export function formatDetail(body, status, statusText = "") {
  if (body && typeof body === "object" && "detail" in body) {
    const d = body.detail;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) {
      return d
        .map((e) => {
          const loc = Array.isArray(e.loc) ? e.loc.filter((p) => p !== "body").join(".") : "";
          const msg = e.msg || JSON.stringify(e);
          return loc ? `${loc}: ${msg}` : msg;
        })
        .join("; ");
    }
    return JSON.stringify(d);
  }
  if (typeof body === "string" && body) return body;
  return `HTTP ${status}${statusText ? " " + statusText : ""}`;
}

/** Session state: the token (sessionStorage) and the control lease (memory only). */
export class Session extends EventTarget {
  constructor() {
    super();
    this.token = null;
    this.leaseId = null;
    this.leaseTtlS = 5;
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
