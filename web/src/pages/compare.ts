import { api, ok } from "../api/client";
import { scatterChart, type XY } from "../lib/chart";
import { h } from "../lib/dom";
import { comparePoints, type ComparePoint } from "../lib/compare";
import { formatBytes, formatDuration } from "../lib/format";
import { go } from "../main";

const COLORS: Record<string, string> = { gaussians: "#1f6feb", nerf: "#d4631f", sfm: "#6e7781" };

export async function comparePage(root: HTMLElement, [sceneId]: string[]): Promise<void> {
  const scenes = await ok(api.GET("/api/v1/scenes", { params: { query: { limit: 500 } } }));
  const picker = h("select", { id: "compare-scene", "aria-label": "Scene" },
    h("option", { value: "" }, "Choose a scene…"),
    scenes.items.map((s) => h("option", { value: s.id, selected: s.id === sceneId }, `${s.name} (${s.n_images} images)`)));
  picker.addEventListener("change", () => picker.value && go(`/compare/${picker.value}`));
  root.append(h("h1", {}, "Compare jobs"), h("div", { class: "row" }, h("label", { for: "compare-scene" }, "Scene", picker)));
  if (!sceneId) {
    root.append(h("p", { class: "muted" }, "Pick a scene to chart its jobs: speed against accuracy and size against accuracy."));
    return;
  }
  picker.value = sceneId;
  const jobs = await ok(api.GET("/api/v1/jobs", { params: { query: { scene_id: sceneId, limit: 500 } } }));
  const pts = comparePoints(jobs.items);
  const label = (p: ComparePoint) => `${p.job.method} · ${p.job.preset} (${p.job.id.slice(0, 8)}): ${p.psnr.toFixed(2)} dB`;
  const toXY = (p: ComparePoint, x: number): XY => ({ x, y: p.psnr, label: label(p), short: `${p.job.method} ${p.job.preset}`, color: COLORS[p.job.method] ?? "#8250df", href: `#/jobs/${p.job.id}` });
  const speed = pts.filter((p) => p.seconds !== null).map((p) => toXY(p, p.seconds!));
  const size = pts.filter((p) => p.bytes !== null && p.bytes > 0).map((p) => toXY(p, p.bytes!));
  const methods = [...new Set(pts.map((p) => p.job.method))];
  root.append(
    h("p", { class: "muted" }, `${jobs.items.length} job(s), ${pts.length} with a held-out PSNR. Up and to the left is better.`),
    h("div", { class: "legend" }, methods.map((m) => h("span", {}, h("span", { class: "swatch", style: `background:${COLORS[m] ?? "#8250df"}` }), m))),
    h("div", { class: "grid2" },
      h("section", { class: "card", "data-testid": "chart-speed" }, h("h2", {}, "Speed vs accuracy"),
        speed.length ? scatterChart(speed, { xLabel: "train time", yLabel: "PSNR (dB)", logX: true, formatX: formatDuration }) : h("p", { class: "muted" }, "No finished trainings yet.")),
      h("section", { class: "card", "data-testid": "chart-size" }, h("h2", {}, "Size vs accuracy"),
        size.length ? scatterChart(size, { xLabel: "model size", yLabel: "PSNR (dB)", logX: true, formatX: formatBytes }) : h("p", { class: "muted" }, "No model sizes yet."))),
    h("div", { class: "card table-wrap" },
      h("table", {},
        h("thead", {}, h("tr", {}, h("th", {}, "Job"), h("th", {}, "Method"), h("th", {}, "PSNR"), h("th", {}, "Train time"), h("th", {}, "Model size"), h("th", {}, "State"))),
        h("tbody", {}, jobs.items.map((j) => {
          const p = pts.find((x) => x.job.id === j.id);
          return h("tr", {},
            h("td", {}, h("a", { href: `#/jobs/${j.id}` }, h("code", {}, j.id.slice(0, 8)))),
            h("td", {}, `${j.method} · ${j.preset}`),
            h("td", {}, p ? p.psnr.toFixed(2) : "–"),
            h("td", {}, formatDuration(p?.seconds ?? null)),
            h("td", {}, formatBytes(p?.bytes ?? null)),
            h("td", {}, j.state));
        })))),
  );
}
