import type { Job } from "../api/client";
import { MODEL_BYTES_KEYS, PSNR_KEYS, TRAIN_SECONDS_KEYS, pickNumber } from "./format";

export interface ComparePoint {
  job: Job;
  psnr: number;
  seconds: number | null;
  bytes: number | null;
}

export function comparePoints(jobs: Job[]): ComparePoint[] {
  return jobs.flatMap((job) => {
    const m = (job.metrics ?? {}) as Record<string, unknown>;
    const psnr = pickNumber(m, PSNR_KEYS);
    if (psnr === null) return [];
    return [{ job, psnr, seconds: pickNumber(m, TRAIN_SECONDS_KEYS), bytes: pickNumber(m, MODEL_BYTES_KEYS) }];
  });
}
