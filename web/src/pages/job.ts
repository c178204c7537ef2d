import { api, getRaw, ok, type Job } from "../api/client";
import { lineChart } from "../lib/chart";
import { clear, h } from "../lib/dom";
import { MODEL_BYTES_KEYS, TRAIN_SECONDS_KEYS, curveOf, formatBytes, formatDuration, formatTime, pickNumber } from "../lib/format";
import { errorBox, growthNote, progressCell, psnrOf, stateBadge, stopReason } from "../lib/jobUi";
import { TERMINAL, watchJob } from "../lib/liveJob";
import { eventPayload } from "../lib/sse";
import { go } from "../main";
import { sharePanel } from "./shares";

const MAX_LOG = 200_000;

export async function jobPage(root: HTMLElement, [id]: string[]): Promise<() => void> {
  let job = await ok(api.GET("/api/v1/jobs/{job_id}", { params: { path: { job_id: id } } }));
  let alive = true;

  const title = h("h1", {});
  const conn = h("small", { class: "muted", "data-testid": "connection" });
  const head = h("div", { class: "card" });
  const actions = h("div", { class: "row" });
  const progressMsg = h("p", { class: "muted", "data-testid": "progress-message", "aria-live": "polite" });
  const errorSlot = h("div");
  const curve = h("div", { "data-testid": "psnr-curve" });
  const metrics = h("div");
  const warnings = h("div");
  const log = h("pre", { class: "log", "data-testid": "log", tabindex: 0, "aria-label": "Job log" });
  const actionMsg = h("p", { role: "alert", class: "error" });
  const shares = sharePanel(id);
  root.append(
    title, conn, head, progressMsg, errorSlot, actions, actionMsg, shares,
    h("div", { class: "grid2" },
      h("section", { class: "card" }, h("h2", {}, "Held-out PSNR over time"), curve),
      h("section", { class: "card" }, h("h2", {}, "Metrics"), metrics)),
    warnings,
    h("section", { class: "card" }, h("h2", {}, "Log"), log),
  );

  const act = async (what: "cancel" | "retry" | "delete") => {
    actionMsg.textContent = "";
    try {
      if (what === "delete") {
        if (!confirm("Delete this job and its artifacts?")) return;
        await ok(api.DELETE("/api/v1/jobs/{job_id}", { params: { path: { job_id: id } } }));
        go("/jobs");
        return;
      }
      const path = what === "cancel" ? "/api/v1/jobs/{job_id}/cancel" : "/api/v1/jobs/{job_id}/retry";
      const j = await ok(api.POST(path, { params: { path: { job_id: id } } }));
      render(j);
      if (what === "retry") startWatch();
    } catch (err) {
      const e = err as { code?: string; message: string };
      actionMsg.textContent = [e.code, e.message].filter(Boolean).join(": ");
    }
  };

  // Sections are rebuilt only when what they show changed, so keyboard focus survives live updates.
  const memo = new Map<HTMLElement, string>();
  const changed = (el: HTMLElement, key: unknown): boolean => {
    const k = JSON.stringify(key);
    if (memo.get(el) === k) return false;
    memo.set(el, k);
    clear(el);
    return true;
  };

  const render = (j: Job) => {
    job = j;
    title.textContent = `${j.method} · ${j.preset}`;
    if (changed(head, [j.state, j.stage, j.progress, j.eta_seconds, j.cancel_requested, j.attempts, j.worker_id, j.started_at, j.finished_at])) head.append(
      h("div", { class: "row", style: "align-items:center" }, stateBadge(j.state), h("span", { "data-testid": "stage" }, j.stage ?? ""), j.cancel_requested && !TERMINAL.has(j.state) ? h("span", { class: "warn" }, "cancel requested") : null),
      h("div", { style: "margin:8px 0" }, progressCell(j)),
      h("dl", { class: "kv" },
        h("dt", {}, "Job"), h("dd", {}, h("code", {}, j.id)),
        h("dt", {}, "Scene"), h("dd", {}, h("a", { href: `#/compare/${j.scene_id}` }, h("code", {}, j.scene_id))),
        h("dt", {}, "Attempts"), h("dd", {}, String(j.attempts)),
        h("dt", {}, "Worker"), h("dd", {}, j.worker_id ?? "–"),
        h("dt", {}, "Created"), h("dd", {}, formatTime(j.created_at)),
        h("dt", {}, "Started"), h("dd", {}, formatTime(j.started_at)),
        h("dt", {}, "Finished"), h("dd", {}, formatTime(j.finished_at))),
    );
    if (changed(errorSlot, j.error)) {
      const eb = errorBox(j);
      if (eb) errorSlot.append(eb);
    }
    if (changed(actions, [j.state, j.cancel_requested])) {
      if (!TERMINAL.has(j.state)) actions.append(h("button", { type: "button", "data-testid": "cancel", onclick: () => void act("cancel"), disabled: !!j.cancel_requested }, "Cancel"));
      if (j.state === "failed" || j.state === "canceled") actions.append(h("button", { type: "button", class: "primary", "data-testid": "retry", onclick: () => void act("retry") }, "Retry"));
      if (j.state === "succeeded" || j.state === "running") actions.append(h("a", { class: "button primary", href: `#/view/${j.id}`, "data-testid": "open-viewer" }, "Open viewer"));
      if (TERMINAL.has(j.state)) actions.append(h("button", { type: "button", "data-testid": "delete", onclick: () => void act("delete") }, "Delete"));
      actions.append(h("a", { class: "button", href: `#/compare/${j.scene_id}` }, "Compare jobs of this scene"));
      actions.append(h("button", { type: "button", "data-testid": "share", "aria-controls": "share-panel", onclick: () => { shares.hidden = !shares.hidden; } }, "Share"));
    }

    const pts = curveOf(j.metrics as Record<string, unknown>).map((p) => ({ x: p.t, y: p.psnr }));
    if (changed(curve, pts)) {
      if (pts.length) curve.append(lineChart(pts, { xLabel: "seconds", yLabel: "PSNR (dB)", formatX: (v) => formatDuration(v) }));
      else curve.append(h("p", { class: "muted" }, j.method === "sfm" ? "Structure-from-Motion jobs do not train a model." : "No held-out evaluations yet."));
    }

    const m = (j.metrics ?? {}) as Record<string, unknown>;
    if (changed(metrics, m)) {
      const rows: [string, string][] = [];
      const psnr = psnrOf(j);
      if (psnr !== null) rows.push(["PSNR", `${psnr.toFixed(2)} dB`]);
      const ts = pickNumber(m, TRAIN_SECONDS_KEYS);
      if (ts !== null) rows.push(["Train time", formatDuration(ts)]);
      const mb = pickNumber(m, MODEL_BYTES_KEYS);
      if (mb !== null) rows.push(["Model size", formatBytes(mb)]);
      const why = stopReason(m);
      if (why) rows.push(["Why it stopped", why]);
      const grew = growthNote(m);
      if (grew) rows.push(["Model growth", grew]);
      for (const [k, v] of Object.entries(m)) {
        if (k === "curve" || typeof v === "object") continue;
        if (["psnr", ...TRAIN_SECONDS_KEYS, ...MODEL_BYTES_KEYS].includes(k)) continue;
        rows.push([k, typeof v === "number" ? String(Number(v.toPrecision(6))) : String(v)]);
    }
    metrics.append(rows.length ? h("dl", { class: "kv" }, rows.flatMap(([k, v]) => [h("dt", {}, k), h("dd", {}, v)])) : h("p", { class: "muted" }, "No metrics yet."));
    }

    if (changed(warnings, j.warnings ?? []) && j.warnings?.length)
      warnings.append(h("section", { class: "card" }, h("h2", {}, "Warnings"),
        h("ul", {}, j.warnings.map((w) => h("li", { class: "warn" }, h("strong", {}, w.code), ": ", w.message, w.hint ? h("div", { class: "help" }, w.hint) : null)))));
  };

  const appendLog = (line: string) => {
    const atBottom = log.scrollTop + log.clientHeight >= log.scrollHeight - 4;
    log.textContent = (log.textContent + line + (line.endsWith("\n") ? "" : "\n")).slice(-MAX_LOG);
    if (atBottom) log.scrollTop = log.scrollHeight;
  };
  const loadLog = async () => {
    try {
      const text = await (await getRaw(`/api/v1/jobs/${encodeURIComponent(id)}/log`)).text();
      if (!alive) return;
      log.textContent = text.slice(-MAX_LOG) || "(empty)";
      log.scrollTop = log.scrollHeight;
    } catch (err) {
      log.textContent = `Log unavailable: ${(err as Error).message}`;
    }
  };

  let stop: () => void = () => {};
  const startWatch = () => {
    stop();
    stop = watchJob(job, {
      onJob: (j) => alive && render(j),
      onLog: appendLog,
      onEvent: (ev) => {
        if (ev.event !== "progress") return;
        const p = eventPayload(ev) as { stage?: string; progress?: number; message?: string } | null;
        if (p && typeof p === "object" && p.message) progressMsg.textContent = `${p.stage ?? ""} ${Math.round((p.progress ?? 0) * 100)}% · ${p.message}`;
      },
      onConnection: (c) => {
        conn.textContent = c === "live" ? "● live" : c === "done" ? "" : c;
        if (c === "done") {
          progressMsg.textContent = "";
          void loadLog();
        }
      },
    });
  };

  render(job);
  await loadLog();
  startWatch();
  return () => {
    alive = false;
    stop();
  };
}
