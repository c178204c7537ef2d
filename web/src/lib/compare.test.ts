import { describe, expect, it } from "vitest";
import type { Job } from "../api/client";
import { ticks } from "./chart";
import { comparePoints } from "./compare";
import { curveOf, formatBytes, formatDuration } from "./format";

const job = (id: string, metrics: Record<string, unknown>): Job => ({
  id, scene_id: "s", method: "gaussians", preset: "preview", state: "succeeded", progress: 1, attempts: 1, created_at: "", metrics,
});

describe("compare points", () => {
  it("takes jobs with a PSNR, with train seconds and model bytes when known", () => {
    const pts = comparePoints([
      job("a", { psnr: 23.5, train_seconds: 80, model_bytes: 409454 }),
      job("b", { psnr: 25 }),
      job("c", { train_seconds: 10 }),
    ]);
    expect(pts.map((p) => [p.job.id, p.psnr, p.seconds, p.bytes])).toEqual([["a", 23.5, 80, 409454], ["b", 25, null, null]]);
  });
});

describe("chart helpers", () => {
  it("nice ticks cover the range", () => {
    expect(ticks(0, 10, 5)).toEqual([0, 2, 4, 6, 8, 10]);
    expect(ticks(17.3, 23.9, 4)).toEqual([18, 20, 22]);
    expect(ticks(1, 1)).toEqual([1]);
  });
  it("curve points sorted by time, junk dropped", () => {
    expect(curveOf({ curve: [{ t: 2, psnr: 20, step: 5 }, { t: 1, psnr: 18 }, { t: "x", psnr: 1 }, null] })).toEqual([{ t: 1, psnr: 18 }, { t: 2, psnr: 20, step: 5 }]);
    expect(curveOf({})).toEqual([]);
  });
  it("formats bytes and durations", () => {
    expect(formatBytes(409454)).toBe("400 KB");
    expect(formatBytes(1536)).toBe("1.5 KB");
    expect(formatDuration(80)).toBe("1m 20s");
    expect(formatDuration(3725)).toBe("1h 02m");
    expect(formatDuration(null)).toBe("–");
  });
});
