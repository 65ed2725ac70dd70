// The per-frame confidence plot on a <canvas>: x = frame number (0..frames_total-1), y = confidence 0..1;
// failed frames are red crosses at the bottom. `points` is a Map n -> confidence | null (failed).
export function drawConfidence(canvas, points, total) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height, left = 34, right = 8, top = 8, bottom = 22;
  ctx.clearRect(0, 0, w, h);
  ctx.font = "11px sans-serif";
  ctx.strokeStyle = "#ccc"; ctx.fillStyle = "#666"; ctx.lineWidth = 1;
  for (const v of [0, 0.5, 1]) {
    const y = top + (1 - v) * (h - top - bottom);
    ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(w - right, y); ctx.stroke();
    ctx.fillText(v.toFixed(1), 4, y + 4);
  }
  const n = Math.max(total || 0, 1);
  const x = (i) => left + (n === 1 ? 0.5 : i / (n - 1)) * (w - left - right);
  const y = (c) => top + (1 - c) * (h - top - bottom);
  ctx.fillText("frame 0", left, h - 6);
  if (n > 1) ctx.fillText(String(n - 1), w - right - 20, h - 6);
  const done = [...points].filter(([, c]) => c !== null && c !== undefined).sort((a, b) => a[0] - b[0]);
  ctx.strokeStyle = "#1e88e5"; ctx.lineWidth = 2; ctx.beginPath();
  done.forEach(([i, c], k) => (k ? ctx.lineTo(x(i), y(c)) : ctx.moveTo(x(i), y(c))));
  ctx.stroke();
  ctx.fillStyle = "#1e88e5";
  for (const [i, c] of done) { ctx.beginPath(); ctx.arc(x(i), y(c), 3, 0, 2 * Math.PI); ctx.fill(); }
  ctx.strokeStyle = "#e53935";
  for (const [i, c] of points) {
    if (c !== null && c !== undefined) continue;
    const px = x(i), py = y(0);
    ctx.beginPath(); ctx.moveTo(px - 4, py - 4); ctx.lineTo(px + 4, py + 4);
    ctx.moveTo(px + 4, py - 4); ctx.lineTo(px - 4, py + 4); ctx.stroke();
  }
  canvas.dataset.points = String(done.length);
}
