// Orbit camera math. Poses are camera-to-world 4×4 matrices, row-major, OpenCV axes
// (x right, y down, z forward), in the scene's normalised frame, as the render API expects.

export type Vec3 = [number, number, number];
export type Mat4 = number[]; // 16 numbers, row-major

export const add = (a: Vec3, b: Vec3): Vec3 => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
export const sub = (a: Vec3, b: Vec3): Vec3 => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
export const scale = (a: Vec3, s: number): Vec3 => [a[0] * s, a[1] * s, a[2] * s];
export const dot = (a: Vec3, b: Vec3): number => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
export const cross = (a: Vec3, b: Vec3): Vec3 => [
  a[1] * b[2] - a[2] * b[1],
  a[2] * b[0] - a[0] * b[2],
  a[0] * b[1] - a[1] * b[0],
];
export const norm = (a: Vec3): number => Math.hypot(a[0], a[1], a[2]);
export function normalize(a: Vec3): Vec3 {
  const n = norm(a);
  return n > 1e-12 ? scale(a, 1 / n) : [0, 0, 0];
}

const DEG = Math.PI / 180;
const MAX_ELEVATION = 89 * DEG;

/** Camera state for orbiting a target point around an up axis. Angles in radians. */
export interface OrbitState {
  target: Vec3;
  radius: number;
  azimuth: number;
  elevation: number;
  up: Vec3; // unit world "up"
  fov: number; // vertical field of view, degrees
}

