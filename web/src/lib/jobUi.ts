import type { Job } from "../api/client";
import { h } from "./dom";
import { PSNR_KEYS, formatDuration, pickNumber } from "./format";

export function stateBadge(state: string): HTMLElement {
  return h("span", { class: `state state-${state}`, "data-testid": "state" }, state);
}

export function progressCell(job: Job): HTMLElement {
  const pct = Math.round((job.progress ?? 0) * 100);
  const eta = job.state === "running" && job.eta_seconds !== null && job.eta_seconds !== undefined ? ` · ETA ${formatDuration(job.eta_seconds)}` : "";
  return h(
    "div",
    { class: "bar" },
    h("progress", { max: 1, value: job.progress ?? 0, "aria-label": `Progress ${pct}%`, "data-testid": "progress" }),
    h("span", { "data-testid": "progress-text" }, `${pct}%${eta}`),
  );
}

export function psnrOf(job: Job): number | null {
  return pickNumber(job.metrics as Record<string, unknown> | undefined, PSNR_KEYS);
}

export function errorBox(job: Job): HTMLElement | null {
  if (!job.error) return null;
  return h(
    "div",
    { class: "card error", role: "alert", "data-testid": "job-error" },
    h("strong", { "data-testid": "error-code" }, job.error.code),
    ": ",
    job.error.message,
    job.error.hint ? h("p", { class: "help" }, "Hint: ", job.error.hint) : null,
  );
}
