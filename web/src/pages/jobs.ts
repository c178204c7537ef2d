import { api, getInfo, ok, type Job, type Scene } from "../api/client";
import { clear, h } from "../lib/dom";
import { formatDuration, formatTime } from "../lib/format";
import { progressCell, psnrOf, stateBadge } from "../lib/jobUi";
import { TERMINAL, watchJob } from "../lib/liveJob";

const MAX_LIVE = 3; // each is a long-lived connection; browsers allow ~6 per host over HTTP/1.1

export async function jobsPage(root: HTMLElement): Promise<() => void> {
  const q = new URLSearchParams(location.hash.split("?")[1] ?? "");
  const sceneFilter = q.get("scene") ?? undefined;
  const tbody = h("tbody");
  const empty = h("p", { class: "muted" });
  const ops = h("section", { "aria-labelledby": "ops-title", hidden: true, "data-testid": "operators" });
  root.append(
    h("h1", {}, "Jobs"),
    sceneFilter ? h("p", {}, "Scene ", h("code", {}, sceneFilter), " · ", h("a", { href: "#/jobs" }, "all jobs")) : "",
    h("div", { class: "card table-wrap" },
      h("table", { "data-testid": "jobs-table" },
        h("thead", {}, h("tr", {},
          h("th", { class: "hide-narrow" }, "Job"), h("th", { class: "hide-narrow" }, "Scene"), h("th", {}, "Method"), h("th", {}, "State"),
          h("th", { class: "hide-narrow" }, "Stage"), h("th", {}, "Progress"), h("th", { class: "hide-narrow" }, "PSNR"),
          h("th", { class: "hide-narrow" }, "Created"), h("th", { class: "hide-narrow" }, ""))),
        tbody),
      empty),
    ops,
  );

  const scenes = new Map<string, Scene>();
  const watchers = new Map<string, () => void>();
  const rows = new Map<string, HTMLTableRowElement>();
  let alive = true;

  const rowFor = (job: Job): HTMLTableRowElement => {
    const sc = scenes.get(job.scene_id);
    const actions = h("td", { class: "hide-narrow" },
      h("a", { href: `#/jobs/${job.id}` }, "Details"),
      job.state === "succeeded" || job.state === "running" ? [" · ", h("a", { href: `#/view/${job.id}` }, "View")] : null);
    return h("tr", { "data-job": job.id, "data-state": job.state },
      h("td", { class: "hide-narrow" }, h("a", { href: `#/jobs/${job.id}` }, h("code", {}, job.id.slice(0, 8)))),
      h("td", { class: "hide-narrow" }, sc ? h("a", { href: `#/compare/${sc.id}` }, sc.name) : h("code", {}, job.scene_id.slice(0, 8))),
      h("td", {}, h("a", { href: `#/jobs/${job.id}`, "aria-label": `Job ${job.id}: ${job.method} ${job.preset}` }, `${job.method} · ${job.preset}`)),
      h("td", {}, stateBadge(job.state), job.error ? h("div", { class: "error" }, h("small", {}, job.error.code)) : null),
      h("td", { class: "hide-narrow" }, job.stage ?? "–"),
      h("td", {}, progressCell(job)),
      h("td", { class: "hide-narrow" }, psnrOf(job)?.toFixed(2) ?? "–"),
      h("td", { class: "hide-narrow" }, h("small", {}, formatTime(job.created_at))),
      actions,
    );
  };

  const seen = new Map<string, string>(); // job id → JSON last rendered (rows are only rebuilt on change, keeping focus)
  const upsert = (job: Job) => {
    const key = JSON.stringify(job);
    const prev = rows.get(job.id);
    if (prev && seen.get(job.id) === key) return;
    seen.set(job.id, key);
    const next = rowFor(job);
    if (prev) prev.replaceWith(next);
    else tbody.append(next);
    rows.set(job.id, next);
  };

  const load = async () => {
    const [list, sl] = await Promise.all([
      ok(api.GET("/api/v1/jobs", { params: { query: { limit: 100, scene_id: sceneFilter } } })),
      scenes.size ? Promise.resolve(null) : ok(api.GET("/api/v1/scenes", { params: { query: { limit: 500 } } })).catch(() => null),
    ]);
    if (!alive) return;
    for (const s of sl?.items ?? []) scenes.set(s.id, s);
    const ids = new Set(list.items.map((j) => j.id));
    for (const [id, tr] of rows) if (!ids.has(id)) { tr.remove(); rows.delete(id); seen.delete(id); }
    for (const j of list.items) upsert(j);
    // Newest first: reorder only when the order changed (moving rows would drop keyboard focus).
    const order = list.items.map((j) => rows.get(j.id)!);
    if (order.some((tr, i) => tbody.children[i] !== tr)) for (const tr of order) tbody.append(tr);
    empty.textContent = list.items.length ? "" : "No jobs yet. Upload photos to start one.";
    if (!list.items.length) empty.append(" ", h("a", { href: "#/upload" }, "Upload"));
    // Live updates for the newest active jobs.
    const active = list.items.filter((j) => !TERMINAL.has(j.state)).slice(0, MAX_LIVE);
    for (const [id, stop] of watchers) if (!active.some((j) => j.id === id)) { stop(); watchers.delete(id); }
    for (const j of active) {
      if (watchers.has(j.id)) continue;
      watchers.set(j.id, watchJob(j, { onJob: (nj) => alive && upsert(nj) }));
    }
  };

  const loadOps = async () => {
    // Only operators may list workers and the queue; others would get 403s.
    const info = await getInfo().catch(() => null);
    if (info?.owner?.role !== "operator") {
      ops.hidden = true;
      return false;
    }
    const [w, qd] = await Promise.all([api.GET("/api/v1/workers"), api.GET("/api/v1/queue")]);
    if (!alive) return;
    if (!w.response.ok || !qd.response.ok || !w.data || !qd.data) {
      ops.hidden = true; // 403 for non-operators
      return false;
    }
    clear(ops);
    ops.hidden = false;
    ops.append(
      h("h2", { id: "ops-title" }, "Workers and queue"),
      h("div", { class: "grid2" },
        h("div", { class: "card table-wrap" },
          h("table", {},
            h("thead", {}, h("tr", {}, h("th", {}, "Worker"), h("th", {}, "Pool"), h("th", {}, "Device"), h("th", {}, "State"), h("th", {}, "Job"), h("th", {}, "Heartbeat"))),
            h("tbody", {}, w.data.items.length ? w.data.items.map((x) => h("tr", {},
              h("td", {}, h("code", {}, x.host ? `${x.host}:${x.pid ?? ""}` : x.id.slice(0, 12))),
              h("td", {}, x.pool), h("td", {}, x.device ?? "–"), h("td", {}, x.state),
              h("td", {}, x.current_job ? h("a", { href: `#/jobs/${x.current_job}` }, x.current_job.slice(0, 8)) : "–"),
              h("td", { class: x.heartbeat_age_seconds > 30 ? "warn" : "" }, `${formatDuration(x.heartbeat_age_seconds)} ago`)))
              : h("tr", {}, h("td", { colspan: 6, class: "muted" }, "No workers."))))),
        h("div", { class: "card table-wrap" },
          h("table", {},
            h("thead", {}, h("tr", {}, h("th", {}, `Queue${qd.data.backend ? ` (${qd.data.backend})` : ""}`), h("th", {}, "Queued"), h("th", {}, "Running"))),
            h("tbody", {}, Object.entries(qd.data.pools).map(([pool, v]) => h("tr", {}, h("td", {}, pool), h("td", {}, v.queued ?? 0), h("td", {}, v.running ?? 0))))))),
    );
    return true;
  };

  await load();
  let isOperator = await loadOps().catch(() => false);
  const timer = setInterval(() => {
    void load().catch(() => {});
    if (isOperator) void loadOps().then((v) => (isOperator = v)).catch(() => {});
  }, 5000);

  return () => {
    alive = false;
    clearInterval(timer);
    for (const stop of watchers.values()) stop();
  };
}
