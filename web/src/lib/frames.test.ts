import { describe, expect, it } from "vitest";
import { LatestFrameScheduler, frameSize, type FrameRequest } from "./frames";

const P = (v: number) => Array(16).fill(v);

describe("LatestFrameScheduler", () => {
  it("keeps one request in flight and sends only the latest pending pose", () => {
    const sent: FrameRequest[] = [];
    const s = new LatestFrameScheduler((r) => sent.push(r));
    s.request(P(1), 160, 120, 50);
    s.request(P(2), 160, 120, 50);
    s.request(P(3), 160, 120, 50);
    expect(sent.map((r) => r.pose[0])).toEqual([1]);
    expect(s.frame(sent[0].seq)).toBe(true);
    expect(sent.map((r) => r.pose[0])).toEqual([1, 3]); // 2 was superseded, never sent
    expect(sent[1].seq).toBeGreaterThan(sent[0].seq);
    expect(s.frame(sent[1].seq)).toBe(true);
    expect(s.inflight).toBeNull();
  });
  it("drops frames older than the newest drawn one", () => {
    const sent: FrameRequest[] = [];
    const s = new LatestFrameScheduler((r) => sent.push(r));
    s.request(P(1), 8, 8, 50);
    expect(s.frame(5)).toBe(true);
    expect(s.frame(3)).toBe(false);
    expect(s.frame(4)).toBe(false);
    expect(s.frame(5)).toBe(true); // the same view re-rendered by the server (new checkpoint)
    expect(s.dropped).toBe(2);
    expect(s.drawn).toBe(2);
  });
  it("a late answer to an old request does not release the newer in-flight one", () => {
    const sent: FrameRequest[] = [];
    let now = 0;
    const s = new LatestFrameScheduler((r) => sent.push(r), 1000, () => now);
    s.request(P(1), 8, 8, 50);
    now = 2000;
    s.tick(); // lost: re-sent with a new seq
    expect(sent).toHaveLength(2);
    expect(s.frame(sent[0].seq)).toBe(true); // the old one turns up late: draw it, still wait for the new
    expect(s.inflight?.seq).toBe(sent[1].seq);
    s.request(P(9), 8, 8, 50);
    expect(sent).toHaveLength(2);
    expect(s.frame(sent[1].seq)).toBe(true);
    expect(sent).toHaveLength(3);
    expect(sent[2].pose[0]).toBe(9);
  });
  it("fail() releases the in-flight request", () => {
    const sent: FrameRequest[] = [];
    const s = new LatestFrameScheduler((r) => sent.push(r));
    s.request(P(1), 8, 8, 50);
    s.request(P(2), 8, 8, 50);
    s.fail();
    expect(sent.map((r) => r.pose[0])).toEqual([1, 2]);
  });
});

describe("frameSize", () => {
  it("is small while moving and sharper when still, keeping the aspect", () => {
    expect(frameSize(800, 600, 1, true)).toEqual({ w: 320, h: 240 });
    expect(frameSize(800, 600, 2, false)).toEqual({ w: 960, h: 720 });
    expect(frameSize(360, 480, 1, true)).toEqual({ w: 240, h: 320 });
    const f = frameSize(4, 3, 1, false);
    expect(f.w).toBeGreaterThanOrEqual(16);
    expect(f.h).toBeGreaterThanOrEqual(16);
  });
});
