// Small line charts on a canvas: time on x, one or more series on y (NaN leaves a gap).

const COLOURS = ["#c62828", "#1565c0", "#ef9a9a", "#90caf9"];

/** Draw ``series`` ({label, values, dashed}) over ``times`` (s); ``cursor``: a time to mark. */
export function drawChart(canvas, times, series, { cursor = null, unit = "" } = {}) {
  const ctx = canvas.getContext("2d");
  const { width, height } = canvas;
  const pad = { left: 44, right: 8, top: 8, bottom: 34 };
  ctx.clearRect(0, 0, width, height);
  ctx.fillStyle = "#ffffff";
  ctx.fillRect(0, 0, width, height);
  const finite = series.flatMap((s) => s.values).filter(Number.isFinite);
  if (times.length < 1 || finite.length < 1) return;
  let [low, high] = [Math.min(...finite), Math.max(...finite)];
  if (high - low < 1e-6) [low, high] = [low - 1, high + 1];
  const [t0, t1] = [times[0], Math.max(times[times.length - 1], times[0] + 1e-3)];
  const x = (t) => pad.left + ((t - t0) / (t1 - t0)) * (width - pad.left - pad.right);
  const y = (v) => pad.top + (1 - (v - low) / (high - low)) * (height - pad.top - pad.bottom);
  ctx.strokeStyle = "#757575";
  ctx.lineWidth = 1;
  ctx.strokeRect(pad.left, pad.top, width - pad.left - pad.right, height - pad.top - pad.bottom);
  ctx.fillStyle = "#212121";
  ctx.font = "11px sans-serif";
  ctx.fillText(`${high.toFixed(2)}${unit}`, 2, pad.top + 10);
  ctx.fillText(`${low.toFixed(2)}${unit}`, 2, height - pad.bottom);
  ctx.fillText(`${t0.toFixed(1)} s`, pad.left, height - pad.bottom + 12);
  ctx.fillText(`${t1.toFixed(1)} s`, width - pad.right - 40, height - pad.bottom + 12);
  series.forEach((s, k) => {
    ctx.strokeStyle = COLOURS[k % COLOURS.length];
    ctx.setLineDash(s.dashed ? [4, 4] : []);
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    let drawing = false;
    s.values.forEach((v, i) => {
      if (!Number.isFinite(v)) {
        drawing = false;
        return;
      }
      if (drawing) ctx.lineTo(x(times[i]), y(v));
      else ctx.moveTo(x(times[i]), y(v));
      drawing = true;
    });
    ctx.stroke();
    ctx.setLineDash([]);
    const legendX = pad.left + k * 110;
    ctx.fillStyle = COLOURS[k % COLOURS.length];
    ctx.fillRect(legendX, height - 12, 12, 3);
    ctx.fillStyle = "#212121";
    ctx.fillText(s.label, legendX + 16, height - 8);
  });
  if (cursor !== null) {
    ctx.strokeStyle = "#212121";
    ctx.beginPath();
    ctx.moveTo(x(cursor), pad.top);
    ctx.lineTo(x(cursor), height - pad.bottom);
    ctx.stroke();
  }
}

/** Vertical bars (``values`` in [0, max]) with their labels, for per-policy summaries. */
export function drawBars(canvas, labels, values, { max = 1, format = (v) => v.toFixed(2) } = {}) {
  const ctx = canvas.getContext("2d");
  const { width, height } = canvas;
  ctx.fillStyle = "#ffffff";
  ctx.fillRect(0, 0, width, height);
  const slot = (width - 20) / Math.max(labels.length, 1);
  ctx.font = "12px sans-serif";
  labels.forEach((label, i) => {
    const h = (Math.max(0, Math.min(values[i], max)) / max) * (height - 50);
    ctx.fillStyle = COLOURS[1];
    ctx.fillRect(10 + i * slot + slot * 0.2, height - 30 - h, slot * 0.6, h);
    ctx.fillStyle = "#212121";
    ctx.fillText(format(values[i]), 10 + i * slot + slot * 0.2, height - 34 - h);
    ctx.fillText(label, 10 + i * slot + slot * 0.1, height - 12);
  });
}
