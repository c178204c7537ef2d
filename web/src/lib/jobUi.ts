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

const STOP_REASONS: Record<string, string> = {
  plateau: "held-out PSNR stopped improving (plateau)",
  budget: "the time budget ran out",
  max_steps: "the step limit was reached",
  refined: "the refinement window after growth stopped ended",
};

/** Why training ended, in words (the trainer's `stopped_because`). */
export function stopReason(m: Record<string, unknown>): string | null {
  const s = m.stopped_because;
  return typeof s === "string" ? STOP_REASONS[s] ?? s : null;
}

/** How the model's size was decided (gaussians: `sizing` and `growth`). */
export function growthNote(m: Record<string, unknown>): string | null {
  const g = m.growth as { stopped?: string; n?: number; gain_db?: number; refine_until?: number; window?: number } | undefined;
  const sz = m.sizing as { from?: string; budget?: number; by_points?: number; views?: number; seconds?: number } | undefined;
  if (!g || !sz) return null;
  const from = { sfm_points: "SfM points", pixels_per_view: "pixels per view", max_gaussians: "max_gaussians option", max_budget: "the preset's ceiling" }[sz.from ?? ""]
    ?? (sz.from === "views" ? `${sz.views} views` : sz.from);
  // a scene with SfM points that auto sized by its pixels instead: say what the points alone would have given
  const over = sz.by_points ? `, more than the SfM points' ${sz.by_points.toLocaleString("en-US")}` : "";
  const cap = `ceiling ${sz.budget?.toLocaleString("en-US")} (from ${from}${over})`;
  const sh = m.sh_pruning as { from?: number; to?: number; cost_db?: number; mode?: string; share?: number;
    rows?: number; of?: number; sparse_cost_db?: number } | undefined;
  const refine = g.refine_until ? `; refined until ${Math.round(g.refine_until)} s` : "";
  // sparse SH: the bands stay on the gaussians that hold most of the view-dependent colour, the rest are flat
  const bands = sh?.mode === "sparse" && sh.rows !== undefined && sh.of
    ? `; SH degree ${sh.to} on ${sh.rows.toLocaleString("en-US")} of ${sh.of.toLocaleString("en-US")} gaussians `
      + `(${Math.round((sh.share ?? 0) * 100)} % of the view-dependent colour; dropping them elsewhere cost `
      + `${sh.sparse_cost_db?.toFixed(2)} dB held-out)`
    : sh && sh.to !== undefined && sh.to < (sh.from ?? 0)
      ? `; SH degree ${sh.from} → ${sh.to} (the dropped bands cost ${sh.cost_db?.toFixed(2)} dB held-out)`
      : "";
  const init = m.init as { from?: string; points?: number } | undefined;
  const start = init?.from === "triangulated"
    ? `started from ${init.points?.toLocaleString("en-US")} points triangulated from the known poses; `
    : init?.from === "random" ? `started from ${init.points?.toLocaleString("en-US")} random points; ` : "";
  let note = `grew on schedule; ${cap}`;
  const rounds = (g.window ?? 1) > 1 ? `the last ${g.window} rounds gained` : "a round gained";
  if (g.stopped === "psnr") note = `growth stopped at ${g.n?.toLocaleString("en-US")}: ${rounds} only ${g.gain_db?.toFixed(2)} dB; ${cap}`;
  else if (g.stopped === "budget") note = `grew to the ${cap}`;
  // a time budget sized from the views (seconds_per_view)
  const time = sz.seconds ? `; ${Math.round(sz.seconds)} s of training sized from the views` : "";
  return start + note + refine + time + bands;
}
