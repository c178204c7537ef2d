// Server-rendered view: poses go over the WebSocket, JPEG frames come back; HTTP /render as a fallback.
import { authHeaders, problemFromText, streamUrl } from "../api/client";
import { LatestFrameScheduler, frameSize, type FrameRequest } from "./frames";
import { h } from "./dom";
import { orbitPose, pan, rotate, zoom, type OrbitState, type Vec3 } from "./orbit";
import { project } from "./campath";

const IDLE_MS = 180;

/** Where frames come from: a job of the signed-in owner (by default), or a share link (pages/share.ts). */
export interface FrameSource {
  streamUrl(): Promise<string>; // a WebSocket URL with a fresh ticket
  renderUrl(q: URLSearchParams): string; // GET one JPEG
  headers(): Record<string, string>;
}

export function jobFrames(jobId: string): FrameSource {
  return {
    streamUrl: () => streamUrl(jobId),
    renderUrl: (q) => `/api/v1/jobs/${encodeURIComponent(jobId)}/render?${q}`,
    headers: authHeaders,
  };
}

export interface StreamViewOpts {
  jobId: string;
  orbit: OrbitState;
  live?: () => boolean; // re-request periodically while the job trains
  source?: FrameSource;
}

export class StreamView {
  readonly element: HTMLElement;
  readonly canvas: HTMLCanvasElement;
  private ctx: CanvasRenderingContext2D;
  private hud: HTMLElement;
  private sched: LatestFrameScheduler;
  private ws: WebSocket | null = null;
  private mode: "ws" | "http" = "ws";
  private wsFrames = 0;
  private wsRetries = 0;
  private meta: { seq?: number; w?: number; h?: number } | null = null;
  private moving = false;
  private idleTimer: ReturnType<typeof setTimeout> | null = null;
  private tickTimer: ReturnType<typeof setInterval>;
  private frameTimes: number[] = [];
  private lastSize = "";
  private message = "";
  private closed = false;
  private pointers = new Map<number, { x: number; y: number }>();
  private home: OrbitState;
  orbit: OrbitState;
  private ro: ResizeObserver;
  private overlay: HTMLCanvasElement;
  private path: { line: Vec3[]; marks: Vec3[] } = { line: [], marks: [] };

  private source: FrameSource;

  constructor(private opts: StreamViewOpts) {
    this.source = opts.source ?? jobFrames(opts.jobId);
    this.orbit = opts.orbit;
    this.home = opts.orbit;
    this.canvas = h("canvas", {
      tabindex: 0, "data-testid": "stream-canvas", "data-frames": 0, role: "img",
      "aria-label": "Rendered view. Drag to orbit, right-drag or shift-drag to pan, wheel to zoom; arrow keys orbit, shift+arrows pan, + and - zoom, R resets.",
    });
    this.ctx = this.canvas.getContext("2d")!;
    this.hud = h("div", { class: "hud", "data-testid": "hud", "aria-live": "off" });
    // A camera path (the fly-through's preview) drawn over the frames, projected with the current pose.
    this.overlay = h("canvas", { class: "overlay", "data-testid": "path-overlay", "data-points": 0, "aria-hidden": "true" });
    this.element = h("div", { class: "viewport" }, this.canvas, this.overlay, this.hud);
    this.sched = new LatestFrameScheduler((r) => this.send(r), 8000);
    this.bindInput();
    this.ro = new ResizeObserver(() => this.resize());
    this.ro.observe(this.element);
    this.tickTimer = setInterval(() => {
      this.sched.tick();
      // Over the WebSocket the server re-renders on each new checkpoint by itself; over HTTP, ask again.
      if (this.mode === "http" && this.opts.live?.() && !this.moving && !this.sched.inflight) this.requestFrame();
      this.drawHud();
    }, 2500);
    void this.connect();
  }

  /** Draws `line` (a sampled path) and `marks` (its keyframes) over the view; empty lists clear it. */
  setPath(line: Vec3[], marks: Vec3[] = []): void {
    this.path = { line, marks };
    this.drawOverlay();
  }

  private drawOverlay(): void {
    const r = this.canvas.getBoundingClientRect();
    const dpr = Math.min(2, window.devicePixelRatio || 1);
    const w = Math.max(1, Math.round(r.width * dpr));
    const hh = Math.max(1, Math.round(r.height * dpr));
    if (this.overlay.width !== w || this.overlay.height !== hh) {
      this.overlay.width = w;
      this.overlay.height = hh;
    }
    const g = this.overlay.getContext("2d");
    if (!g) return;
    g.clearRect(0, 0, w, hh);
    const pose = orbitPose(this.orbit);
    const px = (p: Vec3) => project(p, pose, this.orbit.fov, w, hh);
    let drawn = 0;
    g.strokeStyle = "#ffcc33";
    g.lineWidth = 2 * dpr;
    g.beginPath();
    let pen = false;
    for (const p of this.path.line) {
      const q = px(p);
      if (!q) {
        pen = false;
        continue;
      }
      if (pen) g.lineTo(q[0], q[1]);
      else g.moveTo(q[0], q[1]);
      pen = true;
      drawn++;
    }
    g.stroke();
    g.fillStyle = "#ff6633";
    for (const p of this.path.marks) {
      const q = px(p);
      if (!q) continue;
      g.beginPath();
      g.arc(q[0], q[1], 4 * dpr, 0, 2 * Math.PI);
      g.fill();
    }
    this.overlay.dataset.points = String(drawn);
  }

