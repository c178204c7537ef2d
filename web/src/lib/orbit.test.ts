import { describe, expect, it } from "vitest";
import {
  cameraPosition, cross, defaultOrbit, dot, flattenPose, lookAt, lookAtPoint, norm, orbitFromCameras,
  orbitFromPose, orbitPose, pan, poseAxes, rotate, sub, verticalFov, zoom, type Mat4, type Vec3,
} from "./orbit";

const close = (a: number[], b: number[], eps = 1e-6) => a.forEach((v, i) => expect(v).toBeCloseTo(b[i], -Math.log10(eps)));

function expectRotation(m: Mat4) {
  const { x, y, z } = poseAxes(m);
  for (const v of [x, y, z]) expect(norm(v)).toBeCloseTo(1, 9);
  expect(dot(x, y)).toBeCloseTo(0, 9);
  expect(dot(y, z)).toBeCloseTo(0, 9);
  close(cross(x, y), z); // right-handed: x × y = z
  close(m.slice(12), [0, 0, 0, 1]);
}

describe("lookAt (OpenCV c2w, row-major)", () => {
  it("looks along +z with y down when up is -y", () => {
    const m = lookAt([0, 0, -5], [0, 0, 0], [0, -1, 0]);
    close(m, [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, -5, 0, 0, 0, 1]);
  });
  it("forward column points at the target and the image's up is world up", () => {
    const eye: Vec3 = [3, 1, 2];
    const m = lookAt(eye, [0, 0, 0], [0, 0, 1]);
    expectRotation(m);
    const { y, z, c } = poseAxes(m);
    close(c, eye);
    close(z, sub([0, 0, 0], eye).map((v) => v / norm(eye)));
    expect(dot(y, [0, 0, 1])).toBeLessThan(0); // y points down
  });
});

describe("orbit", () => {
  it("keeps the target at the view centre while rotating, at the same radius", () => {
    let s = { ...defaultOrbit(), target: [0.5, -0.2, 1] as Vec3, radius: 2 };
    for (let i = 0; i < 10; i++) {
      s = rotate(s, 0.37, 0.11);
      const m = orbitPose(s);
      expectRotation(m);
      const { z, c } = poseAxes(m);
      expect(norm(sub(c, s.target))).toBeCloseTo(2, 9);
      const toT = sub(s.target, c);
      close(z, toT.map((v) => v / norm(toT)));
    }
  });
  it("clamps elevation short of the poles", () => {
    const s = rotate(defaultOrbit(), 0, 10);
    expect(s.elevation).toBeLessThan(Math.PI / 2);
    expectRotation(orbitPose(s));
  });
  it("zoom scales the radius within limits", () => {
    expect(zoom(defaultOrbit(), 0.5).radius).toBeCloseTo(1.5);
    expect(zoom(defaultOrbit(), 1e-9).radius).toBeGreaterThan(0);
  });
  it("pan moves the target in the image plane, opposite to the drag", () => {
    const s0 = defaultOrbit();
    const s1 = pan(s0, 10, 0, 100);
    const { x, z } = poseAxes(orbitPose(s0));
    const d = sub(s1.target, s0.target);
    expect(dot(d, x)).toBeLessThan(0);
    expect(dot(d, z)).toBeCloseTo(0, 9);
    expect(s1.radius).toBe(s0.radius);
  });
  it("orbitFromPose reproduces the camera position and looks at the target", () => {
    const eye: Vec3 = [1, -2, 3];
    const up: Vec3 = [0, -1, 0];
    const target: Vec3 = [0.1, 0.2, 0.3];
    const s = orbitFromPose(lookAt(eye, target, up), target, up, 40);
    close(cameraPosition(s), eye);
    close(orbitPose(s), lookAt(eye, target, up));
    expect(s.fov).toBe(40);
  });
});

