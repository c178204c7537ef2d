import { api, artifactUrl, getRaw, ok, type Artifact, type Job } from "../api/client";
import { clear, h } from "../lib/dom";
import { formatBytes } from "../lib/format";
import { TERMINAL, watchJob } from "../lib/liveJob";
import { camerasInFrames, defaultOrbit, orbitFromCameras, type CamerasDoc, type OrbitState } from "../lib/orbit";
import { orbitPose } from "../lib/orbit";
import { StreamView } from "../lib/streamView";
import { videoPanel } from "../lib/videoPanel";

type Tab = "stream" | "splat" | "mesh";

export const findArtifact = (items: Artifact[], kind: string, ext: string): Artifact | undefined =>
  items.find((a) => a.name.toLowerCase().endsWith(ext) && (a.kind === kind || !a.kind)) ?? items.find((a) => a.name.toLowerCase().endsWith(ext));

export async function downloadArtifact(jobId: string, a: Artifact): Promise<void> {
  const blob = await (await getRaw(artifactUrl(jobId, a.name))).blob();
  const url = URL.createObjectURL(blob);
  const link = h("a", { href: url, download: a.name.split("/").pop() ?? a.name, hidden: true });
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60_000);
}

export async function viewerPage(root: HTMLElement, [id]: string[]): Promise<() => void> {
  let job: Job = await ok(api.GET("/api/v1/jobs/{job_id}", { params: { path: { job_id: id } } }));
  const artifacts = await ok(api.GET("/api/v1/jobs/{job_id}/artifacts", { params: { path: { job_id: id } } })).then((l) => l.items).catch(() => [] as Artifact[]);

  // The render API takes poses in the scene's normalised frame; exported splats and meshes are in the
  // input frame. cameras.json says which frame it is in (`frame`) and how to convert (`to_input`).
  let orbit: OrbitState = defaultOrbit(); // normalised frame, for server-rendered frames
  let orbitInput: OrbitState = defaultOrbit(); // input frame, for client-side splat/mesh views
  const readCameras = async (jobId: string, items: Artifact[]): Promise<CamerasDoc | null> => {
    const art = findArtifact(items, "cameras", "cameras.json");
    if (!art) return null;
    const doc = (await (await getRaw(artifactUrl(jobId, art.name))).json()) as CamerasDoc;
    return doc.cameras?.length ? doc : null;
  };
  /** The newest finished SfM job of the same scene: its cameras are in the normalised frame the jobs share. */
  const sceneCameras = async (): Promise<CamerasDoc | null> => {
    const jobs = await ok(api.GET("/api/v1/jobs", { params: { query: { scene_id: job.scene_id, state: "succeeded", limit: 20 } } }));
    const sfm = jobs.items.find((j) => j.method === "sfm" && j.id !== id);
    if (!sfm) return null;
    const items = await ok(api.GET("/api/v1/jobs/{job_id}/artifacts", { params: { path: { job_id: sfm.id } } })).then((l) => l.items);
    return readCameras(sfm.id, items);
  };
  let camNote = "No cameras yet: starting from a default view.";
  try {
    const own = await readCameras(id, artifacts);
    let fr = own ? camerasInFrames(own) : { normalised: null, input: null };
    let cams = own?.cameras ?? [];
    if (own) camNote = `Starting at camera ${cams.find((c) => !c.split || c.split === "train")?.name ?? cams[0].name ?? 0} of ${cams.length}.`;
    if (!fr.normalised) {
      // This job's cameras cannot give render poses (none yet, or input frame without to_input).
      const shared = await sceneCameras().catch(() => null);
      if (shared) {
        const sf = camerasInFrames(shared);
        fr = { normalised: sf.normalised, input: fr.input ?? sf.input };
        if (!cams.length) cams = shared.cameras ?? [];
        camNote = `Starting at a camera of the scene's SfM (${cams.length} cameras).`;
      } else if (own) camNote += " (cameras.json is in the input frame without to_input: the streamed view may be off.)";
    }
    if (cams.length) {
      orbit = orbitFromCameras(fr.normalised ?? cams);
      orbitInput = orbitFromCameras(fr.input ?? cams);
    }
  } catch (err) {
    camNote = `cameras.json unreadable (${(err as Error).message}); default view.`;
  }

  const splat = findArtifact(artifacts, "splat", ".spz") ?? findArtifact(artifacts, "splat", ".splat");
  const mesh = findArtifact(artifacts, "mesh", ".glb");
  const stage = h("div", { "data-testid": "viewport" });
  const status = h("p", { class: "muted", role: "status" });
  const tabs = h("div", { class: "tabs", role: "tablist", "aria-label": "View" });
  const title = h("h1", {});
  const setTitle = () => (title.textContent = `Viewer · ${job.method} · ${job.preset} (${job.state})`);
  setTitle();

  const downloads = h("div", { class: "card table-wrap" },
    h("h2", {}, "Downloads"),
    artifacts.length
      ? h("table", { "data-testid": "artifacts" },
          h("thead", {}, h("tr", {}, h("th", {}, "File"), h("th", { class: "hide-narrow" }, "Kind"), h("th", {}, "Size"), h("th", {}, ""))),
          h("tbody", {}, artifacts.map((a) => {
            const msg = h("small", { class: "error" });
            return h("tr", { "data-artifact": a.name },
              h("td", {}, h("code", {}, a.name)),
              h("td", { class: "hide-narrow" }, a.kind ?? a.media_type),
              h("td", {}, formatBytes(a.bytes)),
              h("td", {}, h("button", { type: "button", "data-testid": "download", onclick: async (e: Event) => {
                const b = e.currentTarget as HTMLButtonElement;
                b.disabled = true;
                msg.textContent = "";
                try { await downloadArtifact(id, a); } catch (err) { msg.textContent = (err as Error).message; }
                b.disabled = false;
              } }, "Download"), " ", msg));
          })))
      : h("p", { class: "muted" }, "No artifacts yet."));

  let stream: StreamView | null = null;
  // Fly-through videos of a finished trained job; keyframes come from (and their path is drawn in) the stream.
  const video = job.state === "succeeded" && (job.method === "gaussians" || job.method === "nerf")
    ? videoPanel({ jobId: id, pose: () => (stream ? orbitPose(stream.orbit) : null), fov: () => stream?.orbit.fov ?? orbit.fov,
        showPath: (line, marks) => stream?.setPath(line, marks) })
    : null;
  root.append(
    title,
    h("p", {}, h("a", { href: `#/jobs/${id}` }, "← Job details"), " · ", h("span", { class: "muted" }, camNote)),
    tabs, stage, status, video?.element ?? "", downloads,
  );

  let view3d: import("../lib/view3d").View3D | null = null;
  let cropBox: import("../lib/shape").CropBox | null = null;
  let picker: ((p: [number, number, number]) => void) | undefined;
  let boxDragged: ((b: import("../lib/shape").CropBox) => void) | undefined;
  let current: Tab | null = null;
  let token = 0;

  const teardown = () => {
    stream?.close();
    stream = null;
    view3d?.dispose();
    view3d = null;
    clear(stage);
  };

  const show = async (tab: Tab) => {
    if (tab === current) return;
    current = tab;
    const my = ++token;
    for (const b of tabs.querySelectorAll<HTMLButtonElement>("[role=tab]")) b.setAttribute("aria-selected", String(b.dataset.tab === tab));
    teardown();
    status.textContent = "";
    if (tab === "stream") {
      stream = new StreamView({ jobId: id, orbit, live: () => !TERMINAL.has(job.state) });
      stage.append(stream.element);
      status.textContent = "Drag to orbit · right-drag or shift-drag to pan · wheel or pinch to zoom · keys: arrows, shift+arrows, +/−, R.";
      return;
    }
    const art = tab === "splat" ? splat : mesh;
    if (!art) return;
    const box = h("div", { class: "viewport" });
    stage.append(box);
    const lib = await import("../lib/view3d");
    if (my !== token) return;
    if (!lib.webglAvailable()) {
      status.textContent = "WebGL2 is not available in this browser, so the client-side view cannot run; use the streamed view.";
      return;
    }
    status.textContent = `Loading ${art.name} (${formatBytes(art.bytes)})…`;
    try {
      const bytes = await (await getRaw(artifactUrl(id, art.name))).arrayBuffer();
      if (my !== token) return;
      const onPick = (p: [number, number, number]) => picker?.(p);
      const onDrag = (b: import("../lib/shape").CropBox) => { cropBox = b; boxDragged?.(b); };
      const v = tab === "splat" ? await lib.splatView(box, bytes, orbitInput, onPick, onDrag) : await lib.meshView(box, bytes, orbitInput, onPick, onDrag);
      v.setBox(cropBox);
      if (my !== token) {
        v.dispose();
        return;
      }
      view3d = v;
      status.textContent = "Drag to orbit · right-drag to pan · wheel to zoom.";
    } catch (err) {
      status.textContent = `Could not show ${art.name}: ${(err as Error).message}`;
    }
  };

  const tabButton = (t: Tab, label: string, enabled: boolean, why: string) =>
    h("button", { type: "button", role: "tab", "data-tab": t, "aria-selected": "false", disabled: !enabled, title: enabled ? label : why, onclick: () => void show(t) }, label);
  tabs.append(
    tabButton("stream", "Streamed", true, ""),
    tabButton("splat", "Splats (Spark)", !!splat, "needs the scene.spz of a finished gaussians job"),
    tabButton("mesh", "Mesh", !!mesh, "needs a mesh.glb"),
  );
  tabs.addEventListener("keydown", (e) => {
    if (e.key !== "ArrowRight" && e.key !== "ArrowLeft") return;
    const btns = [...tabs.querySelectorAll<HTMLButtonElement>("[role=tab]:not(:disabled)")];
    const i = btns.indexOf(document.activeElement as HTMLButtonElement);
    const n = btns[(i + (e.key === "ArrowRight" ? 1 : btns.length - 1)) % btns.length];
    n?.focus();
  });
  await show("stream");
  if ((splat || mesh) && TERMINAL.has(job.state)) {
    // The downloads are in the aligned frame of the job's view transform: edit it here.
    const { shapePanel } = await import("../lib/shapePanel");
    const panel = await shapePanel(id, orbitInput.radius, {
      showBox: (b) => { cropBox = b; view3d?.setBox(b); },
      saved: () => { const t = current; current = null; if (t && t !== "stream") void show(t); },
    }).catch(() => null);
    if (panel) {
      picker = panel.pick;
      boxDragged = panel.setBox;
      downloads.before(panel.element);
    }
  }

  const stopWatch = TERMINAL.has(job.state) ? () => {} : watchJob(job, { onJob: (j) => { job = j; setTitle(); } });
  return () => {
    stopWatch();
    video?.dispose();
    token++;
    teardown();
  };
}
