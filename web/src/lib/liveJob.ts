// Follows one job live: SSE events (resuming with Last-Event-ID) plus a throttled re-read of the job,
// so the view is right whatever the event payloads carry. Falls back to polling if SSE is unavailable.
import { api, authHeaders, ok, type Job } from "../api/client";
import { SseClient, eventPayload, type SseEvent } from "./sse";

export const TERMINAL = new Set(["succeeded", "failed", "canceled"]);

export interface LiveJobHandlers {
  onJob: (job: Job) => void;
  onLog?: (line: string) => void;
  onEvent?: (ev: SseEvent) => void;
  onConnection?: (state: "live" | "reconnecting" | "polling" | "done") => void;
}

function looksLikeJob(v: unknown): v is Job {
  return !!v && typeof v === "object" && "id" in v && "state" in v && "scene_id" in v;
}

/** Applies an event payload (a whole job, or some of its fields) to the job. */
export function applyEvent(job: Job, ev: SseEvent): { job: Job; log?: string } {
  const p = eventPayload(ev);
  if (looksLikeJob(p)) return { job: p };
  if (typeof p !== "object" || p === null) return { job, log: ev.event === "log" ? String(p) : undefined };
  const o = p as Record<string, unknown>;
  const inner = looksLikeJob(o.job) ? o.job : null;
  if (inner) return { job: inner };
  const next: Job = { ...job };
  // `progress` events carry the stage's own fraction; the job's overall progress comes with `job` snapshots.
  for (const k of ["state", "stage", ...(ev.event === "progress" ? [] : ["progress"]), "eta_seconds", "error", "warnings", "attempts", "cancel_requested", "started_at", "finished_at", "worker_id"]) {
    if (k in o) (next as Record<string, unknown>)[k] = o[k];
  }
  if (o.metrics && typeof o.metrics === "object") next.metrics = { ...(job.metrics ?? {}), ...(o.metrics as object) };
  if (ev.event === "warning" && o.code) next.warnings = [...(job.warnings ?? []), o as unknown as NonNullable<Job["warnings"]>[number]];
  let log: string | undefined;
  if (ev.event === "log") log = String(o.message ?? o.line ?? o.text ?? ev.data);
  else if (ev.event === "warning" && o.message) log = `warning ${String(o.code ?? "")}: ${String(o.message)}`;
  else if (ev.event === "stage" && o.stage) log = `stage ${String(o.stage)}`;
  return { job: next, log };
}

export function watchJob(initial: Job, h: LiveJobHandlers): () => void {
  let job = initial;
  let closed = false;
  let refetchTimer: ReturnType<typeof setTimeout> | null = null;
  let pollTimer: ReturnType<typeof setInterval> | null = null;
  let lastRefetch = 0;

  const refetch = async () => {
    refetchTimer = null;
    lastRefetch = Date.now();
    try {
      const j = await ok(api.GET("/api/v1/jobs/{job_id}", { params: { path: { job_id: job.id } } }));
      if (closed) return;
      set(j);
    } catch {
      /* next event or poll retries */
    }
  };
  const scheduleRefetch = (soon = false) => {
    if (refetchTimer || closed) return;
    const wait = soon ? 50 : Math.max(0, 1000 - (Date.now() - lastRefetch));
    refetchTimer = setTimeout(() => void refetch(), wait);
  };
  const set = (j: Job) => {
    job = j;
    h.onJob(j);
    if (TERMINAL.has(j.state)) stop("done");
  };
  const stop = (state: "done") => {
    if (closed) return;
    closed = true;
    sse.close();
    if (pollTimer) clearInterval(pollTimer);
    if (refetchTimer) clearTimeout(refetchTimer);
    h.onConnection?.(state);
  };

  const sse = new SseClient(`/api/v1/jobs/${encodeURIComponent(initial.id)}/events`, {
    headers: authHeaders,
    onOpen: () => h.onConnection?.("live"),
    onEvent: (ev) => {
      h.onEvent?.(ev);
      const { job: next, log } = applyEvent(job, ev);
      if (log !== undefined) h.onLog?.(log);
      const stateChanged = next.state !== job.state;
      job = next;
      h.onJob(next);
      if (stateChanged || TERMINAL.has(next.state) || ev.event === "end") scheduleRefetch(true);
      else if (ev.event !== "log") scheduleRefetch();
    },
    onError: (_err, fatal) => {
      if (closed) return;
      if (fatal) {
        h.onConnection?.("polling");
        pollTimer ??= setInterval(() => void refetch(), 2000);
      } else {
        h.onConnection?.("reconnecting");
        scheduleRefetch(true);
      }
    },
  });
  if (TERMINAL.has(initial.state)) {
    closed = true;
    h.onConnection?.("done");
  } else sse.start();
  return () => {
    closed = true;
    sse.close();
    if (pollTimer) clearInterval(pollTimer);
    if (refetchTimer) clearTimeout(refetchTimer);
  };
}
