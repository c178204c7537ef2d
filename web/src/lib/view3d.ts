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
    const hit = ray.intersectObjects(v.scene.children, true).find((h) => !(h.object instanceof THREE.Box3Helper));
    if (hit) onPick([hit.point.x, hit.point.y, hit.point.z]);
  });
}

function boxSetter(scene: THREE.Scene): View3D["setBox"] {
  let helper: THREE.Box3Helper | null = null;
  return (box) => {
    if (helper) scene.remove(helper);
    helper = null;
    if (!box) return;
    helper = new THREE.Box3Helper(new THREE.Box3(new THREE.Vector3(...box.min), new THREE.Vector3(...box.max)), 0xffcc00);
    scene.add(helper);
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
  return { renderer, scene, camera, dispose };
}

/** scene.spz (Niantic's format keeps every SH band, so view-dependent colour survives; .splat drops it). */
export async function splatView(container: HTMLElement, bytes: ArrayBuffer, orbit: OrbitState, onPick?: PickFn): Promise<View3D> {
  const { SparkRenderer, SplatMesh, SplatFileType } = await import("@sparkjsdev/spark");
  const v = setup(container, orbit, false);
  const spark = new SparkRenderer({ renderer: v.renderer });
  v.scene.add(spark);
  const mesh = new SplatMesh({ fileBytes: new Uint8Array(bytes), fileType: SplatFileType.SPZ, fileName: "scene.spz" });
  v.scene.add(mesh);
  await mesh.initialized;
  pickOnClick(v, onPick);
  return {
    dispose() {
      mesh.dispose();
      v.dispose();
    },
    setBox: boxSetter(v.scene),
  };
}

export async function meshView(container: HTMLElement, bytes: ArrayBuffer, orbit: OrbitState, onPick?: PickFn): Promise<View3D> {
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
  return { dispose: v.dispose, setBox: boxSetter(v.scene) };
}
