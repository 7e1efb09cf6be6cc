// The state WebSocket (/ws/state) with reconnection and a staleness watchdog.
//
// Events: "frame" (detail = the parsed snapshot), "status" (detail = {connected, text}).

const BACKOFF_MIN_MS = 500;
const BACKOFF_MAX_MS = 10000;
const STALE_MS = 3000;

export class StateSocket extends EventTarget {
  constructor(path = "/ws/state") {
    const proto = window.location.protocol === "https:" ? "wss:" : "ws:";
    super();
    this.url = `${proto}//${window.location.host}${path}`;
    this.ws = null;
    this.attempt = 0;
    this.lastFrameAt = 0;
    this.retryTimer = null;
    this.connected = false;
    window.setInterval(() => this._watchdog(), 1000);
  }

  start() {
    this._connect();
  }

  _status(connected, text) {
    this.connected = connected;
    this.dispatchEvent(new CustomEvent("status", { detail: { connected, text } }));
  }

  _connect() {
    this.retryTimer = null;
    this._status(false, this.attempt ? `reconnecting (try ${this.attempt + 1})…` : "connecting…");
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch (err) {
      this._scheduleRetry(String(err));
      return;
    }
    this.ws = ws;
    ws.addEventListener("open", () => {
      this.attempt = 0;
      this.lastFrameAt = performance.now();
      this._status(true, "connected");
    });
    ws.addEventListener("message", (ev) => {
      let frame;
      try {
        frame = JSON.parse(ev.data);
      } catch {
        return;
      }
      this.lastFrameAt = performance.now();
      if (!this.connected) this._status(true, "connected");
      this.dispatchEvent(new CustomEvent("frame", { detail: frame }));
    });
    ws.addEventListener("close", (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      const why = ev.code === 1008 ? "refused (origin)" : `closed (${ev.code})`;
      this._scheduleRetry(why);
    });
    ws.addEventListener("error", () => {
      /* a close event follows */
    });
  }

  _scheduleRetry(why) {
    if (this.retryTimer !== null) return;
    const delay = Math.min(BACKOFF_MAX_MS, BACKOFF_MIN_MS * 2 ** this.attempt);
    const jittered = delay * (0.75 + Math.random() * 0.5);
    this.attempt += 1;
    this._status(false, `disconnected: ${why}; retry in ${(jittered / 1000).toFixed(1)} s`);
    this.retryTimer = window.setTimeout(() => this._connect(), jittered);
  }

  _watchdog() {
    if (!this.ws || this.ws.readyState !== WebSocket.OPEN) return;
    if (performance.now() - this.lastFrameAt > STALE_MS) {
      // Open but silent: the server or the network is stuck; start over.
      const ws = this.ws;
      this.ws = null;
      try {
        ws.close();
      } catch {
        /* ignore */
      }
      this._scheduleRetry("no frames for 3 s");
    }
  }
}