/** Two unit vectors completing `up` to a right-handed orthonormal basis (e1, e2, up). */
export function basis(up: Vec3): [Vec3, Vec3] {
  const u = normalize(up);
  const helper: Vec3 = Math.abs(u[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  const e1 = normalize(cross(helper, u));
  const e2 = cross(u, e1);
  return [e1, e2];
}

export function cameraPosition(s: OrbitState): Vec3 {
  const [e1, e2] = basis(s.up);
  const u = normalize(s.up);
  const ce = Math.cos(s.elevation);
  const dir = add(add(scale(e1, ce * Math.cos(s.azimuth)), scale(e2, ce * Math.sin(s.azimuth))), scale(u, Math.sin(s.elevation)));
  return add(s.target, scale(dir, s.radius));
}

/** Camera-to-world pose (OpenCV axes) looking from `eye` at `target` with world `up`. */
export function lookAt(eye: Vec3, target: Vec3, up: Vec3): Mat4 {
  const z = normalize(sub(target, eye));
  let x = normalize(cross(z, up));
  if (norm(x) < 1e-9) x = basis(z)[0];
  const y = cross(z, x); // points down in the image
  return [x[0], y[0], z[0], eye[0], x[1], y[1], z[1], eye[1], x[2], y[2], z[2], eye[2], 0, 0, 0, 1];
}

export function orbitPose(s: OrbitState): Mat4 {
  return lookAt(cameraPosition(s), s.target, s.up);
}

/** Columns of a row-major c2w: right, down, forward, centre. */
export function poseAxes(m: Mat4): { x: Vec3; y: Vec3; z: Vec3; c: Vec3 } {
  return {
    x: [m[0], m[4], m[8]],
    y: [m[1], m[5], m[9]],
    z: [m[2], m[6], m[10]],
    c: [m[3], m[7], m[11]],
  };
}

export function rotate(s: OrbitState, dAzimuth: number, dElevation: number): OrbitState {
  const elevation = Math.max(-MAX_ELEVATION, Math.min(MAX_ELEVATION, s.elevation + dElevation));
  return { ...s, azimuth: s.azimuth + dAzimuth, elevation };
}

export function zoom(s: OrbitState, factor: number, min = 1e-3, max = 1e4): OrbitState {
  return { ...s, radius: Math.max(min, Math.min(max, s.radius * factor)) };
}

/** World units per pixel at the target distance for a view `heightPx` tall. */
export function unitsPerPixel(s: OrbitState, heightPx: number): number {
  return (2 * s.radius * Math.tan((s.fov * DEG) / 2)) / Math.max(1, heightPx);
}

/** Pan by a screen drag of (dx, dy) pixels: the scene follows the pointer. */
export function pan(s: OrbitState, dx: number, dy: number, heightPx: number): OrbitState {
  const { x, y } = poseAxes(orbitPose(s));
  const k = unitsPerPixel(s, heightPx);
  const target = sub(sub(s.target, scale(x, dx * k)), scale(y, dy * k));
  return { ...s, target };
}

/** Orbit state whose camera sits at the pose's centre, looking at `target` around `up`. */
export function orbitFromPose(pose: Mat4, target: Vec3, up: Vec3, fov: number): OrbitState {
  const { c } = poseAxes(pose);
  const u = normalize(up);
  const [e1, e2] = basis(u);
  const d = sub(c, target);
  const radius = Math.max(norm(d), 1e-3);
  const dir = scale(d, 1 / radius);
  const elevation = Math.max(-MAX_ELEVATION, Math.min(MAX_ELEVATION, Math.asin(Math.max(-1, Math.min(1, dot(dir, u))))));
  const azimuth = Math.atan2(dot(dir, e2), dot(dir, e1));
  return { target, radius, azimuth, elevation, up: u, fov };
}

export interface CameraEntry {
  name?: string;
  width?: number;
  height?: number;
  fx?: number;
  fy?: number;
  cx?: number;
  cy?: number;
  c2w: number[][] | number[];
  split?: string;
}

export function flattenPose(c2w: number[][] | number[]): Mat4 {
  const flat = (Array.isArray(c2w[0]) ? (c2w as number[][]).flat() : (c2w as number[])).map(Number);
  if (flat.length === 12) flat.push(0, 0, 0, 1);
  if (flat.length !== 16 || flat.some((v) => !Number.isFinite(v))) throw new Error("pose must have 16 finite numbers");
  return flat;
}

export function verticalFov(cam: CameraEntry, fallback = 50): number {
  if (cam.fy && cam.height) return (2 * Math.atan(cam.height / (2 * cam.fy))) / DEG;
  return fallback;
}

/** Solves a 3×3 system A x = b (row-major A); null when singular. */
export function solve3(A: number[], b: Vec3): Vec3 | null {
  const [a, bb, c, d, e, f, g, h, i] = A;
  const det = a * (e * i - f * h) - bb * (d * i - f * g) + c * (d * h - e * g);
  if (Math.abs(det) < 1e-9) return null;
  const inv = [
    e * i - f * h, c * h - bb * i, bb * f - c * e,
    f * g - d * i, a * i - c * g, c * d - a * f,
    d * h - e * g, bb * g - a * h, a * e - bb * d,
  ];
  return [
    (inv[0] * b[0] + inv[1] * b[1] + inv[2] * b[2]) / det,
    (inv[3] * b[0] + inv[4] * b[1] + inv[5] * b[2]) / det,
    (inv[6] * b[0] + inv[7] * b[1] + inv[8] * b[2]) / det,
  ];
}

/** The point nearest to every camera's optical axis (least squares): what the cameras look at. */
export function lookAtPoint(poses: Mat4[]): Vec3 | null {
  const A = [0, 0, 0, 0, 0, 0, 0, 0, 0];
  let b: Vec3 = [0, 0, 0];
  for (const p of poses) {
    const { z, c } = poseAxes(p);
    const d = normalize(z);
    // (I - d dᵀ)
    const M = [1 - d[0] * d[0], -d[0] * d[1], -d[0] * d[2], -d[1] * d[0], 1 - d[1] * d[1], -d[1] * d[2], -d[2] * d[0], -d[2] * d[1], 1 - d[2] * d[2]];
    for (let k = 0; k < 9; k++) A[k] += M[k];
    b = add(b, [M[0] * c[0] + M[1] * c[1] + M[2] * c[2], M[3] * c[0] + M[4] * c[1] + M[5] * c[2], M[6] * c[0] + M[7] * c[1] + M[8] * c[2]]);
  }
  if (poses.length < 2) return null;
  return solve3(A, b);
}

/** Initial orbit from a cameras.json document: the first training camera, orbiting what the cameras look at. */
export function orbitFromCameras(cameras: CameraEntry[], fallbackFov = 50): OrbitState {
  const poses = cameras.map((c) => flattenPose(c.c2w));
  if (!poses.length) return defaultOrbit();
  const ups = poses.map((p) => scale(poseAxes(p).y, -1));
  let up = normalize(ups.reduce((acc, v) => add(acc, v), [0, 0, 0] as Vec3));
  if (norm(up) < 0.5) up = [0, -1, 0];
  let target = lookAtPoint(poses);
  const centres = poses.map((p) => poseAxes(p).c);
  const mean = scale(centres.reduce((acc, v) => add(acc, v), [0, 0, 0] as Vec3), 1 / centres.length);
  const spread = Math.max(...centres.map((c) => norm(sub(c, mean))), 1e-3);
  // Reject an ill-conditioned or far-away solution (e.g. nearly parallel cameras).
  if (!target || !target.every(Number.isFinite) || norm(sub(target, mean)) > 10 * spread + 10) {
    const fwd = poseAxes(poses[0]).z;
    target = add(poseAxes(poses[0]).c, scale(normalize(fwd), Math.max(spread, 1)));
  }
  const i = Math.max(0, cameras.findIndex((c) => !c.split || c.split === "train"));
  return orbitFromPose(poses[i], target, up, verticalFov(cameras[i], fallbackFov));
}

export function defaultOrbit(): OrbitState {
  return { target: [0, 0, 0], radius: 3, azimuth: 0, elevation: 0.3, up: [0, -1, 0], fov: 50 };
}

/** Splits a similarity 4×4 (row-major or nested) into scale, rotation (row-major 3×3) and translation. */
export function similarityParts(T: number[][] | number[]): { s: number; R: number[]; t: Vec3 } {
  const m = flattenPose(T);
  const A = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
  const det = A[0] * (A[4] * A[8] - A[5] * A[7]) - A[1] * (A[3] * A[8] - A[5] * A[6]) + A[2] * (A[3] * A[7] - A[4] * A[6]);
  const s = Math.cbrt(det);
  if (!(Math.abs(s) > 1e-12)) throw new Error("singular similarity");
  return { s, R: A.map((v) => v / s), t: [m[3], m[7], m[11]] };
}

function mul3(A: number[], B: number[]): number[] {
  const out = new Array(9).fill(0);
  for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) for (let k = 0; k < 3; k++) out[i * 3 + j] += A[i * 3 + k] * B[k * 3 + j];
  return out;
}
const transpose3 = (A: number[]) => [A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8]];
const apply3 = (A: number[], v: Vec3): Vec3 => [
  A[0] * v[0] + A[1] * v[1] + A[2] * v[2], A[3] * v[0] + A[4] * v[1] + A[5] * v[2], A[6] * v[0] + A[7] * v[1] + A[8] * v[2]];

