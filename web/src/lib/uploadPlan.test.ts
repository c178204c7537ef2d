import { describe, expect, it } from "vitest";
import { planRequests } from "./uploadPlan";

const lim = { batchFiles: 3, batchBytes: 100, chunkThreshold: 1000 };
const f = (name: string, size: number, type = "") => ({ name, size, type });

describe("planRequests", () => {
  it("batches small images by count and bytes, keeping order", () => {
    const plan = planRequests([f("a.jpg", 10), f("b.jpg", 10), f("c.jpg", 10), f("d.jpg", 90), f("e.jpg", 20)], lim);
    expect(plan.map((r) => (r.kind === "multipart" ? r.files.map((x) => x.name) : [r.file.name]))).toEqual([["a.jpg", "b.jpg", "c.jpg"], ["d.jpg"], ["e.jpg"]]);
  });
  it("sends large files chunked and zips/videos alone", () => {
    const plan = planRequests([f("a.jpg", 10), f("big.tif", 5000), f("set.zip", 50), f("clip.bin", 50, "video/mp4"), f("b.jpg", 10)], lim);
    expect(plan.map((r) => r.kind)).toEqual(["chunked", "multipart", "multipart", "multipart"]);
    expect(plan[0]).toEqual({ kind: "chunked", file: f("big.tif", 5000) });
    expect(plan[3]).toEqual({ kind: "multipart", files: [f("a.jpg", 10), f("b.jpg", 10)] });
  });
  it("an image bigger than a batch still goes alone", () => {
    expect(planRequests([f("a.jpg", 500)], lim)).toEqual([{ kind: "multipart", files: [f("a.jpg", 500)] }]);
  });
});
