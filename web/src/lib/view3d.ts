// Client-side 3D: Spark for Gaussian splats, three.js for meshes. Loaded on demand (large modules).
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { cameraPosition, type OrbitState } from "./orbit";

export function webglAvailable(): boolean {
  try {
    const c = document.createElement("canvas");
    return !!c.getContext("webgl2");
  } catch {
    return false;
  }
}

export interface View3D {
  dispose(): void;
  /** Shows the crop box (aligned frame, the files' frame) or hides it. */
  setBox(box: { min: [number, number, number]; max: [number, number, number] } | null): void;
}

export type PickFn = (p: [number, number, number]) => void;

/** A click (not a drag) on the view picks the nearest surface point under the pointer. */
function pickOnClick(v: ReturnType<typeof setup>, onPick: PickFn | undefined): void {
  if (!onPick) return;
  const canvas = v.renderer.domElement;
  let down: [number, number] | null = null;
  canvas.addEventListener("pointerdown", (e) => { down = [e.clientX, e.clientY]; });
  canvas.addEventListener("pointerup", (e) => {
    if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) return;
    const r = canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((e.clientX - r.left) / r.width) * 2 - 1, -((e.clientY - r.top) / r.height) * 2 + 1);
    const ray = new THREE.Raycaster();
    ray.setFromCamera(ndc, v.camera);
    const hit = ray.intersectObjects(v.scene.children, true).find((h) => !h.object.parent?.userData.cropBox);
    if (hit) onPick([hit.point.x, hit.point.y, hit.point.z]);
  });
}

type Box = { min: [number, number, number]; max: [number, number, number] };
export type BoxDragFn = (box: Box) => void;

/** The crop box, with a handle on each face's centre that drags that face along its axis (the orbit
 * controls pause while a face is held); `onDrag` hears every change. */
function boxEditor(v: ReturnType<typeof setup>, onDrag: BoxDragFn | undefined): View3D["setBox"] {
  const group = new THREE.Group();
  group.userData.cropBox = true;
  v.scene.add(group);
  let box: Box | null = null;
  const canvas = v.renderer.domElement;
  const rayAt = (e: PointerEvent): THREE.Raycaster => {
    const r = canvas.getBoundingClientRect();
    const ray = new THREE.Raycaster();
    ray.setFromCamera(new THREE.Vector2(((e.clientX - r.left) / r.width) * 2 - 1, -((e.clientY - r.top) / r.height) * 2 + 1), v.camera);
    return ray;
  };
  const draw = () => {
    group.clear();
    if (!box) return;
    const lo = new THREE.Vector3(...box.min);
    const hi = new THREE.Vector3(...box.max);
    group.add(new THREE.Box3Helper(new THREE.Box3(lo, hi), 0xffcc00));
    const size = hi.clone().sub(lo);
    const r = Math.max(1e-3, 0.04 * Math.max(size.x, size.y, size.z));
    for (let axis = 0; axis < 3; axis++) for (const side of ["min", "max"] as const) {
      const c = lo.clone().add(hi).multiplyScalar(0.5);
      c.setComponent(axis, box[side][axis]);
      const m = new THREE.Mesh(new THREE.SphereGeometry(r, 12, 8), new THREE.MeshBasicMaterial({ color: side === "min" ? 0x3399ff : 0xff6633 }));
      m.position.copy(c);
      m.userData = { axis, side };
      group.add(m);
    }
  };
  let held: { axis: number; side: "min" | "max"; at: THREE.Vector3 } | null = null;
  canvas.addEventListener("pointerdown", (e: PointerEvent) => {
    if (!box) return;
    const hit = rayAt(e).intersectObjects(group.children.filter((o) => o instanceof THREE.Mesh))[0];
    if (!hit) return;
    held = { ...(hit.object.userData as { axis: number; side: "min" | "max" }), at: hit.object.position.clone() };
    v.controls.enabled = false;
    canvas.setPointerCapture(e.pointerId);
    e.stopImmediatePropagation();
  }, { capture: true });
  canvas.addEventListener("pointermove", (e: PointerEvent) => {
    if (!held || !box) return;
    // the point of the face's axis line nearest the pointer's ray
    const r = rayAt(e).ray;
    const a = new THREE.Vector3().setComponent(held.axis, 1);
    const w = held.at.clone().sub(r.origin);
    const b = a.dot(r.direction);
    const den = 1 - b * b;
    if (den < 1e-6) return;
    const t = (b * r.direction.dot(w) - a.dot(w)) / den;
    const value = held.at.getComponent(held.axis) + t;
    const next: Box = { min: [...box.min], max: [...box.max] };
    next[held.side][held.axis] = held.side === "min" ? Math.min(value, box.max[held.axis] - 1e-6) : Math.max(value, box.min[held.axis] + 1e-6);
    box = next;
    held.at.setComponent(held.axis, box[held.side][held.axis]);
    draw();
    onDrag?.(box);
  });
  const release = () => {
    held = null;
    v.controls.enabled = true;
  };
  canvas.addEventListener("pointerup", release);
  canvas.addEventListener("pointercancel", release);
  return (b) => {
    box = b ? { min: [...b.min], max: [...b.max] } : null;
    draw();
  };
}

