// A small scrolling line plot on a <canvas>: a time window of samples, auto-scaled y from 0 (the
// plotted quantities are magnitudes, ranges and heights), optional second y axis on the right.
// Samples are pushed as they arrive; draw() is cheap enough to call on every animation frame,
// and does nothing when no sample came since the last one.

const AXIS_COLOUR = "#8a93a6";
const GRID_COLOUR = "#2a303c";
const FONT = "11px system-ui, sans-serif";
const PAD = { left: 44, right: 44, top: 8, bottom: 18 };

export class LinePlot {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{series: {name: string, colour: string, axis?: "left"|"right"}[],
   *          windowS?: number, rightRange?: [number, number], minTop?: number}} options
   *   windowS: seconds shown; rightRange: fixed range of the right axis (e.g. [-1, 1] for Ω);
   *   minTop: the smallest top of the left axis, so noise near zero is not magnified.
   */
  constructor(canvas, { series, windowS = 20, rightRange = null, minTop = 0.1 }) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.series = series;
    this.windowS = windowS;
    this.rightRange = rightRange;
    this.minTop = minTop;
    this.t = [];
    this.values = series.map(() => []);
    this.dirty = true;
  }

  /** One sample per series at time tS (seconds); null for a missing value (a gap). */
  push(tS, values) {
    this.t.push(tS);
    values.forEach((v, i) => this.values[i].push(Number.isFinite(v) ? v : null));
    const cutoff = tS - this.windowS;
    let drop = 0;
    while (drop < this.t.length && this.t[drop] < cutoff) drop++;
    if (drop > 0) {
      this.t.splice(0, drop);
      this.values.forEach((vs) => vs.splice(0, drop));
    }
    this.dirty = true;
  }

  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    const { canvas, ctx } = this;
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (w === 0 || h === 0) return;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    ctx.font = FONT;

    const x0 = PAD.left, x1 = w - PAD.right, y0 = PAD.top, y1 = h - PAD.bottom;
    const tEnd = this.t.length ? this.t[this.t.length - 1] : 0;
    const tStart = tEnd - this.windowS;
    const xOf = (t) => x0 + ((t - tStart) / this.windowS) * (x1 - x0);

    const left = this._range("left");
    const right = this.rightRange ?? this._range("right");
    this._grid(left, right, { x0, x1, y0, y1 });

    ctx.lineWidth = 1.5;
    this.series.forEach((s, i) => {
      const [lo, hi] = s.axis === "right" ? right : left;
      const yOf = (v) => y1 - ((v - lo) / (hi - lo)) * (y1 - y0);
      ctx.strokeStyle = s.colour;
      ctx.beginPath();
      let pen = false;
      this.values[i].forEach((v, k) => {
        if (v === null) { pen = false; return; }
        const x = xOf(this.t[k]), y = yOf(Math.min(Math.max(v, lo), hi));
        if (pen) ctx.lineTo(x, y); else ctx.moveTo(x, y);
        pen = true;
      });
      ctx.stroke();
    });
    this._legend(x0 + 6, y0 + 12);
  }

  /** [lo, hi] of the series on one axis: from 0 (or the lowest value below it) to the highest
   * value plus 10 %, at least minTop high. */
  _range(axis) {
    let lo = 0, hi = this.minTop / 1.1;
    this.series.forEach((s, i) => {
      if ((s.axis ?? "left") !== axis) return;
      for (const v of this.values[i]) {
        if (v === null) continue;
        if (v < lo) lo = v;
        if (v > hi) hi = v;
      }
    });
    return [lo * 1.1, hi * 1.1];
  }

  _grid(left, right, { x0, x1, y0, y1 }) {
    const { ctx } = this;
    ctx.strokeStyle = GRID_COLOUR;
    ctx.fillStyle = AXIS_COLOUR;
    ctx.lineWidth = 1;
    const ticks = 4;
    const hasRight = this.series.some((s) => s.axis === "right");
    for (let k = 0; k <= ticks; k++) {
      const y = y1 - (k / ticks) * (y1 - y0);
      ctx.beginPath();
      ctx.moveTo(x0, y);
      ctx.lineTo(x1, y);
      ctx.stroke();
      ctx.textAlign = "right";
      ctx.fillText(format(left[0] + (k / ticks) * (left[1] - left[0])), x0 - 4, y + 4);
      if (hasRight) {
        ctx.textAlign = "left";
        ctx.fillText(format(right[0] + (k / ticks) * (right[1] - right[0])), x1 + 4, y + 4);
      }
    }
    ctx.textAlign = "center";
    for (let s = 0; s <= this.windowS; s += this.windowS / 4) {
      const x = x0 + (s / this.windowS) * (x1 - x0);
      ctx.fillText(s === this.windowS ? "now" : `-${this.windowS - s}s`, x, y1 + 14);
    }
  }

  _legend(x, y) {
    const { ctx } = this;
    ctx.textAlign = "left";
    this.series.forEach((s) => {
      ctx.fillStyle = s.colour;
      ctx.fillRect(x, y - 8, 10, 3);
      ctx.fillText(s.name + (s.axis === "right" ? " (right)" : ""), x + 14, y - 3);
      x += ctx.measureText(s.name).width + (s.axis === "right" ? 62 : 28);
    });
  }
}

function format(v) {
  const a = Math.abs(v);
  if (a >= 100) return v.toFixed(0);
  if (a >= 10) return v.toFixed(1);
  return v.toFixed(2);
}
