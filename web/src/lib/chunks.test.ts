import { describe, expect, it } from "vitest";
import { missingParts, planParts, receivedBytes, resumeKey, uploadChunked, type ChunkTransport, type KV, type Part, type Session } from "./chunks";

class MemKV implements KV {
  m = new Map<string, string>();
  getItem(k: string) { return this.m.get(k) ?? null; }
  setItem(k: string, v: string) { this.m.set(k, v); }
  removeItem(k: string) { this.m.delete(k); }
}

class FakeServer implements ChunkTransport<string> {
  sessions = new Map<string, Session>();
  puts: number[] = [];
  failAt: number | null = null;
  n = 0;
  async create(_name: string, size: number, partSize: number) {
    const s: Session = { id: `u${++this.n}`, size, part_size: partSize, parts_received: [] };
    this.sessions.set(s.id, s);
    return structuredClone(s);
  }
  async get(id: string) {
    const s = this.sessions.get(id);
    return s ? structuredClone(s) : null;
  }
  async put(id: string, part: Part, onProgress: (n: number) => void) {
    if (this.failAt === part.index) {
      this.failAt = null;
      throw new Error("network down");
    }
    onProgress((part.end - part.start) / 2);
    this.puts.push(part.index);
    this.sessions.get(id)!.parts_received.push(part.index);
  }
  async commit(id: string) {
    const s = this.sessions.get(id)!;
    const want = planParts(s.size, s.part_size).length;
    if (new Set(s.parts_received).size !== want) throw new Error("incomplete");
    return `ok:${id}`;
  }
}

describe("planParts", () => {
  it("covers the file exactly with fixed-size parts, the last one short", () => {
    const p = planParts(25, 10);
    expect(p).toEqual([{ index: 0, start: 0, end: 10 }, { index: 1, start: 10, end: 20 }, { index: 2, start: 20, end: 25 }]);
    expect(planParts(20, 10)).toHaveLength(2);
    expect(planParts(0, 10)).toEqual([]);
    expect(() => planParts(5, 0)).toThrow();
  });
  it("missing parts and received bytes", () => {
    const p = planParts(25, 10);
    expect(missingParts(p, [0, 2]).map((x) => x.index)).toEqual([1]);
    expect(receivedBytes(p, [0, 2])).toBe(15);
  });
  it("resume keys depend on scene and file identity", () => {
    const f = { name: "a.zip", size: 5, lastModified: 7 };
    expect(resumeKey("s1", f)).not.toBe(resumeKey("s2", f));
    expect(resumeKey("s1", f)).not.toBe(resumeKey("s1", { ...f, size: 6 }));
  });
});

describe("uploadChunked", () => {
  const file = { name: "big.zip", size: 95, lastModified: 1 };

  it("uploads every part, reports monotone progress and commits", async () => {
    const srv = new FakeServer();
    const kv = new MemKV();
    const progress: number[] = [];
    const r = await uploadChunked("s", file, srv, kv, (n) => progress.push(n), 20);
    expect(r.result).toBe("ok:u1");
    expect(r.resumed).toBe(false);
    expect(srv.puts).toEqual([0, 1, 2, 3, 4]);
    expect(progress[progress.length - 1]).toBe(95);
    expect(progress).toEqual([...progress].sort((a, b) => a - b));
    expect(kv.m.size).toBe(0); // forgotten once committed
  });

  it("resumes after a failure, sending only the missing parts", async () => {
    const srv = new FakeServer();
    const kv = new MemKV();
    srv.failAt = 3;
    await expect(uploadChunked("s", file, srv, kv, () => {}, 20)).rejects.toThrow("network down");
    expect(srv.puts).toEqual([0, 1, 2]);
    srv.puts = [];
    const r = await uploadChunked("s", file, srv, kv, () => {}, 20);
    expect(r.resumed).toBe(true);
    expect(r.sentParts).toEqual([3, 4]);
    expect(r.result).toBe("ok:u1");
  });

  it("starts over when the server forgot the session", async () => {
    const srv = new FakeServer();
    const kv = new MemKV();
    kv.setItem(resumeKey("s", file), "gone");
    const r = await uploadChunked("s", file, srv, kv, () => {}, 20);
    expect(r.resumed).toBe(false);
    expect(r.sentParts).toHaveLength(5);
  });
});
