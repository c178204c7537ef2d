import {
  api, authHeaders, ok, problemFromText,
  type FileResult, type Scene, type UploadResult, type UploadSession, type Warning,
} from "../api/client";
import { CHUNK_THRESHOLD, PART_SIZE, resumeKey, uploadChunked, type ChunkTransport } from "../lib/chunks";
import { clear, h } from "../lib/dom";
import { formatBytes } from "../lib/format";
import { renderOptionsForm, type OptionsForm } from "../lib/optionsForm";
import { planRequests } from "../lib/uploadPlan";
import { go } from "../main";

const BATCH_FILES = 6;
const BATCH_BYTES = 8 * 1024 * 1024;
const CONCURRENCY = 2;

/** Chunking limits; localStorage `photofield.chunkBytes` overrides both (to exercise resumable uploads). */
function chunkLimits(): { threshold: number; part: number } {
  const o = Number(localStorage.getItem("photofield.chunkBytes"));
  return o >= 65536 ? { threshold: o, part: o } : { threshold: CHUNK_THRESHOLD, part: PART_SIZE };
}

interface XhrResult {
  status: number;
  text: string;
}

/** XMLHttpRequest, for upload progress events (fetch has none). */
export function xhrSend(method: string, url: string, body: XMLHttpRequestBodyInit, onProgress: (loaded: number, total: number) => void, headers: Record<string, string> = {}): Promise<XhrResult> {
  return new Promise((resolve, reject) => {
    const x = new XMLHttpRequest();
    x.open(method, url);
    for (const [k, v] of Object.entries({ ...authHeaders(), ...headers })) x.setRequestHeader(k, v);
    x.upload.onprogress = (e) => onProgress(e.loaded, e.lengthComputable ? e.total : 0);
    x.onload = () => resolve({ status: x.status, text: x.responseText });
    x.onerror = () => reject(new Error("network error"));
    x.onabort = () => reject(new Error("aborted"));
    x.send(body);
  });
}

function parseJson<T>(r: XhrResult): T {
  if (r.status < 200 || r.status >= 300) throw problemFromText(r.status, r.text);
  return JSON.parse(r.text) as T;
}

interface Row {
  file: File;
  li: HTMLLIElement;
  bar: HTMLProgressElement;
  status: HTMLElement;
  why: HTMLElement;
  done: boolean;
}

/** Files from a drop, walking dropped folders. */
async function droppedFiles(dt: DataTransfer): Promise<File[]> {
  const entries = Array.from(dt.items ?? [])
    .map((it) => (it.kind === "file" && "webkitGetAsEntry" in it ? it.webkitGetAsEntry() : null))
    .filter((e): e is FileSystemEntry => !!e);
  if (!entries.length) return Array.from(dt.files ?? []);
  const out: File[] = [];
  const walk = async (e: FileSystemEntry): Promise<void> => {
    if (e.isFile) {
      out.push(await new Promise<File>((res, rej) => (e as FileSystemFileEntry).file(res, rej)));
    } else if (e.isDirectory) {
      const reader = (e as FileSystemDirectoryEntry).createReader();
      for (;;) {
        const batch = await new Promise<FileSystemEntry[]>((res, rej) => reader.readEntries(res, rej));
        if (!batch.length) break;
        for (const c of batch) await walk(c);
      }
    }
  };
  for (const e of entries) await walk(e);
  return out;
}

