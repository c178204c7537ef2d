import { describe, expect, it } from "vitest";
import fixture from "./campath.fixture.json";
import { keyframeOf, poseToQuat, project, quatToMatrix, samplePath, slerp, type Keyframe, type Quat } from "./campath";
import { lookAt, type Mat4, type Vec3 } from "./orbit";

const close = (a: number[], b: number[], eps = 1e-9) => a.forEach((v, i) => expect(Math.abs(v - b[i])).toBeLessThan(eps));

describe("campath", () => {
  it("samples the same spline as the Python engine", () => {
    const keys = fixture.keyframes as Keyframe[];
    const got = samplePath(keys, fixture.n);
    expect(got).toHaveLength(fixture.n);
    got.forEach((s, i) => {
      close(s.position, fixture.positions[i]);
      close(s.rotation, fixture.quaternions[i]);
    });
  });

  it("passes through every keyframe", () => {
    const keys: Keyframe[] = [
      { position: [0, 0, 0], rotation: [1, 0, 0, 0] },
      { position: [1, 2, 0], rotation: [0.7071, 0.7071, 0, 0] },
      { position: [3, 1, 1], rotation: [0, 0, 1, 0] },
    ];
    const s = samplePath(keys, 9); // knots at samples 0, 4, 8
    [0, 4, 8].forEach((f, k) => close(s[f].position, keys[k].position));
  });

  it("slerps unit quaternions", () => {
    const a: Quat = [1, 0, 0, 0];
    const b: Quat = [0, 0, 0, 1];
    for (let u = 0; u <= 1; u += 0.1) expect(Math.hypot(...slerp(a, b, u))).toBeCloseTo(1, 12);
    close(slerp(a, b, 0.5), [Math.SQRT1_2, 0, 0, Math.SQRT1_2]);
  });

  it("turns a pose into a keyframe and back", () => {
    const pose: Mat4 = lookAt([3, 1, 2], [0, 0, 0], [0, 0, 1]);
    const k = keyframeOf(pose, 2);
    expect(k.position).toEqual([3, 1, 2]);
    expect(k.time).toBe(2);
    const r = quatToMatrix(k.rotation);
    close([r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2]],
      [pose[0], pose[1], pose[2], pose[4], pose[5], pose[6], pose[8], pose[9], pose[10]], 1e-12);
    expect(poseToQuat(pose)[0]).toBeGreaterThanOrEqual(0);
  });

  it("projects the point a camera looks at to the image centre", () => {
    const pose = lookAt([3, 0, 0], [0, 0, 0], [0, 0, 1]);
    close(project([0, 0, 0], pose, 50, 640, 360) as number[], [320, 180]);
    expect(project([6, 0, 0] as Vec3, pose, 50, 640, 360)).toBeNull();
    const above = project([0, 0, 0.5], pose, 50, 640, 360) as number[];
    expect(above[1]).toBeLessThan(180); // world up is up in the image
  });
});
