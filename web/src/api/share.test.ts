import { afterEach, describe, expect, it, vi } from "vitest";

afterEach(() => {
  vi.unstubAllGlobals();
  vi.resetModules();
});

/** The client module on a page that holds a token, with a fake fetch recording what is sent. */
async function loadClient(fetchImpl: (input: RequestInfo | URL, init?: RequestInit) => Promise<Response>) {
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

describe("share links", () => {
  it("address the share's own API, with names encoded per segment", async () => {
    const client = await loadClient(async () => new Response("{}"));
    expect(client.shareBase("pfs_a-b_c")).toBe("/s/pfs_a-b_c");
    expect(client.sharedArtifactUrl("pfs_x", "videos/orbit one.mp4")).toBe("/s/pfs_x/api/artifacts/videos/orbit%20one.mp4");
  });

  it("get a stream ticket from the share without sending the page's token", async () => {
    const calls: { url: string; init?: RequestInit }[] = [];
    const client = await loadClient(async (input, init) => {
      calls.push({ url: String(input), init });
      return new Response(JSON.stringify({ ticket: "pft_t.s", expires_at: "x", job_id: "j", scope: "stream" }), { status: 201 });
    });
    const url = await client.sharedStreamUrl("pfs_k");
    expect(url).toBe("wss://pf.example/s/pfs_k/api/stream?ticket=pft_t.s");
    expect(calls).toHaveLength(1);
    expect(calls[0].url).toBe("/s/pfs_k/api/tickets");
    const headers = new Headers(calls[0].init?.headers);
    expect(headers.get("authorization")).toBeNull();
    expect(JSON.parse(String(calls[0].init?.body))).toEqual({ scope: "stream" });
  });

  it("turn a dead share's 404 into an error", async () => {
    const client = await loadClient(async () => new Response(JSON.stringify({ status: 404, code: "NOT_FOUND", detail: "No such share." }), { status: 404 }));
    await expect(client.sharedStreamUrl("pfs_gone")).rejects.toThrow("No such share.");
  });
});
