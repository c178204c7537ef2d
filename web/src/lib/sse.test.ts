import { describe, expect, it } from "vitest";
import { SseClient, SseParser, eventPayload, type SseEvent } from "./sse";

describe("SseParser", () => {
  it("parses events split across chunks, with ids, names, comments and multi-line data", () => {
    const p = new SseParser();
    const out: SseEvent[] = [];
    for (const chunk of [": hello\n\nid: 1\nevent: progress\nda", 'ta: {"progress": 0.5}\n\n', "id: 2\ndata: a\ndata: b\n\n"]) out.push(...p.feed(chunk));
    expect(out).toEqual([
      { event: "progress", data: '{"progress": 0.5}', id: "1" },
      { event: "message", data: "a\nb", id: "2" },
    ]);
    expect(eventPayload(out[0])).toEqual({ progress: 0.5 });
    expect(eventPayload(out[1])).toBe("a\nb");
  });
  it("handles CRLF and CR line endings, a split CRLF, BOM and retry", () => {
    const p = new SseParser();
    const out = [...p.feed("\ufeffretry: 2500\r\ndata: x\r"), ...p.feed("\n\r\ndata: y\r\r\n")];
    expect(out.map((e) => e.data)).toEqual(["x", "y"]);
    expect(p.retry).toBe(2500);
  });
  it("keeps the last event id for following events and ignores blocks without data", () => {
    const p = new SseParser();
    const out = p.feed("id: 7\n\ndata: z\n\n");
    expect(out).toEqual([{ event: "message", data: "z", id: "7" }]);
    expect(p.lastEventId).toBe("7");
  });
});

function streamOf(text: string, keepOpen = false): ReadableStream<Uint8Array> {
  const enc = new TextEncoder();
  return new ReadableStream({
    start(c) {
      c.enqueue(enc.encode(text));
      if (!keepOpen) c.close();
    },
  });
}

describe("SseClient", () => {
  it("reconnects after the stream ends, sending Last-Event-ID and honouring retry", async () => {
    const calls: { headers: Record<string, string> }[] = [];
    const delays: number[] = [];
    const events: SseEvent[] = [];
    const bodies = ["retry: 1234\nid: 10\ndata: {\"state\":\"running\"}\n\n", "id: 11\ndata: {\"state\":\"succeeded\"}\n\n"];
    let pendingReconnect: (() => void) | null = null;
    const client = new SseClient("/events", {
      headers: () => ({ Authorization: "Bearer t" }),
      onEvent: (e) => {
        events.push(e);
        if ((eventPayload(e) as { state: string }).state === "succeeded") client.close();
      },
      fetchImpl: (async (_url: string, init: RequestInit) => {
        calls.push({ headers: init.headers as Record<string, string> });
        return new Response(streamOf(bodies[calls.length - 1] ?? "", calls.length > bodies.length), { status: 200 });
      }) as unknown as typeof fetch,
      schedule: (fn, ms) => {
        delays.push(ms);
        pendingReconnect = fn;
      },
    });
    client.start();
    await vi_wait(() => pendingReconnect !== null);
    expect(calls[0].headers.Authorization).toBe("Bearer t");
    expect(calls[0].headers["Last-Event-ID"]).toBeUndefined();
    expect(delays).toEqual([1234]);
    pendingReconnect!();
    await vi_wait(() => events.length === 2);
    expect(calls[1].headers["Last-Event-ID"]).toBe("10");
    expect(client.lastEventId).toBe("11");
    expect(client.isClosed).toBe(true);
  });

  it("backs off on network errors and gives up on 404", async () => {
    const delays: number[] = [];
    let n = 0;
    let fatal = false;
    const client = new SseClient("/events", {
      onEvent: () => {},
      initialRetryMs: 100,
      onError: (_e, f) => { fatal = f; },
      fetchImpl: (async () => {
        n += 1;
        if (n <= 3) throw new TypeError("network");
        return new Response("nope", { status: 404 });
      }) as unknown as typeof fetch,
      schedule: (fn, ms) => { delays.push(ms); queueMicrotask(fn); },
    });
    client.start();
    await vi_wait(() => fatal);
    expect(delays).toEqual([100, 200, 400]);
    expect(n).toBe(4);
    expect(client.isClosed).toBe(true);
  });
});

async function vi_wait(cond: () => boolean, ms = 2000) {
  const t0 = Date.now();
  while (!cond()) {
    if (Date.now() - t0 > ms) throw new Error("timed out");
    await new Promise((r) => setTimeout(r, 5));
  }
}
