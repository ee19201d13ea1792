"""The dashboard's plots: inline SVG drawn by a few small functions (no library, no CDN).

Every chart is an ``<svg class="plot" data-plot=NAME>`` scaled to its container's width; series
with ``null`` values break into separate segments; points and bars carry ``<title>`` tooltips.
"""

CHARTS_JS = r"""
const SVGNS = "http://www.w3.org/2000/svg";
const PALETTE = {left: "#e8731a", right: "#1f8fcf", head: "#5a4fcf", pass: "#2f9e44", fail: "#d6336c",
                 published: "#2f9e44", qc_failed: "#d6336c", failed: "#a61e4d", queued: "#868e96",
                 band: "rgba(214,51,108,0.15)", mask: "rgba(134,142,150,0.22)", grid: "#e9ecef", axis: "#868e96"};

function sv(tag, attrs, ...kids) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) if (v !== null && v !== undefined) e.setAttribute(k, v);
  for (const c of kids.flat()) if (c !== null && c !== undefined && c !== false)
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function niceTicks(lo, hi, n) {
  if (!isFinite(lo) || !isFinite(hi)) return [];
  if (hi === lo) { hi = lo + 1; lo = lo - 1; }
  const raw = (hi - lo) / Math.max(1, n || 5);
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 2.5, 5, 10].map(m => m * mag).find(s => s >= raw) || raw;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(+v.toPrecision(12));
  return out;
}

// Tick labels with as many decimals as their step needs (1.0035, 1.004, 1.0045 — not 1.004 thrice).
function tickFormat(ticks) {
  if (ticks.length < 2) return v => fmtNum(v);
  const step = Math.abs(ticks[1] - ticks[0]);
  let d = 0;
  while (d < 8 && Math.abs(Math.round(step * 10 ** d) - step * 10 ** d) > 1e-6 * 10 ** d) d++;
  const big = Math.max(...ticks.map(Math.abs)) >= 1e5;
  return v => big ? v.toExponential(1) : v.toFixed(d);
}

function fmtNum(v, digits) {
  if (v === null || v === undefined || !isFinite(v)) return "–";
  const a = Math.abs(v);
  if (digits !== undefined) return v.toFixed(digits);
  if (a !== 0 && (a < 1e-3 || a >= 1e5)) return v.toExponential(2);
  return (+v.toPrecision(4)).toString();
}

function extent(arrays, pad) {
  let lo = Infinity, hi = -Infinity;
  for (const a of arrays) for (const v of a) if (v !== null && isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (lo === Infinity) return [0, 1];
  if (lo === hi) { lo -= 0.5 * (Math.abs(lo) || 1) * 0.1 || 0.5; hi += 0.5 * (Math.abs(hi) || 1) * 0.1 || 0.5; }
  const p = (hi - lo) * (pad || 0);
  return [lo - p, hi + p];
}

// The frame of a chart: axes, grid, ticks and labels; returns {svg, g, x(), y()}.
function frame(o) {
  const W = o.width || 480, H = o.height || 210, m = {l: o.ml || 54, r: 14, t: o.legend ? 26 : 12, b: 36};
  const [x0, x1] = o.xdom, [y0, y1] = o.ydom;
  const x = v => m.l + (v - x0) / ((x1 - x0) || 1) * (W - m.l - m.r);
  const y = v => H - m.b - (v - y0) / ((y1 - y0) || 1) * (H - m.t - m.b);
  const svg = sv("svg", {class: "plot", "data-plot": o.name, viewBox: `0 0 ${W} ${H}`, role: "img",
                         "aria-label": o.title || o.name, preserveAspectRatio: "xMidYMid meet"});
  if (o.title) svg.append(sv("title", {}, o.title));
  const grid = sv("g", {class: "grid"});
  const yt = o.noY ? [] : niceTicks(y0, y1, 4), yf = tickFormat(yt);
  for (const t of yt) {
    grid.append(sv("line", {x1: m.l, x2: W - m.r, y1: y(t), y2: y(t), stroke: PALETTE.grid}));
    grid.append(sv("text", {x: m.l - 6, y: y(t) + 4, "text-anchor": "end", class: "tick"}, yf(t)));
  }
  const xt = o.categories ? [] : niceTicks(x0, x1, 6), xf = tickFormat(xt);
  for (const t of xt) {
    grid.append(sv("line", {x1: x(t), x2: x(t), y1: H - m.b, y2: H - m.b + 4, stroke: PALETTE.axis}));
    grid.append(sv("text", {x: x(t), y: H - m.b + 16, "text-anchor": "middle", class: "tick"}, xf(t)));
  }
  svg.append(grid);
  svg.append(sv("line", {x1: m.l, x2: W - m.r, y1: H - m.b, y2: H - m.b, stroke: PALETTE.axis}));
  svg.append(sv("line", {x1: m.l, x2: m.l, y1: m.t, y2: H - m.b, stroke: PALETTE.axis}));
  if (o.xlabel) svg.append(sv("text", {x: (m.l + W - m.r) / 2, y: H - 4, "text-anchor": "middle", class: "label"}, o.xlabel));
  if (o.ylabel) svg.append(sv("text", {x: 12, y: (m.t + H - m.b) / 2, "text-anchor": "middle", class: "label",
                                       transform: `rotate(-90 12 ${(m.t + H - m.b) / 2})`}, o.ylabel));
  const g = sv("g", {});
  svg.append(g);
  if (o.legend) {
    let lx = m.l;
    for (const [name, color] of o.legend) {
      svg.append(sv("rect", {x: lx, y: 8, width: 10, height: 10, fill: color, rx: 2}));
      const t = sv("text", {x: lx + 14, y: 17, class: "legend"}, name);
      svg.append(t);
      lx += 22 + 7 * String(name).length;
    }
  }
  return {svg, g, x, y, m, W, H};
}

function segments(xs, ys) {
  const out = [];
  let cur = [];
  for (let i = 0; i < xs.length; i++) {
    if (ys[i] === null || xs[i] === null || !isFinite(ys[i])) { if (cur.length) out.push(cur); cur = []; }
    else cur.push([xs[i], ys[i]]);
  }
  if (cur.length) out.push(cur);
  return out;
}

// Time series: o.series [{name, color, x, y}], o.bands [{x0, x1, color, label}],
// o.marks [{x, color, label}], o.hlines [{y, label, color}].
function lineChart(o) {
  const xs = o.series.map(s => s.x), ys = o.series.map(s => s.y);
  const ydom = o.ydom || extent(ys.concat((o.hlines || []).map(h => [h.y])), 0.08);
  const f = frame({...o, xdom: o.xdom || extent(xs, 0), ydom, legend: o.series.length > 1 || o.legendAlways
                   ? o.series.map(s => [s.name, s.color]).concat(o.legendExtra || []) : null});
  for (const b of o.bands || []) {
    const x0 = f.x(b.x0), x1 = Math.max(f.x(b.x1), x0 + 2);
    f.g.append(sv("rect", {x: x0, y: f.m.t, width: x1 - x0, height: f.H - f.m.t - f.m.b, fill: b.color || PALETTE.band,
                           class: "band", "data-kind": b.kind || "band"}, sv("title", {}, b.label || "")));
  }
  for (const h of o.hlines || []) {
    f.g.append(sv("line", {x1: f.m.l, x2: f.W - f.m.r, y1: f.y(h.y), y2: f.y(h.y), stroke: h.color || "#495057",
                           "stroke-dasharray": "4 3"}));
    if (h.label) f.g.append(sv("text", {x: f.W - f.m.r - 4, y: f.y(h.y) - 4, "text-anchor": "end", class: "tick"}, h.label));
  }
  for (const s of o.series) {
    for (const seg of segments(s.x, s.y)) {
      const pts = seg.map(([a, b]) => `${f.x(a).toFixed(1)},${f.y(b).toFixed(1)}`).join(" ");
      if (seg.length === 1) f.g.append(sv("circle", {cx: f.x(seg[0][0]), cy: f.y(seg[0][1]), r: 2, fill: s.color}));
      else f.g.append(sv("polyline", {points: pts, fill: "none", stroke: s.color, "stroke-width": 1.6,
                                      "data-series": s.name}));
    }
  }
  for (const k of o.marks || []) {
    f.g.append(sv("path", {d: `M${f.x(k.x)},${f.m.t + 2} l-5,-8 h10 z`, fill: k.color || PALETTE.fail, class: "mark"},
                  sv("title", {}, k.label || "")));
    f.g.append(sv("line", {x1: f.x(k.x), x2: f.x(k.x), y1: f.m.t, y2: f.H - f.m.b, stroke: k.color || PALETTE.fail,
                           "stroke-width": 1, "stroke-dasharray": "2 2"}));
  }
  return f.svg;
}

// A path in the plane with equal axes (the head's top view): o.x, o.y, o.color.
function pathChart(o) {
  let [x0, x1] = extent([o.x], 0.08), [y0, y1] = extent([o.y], 0.08);
  const W = o.width || 440, H = o.height || 300;
  const sx = (x1 - x0) / (W - 68), sy = (y1 - y0) / (H - 48);
  if (sx > sy) { const c = (y0 + y1) / 2, h = sx * (H - 48) / 2; y0 = c - h; y1 = c + h; }
  else { const c = (x0 + x1) / 2, h = sy * (W - 68) / 2; x0 = c - h; x1 = c + h; }
  const f = frame({...o, width: W, height: H, xdom: [x0, x1], ydom: [y0, y1],
                   legend: [["start", PALETTE.pass], ["end", PALETTE.fail]]});
  for (const seg of segments(o.x, o.y)) {
    f.g.append(sv("polyline", {points: seg.map(([a, b]) => `${f.x(a).toFixed(1)},${f.y(b).toFixed(1)}`).join(" "),
                               fill: "none", stroke: o.color || PALETTE.head, "stroke-width": 1.8, "data-series": "path"}));
  }
  const first = o.x.findIndex(v => v !== null), last = o.x.length - 1 - [...o.x].reverse().findIndex(v => v !== null);
  if (first >= 0) {
    f.g.append(sv("circle", {cx: f.x(o.x[first]), cy: f.y(o.y[first]), r: 4, fill: PALETTE.pass}));
    f.g.append(sv("circle", {cx: f.x(o.x[last]), cy: f.y(o.y[last]), r: 4, fill: PALETTE.fail}));
  }
  return f.svg;
}

// Values with a 1-sigma bar each around a reference band: o.items [{label, value, sigma, note}],
// o.band [lo, hi] (the accepted range), o.ref.
function errorBarChart(o) {
  const vals = [];
  for (const it of o.items) if (it.value !== null) vals.push(it.value - (it.sigma || 0), it.value + (it.sigma || 0));
  const ydom = extent([vals, o.band || [], [o.ref]], 0.15);
  const n = o.items.length;
  const f = frame({...o, xdom: [0, n], ydom, categories: true});
  if (o.band) f.g.append(sv("rect", {x: f.m.l, width: f.W - f.m.l - f.m.r, y: f.y(o.band[1]),
                                     height: Math.max(1, f.y(o.band[0]) - f.y(o.band[1])),
                                     fill: "rgba(47,158,68,0.12)", class: "band"},
                            sv("title", {}, `accepted: ${fmtNum(o.band[0])} – ${fmtNum(o.band[1])}`)));
  if (o.ref !== undefined) f.g.append(sv("line", {x1: f.m.l, x2: f.W - f.m.r, y1: f.y(o.ref), y2: f.y(o.ref),
                                                  stroke: "#495057", "stroke-dasharray": "4 3"}));
  o.items.forEach((it, i) => {
    const cx = f.x(i + 0.5);
    f.g.append(sv("text", {x: cx, y: f.H - f.m.b + 16, "text-anchor": "middle", class: "tick"}, it.label));
    if (it.value === null) {
      f.g.append(sv("text", {x: cx, y: f.H - f.m.b - 8, "text-anchor": "middle", class: "note"},
                    it.note || "no estimate"));
      return;
    }
    const color = it.color || PALETTE.head;
    if (it.sigma) {
      const a = f.y(it.value - it.sigma), b = f.y(it.value + it.sigma);
      f.g.append(sv("line", {x1: cx, x2: cx, y1: a, y2: b, stroke: color, "stroke-width": 2}));
      f.g.append(sv("line", {x1: cx - 8, x2: cx + 8, y1: a, y2: a, stroke: color, "stroke-width": 2}));
      f.g.append(sv("line", {x1: cx - 8, x2: cx + 8, y1: b, y2: b, stroke: color, "stroke-width": 2}));
    }
    f.g.append(sv("circle", {cx, cy: f.y(it.value), r: 5, fill: color, class: "point"},
                  sv("title", {}, `${it.label}: ${fmtNum(it.value)}${it.sigma ? " ± " + fmtNum(it.sigma) : ""}${it.note ? " (" + it.note + ")" : ""}`)));
    f.g.append(sv("text", {x: cx + 10, y: f.y(it.value) - 6, class: "tick"},
                  fmtNum(it.value) + (it.sigma ? " ± " + fmtNum(it.sigma) : "")));
  });
  return f.svg;
}

// Grouped bars: o.categories [label], o.groups [{name, color, values}].
function barChart(o) {
  const all = o.groups.flatMap(g => g.values);
  const ydom = [0, Math.max(1, ...all.filter(v => v !== null && isFinite(v))) * 1.1];
  const n = Math.max(1, o.categories.length);
  const f = frame({...o, xdom: [0, n], ydom, categories: true,
                   legend: o.groups.length > 1 ? o.groups.map(g => [g.name, g.color]) : null});
  const every = Math.ceil(n / 12);
  const slot = f.x(1) - f.x(0), bw = Math.min(slot * 0.8, 36 * o.groups.length) / o.groups.length;
  const pad = (slot - bw * o.groups.length) / 2;
  o.categories.forEach((c, i) => {
    if (i % every === 0) f.g.append(sv("text", {x: f.x(i + 0.5), y: f.H - f.m.b + 16, "text-anchor": "middle", class: "tick"}, c));
    o.groups.forEach((g, k) => {
      const v = g.values[i];
      if (v === null || v === undefined || !isFinite(v)) return;
      const x = f.x(i) + pad + k * bw;
      f.g.append(sv("rect", {x, width: Math.max(1, bw - 1), y: f.y(v), height: Math.max(0, f.y(0) - f.y(v)),
                             fill: g.color, class: "bar"}, sv("title", {}, `${c} · ${g.name}: ${fmtNum(v)}`)));
    });
  });
  return f.svg;
}

// A histogram: o.edges (n+1), o.counts (n).
function histogramChart(o) {
  const ydom = [0, Math.max(1, ...o.counts) * 1.1];
  const f = frame({...o, xdom: [o.edges[0], o.edges[o.edges.length - 1]], ydom});
  o.counts.forEach((c, i) => {
    const a = f.x(o.edges[i]), b = f.x(o.edges[i + 1]);
    f.g.append(sv("rect", {x: a + 0.5, width: Math.max(1, b - a - 1), y: f.y(c), height: f.y(0) - f.y(c),
                           fill: o.color || PALETTE.head, class: "bar"},
                  sv("title", {}, `${fmtNum(o.edges[i])} – ${fmtNum(o.edges[i + 1])}: ${c}`)));
  });
  for (const h of o.vlines || []) f.g.append(sv("line", {x1: f.x(h), x2: f.x(h), y1: f.m.t, y2: f.H - f.m.b,
                                                         stroke: "#495057", "stroke-dasharray": "4 3"}));
  return f.svg;
}

// Stage timeline: o.rows [{name, queued, start, end, status}] in seconds from o.t0.
function ganttChart(o) {
  const W = o.width || 520, rowH = 18, H = 30 + rowH * o.rows.length + 20;
  const ends = o.rows.flatMap(r => [r.start, r.end, r.queued]).filter(v => v !== null && isFinite(v));
  const x1 = Math.max(1e-3, ...ends);
  const f = frame({name: o.name, title: o.title, width: W, height: H, xdom: [0, x1 * 1.02], ydom: [0, 1], ml: 84,
                   xlabel: "seconds since commit", noY: true});
  o.rows.forEach((r, i) => {
    const y = f.m.t + 4 + i * rowH;
    f.g.append(sv("text", {x: f.m.l - 6, y: y + 12, "text-anchor": "end", class: "tick"}, r.name));
    if (r.queued !== null && r.start !== null && r.start > r.queued)
      f.g.append(sv("rect", {x: f.x(r.queued), y: y + 5, width: Math.max(1, f.x(r.start) - f.x(r.queued)), height: 4,
                             fill: "#ced4da"}, sv("title", {}, `${r.name} waited ${fmtNum(r.start - r.queued)} s`)));
    if (r.start !== null) {
      const end = r.end !== null ? r.end : x1;
      f.g.append(sv("rect", {x: f.x(r.start), y: y + 1, width: Math.max(2, f.x(end) - f.x(r.start)), height: 12, rx: 2,
                             fill: PALETTE[r.status] || (r.status === "succeeded" ? PALETTE.pass : r.status === "running" ? PALETTE.right : PALETTE.queued),
                             class: "bar"}, sv("title", {}, `${r.name}: ${fmtNum(end - r.start)} s (${r.status})`)));
    }
  });
  return f.svg;
}
"""
