// The control lease's heartbeat, sent from this dedicated worker itself (not merely timed
// here): the page's main thread can be blocked for seconds (a long task, a slow layout
// on a busy 2-core console PC, a background tab's throttled timers) and the heartbeats
// still go out on time, because nothing here waits for the main thread.
//
// Messages in:  {start: {url, token, leaseId, periodMs, timeoutMs}} starts (or restarts)
//               the beat for that lease; {stop: true} stops it.
// Messages out: {type: "ok", leaseId, gapMs, rttMs, expiresInS, at} after each renewal
//               (gapMs: time since the previous renewal, as this worker saw it);
//               {type: "refused", leaseId, status, detail} when the server refuses the
//               lease (expired, taken over, released; the beat stops);
//               {type: "unreachable", leaseId, detail} on a network failure or a timeout
//               (the beat goes on: the lease may still be alive).
let cfg = null;
let timer = null;
let lastOkAt = null;

function schedule(delayMs) {
  if (timer !== null) clearTimeout(timer);
  timer = setTimeout(beat, Math.max(0, delayMs));
}

async function beat() {
  timer = null;
  const my = cfg;
  if (!my) return;
  const t0 = performance.now();
  try {
    const response = await fetch(my.url, {
      method: "POST",
      headers: { Accept: "application/json", Authorization: `Bearer ${my.token}`, "X-Lease": my.leaseId },
      cache: "no-store",
      signal: AbortSignal.timeout(my.timeoutMs),
    });
    const text = await response.text();
    let body = null;
    try {
      body = text ? JSON.parse(text) : null;
    } catch {
      body = text;
    }
    if (cfg !== my) return; // restarted or stopped meanwhile
    if (response.ok) {
      const now = performance.now();
      const gapMs = lastOkAt === null ? 0 : now - lastOkAt;
      lastOkAt = now;
      self.postMessage({
        type: "ok",
        leaseId: my.leaseId,
        gapMs,
        rttMs: now - t0,
        expiresInS: body && typeof body.expires_in_s === "number" ? body.expires_in_s : null,
        at: Date.now(),
      });
    } else {
      const detail = body && typeof body === "object" && typeof body.detail === "string" ? body.detail : `HTTP ${response.status}`;
      cfg = null;
      self.postMessage({ type: "refused", leaseId: my.leaseId, status: response.status, detail });
      return;
    }
  } catch (err) {
    if (cfg !== my) return;
    const detail = err && err.name === "TimeoutError" ? `no answer within ${my.timeoutMs / 1000} s` : String((err && err.message) || err);
    self.postMessage({ type: "unreachable", leaseId: my.leaseId, detail });
  }
  if (cfg === my) schedule(my.periodMs - (performance.now() - t0));
}

self.onmessage = (ev) => {
  const msg = ev.data || {};
  if (msg.stop) {
    cfg = null;
    if (timer !== null) clearTimeout(timer);
    timer = null;
    return;
  }
  if (msg.start) {
    cfg = { ...msg.start };
    lastOkAt = performance.now(); // the lease was granted just now
    schedule(cfg.periodMs);
  }
};
