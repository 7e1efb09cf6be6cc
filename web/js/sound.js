// Alarm tones with WebAudio (no audio files). Browsers only allow audio after a
// user gesture, so the context is created on the first click or key press.

let ctx = null;
let muted = false;

function unlock() {
  if (ctx) {
    if (ctx.state === "suspended") ctx.resume().catch(() => {});
    return;
  }
  const AudioCtx = window.AudioContext || window.webkitAudioContext;
  if (!AudioCtx) return;
  try {
    ctx = new AudioCtx();
  } catch {
    ctx = null;
  }
}

export function initSound() {
  window.addEventListener("pointerdown", unlock, { capture: true });
  window.addEventListener("keydown", unlock, { capture: true });
}

export function setMuted(value) {
  muted = Boolean(value);
}

export function isMuted() {
  return muted;
}

/** Whether a tone can be played now (a gesture happened and not muted). */
export function soundReady() {
  return Boolean(ctx) && ctx.state === "running" && !muted;
}

function tone(freqHz, startS, durS, gain) {
  const osc = ctx.createOscillator();
  const amp = ctx.createGain();
  osc.type = "square";
  osc.frequency.value = freqHz;
  const t0 = ctx.currentTime + startS;
  amp.gain.setValueAtTime(0, t0);
  amp.gain.linearRampToValueAtTime(gain, t0 + 0.01);
  amp.gain.setValueAtTime(gain, t0 + durS - 0.03);
  amp.gain.linearRampToValueAtTime(0, t0 + durS);
  osc.connect(amp).connect(ctx.destination);
  osc.start(t0);
  osc.stop(t0 + durS + 0.02);
}

/** Play the tone of a severity: critical = three high-low pairs, warning = two beeps. */
export function playAlarm(severity) {
  if (muted || !ctx) return;
  if (ctx.state === "suspended") ctx.resume().catch(() => {});
  if (severity === "critical") {
    for (let i = 0; i < 3; i++) {
      tone(988, i * 0.5, 0.2, 0.12);
      tone(740, i * 0.5 + 0.22, 0.2, 0.12);
    }
  } else if (severity === "warning") {
    tone(660, 0, 0.18, 0.09);
    tone(660, 0.3, 0.18, 0.09);
  }
}
