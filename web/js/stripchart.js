// A small canvas strip chart: a sliding time window, autoscaled y axis,
// horizontal threshold lines, gaps where a value is missing (null / NaN),
// and an HTML legend with the latest value of each series.

const AXIS = "#93a1b0";
const GRID = "#223040";

/** 1-2-5 tick step for a span and a wanted tick count. */
function niceStep(span, count) {
  const raw = span / Math.max(count, 1);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const norm = raw / mag;
  const nice = norm < 1.5 ? 1 : norm < 3.5 ? 2 : norm < 7.5 ? 5 : 10;
  return nice * mag;
}

function fmt(value, decimals) {
  if (value === null || value === undefined || !Number.isFinite(value)) return "—";
  return value.toFixed(decimals);
}

export class StripChart {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{
   *   series: {label: string, color: string, dash?: number[]}[],
   *   windowS?: number,
   *   thresholds?: {value: number, label: string, color: string}[],
   *   unit?: string,
   *   decimals?: number,
   *   minSpan?: number,
   *   includeZero?: boolean,
   *   legend?: HTMLElement|null,
   * }} options
   */
  constructor(canvas, options) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.windowS = options.windowS ?? 60;
    this.thresholds = options.thresholds ?? [];
    this.unit = options.unit ?? "";
    this.decimals = options.decimals ?? 2;
    this.minSpan = options.minSpan ?? 1e-3;
    this.includeZero = options.includeZero ?? false;
    this.legend = options.legend ?? null;
    this.t = [];
    this.values = [];
    this.dirty = true;
    this.setSeries(options.series);
  }

  /** Replace the series (clears the data). */
  setSeries(series) {
    this.series = series;
    this.clear();
    this._buildLegend();
  }

  clear() {
    this.t = [];
    this.values = this.series.map(() => []);
    this.dirty = true;
  }

  /**
   * Append one sample.
   * @param {number} t Time [s] (monotonic within a session; a step back clears the chart).
   * @param {(number|null)[]} values One per series.
   */
  push(t, values) {
    const n = this.t.length;
    if (n && t < this.t[n - 1] - 1e-9) this.clear();
    this.t.push(t);
    for (let i = 0; i < this.series.length; i++) {
      const v = values[i];
      this.values[i].push(v === null || v === undefined || !Number.isFinite(v) ? NaN : v);
    }
    // Keep one window plus a little; trim in chunks so pushes stay O(1) on average.
    const cutoff = t - this.windowS * 1.05;
    if (this.t.length > 64 && this.t[32] < cutoff) {
      let k = 0;
      while (k < this.t.length && this.t[k] < cutoff) k++;
      this.t.splice(0, k);
      for (const arr of this.values) arr.splice(0, k);
    }
    this.dirty = true;
  }

  _buildLegend() {
    if (!this.legend) return;
    this.legend.textContent = "";
    this.legendValues = [];
    for (const s of this.series) {
      const item = document.createElement("span");
      item.className = "item";
      const sw = document.createElement("span");
      sw.className = "swatch";
      sw.style.background = s.color;
      const label = document.createElement("span");
      label.textContent = s.label;
      const val = document.createElement("span");
      val.className = "val";
      val.textContent = "—";
      item.append(sw, label, val);
      this.legend.append(item);
      this.legendValues.push(val);
    }
    for (const th of this.thresholds) {
      const item = document.createElement("span");
      item.className = "item";
      const sw = document.createElement("span");
      sw.className = "swatch dash";
      sw.style.color = th.color;
      const label = document.createElement("span");
      label.textContent = th.label;
      item.append(sw, label);
      this.legend.append(item);
    }
  }

  /** Latest value of series i (NaN if none). */
  latest(i) {
    const arr = this.values[i];
    return arr && arr.length ? arr[arr.length - 1] : NaN;
  }

  /** Redraw if something changed or the canvas was resized. */
  draw() {
    const canvas = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const cssW = canvas.clientWidth;
    const cssH = canvas.clientHeight;
    if (cssW === 0 || cssH === 0) return;
    const w = Math.round(cssW * dpr);
    const h = Math.round(cssH * dpr);
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
      this.dirty = true;
    }
    if (!this.dirty) return;
    this.dirty = false;
    const ctx = this.ctx;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, cssW, cssH);

    const padL = 46;
    const padR = 8;
    const padT = 6;
    const padB = 18;
    const plotW = cssW - padL - padR;
    const plotH = cssH - padT - padB;
    const n = this.t.length;
    const tEnd = n ? this.t[n - 1] : 0;
    const tStart = tEnd - this.windowS;

    // y range from the visible data and the thresholds
    let lo = Infinity;
    let hi = -Infinity;
    let first = 0;
    while (first < n && this.t[first] < tStart) first++;
    for (const arr of this.values) {
      for (let k = first; k < n; k++) {
        const v = arr[k];
        if (v < lo) lo = v;
        if (v > hi) hi = v;
      }
    }
    for (const th of this.thresholds) {
      if (th.value < lo) lo = th.value;
      if (th.value > hi) hi = th.value;
    }
    if (this.includeZero) {
      lo = Math.min(lo, 0);
      hi = Math.max(hi, 0);
    }
    if (!Number.isFinite(lo) || !Number.isFinite(hi)) {
      lo = 0;
      hi = 1;
    }
    if (hi - lo < this.minSpan) {
      const mid = (hi + lo) / 2;
      lo = mid - this.minSpan / 2;
      hi = mid + this.minSpan / 2;
    }
    const pad = (hi - lo) * 0.08;
    lo -= pad;
    hi += pad;
    const y = (v) => padT + plotH - ((v - lo) / (hi - lo)) * plotH;
    const x = (t) => padL + ((t - tStart) / this.windowS) * plotW;

    // grid and axes
    ctx.font = "11px system-ui, sans-serif";
    ctx.lineWidth = 1;
    const step = niceStep(hi - lo, Math.max(2, Math.floor(plotH / 28)));
    const stepDecimals = Math.max(0, -Math.floor(Math.log10(step)));
    ctx.fillStyle = AXIS;
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (let v = Math.ceil(lo / step) * step; v <= hi; v += step) {
      const yy = Math.round(y(v)) + 0.5;
      ctx.strokeStyle = Math.abs(v) < step / 1e6 ? "#3a4a5c" : GRID;
      ctx.beginPath();
      ctx.moveTo(padL, yy);
      ctx.lineTo(padL + plotW, yy);
      ctx.stroke();
      ctx.fillText(Math.abs(v) < step / 1e6 ? "0" : v.toFixed(stepDecimals), padL - 5, yy);
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    const tick = plotW < 320 ? 20 : 10;
    for (let s = 0; s <= this.windowS; s += tick) {
      const xx = Math.round(x(tEnd - s)) + 0.5;
      ctx.strokeStyle = GRID;
      ctx.beginPath();
      ctx.moveTo(xx, padT);
      ctx.lineTo(xx, padT + plotH);
      ctx.stroke();
      ctx.fillText(s === 0 ? "now" : `-${s}s`, Math.min(Math.max(xx, padL + 10), padL + plotW - 12), padT + plotH + 3);
    }

    // thresholds
    for (const th of this.thresholds) {
      const yy = Math.round(y(th.value)) + 0.5;
      ctx.save();
      ctx.strokeStyle = th.color;
      ctx.setLineDash([6, 4]);
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      ctx.moveTo(padL, yy);
      ctx.lineTo(padL + plotW, yy);
      ctx.stroke();
      ctx.restore();
      ctx.fillStyle = th.color;
      ctx.textAlign = "left";
      ctx.textBaseline = "bottom";
      ctx.fillText(th.label, padL + 4, yy - 1);
    }

    // series
    ctx.save();
    ctx.beginPath();
    ctx.rect(padL, padT, plotW, plotH);
    ctx.clip();
    ctx.lineWidth = 1.6;
    ctx.lineJoin = "round";
    this.series.forEach((s, i) => {
      const arr = this.values[i];
      ctx.strokeStyle = s.color;
      ctx.setLineDash(s.dash ?? []);
      ctx.beginPath();
      let pen = false;
      for (let k = Math.max(first - 1, 0); k < n; k++) {
        const v = arr[k];
        if (Number.isNaN(v)) {
          pen = false;
          continue;
        }
        const xx = x(this.t[k]);
        const yy = y(v);
        if (pen) ctx.lineTo(xx, yy);
        else ctx.moveTo(xx, yy);
        pen = true;
      }
      ctx.stroke();
    });
    ctx.restore();

    ctx.strokeStyle = "#3a4a5c";
    ctx.strokeRect(padL + 0.5, padT + 0.5, plotW - 1, plotH - 1);

    if (this.legendValues) {
      this.series.forEach((_, i) => {
        const v = this.latest(i);
        this.legendValues[i].textContent = `${fmt(v, this.decimals)}${Number.isFinite(v) && this.unit ? " " + this.unit : ""}`;
      });
    }
  }
}
