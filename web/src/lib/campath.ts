// Keyframe camera paths, as worker/video/camera_path.py samples them: a uniform Catmull-Rom spline through
// the positions (end tangents mirror the neighbour) and a slerp of the rotations between neighbouring
// keyframes, on the keyframes' clock rescaled to [0, 1]. campath.fixture.json holds the Python side's samples
// of one path; both test suites compare with it. Quaternions are [w, x, y, z] of the camera-to-world rotation
// (OpenCV axes, the scene's normalised frame); Mat4 is row-major, as in orbit.ts.
import type { Mat4, Vec3 } from "./orbit";

export type Quat = [number, number, number, number];

export interface Keyframe {
  position: Vec3;
  rotation: Quat;
  time?: number;
}

export function quatToMatrix(q: Quat): number[][] {
  const n = Math.hypot(...q);
  const [w, x, y, z] = q.map((v) => v / n);
  return [
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ];
}

/** The unit quaternion of a row-major pose's rotation (Shepperd's method), w ≥ 0. */
export function poseToQuat(m: Mat4): Quat {
  const r = (i: number, j: number) => m[i * 4 + j];
  const tr = r(0, 0) + r(1, 1) + r(2, 2);
  let q: Quat;
  if (tr > 0) {
    const s = 2 * Math.sqrt(tr + 1);
    q = [0.25 * s, (r(2, 1) - r(1, 2)) / s, (r(0, 2) - r(2, 0)) / s, (r(1, 0) - r(0, 1)) / s];
  } else if (r(0, 0) > r(1, 1) && r(0, 0) > r(2, 2)) {
    const s = 2 * Math.sqrt(1 + r(0, 0) - r(1, 1) - r(2, 2));
    q = [(r(2, 1) - r(1, 2)) / s, 0.25 * s, (r(0, 1) + r(1, 0)) / s, (r(0, 2) + r(2, 0)) / s];
  } else if (r(1, 1) > r(2, 2)) {
    const s = 2 * Math.sqrt(1 + r(1, 1) - r(0, 0) - r(2, 2));
    q = [(r(0, 2) - r(2, 0)) / s, (r(0, 1) + r(1, 0)) / s, 0.25 * s, (r(1, 2) + r(2, 1)) / s];
  } else {
    const s = 2 * Math.sqrt(1 + r(2, 2) - r(0, 0) - r(1, 1));
    q = [(r(1, 0) - r(0, 1)) / s, (r(0, 2) + r(2, 0)) / s, (r(1, 2) + r(2, 1)) / s, 0.25 * s];
  }
  const n = Math.hypot(...q) * (q[0] < 0 ? -1 : 1);
  return q.map((v) => v / n) as Quat;
}

export function slerp(a: Quat, b: Quat, u: number): Quat {
  const na = Math.hypot(...a);
  const nb = Math.hypot(...b);
  let bb = b.map((v) => v / nb) as Quat;
  const aa = a.map((v) => v / na) as Quat;
  let d = aa.reduce((s, v, i) => s + v * bb[i], 0);
  if (d < 0) {
    bb = bb.map((v) => -v) as Quat;
    d = -d;
  }
  if (d > 0.9995) {
    const q = aa.map((v, i) => v + u * (bb[i] - v));
    const n = Math.hypot(...q);
    return q.map((v) => v / n) as Quat;
  }
  const th = Math.acos(d);
  const s = Math.sin(th);
  return aa.map((v, i) => (Math.sin((1 - u) * th) * v + Math.sin(u * th) * bb[i]) / s) as Quat;
}

export function catmullRom(pts: Vec3[], i: number, u: number): Vec3 {
  const p1 = pts[i];
  const p2 = pts[i + 1];
  const p0 = i > 0 ? pts[i - 1] : (p1.map((v, k) => 2 * v - p2[k]) as Vec3);
  const p3 = i + 2 < pts.length ? pts[i + 2] : (p2.map((v, k) => 2 * v - p1[k]) as Vec3);
  const u2 = u * u;
  const u3 = u2 * u;
  return [0, 1, 2].map((k) => 0.5 * (2 * p1[k] + (p2[k] - p0[k]) * u + (2 * p0[k] - 5 * p1[k] + 4 * p2[k] - p3[k]) * u2 + (3 * p1[k] - p0[k] - 3 * p2[k] + p3[k]) * u3)) as Vec3;
}

/** Where each keyframe lies on [0, 1]: by their times when all have one, else evenly spaced. */
export function knots(keys: Keyframe[]): number[] {
  const n = keys.length;
  if (keys.some((k) => k.time === undefined || k.time === null)) return keys.map((_, i) => (n > 1 ? i / (n - 1) : 0));
  const t = keys.map((k) => k.time as number);
  return t.map((v) => (v - t[0]) / (t[n - 1] - t[0]));
}

export interface PathSample {
  position: Vec3;
  rotation: Quat;
}

/** n samples along the keyframes' path (n ≥ 1; at least two keyframes). */
export function samplePath(keys: Keyframe[], n: number): PathSample[] {
  if (keys.length < 2) return keys.map((k) => ({ position: k.position, rotation: k.rotation }));
  const ks = knots(keys);
  const pts = keys.map((k) => k.position);
  const quats: Quat[] = [];
  for (const k of keys) {
    let q = k.rotation;
    const prev = quats[quats.length - 1];
    if (prev && prev.reduce((s, v, i) => s + v * q[i], 0) < 0) q = q.map((v) => -v) as Quat;
    quats.push(q);
  }
  const out: PathSample[] = [];
  for (let f = 0; f < n; f++) {
    const s = n > 1 ? f / (n - 1) : 0;
    let i = 0;
    while (i < ks.length - 2 && ks[i + 1] <= s) i++;
    const u = Math.min(1, Math.max(0, (s - ks[i]) / (ks[i + 1] - ks[i])));
    const q = slerp(quats[i], quats[i + 1], u);
    out.push({ position: catmullRom(pts, i, u), rotation: (q[0] < 0 ? q.map((v) => -v) : q) as Quat });
  }
  return out;
}

/** A keyframe of a pose (row-major camera-to-world). */
export function keyframeOf(pose: Mat4, time?: number): Keyframe {
  return { position: [pose[3], pose[7], pose[11]], rotation: poseToQuat(pose), ...(time === undefined ? {} : { time }) };
}

/** Pixel of world point `p` in a view of pose `pose` (row-major c2w), vertical fov in degrees; null behind. */
export function project(p: Vec3, pose: Mat4, fovDeg: number, w: number, h: number): [number, number] | null {
  const d = [p[0] - pose[3], p[1] - pose[7], p[2] - pose[11]];
  const x = d[0] * pose[0] + d[1] * pose[4] + d[2] * pose[8];
  const y = d[0] * pose[1] + d[1] * pose[5] + d[2] * pose[9];
  const z = d[0] * pose[2] + d[1] * pose[6] + d[2] * pose[10];
  if (z <= 1e-6) return null;
  const f = (0.5 * h) / Math.tan((fovDeg * Math.PI) / 360);
  return [w / 2 + (f * x) / z, h / 2 + (f * y) / z];
}
