// Server-sent events over fetch, so the bearer token goes in a header, with reconnection
// that resumes after the last event id (Last-Event-ID header), as EventSource would.

export interface SseEvent {
  event: string;
  data: string;
  id?: string;
}

/** Incremental text/event-stream parser (WHATWG rules: CR/LF/CRLF, comments, multi-line data, retry). */
export class SseParser {
  private buf = "";
  private data: string[] = [];
  private event = "";
  private id: string | undefined;
  lastEventId: string | undefined;
  retry: number | undefined;
  private first = true;

  feed(chunk: string): SseEvent[] {
    if (this.first && chunk.length) {
      if (chunk.charCodeAt(0) === 0xfeff) chunk = chunk.slice(1);
      this.first = false;
    }
    this.buf += chunk;
    const out: SseEvent[] = [];
    for (;;) {
      const m = /\r\n|\r|\n/.exec(this.buf);
      if (!m) break;
      // A lone CR at the end may be the first half of CRLF: wait for more input.
      if (m[0] === "\r" && m.index === this.buf.length - 1) break;
      const line = this.buf.slice(0, m.index);
      this.buf = this.buf.slice(m.index + m[0].length);
      const ev = this.line(line);
      if (ev) out.push(ev);
    }
    return out;
  }

  private line(line: string): SseEvent | null {
    if (line === "") {
      if (this.id !== undefined) this.lastEventId = this.id;
      if (!this.data.length) {
        this.event = "";
        return null;
      }
      const ev: SseEvent = { event: this.event || "message", data: this.data.join("\n"), id: this.lastEventId };
      this.data = [];
      this.event = "";
      return ev;
    }
    if (line.startsWith(":")) return null;
    const i = line.indexOf(":");
    const field = i < 0 ? line : line.slice(0, i);
    let value = i < 0 ? "" : line.slice(i + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (field === "data") this.data.push(value);
    else if (field === "event") this.event = value;
    else if (field === "id") {
      if (!value.includes("\0")) this.id = value;
    } else if (field === "retry" && /^\d+$/.test(value)) this.retry = Number(value);
    return null;
  }
}

export interface SseOptions {
  headers?: () => Record<string, string>;
  onEvent: (ev: SseEvent) => void;
  onOpen?: () => void;
  /** Called on every disconnect; `fatal` when the client gives up (4xx other than 408/429). */
  onError?: (err: unknown, fatal: boolean) => void;
  fetchImpl?: typeof fetch;
  initialRetryMs?: number;
  maxRetryMs?: number;
  schedule?: (fn: () => void, ms: number) => unknown;
}

export class HttpStatusError extends Error {
  constructor(public status: number) {
    super(`HTTP ${status}`);
  }
}

export function isFatalStatus(status: number): boolean {
  return status >= 400 && status < 500 && status !== 408 && status !== 429;
}

export class SseClient {
  lastEventId: string | undefined;
  private closed = false;
  private ctrl: AbortController | null = null;
  private retryMs: number;
  private failures = 0;
  connects = 0;

  constructor(
    private url: string,
    private opts: SseOptions,
  ) {
    this.retryMs = opts.initialRetryMs ?? 1000;
  }

  start(): this {
    void this.connect();
    return this;
  }

  close(): void {
    this.closed = true;
    this.ctrl?.abort();
  }

  get isClosed(): boolean {
    return this.closed;
  }

  /** Delay before the next reconnection: the server's `retry`, doubled per consecutive failure, capped. */
  nextDelay(): number {
    const max = this.opts.maxRetryMs ?? 15000;
    return Math.min(max, this.retryMs * 2 ** Math.max(0, this.failures - 1));
  }

  private async connect(): Promise<void> {
    if (this.closed) return;
    this.connects += 1;
    const f = this.opts.fetchImpl ?? fetch.bind(globalThis);
    this.ctrl = new AbortController();
    const headers: Record<string, string> = { Accept: "text/event-stream", ...(this.opts.headers?.() ?? {}) };
    if (this.lastEventId !== undefined) headers["Last-Event-ID"] = this.lastEventId;
    const parser = new SseParser();
    try {
      const res = await f(this.url, { headers, signal: this.ctrl.signal, cache: "no-store" });
      if (!res.ok || !res.body) throw new HttpStatusError(res.status);
      this.failures = 0;
      this.opts.onOpen?.();
      const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        for (const ev of parser.feed(value)) {
          if (ev.id !== undefined) this.lastEventId = ev.id;
          if (this.closed) return;
          this.opts.onEvent(ev);
        }
        if (parser.retry !== undefined) this.retryMs = parser.retry;
      }
      if (parser.retry !== undefined) this.retryMs = parser.retry;
      if (parser.lastEventId !== undefined) this.lastEventId = parser.lastEventId;
      this.failures += 1;
      this.opts.onError?.(new Error("stream ended"), false);
    } catch (err) {
      if (this.closed) return;
      const fatal = err instanceof HttpStatusError && isFatalStatus(err.status);
      this.failures += 1;
      this.opts.onError?.(err, fatal);
      if (fatal) {
        this.closed = true;
        return;
      }
    }
    if (this.closed) return;
    const schedule = this.opts.schedule ?? ((fn: () => void, ms: number) => setTimeout(fn, ms));
    schedule(() => void this.connect(), this.nextDelay());
  }
}

/** Parses an event's data as JSON when it is JSON; otherwise returns the text. */
export function eventPayload(ev: SseEvent): unknown {
  try {
    return JSON.parse(ev.data);
  } catch {
    return ev.data;
  }
}
