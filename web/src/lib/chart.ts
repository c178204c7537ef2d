// Small SVG charts: a line (PSNR vs time) and a scatter (speed/size vs accuracy).
import { s } from "./dom";

export interface XY {
  x: number;
  y: number;
  label?: string;
  short?: string; // drawn next to the point when there are few
  color?: string;
  href?: string;
}

export interface ChartOpts {
  xLabel: string;
  yLabel: string;
  width?: number;
  height?: number;
  logX?: boolean;
  formatX?: (v: number) => string;
  formatY?: (v: number) => string;
  title?: string;
}

/** "Nice" ticks covering [lo, hi]. */
export function ticks(lo: number, hi: number, n = 5): number[] {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / n;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((st) => st >= raw) ?? raw;
  const out: number[] = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Number(v.toPrecision(12)));
  return out;
}

function extent(vals: number[], pad = 0.05): [number, number] {
  let lo = Math.min(...vals);
  let hi = Math.max(...vals);
  if (!Number.isFinite(lo)) return [0, 1];
  if (hi - lo < 1e-9) {
    lo -= Math.abs(lo) * 0.1 + 1;
    hi += Math.abs(hi) * 0.1 + 1;
  }
  const p = (hi - lo) * pad;
  return [lo - p, hi + p];
}

function frame(pts: XY[], o: ChartOpts) {
  const W = o.width ?? 480;
  const H = o.height ?? 260;
  const m = { l: 52, r: 14, t: o.title ? 26 : 12, b: 40 };
  const fx = (v: number) => (o.logX ? Math.log10(Math.max(v, 1e-12)) : v);
  const [x0, x1] = extent(pts.map((p) => fx(p.x)));
  const [y0, y1] = extent(pts.map((p) => p.y));
  const X = (v: number) => m.l + ((fx(v) - x0) / (x1 - x0)) * (W - m.l - m.r);
  const Y = (v: number) => H - m.b - ((v - y0) / (y1 - y0)) * (H - m.t - m.b);
  const svg = s("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img", "aria-label": `${o.yLabel} against ${o.xLabel}` });
  if (o.title) svg.appendChild(s("text", { x: m.l, y: 16, class: "chart-title" }, o.title));
  const fmtX = o.formatX ?? ((v: number) => String(Number(v.toPrecision(3))));
  const fmtY = o.formatY ?? ((v: number) => String(Number(v.toPrecision(3))));
  const xt = o.logX
    ? ticks(x0, x1, 4).map((e) => 10 ** e)
    : ticks(x0, x1, 5);
  for (const t of xt) {
    const x = X(t);
    if (x < m.l - 1 || x > W - m.r + 1) continue;
    svg.appendChild(s("line", { x1: x, x2: x, y1: m.t, y2: H - m.b, class: "grid" }));
    svg.appendChild(s("text", { x, y: H - m.b + 14, "text-anchor": "middle", class: "tick" }, fmtX(t)));
  }
  for (const t of ticks(y0, y1, 4)) {
    const y = Y(t);
    svg.appendChild(s("line", { x1: m.l, x2: W - m.r, y1: y, y2: y, class: "grid" }));
    svg.appendChild(s("text", { x: m.l - 6, y: y + 4, "text-anchor": "end", class: "tick" }, fmtY(t)));
  }
  svg.appendChild(s("text", { x: (m.l + W - m.r) / 2, y: H - 6, "text-anchor": "middle", class: "axis-label" }, o.xLabel));
  svg.appendChild(s("text", { x: 12, y: (m.t + H - m.b) / 2, "text-anchor": "middle", class: "axis-label", transform: `rotate(-90 12 ${(m.t + H - m.b) / 2})` }, o.yLabel));
  return { svg, X, Y };
}

export function lineChart(pts: XY[], o: ChartOpts): SVGElement {
  const { svg, X, Y } = frame(pts.length ? pts : [{ x: 0, y: 0 }, { x: 1, y: 1 }], o);
  if (pts.length) {
    svg.appendChild(s("polyline", { points: pts.map((p) => `${X(p.x).toFixed(1)},${Y(p.y).toFixed(1)}`).join(" "), class: "line" }));
    const last = pts[pts.length - 1];
    svg.appendChild(s("circle", { cx: X(last.x), cy: Y(last.y), r: 3, class: "dot" }));
  }
  return svg;
}

export function scatterChart(pts: XY[], o: ChartOpts): SVGElement {
  const { svg, X, Y } = frame(pts.length ? pts : [{ x: 1, y: 0 }, { x: 10, y: 1 }], o);
  const labelled = pts.length <= 12;
  for (const p of pts) {
    if (labelled && p.short) svg.appendChild(s("text", { x: X(p.x) + 7, y: Y(p.y) - 6, class: "tick point-label" }, p.short));
    const c = s("circle", { cx: X(p.x), cy: Y(p.y), r: 5, class: "point", fill: p.color ?? "currentColor" });
    c.appendChild(s("title", {}, p.label ?? `${p.x}, ${p.y}`));
    if (p.href) {
      const a = s("a", { href: p.href });
      a.appendChild(c);
      svg.appendChild(a);
    } else svg.appendChild(c);
  }
  return svg;
}
