// The view transform the viewer edits (PUT /jobs/{id}/transform): pure helpers, tested in shape.test.ts.
// Frames: the input frame (the job's originals) → aligned = scale · R(up) · input + translation, +Z up.
export type Vec3 = [number, number, number];

const sub = (a: Vec3, b: Vec3): Vec3 => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const cross = (a: Vec3, b: Vec3): Vec3 => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const dot = (a: Vec3, b: Vec3): number => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const len = (a: Vec3): number => Math.sqrt(dot(a, a));

/** The unit normal of the plane through three picked floor points, on the side of `towards` (a direction the
 * answer should agree with, e.g. the current up); null when the points are (nearly) on one line. */
export function normalFromPoints(a: Vec3, b: Vec3, c: Vec3, towards: Vec3 = [0, 0, 1]): Vec3 | null {
  const n = cross(sub(b, a), sub(c, a));
  const l = len(n);
  const scale = Math.max(len(sub(b, a)), len(sub(c, a)), 1e-12);
  if (l < 1e-6 * scale * scale) return null;
  const s = dot(n, towards) < 0 ? -1 / l : 1 / l;
  return [n[0] * s, n[1] * s, n[2] * s];
}

/** The new scale that makes the two picked points (in the frame of the current scale) `distance` apart. */
export function scaleFromPoints(a: Vec3, b: Vec3, distance: number, currentScale: number): number | null {
  const d = len(sub(a, b));
  if (!(d > 0) || !(distance > 0)) return null;
  return (currentScale * distance) / d;
}

/** Points (input frame) → the aligned frame of a 4×4 row-major matrix. */
export function applyMatrix(m: number[][], p: Vec3): Vec3 {
  return [0, 1, 2].map((i) => m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3]) as Vec3;
}

export interface CropBox { min: Vec3; max: Vec3 }

/** A crop box with every min below its max (null where a face was dragged through its opposite). */
export function validBox(b: CropBox): CropBox | null {
  return b.min.every((v, i) => v < b.max[i]) ? b : null;
}
