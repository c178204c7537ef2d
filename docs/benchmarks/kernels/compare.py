"""Native CPU kernels of two or more revisions on one trained model: ms per render + backward step.

    python docs/benchmarks/kernels/compare.py --run RUN_DIR --revs dd673d9,WORKTREE [--scales 1,0.5]
        [--out docs/benchmarks/kernels/results.json]

RUN_DIR is a finished gaussians run (its model/ckpt.pt and scene/ or sfm/scene/); each revision's
worker/gaussians/csrc is built (cached by its sources) and run in its own process on the same 16 training
views, three passes after a warm-up. WORKTREE is the checkout as it is. Run it on an idle machine: the figures
are wall time, and a second process on one of the 2 cores doubles them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
FILES = ("raster.cpp", "project.cpp", "loss.cpp")

CHILD = r"""
import json, sys, time
from pathlib import Path
import torch
from worker.gaussians import _ext
src, run, scale = Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3])
_ext.SOURCES = [src / f for f in ("raster.cpp", "project.cpp", "loss.cpp")]
_ext.load().set_num_threads(2)
torch.set_num_threads(1)
from worker.gaussians import backends as B
from worker.scene import Camera, Scene
scene = Scene.load(run / "scene" if (run / "scene").exists() else run / "sfm" / "scene")
st = torch.load(run / "model" / "ckpt.pt", map_location="cpu", weights_only=False)
p = {k: v.detach().clone().requires_grad_(True) for k, v in st["params"].items()}
deg = int(st.get("sh_degree", 3))
def at(c):
    f = scale * min(1.0, 1600 / max(c.width, c.height))
    w, h = round(c.width * f), round(c.height * f)
    return Camera(c.name, c.image_path, w, h, c.fx * w / c.width, c.fy * h / c.height, c.cx * w / c.width,
                  c.cy * h / c.height, c.c2w, c.split, c.mask_path)
cams = [B.CamT.from_camera(at(c)) for c in scene.train[:: max(1, len(scene.train) // 16)][:16]]
tot = {}
def passes(k):
    for _ in range(k):
        for cam in cams:
            img, info = B.render(p, cam, "cpu", torch.zeros(3), deg)
            (img * 0.5).sum().backward()
            for v in p.values():
                v.grad = None
            for key in ("bin_s", "raster_s", "raster_bwd_s", "project_s", "project_bwd_s"):
                tot[key] = tot.get(key, 0.0) + info["stats"].get(key, 0.0)
passes(1)
tot.clear()
t0 = time.perf_counter()
passes(3)
n = 3 * len(cams)
print(json.dumps({"gaussians": int(p["means"].shape[0]), "size": [cams[0].width, cams[0].height],
                  "ms_per_step": round((time.perf_counter() - t0) / n * 1e3, 2),
                  **{k.removesuffix("_s") + "_ms": round(v / n * 1e3, 2) for k, v in tot.items()}}))
"""


def sources(rev: str, into: Path) -> Path:
    into.mkdir(parents=True, exist_ok=True)
    for f in FILES:
        rel = f"worker/gaussians/csrc/{f}"
        text = (ROOT / rel).read_text() if rev == "WORKTREE" else subprocess.run(
            ["git", "show", f"{rev}:{rel}"], cwd=ROOT, check=True, capture_output=True, text=True).stdout
        (into / f).write_text(text)
    return into


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--revs", default="HEAD,WORKTREE")
    ap.add_argument("--scales", default="1,0.5")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scale in (float(s) for s in a.scales.split(",")):
            for rev in a.revs.split(","):
                src = sources(rev, Path(tmp) / rev)
                out = subprocess.run([sys.executable, "-c", CHILD, str(src), str(a.run.resolve()), str(scale)],
                                     cwd=ROOT, check=True, capture_output=True, text=True).stdout
                row = {"rev": rev, "scale": scale, **json.loads(out.strip().splitlines()[-1])}
                print(json.dumps(row), flush=True)
                rows.append(row)
    if a.out:
        a.out.write_text(json.dumps({"run": str(a.run), "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
