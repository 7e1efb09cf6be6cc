// A dedicated worker that only ticks: timers in a background tab are throttled hard
// (to once a minute after a few minutes), workers much less, so the lease heartbeat
// is driven from here. Messages: {period_ms} starts/changes the tick, {stop: true} stops.
let timer = null;
self.onmessage = (ev) => {
  const msg = ev.data || {};
  if (timer !== null) clearInterval(timer);
  timer = null;
  if (msg.stop) return;
  timer = setInterval(() => self.postMessage("tick"), Math.max(200, msg.period_ms || 1000));
};
