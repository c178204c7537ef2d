export function formatBytes(n: number | null | undefined): string {
  if (n === null || n === undefined || !Number.isFinite(n)) return "–";
  const units = ["B", "KB", "MB", "GB", "TB"];
  let v = n;
  let i = 0;
  while (v >= 1024 && i < units.length - 1) {
    v /= 1024;
    i++;
  }
  return `${i === 0 ? v.toFixed(0) : v < 10 ? v.toFixed(1) : v.toFixed(0)} ${units[i]}`;
}

export function formatDuration(sec: number | null | undefined): string {
  if (sec === null || sec === undefined || !Number.isFinite(sec) || sec < 0) return "–";
  const s = Math.round(sec);
  if (s < 60) return `${s}s`;
  const m = Math.floor(s / 60);
  if (m < 60) return `${m}m ${String(s % 60).padStart(2, "0")}s`;
  return `${Math.floor(m / 60)}h ${String(m % 60).padStart(2, "0")}m`;
}

export function formatTime(iso: string | null | undefined): string {
  if (!iso) return "–";
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? iso : d.toLocaleString();
}

/** A finite number from the first of `keys` present in `obj`. */
export function pickNumber(obj: Record<string, unknown> | null | undefined, keys: string[]): number | null {
  if (!obj) return null;
  for (const k of keys) {
    const v = obj[k];
    if (typeof v === "number" && Number.isFinite(v)) return v;
  }
  return null;
}

export const PSNR_KEYS = ["psnr", "mean_psnr", "psnr_mean", "test_psnr"];
export const TRAIN_SECONDS_KEYS = ["train_seconds", "training_seconds", "seconds"];
export const MODEL_BYTES_KEYS = ["model_bytes", "bytes"];

export interface CurvePoint {
  t: number;
  step?: number;
  psnr: number;
}

export function curveOf(metrics: Record<string, unknown> | null | undefined): CurvePoint[] {
  const c = metrics?.curve;
  if (!Array.isArray(c)) return [];
  return c
    .filter((p): p is CurvePoint => !!p && typeof p === "object" && Number.isFinite((p as CurvePoint).t) && Number.isFinite((p as CurvePoint).psnr))
    .sort((a, b) => a.t - b.t);
}
