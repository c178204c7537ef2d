"""A restructuring keeps behaviour: a fixed-step gaussians run and a fixed-step nerf run, on one thread, give
the same held-out renders, per-view PSNR and PSNR curve as the engine at BEFORE (the last commit before the
trainers were split into a loop, strategies and rules). BEFORE's `worker/` is taken from git into a temporary
folder and run there, on this machine, so native code compiled for this CPU is compared with itself."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BEFORE = "6bf27b2a7db7af5bc06906f2f993f1bae7926902"

# Both trees expose train(scene, out_dir, preset, options, ctx) for each method; nothing else is assumed.
RUN = r'''
import json, sys
root, method, datasets, out = sys.argv[1:5]
sys.path.insert(0, root)
from pathlib import Path
import torch
torch.set_num_threads(1)
from worker.context import StageContext
from worker.scene import Scene, load_transforms

full = load_transforms(Path(datasets) / "nerf_synthetic_lego")
n_train, n_test, f = (10, 3, 0.125) if method == "gaussians" else (12, 2, 0.25)
cams = [c.scaled(f) for c in full.train[:: len(full.train) // n_train][:n_train]]
cams += [c.scaled(f) for c in full.test[:: len(full.test) // n_test][:n_test]]
scene = Scene(cameras=cams, to_input=full.to_input, background=full.background, radius=full.radius,
              source=full.source)
ctx = StageContext(out_dir=Path(out), threads=1, resume=False)
if method == "gaussians":
    from worker.gaussians import train
    opts = {"max_seconds": 1e6, "max_steps": 150, "eval_points": 3, "eval_views": 2, "max_gaussians": 3000,
            "init_random": 1500, "densify_every": 20, "densify_from_step": 20, "checkpoint_seconds": 1e6,
            "export_mesh": False}
else:
    from worker.nerf import train
    opts = {"n_levels": 8, "log2_hashmap_size": 14, "max_resolution": 128, "occupancy_resolution": 32,
            "occupancy_samples": 1 << 15, "steps_per_diagonal": 256, "samples_per_step": 1 << 13,
            "max_rays_per_step": 4096, "eval_every_seconds": 3600, "checkpoint_every_seconds": 1e6,
            "hidden": 32, "max_steps": 120, "max_seconds": 86400, "export_mesh": False, "export_onnx": False,
            # the renderer as it was (training grid, transmittance 1e-4, colour by alpha); BEFORE ignores them
            "render_occupancy_resolution": 0, "render_min_transmittance": 1e-4, "render_min_weight": 0}
m = train(scene, Path(out), "preview", opts, ctx)
print(json.dumps({"views": m["views"], "curve": [[p["step"], p["psnr"]] for p in m["curve"]],
                  "steps": m["steps"], "n_gaussians": m.get("n_gaussians")}))
'''


@pytest.fixture(scope="module")
def before_tree(tmp_path_factory) -> Path:
    have = subprocess.run(["git", "-C", str(REPO), "cat-file", "-e", f"{BEFORE}^{{commit}}"], capture_output=True)
    if have.returncode != 0:
        pytest.skip(f"this checkout's history lacks {BEFORE[:10]} (a shallow clone)")
    root = tmp_path_factory.mktemp("before")
    archive = subprocess.run(["git", "-C", str(REPO), "archive", BEFORE, "worker"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
    return root


def _run(root: Path, method: str, datasets: Path, out: Path) -> dict:
    env = {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    import os

    proc = subprocess.run([sys.executable, "-c", RUN, str(root), method, str(datasets), str(out)],
                          capture_output=True, text=True, env={**os.environ, **env}, cwd=out, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["gaussians", "nerf"])
def test_a_fixed_step_run_renders_what_the_engine_before_the_restructuring_rendered(
        method, before_tree, datasets, tmp_path):
    old_out, new_out = tmp_path / "before", tmp_path / "now"
    old_out.mkdir()
    new_out.mkdir()
    old = _run(before_tree, method, datasets, old_out)
    new = _run(REPO, method, datasets, new_out)
    assert new["steps"] == old["steps"] > 0
    assert new["n_gaussians"] == old["n_gaussians"]
    assert new["curve"] == old["curve"]
    assert new["views"] == old["views"]  # per-view PSNR and SSIM as floats: the images are the same
    for png in sorted((old_out / "eval" / "renders").glob("*.png")):
        assert (new_out / "eval" / "renders" / png.name).read_bytes() == png.read_bytes(), png.name
