import { describe, expect, it } from "vitest";
import type { Job } from "../api/client";
import { applyEvent } from "./liveJob";

const job: Job = { id: "j1", scene_id: "s1", method: "sfm", preset: "balanced", state: "queued", progress: 0, attempts: 0, created_at: "2026-01-01T00:00:00Z" };

describe("applyEvent", () => {
  it("replaces the job with a snapshot", () => {
    const snap = { ...job, state: "running", progress: 0.4, stage: "sfm" };
    expect(applyEvent(job, { event: "job", data: JSON.stringify(snap) }).job).toEqual(snap);
  });
  it("merges stage and metrics, keeps overall progress on stage-progress events, and yields log lines", () => {
    const a = applyEvent(job, { event: "stage", data: '{"stage": "train"}' });
    expect(a.job.stage).toBe("train");
    expect(a.log).toBe("stage train");
    const b = applyEvent({ ...job, progress: 0.5 }, { event: "progress", data: '{"stage": "train", "progress": 0.1, "metrics": {"psnr": 20}}' });
    expect(b.job.progress).toBe(0.5);
    expect(b.job.metrics).toEqual({ psnr: 20 });
    expect(applyEvent(job, { event: "log", data: '{"message": "hello"}' }).log).toBe("hello");
    expect(applyEvent(job, { event: "state", data: '{"state": "failed", "error": {"code": "TOO_FEW_IMAGES", "message": "m"}}' }).job.error?.code).toBe("TOO_FEW_IMAGES");
  });
});
