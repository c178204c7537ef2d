import { afterEach, describe, expect, it, vi } from "vitest";

afterEach(() => {
  vi.unstubAllGlobals();
  vi.resetModules();
});

/** The client module loaded against a fake page (location, localStorage) and a fake fetch. */
async function loadClient(fetchImpl: (req: Request) => Promise<Response>) {
  const store = new Map<string, string>([["photofield.token", "pf_secret-token"]]);
  vi.stubGlobal("location", { origin: "https://pf.example", protocol: "https:", host: "pf.example" });
  vi.stubGlobal("localStorage", {
    getItem: (k: string) => store.get(k) ?? null,
    setItem: (k: string, v: string) => void store.set(k, v),
    removeItem: (k: string) => void store.delete(k),
  });
  vi.stubGlobal("fetch", vi.fn(fetchImpl));
  vi.resetModules();
  return import("./client");
}

describe("stream tickets", () => {
  it("are fetched with the token in the header, and only the ticket goes in the WebSocket URL", async () => {
    const seen: Request[] = [];
    const client = await loadClient(async (req) => {
      seen.push(req.clone());
      return new Response(JSON.stringify({ ticket: "pft_abc.d-e_f", expires_at: "2026-01-01T00:01:00+00:00", job_id: "j/1", scope: "stream" }),
        { status: 201, headers: { "content-type": "application/json" } });
    });
    const url = await client.streamUrl("j/1");
    expect(url).toBe("wss://pf.example/api/v1/jobs/j%2F1/stream?ticket=pft_abc.d-e_f");
    expect(url).not.toContain("access_token");
    expect(url).not.toContain("pf_secret-token");
    expect(seen).toHaveLength(1);
    expect(seen[0].method).toBe("POST");
    expect(new URL(seen[0].url).pathname).toBe("/api/v1/jobs/j%2F1/tickets");
    expect(seen[0].headers.get("Authorization")).toBe("Bearer pf_secret-token");
    expect(await seen[0].json()).toEqual({ scope: "stream" });
  });

  it("raise the problem when the server refuses", async () => {
    const client = await loadClient(async () =>
      new Response(JSON.stringify({ type: "t", title: "Not Found", status: 404, code: "NOT_FOUND", detail: "No job j." }),
        { status: 404, headers: { "content-type": "application/problem+json" } }));
    await expect(client.getTicket("j", "events")).rejects.toMatchObject({ status: 404, code: "NOT_FOUND" });
  });

  it("build ws: URLs on plain http", async () => {
    const { streamUrlFor } = await loadClient(async () => new Response("{}"));
    expect(streamUrlFor("j", "pft_x.y", { protocol: "http:", host: "127.0.0.1:8000" })).toBe("ws://127.0.0.1:8000/api/v1/jobs/j/stream?ticket=pft_x.y");
  });
});