function setup(container: HTMLElement, orbit: OrbitState, antialias: boolean) {
  const renderer = new THREE.WebGLRenderer({ antialias });
  renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
  const canvas = renderer.domElement;
  canvas.tabIndex = 0;
  canvas.setAttribute("aria-label", "3D view. Drag to orbit, right-drag to pan, wheel to zoom; arrow keys pan.");
  container.append(canvas);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x111111);
  const camera = new THREE.PerspectiveCamera(orbit.fov, 4 / 3, 0.01, 1000);
  camera.up.set(...orbit.up);
  camera.position.set(...cameraPosition(orbit));
  const controls = new OrbitControls(camera, canvas);
  controls.target.set(...orbit.target);
  controls.enableDamping = true;
  controls.listenToKeyEvents(canvas);
  controls.update();
  const resize = () => {
    const r = container.getBoundingClientRect();
    const w = Math.max(1, r.width);
    const h = Math.max(1, r.height);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  };
  const ro = new ResizeObserver(resize);
  ro.observe(container);
  resize();
  renderer.setAnimationLoop(() => {
    controls.update();
    renderer.render(scene, camera);
  });
  const dispose = () => {
    renderer.setAnimationLoop(null);
    ro.disconnect();
    controls.dispose();
    renderer.dispose();
    canvas.remove();
  };
  return { renderer, scene, camera, controls, dispose };
}

/** scene.spz (Niantic's format keeps every SH band, so view-dependent colour survives; .splat drops it), or
 * a scene.splat. */
export async function splatView(container: HTMLElement, bytes: ArrayBuffer, orbit: OrbitState, onPick?: PickFn, onBoxDrag?: BoxDragFn): Promise<View3D> {
  const { SparkRenderer, SplatMesh, SplatFileType } = await import("@sparkjsdev/spark");
  const v = setup(container, orbit, false);
  const spark = new SparkRenderer({ renderer: v.renderer });
  v.scene.add(spark);
  const data = new Uint8Array(bytes);
  const spz = data[0] === 0x1f && data[1] === 0x8b; // .spz is gzip; anything else is taken as a .splat
  const mesh = new SplatMesh({ fileBytes: data, fileType: spz ? SplatFileType.SPZ : SplatFileType.SPLAT,
    fileName: spz ? "scene.spz" : "scene.splat" });
  v.scene.add(mesh);
  await mesh.initialized;
  pickOnClick(v, onPick);
  return {
    dispose() {
      mesh.dispose();
      v.dispose();
    },
    setBox: boxEditor(v, onBoxDrag),
  };
}

export async function meshView(container: HTMLElement, bytes: ArrayBuffer, orbit: OrbitState, onPick?: PickFn, onBoxDrag?: BoxDragFn): Promise<View3D> {
  const { GLTFLoader } = await import("three/examples/jsm/loaders/GLTFLoader.js");
  const v = setup(container, orbit, true);
  v.scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.2));
  const dir = new THREE.DirectionalLight(0xffffff, 1.5);
  dir.position.set(...cameraPosition(orbit));
  v.scene.add(dir);
  const gltf = await new GLTFLoader().parseAsync(bytes, "");
  gltf.scene.traverse((o) => {
    const m = o as THREE.Mesh;
    if (m.isMesh && m.material && !(m.material as THREE.MeshStandardMaterial).map && !m.geometry.getAttribute("color")) {
      (m.material as THREE.MeshStandardMaterial).side = THREE.DoubleSide;
    }
  });
  v.scene.add(gltf.scene);
  pickOnClick(v, onPick);
  return { dispose: v.dispose, setBox: boxEditor(v, onBoxDrag) };
}