  get frames(): number {
    return this.sched.drawn;
  }

  private async connect(): Promise<void> {
    if (this.closed) return;
    let opened = false;
    let url: string;
    try {
      url = await this.source.streamUrl(); // a fresh ticket: the token never goes in a URL
    } catch (err) {
      const e = err as Error & { code?: string };
      this.useHttp(`no stream ticket (${[e.code, e.message].filter(Boolean).join(": ")})`);
      return;
    }
    if (this.closed) return;
    try {
      this.ws = new WebSocket(url);
    } catch {
      this.useHttp("WebSocket unavailable");
      return;
    }
    const ws = this.ws;
    ws.binaryType = "blob";
    ws.onopen = () => {
      opened = true;
      this.mode = "ws";
      this.sched.fail(); // (re)send whatever is pending on the new socket
      this.requestFrame();
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") {
        try {
          const m = JSON.parse(ev.data) as { seq?: number; w?: number; h?: number; error?: string; detail?: string; code?: string };
          if (m.error || m.code || m.detail) {
            this.message = [m.code, m.error ?? m.detail].filter(Boolean).join(": ");
            this.drawHud();
            if (m.seq !== undefined) this.sched.frame(m.seq);
            else this.sched.fail();
          } else this.meta = m;
        } catch {
          /* ignore non-JSON text */
        }
        return;
      }
      const seq = this.meta?.seq;
      this.meta = null;
      this.wsFrames += 1;
      this.onFrame(seq, ev.data as Blob);
    };
    ws.onerror = () => {};
    ws.onclose = () => {
      if (this.closed || this.ws !== ws) return;
      this.ws = null;
      if (!opened || (this.wsFrames === 0 && this.wsRetries >= 1) || this.wsRetries >= 3) {
        this.useHttp(opened ? "stream closed" : "WebSocket failed");
        return;
      }
      this.wsRetries += 1;
      setTimeout(() => void this.connect(), 800);
    };
  }

  private useHttp(why: string): void {
    this.mode = "http";
    this.message = `${why}; using HTTP frames`;
    this.sched.fail();
    this.requestFrame();
  }

  private send(r: FrameRequest): void {
    if (this.mode === "ws") {
      if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify(r));
      // else: kept in flight; onopen re-sends via fail()+requestFrame()
      return;
    }
    const q = new URLSearchParams({ pose: r.pose.map((v) => Number(v.toFixed(6))).join(","), w: String(r.w), h: String(r.h), fov: String(Number(r.fov.toFixed(3))) });
    fetch(this.source.renderUrl(q), { headers: this.source.headers() })
      .then(async (res) => {
        if (!res.ok) throw problemFromText(res.status, await res.text());
        return res.blob();
      })
      .then((b) => this.onFrame(r.seq, b))
      .catch((err: Error & { code?: string }) => {
        this.message = [err.code, err.message].filter(Boolean).join(": ");
        this.drawHud();
        setTimeout(() => this.sched.fail(), 1000);
      });
  }

  private onFrame(seq: number | undefined, blob: Blob): void {
    if (!this.sched.frame(seq)) return;
    createImageBitmap(blob)
      .then((bmp) => {
        if (this.closed) return;
        this.ctx.imageSmoothingEnabled = true;
        this.ctx.drawImage(bmp, 0, 0, this.canvas.width, this.canvas.height);
        bmp.close();
        const now = performance.now();
        this.frameTimes.push(now);
        while (this.frameTimes.length && now - this.frameTimes[0] > 2000) this.frameTimes.shift();
        this.message = "";
        this.canvas.dataset.frames = String(this.sched.drawn);
        this.drawHud();
      })
      .catch(() => {
        this.message = "could not decode a frame";
      });
  }

  private drawHud(): void {
    const fps = this.frameTimes.length > 1 ? ((this.frameTimes.length - 1) * 1000) / (this.frameTimes[this.frameTimes.length - 1] - this.frameTimes[0]) : 0;
    this.hud.textContent = `${this.mode.toUpperCase()} ${this.lastSize} · ${fps.toFixed(1)} fps · ${this.sched.drawn} frames${this.sched.dropped ? `, ${this.sched.dropped} stale` : ""}${this.message ? ` · ${this.message}` : ""}`;
  }

  private resize(): void {
    const r = this.canvas.getBoundingClientRect();
    const dpr = Math.min(2, window.devicePixelRatio || 1);
    const w = Math.max(1, Math.round(r.width * dpr));
    const hh = Math.max(1, Math.round(r.height * dpr));
    if (w !== this.canvas.width || hh !== this.canvas.height) {
      this.canvas.width = w;
      this.canvas.height = hh;
      this.requestFrame();
      this.drawOverlay();
    }
  }

  requestFrame(): void {
    const r = this.canvas.getBoundingClientRect();
    const { w, h: hh } = frameSize(r.width || 640, r.height || 480, Math.min(2, window.devicePixelRatio || 1), this.moving);
    this.lastSize = `${w}×${hh}`;
    this.sched.request(orbitPose(this.orbit), w, hh, this.orbit.fov, this.moving);
  }

  /** Applies a camera change: low resolution now, full resolution once still. */
  private change(next: OrbitState): void {
    this.orbit = next;
    this.moving = true;
    if (this.path.line.length || this.path.marks.length) this.drawOverlay();
    this.requestFrame();
    if (this.idleTimer) clearTimeout(this.idleTimer);
    this.idleTimer = setTimeout(() => {
      this.moving = false;
      this.requestFrame();
    }, IDLE_MS);
  }

  reset(): void {
    this.change(this.home);
  }

  private bindInput(): void {
    const c = this.canvas;
    const height = () => c.getBoundingClientRect().height || 480;
    let mode: "orbit" | "pan" = "orbit";
    let pinch: { d: number; mx: number; my: number } | null = null;
    c.addEventListener("contextmenu", (e) => e.preventDefault());
    c.addEventListener("pointerdown", (e) => {
      c.setPointerCapture(e.pointerId);
      this.pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
      mode = e.button === 2 || e.button === 1 || e.shiftKey || e.ctrlKey ? "pan" : "orbit";
      if (this.pointers.size === 2) {
        const [a, b] = [...this.pointers.values()];
        pinch = { d: Math.hypot(a.x - b.x, a.y - b.y), mx: (a.x + b.x) / 2, my: (a.y + b.y) / 2 };
      }
    });
    c.addEventListener("pointermove", (e) => {
      const p = this.pointers.get(e.pointerId);
      if (!p) return;
      const dx = e.clientX - p.x;
      const dy = e.clientY - p.y;
      p.x = e.clientX;
      p.y = e.clientY;
      if (this.pointers.size >= 2 && pinch) {
        const [a, b] = [...this.pointers.values()];
        const d = Math.hypot(a.x - b.x, a.y - b.y);
        const mx = (a.x + b.x) / 2;
        const my = (a.y + b.y) / 2;
        let s = zoom(this.orbit, pinch.d / Math.max(d, 1));
        s = pan(s, mx - pinch.mx, my - pinch.my, height());
        pinch = { d, mx, my };
        this.change(s);
      } else if (dx || dy) {
        this.change(mode === "pan" ? pan(this.orbit, dx, dy, height()) : rotate(this.orbit, -dx * 0.008, dy * 0.008));
      }
    });
    const up = (e: PointerEvent) => {
      this.pointers.delete(e.pointerId);
      if (this.pointers.size < 2) pinch = null;
    };
    c.addEventListener("pointerup", up);
    c.addEventListener("pointercancel", up);
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.change(zoom(this.orbit, Math.exp(Math.max(-1, Math.min(1, e.deltaY * 0.0015)))));
    }, { passive: false });
    c.addEventListener("keydown", (e) => {
      const step = 0.08;
      const px = 24;
      let next: OrbitState | null = null;
      switch (e.key) {
        case "ArrowLeft": next = e.shiftKey ? pan(this.orbit, -px, 0, height()) : rotate(this.orbit, step, 0); break;
        case "ArrowRight": next = e.shiftKey ? pan(this.orbit, px, 0, height()) : rotate(this.orbit, -step, 0); break;
        case "ArrowUp": next = e.shiftKey ? pan(this.orbit, 0, -px, height()) : rotate(this.orbit, 0, -step); break;
        case "ArrowDown": next = e.shiftKey ? pan(this.orbit, 0, px, height()) : rotate(this.orbit, 0, step); break;
        case "+": case "=": case "PageUp": next = zoom(this.orbit, 0.9); break;
        case "-": case "_": case "PageDown": next = zoom(this.orbit, 1.1); break;
        case "r": case "R": case "Home": next = this.home; break;
        default: return;
      }
      e.preventDefault();
      this.change(next);
    });
  }

  close(): void {
    this.closed = true;
    this.ro.disconnect();
    clearInterval(this.tickTimer);
    if (this.idleTimer) clearTimeout(this.idleTimer);
    const ws = this.ws;
    this.ws = null;
    ws?.close();
  }
}
