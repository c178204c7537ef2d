// The read-only viewer of a share link (/s/{share}): no sign-in, no navigation, only what the share offers.
import { problemFromText, shareBase, sharedArtifactUrl, sharedStreamUrl, type Artifact, type SharedJob } from "../api/client";
import { clear, h } from "../lib/dom";
import { formatBytes } from "../lib/format";
import { camerasInFrames, defaultOrbit, orbitFromCameras, type CamerasDoc, type OrbitState } from "../lib/orbit";
import { StreamView, type FrameSource } from "../lib/streamView";
import { findArtifact } from "./viewer";

type Tab = "splat" | "mesh" | "stream" | "video";

async function getShared(secret: string, path: string): Promise<Response> {
  const res = await fetch(`${shareBase(secret)}${path}`);
  if (!res.ok) throw problemFromText(res.status, await res.text());
  return res;
}

export function shareFrames(secret: string): FrameSource {
  return {
    streamUrl: () => sharedStreamUrl(secret),
    renderUrl: (q) => `${shareBase(secret)}/api/render?${q}`,
    headers: () => ({}),
  };
}

async function orbits(secret: string, items: Artifact[]): Promise<{ normalised: OrbitState; input: OrbitState }> {
  const art = findArtifact(items, "cameras", "cameras.json");
  if (!art) return { normalised: defaultOrbit(), input: defaultOrbit() };
  try {
    const doc = (await (await getShared(secret, `/api/artifacts/${encodeURIComponent(art.name)}`)).json()) as CamerasDoc;
    const cams = doc.cameras ?? [];
    if (!cams.length) return { normalised: defaultOrbit(), input: defaultOrbit() };
    const fr = camerasInFrames(doc);
    return { normalised: orbitFromCameras(fr.normalised ?? cams), input: orbitFromCameras(fr.input ?? cams) };
  } catch {
    return { normalised: defaultOrbit(), input: defaultOrbit() };
  }
}

export async function sharePage(root: HTMLElement, secret: string): Promise<void> {
  let job: SharedJob;
  try {
    job = (await (await getShared(secret, "/api/job")).json()) as SharedJob;
  } catch (err) {
    root.append(h("h1", {}, "This link does not open anything"), h("p", { class: "error", role: "alert" }, (err as Error).message));
    return;
  }
  const items = job.artifacts;
  const { normalised, input } = await orbits(secret, items);
  const splat = findArtifact(items, "splat", ".spz") ?? findArtifact(items, "splat", ".splat");
  const mesh = findArtifact(items, "mesh", ".glb");
  const video = job.video ? items.find((a) => a.name === job.video) : undefined;
  const stage = h("div", { "data-testid": "viewport" });
  const status = h("p", { class: "muted", role: "status" });
  const tabs = h("div", { class: "tabs", role: "tablist", "aria-label": "View" });
  const psnr = typeof job.metrics?.psnr === "number" ? ` · ${Number(job.metrics.psnr).toFixed(2)} dB held-out PSNR` : "";
  root.append(
    h("h1", { "data-testid": "share-title" }, job.label || "Shared capture"),
    h("p", { class: "muted" }, `${job.method} · ${job.preset} · ${job.state}${psnr}`),
    tabs, stage, status,
    h("section", { class: "card" }, h("h2", {}, "Files"),
      h("ul", { "data-testid": "shared-artifacts" }, items.map((a) =>
        h("li", {}, h("a", { href: sharedArtifactUrl(secret, a.name), download: a.name.split("/").pop() ?? a.name }, a.name), ` (${formatBytes(a.bytes)})`)))),
  );

  let current: Tab | null = null;
  let token = 0;
  let dispose: (() => void) | null = null;
  const show = async (tab: Tab) => {
    if (tab === current) return;
    current = tab;
    const my = ++token;
    for (const b of tabs.querySelectorAll<HTMLButtonElement>("[role=tab]")) b.setAttribute("aria-selected", String(b.dataset.tab === tab));
    dispose?.();
    dispose = null;
    clear(stage);
    status.textContent = "";
    if (tab === "stream") {
      const v = new StreamView({ jobId: "", orbit: normalised, source: shareFrames(secret), live: () => job.state === "running" });
      stage.append(v.element);
      dispose = () => v.close();
      return;
    }
    if (tab === "video" && video) {
      stage.append(h("video", { controls: true, src: sharedArtifactUrl(secret, video.name), "data-testid": "share-video", class: "viewport" }));
      return;
    }
    const art = tab === "splat" ? splat : mesh;
    if (!art) return;
    const box = h("div", { class: "viewport", "data-testid": `share-${tab}` });
    stage.append(box);
    const lib = await import("../lib/view3d");
    if (my !== token) return;
    if (!lib.webglAvailable()) {
      status.textContent = "WebGL2 is not available in this browser; use the streamed view.";
      return;
    }
    status.textContent = `Loading ${art.name} (${formatBytes(art.bytes)})…`;
    try {
      const bytes = await (await getShared(secret, `/api/artifacts/${encodeURIComponent(art.name)}`)).arrayBuffer();
      if (my !== token) return;
      const v = tab === "splat" ? await lib.splatView(box, bytes, input) : await lib.meshView(box, bytes, input);
      if (my !== token) return v.dispose();
      dispose = () => v.dispose();
      box.dataset.loaded = "true";
      status.textContent = "Drag to orbit · right-drag to pan · wheel to zoom.";
    } catch (err) {
      status.textContent = `Could not show ${art.name}: ${(err as Error).message}`;
    }
  };
  const tab = (t: Tab, label: string, enabled: boolean) =>
    enabled ? h("button", { type: "button", role: "tab", "data-tab": t, "aria-selected": "false", onclick: () => void show(t) }, label) : null;
  for (const b of [tab("splat", "Splats", !!splat), tab("mesh", "Mesh", !!mesh), tab("stream", "Streamed", true), tab("video", "Video", !!video)])
    if (b) tabs.append(b);
  await show(splat ? "splat" : mesh ? "mesh" : video ? "video" : "stream");
}
