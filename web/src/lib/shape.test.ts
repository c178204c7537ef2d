import { describe, expect, it } from "vitest";
import { applyMatrix, normalFromPoints, scaleFromPoints, validBox } from "./shape";

describe("shape", () => {
  it("takes the floor normal from three points, on the side asked for", () => {
    expect(normalFromPoints([0, 0, 0], [1, 0, 0], [0, 1, 0])).toEqual([0, 0, 1]);
    expect(normalFromPoints([0, 0, 0], [0, 1, 0], [1, 0, 0])![2]).toBeCloseTo(1);
    const n = normalFromPoints([0, 0, 0], [1, 0, 0], [0, 0, 1], [0, -1, 0])!;
    expect(n[1]).toBeCloseTo(-1);
    expect(normalFromPoints([0, 0, 0], [1, 1, 1], [2, 2, 2])).toBeNull();
  });
  it("scales so that two points lie the typed distance apart", () => {
    expect(scaleFromPoints([0, 0, 0], [0, 2, 0], 1, 1)).toBeCloseTo(0.5);
    expect(scaleFromPoints([0, 0, 0], [0, 2, 0], 1, 4)).toBeCloseTo(2);
    expect(scaleFromPoints([0, 0, 0], [0, 0, 0], 1, 1)).toBeNull();
  });
  it("applies a row-major 4x4 and checks boxes", () => {
    expect(applyMatrix([[2, 0, 0, 1], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]], [1, 1, 1])).toEqual([3, 2, 2]);
    expect(validBox({ min: [0, 0, 0], max: [1, 1, 1] })).not.toBeNull();
    expect(validBox({ min: [0, 2, 0], max: [1, 1, 1] })).toBeNull();
  });
});