export async function uploadPage(root: HTMLElement, [sceneParam]: string[]): Promise<() => void> {
  let scene: Scene | null = sceneParam ? await ok(api.GET("/api/v1/scenes/{scene_id}", { params: { path: { scene_id: sceneParam } } })) : null;
  let alive = true;

  const nameInput = h("input", { id: "scene-name", name: "scene-name", value: scene?.name ?? `Scene ${new Date().toLocaleString()}`, maxlength: 200, disabled: !!scene });
  const sceneInfo = h("p", { class: "muted", "data-testid": "scene-info" });
  const fileInput = h("input", { id: "files", type: "file", multiple: true, accept: "image/*,video/*,.zip,.heic,.heif,.tif,.tiff,.exr,.dng", "data-testid": "file-input" });
  const folderInput = h("input", { id: "folder", type: "file", multiple: true, webkitdirectory: true, "aria-label": "Choose a folder" });
  const drop = h(
    "div",
    { class: "dropzone", "data-testid": "dropzone" },
    h("p", {}, h("strong", {}, "Drop photos, a folder, a zip or a video here")),
    h("div", { class: "row", style: "justify-content:center" },
      h("label", { for: "files" }, "Files…", fileInput),
      h("label", { for: "folder" }, "Folder…", folderInput)),
  );
  const list = h("ul", { class: "files", "data-testid": "file-list", "aria-live": "polite" });
  const summary = h("p", { "data-testid": "upload-summary", role: "status" });
  const warningsBox = h("div", { "data-testid": "warnings" });
  const formBox = h("div");
  const startBtn = h("button", { type: "button", class: "primary", disabled: true, "data-testid": "start-job" }, "Start job");
  const jobMsg = h("p", { role: "alert", class: "error" });

  root.append(
    h("h1", {}, scene ? `Add photos to ${scene.name}` : "New scene"),
    h("div", { class: "card" },
      h("div", { class: "row" }, h("label", { for: "scene-name", style: "flex:1" }, "Scene name", nameInput)),
      sceneInfo),
    drop,
    h("div", { class: "card" }, h("h2", {}, "Files"), summary, list),
    h("div", { class: "card" }, h("h2", {}, "Checks before training"), warningsBox),
    h("div", { class: "card" }, formBox, h("div", { class: "row" }, startBtn), jobMsg),
  );

  const rows: Row[] = [];
  let accepted = 0;
  let rejected = 0;
  let lastWarnings: Warning[] = [];
  let active = 0;
  const queue: Row[][] = [];
  let creating: Promise<Scene> | null = null;

  const showScene = () => {
    if (!scene) {
      sceneInfo.textContent = "The scene is created with the first upload.";
      return;
    }
    sceneInfo.textContent = `${scene.n_images} image(s), ${formatBytes(scene.bytes)} · id ${scene.id}`;
    startBtn.disabled = !(scene.n_images > 0);
  };
  showScene();

  const ensureScene = async (): Promise<Scene> => {
    if (scene) return scene;
    creating ??= ok(api.POST("/api/v1/scenes", { body: { name: nameInput.value.trim() || "Untitled" } })).then((s) => {
      scene = s;
      nameInput.disabled = true;
      history.replaceState(null, "", `#/upload/${encodeURIComponent(s.id)}`);
      showScene();
      return s;
    });
    return creating;
  };

  const renderWarnings = (ws: Warning[]) => {
    clear(warningsBox);
    if (!ws.length) {
      warningsBox.append(h("p", { class: "muted" }, rows.length ? "No warnings." : "Upload photos to see checks (blur, duplicates, too few)."));
      return;
    }
    warningsBox.append(
      h("ul", {}, ws.map((w) =>
        h("li", { class: w.severity === "error" ? "error" : "warn", "data-code": w.code },
          h("strong", {}, w.code), ": ", w.message, w.hint ? h("div", { class: "help" }, w.hint) : null))),
    );
  };
  renderWarnings([]);

  const updateSummary = () => {
    const pending = rows.filter((r) => !r.done).length;
    summary.textContent = `${accepted} accepted, ${rejected} rejected${pending ? `, ${pending} uploading` : ""}.`;
  };

  const setResult = (row: Row, r: FileResult) => {
    row.done = true;
    row.bar.value = 1;
    row.li.classList.add(r.accepted ? "ok" : "rejected");
    row.li.dataset.state = r.accepted ? "accepted" : "rejected";
    row.status.textContent = r.accepted ? "accepted" : "rejected";
    row.status.className = r.accepted ? "st accepted" : "st rejected";
    if (!r.accepted) row.why.textContent = [r.code, r.reason].filter(Boolean).join(": ") || "rejected";
    else if (r.image) row.why.textContent = `${r.image.width}×${r.image.height}`;
  };

  const addRow = (file: File): Row => {
    const bar = h("progress", { max: 1, value: 0, "aria-label": `Upload progress of ${file.name}` });
    const status = h("span", { class: "st muted" }, "waiting");
    const why = h("span", { class: "why", "data-testid": "reason" });
    const li = h("li", { "data-name": file.name, "data-state": "pending" }, h("span", { class: "name", title: file.name }, file.name, " ", h("small", {}, formatBytes(file.size))), why, bar, status);
    list.append(li);
    const row = { file, li, bar, status, why, done: false };
    rows.push(row);
    return row;
  };

  const applyResult = (batch: Row[], res: UploadResult) => {
    const byName = new Map(batch.map((r) => [r.file.name, r]));
    for (const fr of res.files) {
      const row = byName.get(fr.name);
      if (row && !row.done) {
        setResult(row, fr);
        byName.delete(fr.name);
      } else {
        // e.g. an image expanded from a zip: its own row.
        const extra = addRow(new File([], fr.name));
        setResult(extra, fr);
      }
      if (fr.accepted) accepted += 1;
      else rejected += 1;
    }
    for (const row of byName.values()) {
      row.done = true;
      row.bar.value = 1;
      row.status.textContent = "expanded";
      row.li.dataset.state = "expanded";
    }
    if (res.warnings) lastWarnings = res.warnings;
  };

  const fail = (batch: Row[], err: unknown) => {
    for (const row of batch) {
      if (row.done) continue;
      row.done = true;
      rejected += 1;
      row.li.dataset.state = "rejected";
      row.li.classList.add("rejected");
      row.status.textContent = "failed";
      row.status.className = "st rejected";
      const e = err as { code?: string; message?: string; hint?: string };
      row.why.textContent = [e.code, e.message, e.hint].filter(Boolean).join(": ");
      if (localStorage.getItem(resumeKey(scene?.id ?? "", row.file))) row.why.textContent += " · choose the file again to resume";
    }
  };

  const chunkTransport = (s: Scene, file: File): ChunkTransport<UploadResult> => ({
    create: (name, size, partSize) => ok(api.POST("/api/v1/scenes/{scene_id}/uploads", { params: { path: { scene_id: s.id } }, body: { name, size, part_size: partSize } })),
    get: async (id) => {
      const { data, response } = await api.GET("/api/v1/uploads/{upload_id}", { params: { path: { upload_id: id } } });
      return response.ok ? (data as UploadSession) : null;
    },
    put: async (id, part, onProgress) => {
      const r = await xhrSend("PUT", `/api/v1/uploads/${encodeURIComponent(id)}/parts/${part.index}`, file.slice(part.start, part.end), (l) => onProgress(l), { "Content-Type": "application/octet-stream" });
      parseJson<UploadSession>(r);
    },
    commit: (id) => ok(api.POST("/api/v1/uploads/{upload_id}/commit", { params: { path: { upload_id: id } } })),
  });
  let chunkChain: Promise<void> = Promise.resolve();

  const runBatch = async (batch: Row[]) => {
    const s = await ensureScene();
    for (const r of batch) r.status.textContent = "uploading";
    const limits = chunkLimits();
    if (batch.length === 1 && batch[0].file.size >= limits.threshold) {
      const row = batch[0];
      // One chunked upload at a time (parts go in order; resumable after a reload).
      const p = chunkChain.then(async () => {
        row.status.textContent = "uploading (resumable)";
        let first = true;
        const { result } = await uploadChunked(s.id, row.file, chunkTransport(s, row.file), localStorage, (sent, total) => {
          if (first && sent > 0) row.status.textContent = `resuming at ${Math.round((sent / total) * 100)}%`;
          first = false;
          row.bar.value = total ? sent / total : 0;
        }, limits.part);
        applyResult(batch, result);
      });
      chunkChain = p.catch(() => {});
      return p;
    }
    const form = new FormData();
    for (const r of batch) form.append("files", r.file, r.file.name);
    const sizes = batch.map((r) => r.file.size);
    const sum = sizes.reduce((a, b) => a + b, 0) || 1;
    const res = await xhrSend("POST", `/api/v1/scenes/${encodeURIComponent(s.id)}/images`, form, (loaded, total) => {
      const sent = total ? (loaded / total) * sum : 0;
      let acc = 0;
      batch.forEach((r, i) => {
        r.bar.value = Math.max(0, Math.min(1, (sent - acc) / (sizes[i] || 1))) * 0.98;
        acc += sizes[i];
      });
    });
    applyResult(batch, parseJson<UploadResult>(res));
  };

  const refreshScene = async () => {
    if (!scene) return;
    const d = await ok(api.GET("/api/v1/scenes/{scene_id}", { params: { path: { scene_id: scene.id } } }));
    scene = d;
    showScene();
    renderWarnings(d.warnings ?? lastWarnings);
  };

  const pump = () => {
    while (alive && active < CONCURRENCY && queue.length) {
      const batch = queue.shift()!;
      active += 1;
      runBatch(batch)
        .catch((err) => fail(batch, err))
        .finally(() => {
          active -= 1;
          updateSummary();
          if (!queue.length && active === 0) {
            renderWarnings(lastWarnings);
            refreshScene().catch(() => {});
          }
          pump();
        });
    }
    updateSummary();
  };

  const enqueue = (files: File[]) => {
    if (!files.length) return;
    const rowOf = new Map<File, Row>(files.map((f) => [f, addRow(f)]));
    const { threshold } = chunkLimits();
    for (const r of planRequests(files, { batchFiles: BATCH_FILES, batchBytes: BATCH_BYTES, chunkThreshold: threshold })) {
      queue.push(r.kind === "chunked" ? [rowOf.get(r.file)!] : r.files.map((f) => rowOf.get(f)!));
    }
    pump();
  };

  fileInput.addEventListener("change", () => {
    enqueue(Array.from(fileInput.files ?? []));
    fileInput.value = "";
  });
  folderInput.addEventListener("change", () => {
    enqueue(Array.from(folderInput.files ?? []).filter((f) => !f.name.startsWith(".")));
    folderInput.value = "";
  });
  drop.addEventListener("dragover", (e) => {
    e.preventDefault();
    drop.classList.add("over");
  });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", async (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    if (e.dataTransfer) enqueue((await droppedFiles(e.dataTransfer)).filter((f) => !f.name.startsWith(".")));
  });

  // Job form from GET /options.
  let form: OptionsForm | null = null;
  try {
    const doc = await ok(api.GET("/api/v1/options"));
    form = renderOptionsForm(doc, "gaussians");
    formBox.append(form.element);
  } catch (err) {
    formBox.append(h("p", { class: "error" }, `Could not load job options: ${(err as Error).message}`));
  }
  startBtn.addEventListener("click", async () => {
    if (!scene || !form) return;
    jobMsg.textContent = "";
    let body;
    try {
      body = form.value();
    } catch (err) {
      jobMsg.textContent = (err as Error).message;
      return;
    }
    startBtn.disabled = true;
    try {
      const job = await ok(api.POST("/api/v1/scenes/{scene_id}/jobs", { params: { path: { scene_id: scene.id } }, body }));
      go(`/jobs/${job.id}`);
    } catch (err) {
      const e = err as { code?: string; message: string; hint?: string };
      jobMsg.textContent = [e.code, e.message, e.hint].filter(Boolean).join(": ");
      startBtn.disabled = false;
    }
  });

  return () => {
    alive = false;
  };
}