function compose(Rc: number[], c: Vec3): Mat4 {
  return [Rc[0], Rc[1], Rc[2], c[0], Rc[3], Rc[4], Rc[5], c[1], Rc[6], Rc[7], Rc[8], c[2], 0, 0, 0, 1];
}
const rot = (m: Mat4) => [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];

/** A camera pose in the normalised frame moved to the input frame by `toInput` (x_in = s R x + t). */
export function poseToInput(pose: Mat4, toInput: number[][] | number[]): Mat4 {
  const { s, R, t } = similarityParts(toInput);
  return compose(mul3(R, rot(pose)), add(scale(apply3(R, poseAxes(pose).c), s), t));
}

/** The inverse of poseToInput: an input-frame camera pose in the normalised frame. */
export function poseToNormalised(pose: Mat4, toInput: number[][] | number[]): Mat4 {
  const { s, R, t } = similarityParts(toInput);
  const Rt = transpose3(R);
  return compose(mul3(Rt, rot(pose)), scale(apply3(Rt, sub(poseAxes(pose).c, t)), 1 / s));
}

export interface CamerasDoc {
  cameras?: CameraEntry[];
  frame?: string; // "input", "aligned" (the job's view transform: +Z up) or absent/"normalised"
  to_input?: number[][];
  to_frame?: number[][]; // "aligned": normalised → aligned
}

/**
 * Cameras of a cameras.json in both frames: `normalised` for the render API (server-side frames) and
 * `input` for the exported splat/mesh (client-side views). Null where the document cannot tell.
 */
export function camerasInFrames(doc: CamerasDoc): { normalised: CameraEntry[] | null; input: CameraEntry[] | null } {
  const cams = doc.cameras ?? [];
  const isInput = doc.frame === "input";
  const T = doc.to_input;
  const map = (f: (m: Mat4) => Mat4) => cams.map((c) => ({ ...c, c2w: f(flattenPose(c.c2w)) }));
  if (isInput) return { input: cams, normalised: T ? map((m) => poseToNormalised(m, T)) : null };
  // the exports the client shows are in the aligned frame too: `input` is the frame of the downloads
  if (doc.frame === "aligned") return { input: cams, normalised: doc.to_frame ? map((m) => poseToNormalised(m, doc.to_frame!)) : null };
  return { normalised: cams, input: T ? map((m) => poseToInput(m, T)) : null };
}
