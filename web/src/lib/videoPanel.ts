// The viewer's fly-through panel: record keyframes from the current view, preview their path over the
// streamed view, make the video (POST /jobs/{id}/videos), follow the video job live and show the MP4.
import { api, artifactUrl, getRaw, ok, type Job, type Schemas } from "../api/client";
import { keyframeOf, samplePath, type Keyframe } from "./campath";
import { h } from "./dom";
import { formatBytes, formatDuration } from "./format";
import { TERMINAL, watchJob } from "./liveJob";
import type { Mat4, Vec3 } from "./orbit";

type VideoCreate = Schemas["VideoCreate"];
const PREVIEW_SAMPLES = 120;

export interface VideoPanelOpts {
  jobId: string;
  pose: () => Mat4 | null; // the view's current camera-to-world pose (normalised frame)
  fov: () => number;
  showPath: (line: Vec3[], marks: Vec3[]) => void;
}

export function videoPanel(o: VideoPanelOpts): { element: HTMLElement; dispose(): void } {
  const keys: Keyframe[] = [];
  let stopWatch: () => void = () => {};
  let blobUrl: string | null = null;
  const list = h("ol", { "data-testid": "keyframes", class: "keyframes" });
  const num = (name: string, value: number, min: number, max: number, step = 1) =>
    h("input", { type: "number", name, value, min, max, step, "data-testid": `video-${name}`, class: "narrow" }) as HTMLInputElement;
  const seconds = num("seconds", 4, 0.5, 120, 0.5);
  const fps = num("fps", 24, 1, 60);
  const width = num("width", 640, 64, 1920, 2);
  const height = num("height", 360, 64, 1920, 2);
  const kind = h("select", { "data-testid": "video-path", name: "path" },
    ["keyframes", "orbit", "spiral", "training"].map((k) => h("option", { value: k }, k))) as HTMLSelectElement;
  const state = h("span", { "data-testid": "video-state" });
  const bar = h("progress", { max: 1, value: 0, "data-testid": "video-bar" }) as HTMLProgressElement;
  const pct = h("span", { "data-testid": "video-progress" });
  const result = h("div", { "data-testid": "video-result" });
  const msg = h("p", { class: "error", role: "alert" });

  const redraw = () => {
    list.replaceChildren(...keys.map((k, i) => h("li", { "data-keyframe": i }, `(${k.position.map((v) => v.toFixed(2)).join(", ")})`)));
    const line = keys.length >= 2 ? samplePath(keys, PREVIEW_SAMPLES).map((s) => s.position) : [];
    o.showPath(line, keys.map((k) => k.position));
    make.disabled = kind.value === "keyframes" && keys.length < 2;
  };
  const add = h("button", { type: "button", "data-testid": "add-keyframe", onclick: () => {
    const pose = o.pose();
    if (!pose) return;
    keys.push(keyframeOf(pose));
    redraw();
  } }, "Add keyframe");
  const clearKeys = h("button", { type: "button", onclick: () => { keys.length = 0; redraw(); } }, "Clear");

  const showVideo = async (job: Job) => {
    const res = await getRaw(artifactUrl(job.id, "video.mp4"));
    const blob = await res.blob();
    if (blobUrl) URL.revokeObjectURL(blobUrl);
    blobUrl = URL.createObjectURL(blob);
    result.replaceChildren(
      h("video", { src: blobUrl, controls: true, loop: true, muted: true, playsinline: true, "data-testid": "video", class: "video" }),
      h("p", {}, h("a", { href: blobUrl, download: `flythrough-${o.jobId}.mp4`, "data-testid": "video-download" }, "Download video.mp4"),
        ` (${formatBytes(blob.size)})`));
  };
  const follow = (job: Job) => {
    const show = (j: Job) => {
      state.textContent = j.state;
      state.dataset.state = j.state;
      bar.value = j.progress ?? 0;
      pct.textContent = `${Math.round((j.progress ?? 0) * 100)}%${j.eta_seconds ? ` · ${formatDuration(j.eta_seconds)} left` : ""}`;
      if (j.state === "failed") msg.textContent = `${j.error?.code ?? ""}: ${j.error?.message ?? ""}`;
    };
    show(job);
    stopWatch = watchJob(job, { onJob: (j) => {
      show(j);
      if (TERMINAL.has(j.state)) {
        make.disabled = false;
        if (j.state === "succeeded") showVideo(j).catch((e: Error) => (msg.textContent = e.message));
      }
    } });
  };
  const make = h("button", { type: "button", "data-testid": "make-video", class: "primary", onclick: async () => {
    msg.textContent = "";
    const body: VideoCreate = { path: kind.value as VideoCreate["path"], seconds: Number(seconds.value), fps: Number(fps.value),
      width: Number(width.value), height: Number(height.value), fov_deg: o.fov() };
    if (kind.value === "keyframes") body.keyframes = keys.map((k) => ({ position: k.position, rotation: k.rotation }));
    make.disabled = true;
    try {
      const job = await ok(api.POST("/api/v1/jobs/{job_id}/videos", { params: { path: { job_id: o.jobId } }, body }));
      stopWatch();
      result.replaceChildren(h("p", {}, h("a", { href: `#/jobs/${job.id}`, "data-testid": "video-job" }, `Video job ${job.id}`)));
      follow(job);
    } catch (e) {
      msg.textContent = (e as Error).message;
      make.disabled = false;
    }
  } }, "Make video") as HTMLButtonElement;
  kind.addEventListener("change", redraw);

  const element = h("div", { class: "card", "data-testid": "video-panel" },
    h("h2", {}, "Fly-through video"),
    h("p", { class: "muted" }, "Move the view and add keyframes; the path through them is drawn over the view."),
    h("p", {}, add, " ", clearKeys), list,
    h("p", {}, h("label", {}, "Path ", kind), " ", h("label", {}, "Seconds ", seconds), " ", h("label", {}, "FPS ", fps), " ",
      h("label", {}, "Width ", width), " ", h("label", {}, "Height ", height)),
    h("p", {}, make, " ", state, " ", bar, " ", pct), msg, result);
  redraw();
  return {
    element,
    dispose: () => {
      stopWatch();
      if (blobUrl) URL.revokeObjectURL(blobUrl);
    },
  };
}