describe("cameras.json", () => {
  it("flattens 4×4 and 3×4 poses", () => {
    expect(flattenPose([[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])).toHaveLength(16);
    expect(flattenPose([[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3]]).slice(12)).toEqual([0, 0, 0, 1]);
    expect(() => flattenPose([[1, 2]])).toThrow();
  });
  it("vertical fov from fy and height", () => {
    expect(verticalFov({ c2w: [], fy: 100, height: 200 })).toBeCloseTo(90);
    expect(verticalFov({ c2w: [] }, 55)).toBe(55);
  });
  it("finds the point a ring of cameras looks at and starts at the first training camera", () => {
    const target: Vec3 = [0.2, 0.1, -0.3];
    const up: Vec3 = [0, 0, 1];
    const cams = Array.from({ length: 8 }, (_, i) => {
      const a = (i / 8) * 2 * Math.PI;
      const eye: Vec3 = [target[0] + 2 * Math.cos(a), target[1] + 2 * Math.sin(a), target[2] + 0.5];
      const m = lookAt(eye, target, up);
      return { name: `v${i}`, width: 640, height: 480, fx: 500, fy: 500, cx: 320, cy: 240, split: i === 0 ? "test" : "train",
        c2w: [m.slice(0, 4), m.slice(4, 8), m.slice(8, 12), m.slice(12)] };
    });
    const p = lookAtPoint(cams.map((c) => flattenPose(c.c2w)));
    close(p!, target, 1e-6);
    const s = orbitFromCameras(cams);
    close(s.target, target, 1e-6);
    close(s.up, up, 1e-6);
    close(cameraPosition(s), poseAxes(flattenPose(cams[1].c2w)).c, 1e-6);
    expect(s.fov).toBeCloseTo(2 * Math.atan(240 / 500) * 180 / Math.PI);
  });
  it("falls back when cameras are parallel", () => {
    const cams = [0, 1, 2].map((i) => ({ c2w: lookAt([i, 0, 0], [i, 0, 5], [0, -1, 0]) }));
    const s = orbitFromCameras(cams);
    expect(s.target.every(Number.isFinite)).toBe(true);
    expect(s.radius).toBeGreaterThan(0);
  });
});

import { camerasInFrames, poseToInput, poseToNormalised, similarityParts } from "./orbit";
describe("frames (normalised ↔ input)", () => {
  const s = 2.5;
  const c = Math.cos(0.7), n = Math.sin(0.7);
  const T = [[s * c, -s * n, 0, 1], [s * n, s * c, 0, -2], [0, 0, s, 0.5], [0, 0, 0, 1]];
  it("splits a similarity", () => {
    const p = similarityParts(T);
    expect(p.s).toBeCloseTo(s);
    close(p.t, [1, -2, 0.5]);
  });
  it("round-trips a pose and keeps its rotation orthonormal", () => {
    const pose = lookAt([0.3, -0.4, 1.2], [0, 0, 0], [0, -1, 0]);
    const inp = poseToInput(pose, T);
    expectRotation(inp);
    close(poseAxes(inp).c, [s * (c * 0.3 + n * 0.4) + 1, s * (n * 0.3 - c * 0.4) - 2, s * 1.2 + 0.5]);
    close(poseToNormalised(inp, T), pose);
  });
  it("gives both frames from either kind of cameras.json", () => {
    const pose = lookAt([0.3, -0.4, 1.2], [0, 0, 0], [0, -1, 0]);
    const inp = poseToInput(pose, T);
    const a = camerasInFrames({ cameras: [{ c2w: pose }], to_input: T });
    close(flattenPose(a.input![0].c2w), inp);
    const b = camerasInFrames({ frame: "input", cameras: [{ c2w: inp }], to_input: T });
    close(flattenPose(b.normalised![0].c2w), pose);
    expect(camerasInFrames({ frame: "input", cameras: [{ c2w: inp }] }).normalised).toBeNull();
    expect(camerasInFrames({ cameras: [{ c2w: pose }] }).input).toBeNull();
  });
});
