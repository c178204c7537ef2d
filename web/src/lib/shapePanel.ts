// "Shape": the job's view transform in the viewer. Up (defaults to the estimated gravity; three picked floor
// points set it), scale (two picked points and a typed distance), a crop box whose faces drag in the 3D view
// (a handle on each face) or move by a slider each, Save → PUT /jobs/{id}/transform. Picked points and the box are in the aligned frame the
// downloads are in; the up is sent in the input frame.
import { api, ok } from "../api/client";
import type { components } from "../api/schema";
import { h } from "./dom";
import { normalFromPoints, scaleFromPoints, validBox, type CropBox, type Vec3 } from "./shape";

type ViewTransform = components["schemas"]["ViewTransform"];
const AXES = ["x", "y", "z"] as const;

export interface ShapeHooks {
  showBox(box: CropBox | null): void;
  saved(t: ViewTransform): void; // the downloads changed: reload the 3D view
}

export async function shapePanel(jobId: string, extent: number, hooks: ShapeHooks): Promise<{ element: HTMLElement; pick(p: Vec3): void; setBox(b: CropBox): void }> {
  let t: ViewTransform = await ok(api.GET("/api/v1/jobs/{job_id}/transform", { params: { path: { job_id: jobId } } }));
  const status = h("p", { class: "muted", role: "status", "data-testid": "shape-status" });
  const num = (id: string, value: number, step = "any") => h("input", { type: "number", step, value: String(value), "data-testid": id, size: 7 }) as HTMLInputElement;
  // the current rotation (input → aligned) is the matrix's 3×3 over the scale
  const R = () => t.matrix.slice(0, 3).map((row) => row.slice(0, 3).map((v) => v / t.scale));
  const upIn = AXES.map((a, i) => num(`up-${a}`, +t.up[i].toFixed(6)));
  const scaleIn = num("scale", t.scale);
  const distIn = num("distance", 1);
  const R0 = Math.max(extent, 1e-3) * 1.5;
  const crop = (t.crop ?? null) as CropBox | null;
  const cropOn = h("input", { type: "checkbox", checked: !!crop, "data-testid": "crop-on" }) as HTMLInputElement;
  const slider = (id: string, v: number) => h("input", { type: "range", min: String(-R0), max: String(R0), step: String(R0 / 500), value: String(v), "data-testid": id }) as HTMLInputElement;
  const mins = AXES.map((a, i) => slider(`crop-min-${a}`, crop ? crop.min[i] : -R0 / 2));
  const maxs = AXES.map((a, i) => slider(`crop-max-${a}`, crop ? crop.max[i] : R0 / 2));
  const box = (): CropBox | null => cropOn.checked ? validBox({ min: mins.map((m) => +m.value) as Vec3, max: maxs.map((m) => +m.value) as Vec3 }) : null;
  const redraw = () => hooks.showBox(box());
  for (const el of [...mins, ...maxs, cropOn]) el.addEventListener("input", redraw);

  let picking: "floor" | "scale" | null = null;
  let picks: Vec3[] = [];
  const startPick = (what: "floor" | "scale") => { picking = what; picks = []; status.textContent = what === "floor" ? "Click three points on the floor." : "Click two points a known distance apart."; };
  const pick = (p: Vec3) => {
    if (!picking) return;
    picks.push(p);
    if (picking === "floor" && picks.length === 3) {
      const n = normalFromPoints(picks[0], picks[1], picks[2], [0, 0, 1]);
      if (!n) status.textContent = "Those points are on one line: pick again.";
      else {
        const Rm = R(); // aligned direction → input: Rᵀ n
        const u = [0, 1, 2].map((j) => Rm[0][j] * n[0] + Rm[1][j] * n[1] + Rm[2][j] * n[2]);
        u.forEach((v, i) => (upIn[i].value = v.toFixed(6)));
        status.textContent = "Up set from the floor: Save to apply.";
      }
      picking = null;
    } else if (picking === "scale" && picks.length === 2) {
      const s = scaleFromPoints(picks[0], picks[1], +distIn.value, t.scale);
      status.textContent = s ? "Scale set from the two points: Save to apply." : "Type a distance above 0 and pick again.";
      if (s) scaleIn.value = String(+s.toPrecision(6));
      picking = null;
    } else status.textContent = `Point ${picks.length} picked.`;
  };

  const save = async () => {
    const c = box();
    if (cropOn.checked && !c) { status.textContent = "Each crop minimum must be below its maximum."; return; }
    try {
      t = await ok(api.PUT("/api/v1/jobs/{job_id}/transform", { params: { path: { job_id: jobId } }, body: { up: upIn.map((u) => +u.value), scale: +scaleIn.value, crop: c } }));
      status.textContent = `Saved (${t.key}): downloads are cropped and aligned, +Z up.`;
      hooks.saved(t);
    } catch (err) { status.textContent = `Not saved: ${(err as Error).message}`; }
  };
  const row = (label: string, ...els: (HTMLElement | string)[]) => h("div", { class: "shape-row" }, h("span", {}, label), ...els);
  const element = h("div", { class: "card", "data-testid": "shape" },
    h("h2", {}, "Shape: crop, up, scale"),
    h("p", { class: "muted" }, `Up ${t.source === "estimated" ? "is the estimated gravity" : "was set"}; the downloads are in the aligned frame (+Z up); originals: ?frame=original.`),
    row("Up (input frame)", ...upIn, h("button", { type: "button", "data-testid": "pick-floor", onclick: () => startPick("floor") }, "Pick 3 floor points")),
    row("Scale", scaleIn, " or ", distIn, h("button", { type: "button", "data-testid": "pick-scale", onclick: () => startPick("scale") }, "Pick 2 points")),
    row("Crop", h("label", {}, cropOn, " on")),
    ...AXES.map((a, i) => row(`${a} min / max`, mins[i], maxs[i])),
    h("button", { type: "button", "data-testid": "save-transform", onclick: () => void save() }, "Save"),
    status);
  redraw();
  // a face dragged in the 3D view moves its slider
  const setBox = (b: CropBox) => { cropOn.checked = true; AXES.forEach((_, i) => { mins[i].value = String(b.min[i]); maxs[i].value = String(b.max[i]); }); };
  return { element, pick, setBox };
}
