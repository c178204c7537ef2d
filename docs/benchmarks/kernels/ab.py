"""Projection, rasterizer and loss kernels of two source trees, interleaved in one process (min over repetitions).

    python docs/benchmarks/kernels/ab.py --run RUN_DIR --roots /path/a,/path/b [--reps 5] [--threads 2] [--out F]

Each root's worker/gaussians/csrc is built (cached by its sources) and loaded side by side. The model is RUN_DIR's
model/ckpt.pt, projected once for 8 of its training views; every repetition times forward and backward of each
root in turn on the same inputs, so a noisy shared machine slows both alike, and the minimum is reported. The
projection (EWA + SH) is timed on the same views, its backward on random output gradients; the fused loss on
random 200² and 400² images with SSIM on. The outputs of the roots are compared too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from worker import native  # noqa: E402
from worker.gaussians import _ext  # noqa: E402


def load(root: Path):
    srcs = [root / "worker/gaussians/csrc" / f for f in ("raster.cpp", "project.cpp", "loss.cpp")]
    hdrs = sorted((root / "worker/gaussians/csrc").glob("*.h"))  # in the key, as _ext.build_spec has them
    _, _, cflags = _ext.build_spec()
    digest = native.build_digest(srcs + hdrs, cflags)
    return native.build_extension(f"photofield_gs_{digest}", srcs, _ext.cache_root() / digest, extra_cflags=cflags,
                                  extra_ldflags=["-fopenmp"])


def interleave(mods, items, run, reps):
    """Each module in turn on every item, reps times: per module the minimum over repetitions of the mean
    forward and backward seconds an item, and its first item's (forward output, backward output).
    run(mod, item, i) does the forward pass and returns (its output, a callable doing the backward)."""
    best = [[float("inf")] * 2 for _ in mods]
    first = {}
    for rep in range(reps):
        for j, mod in enumerate(mods):
            tf = tb = 0.0
            for i, item in enumerate(items):
                t0 = time.perf_counter()
                out, backward = run(mod, item, i)
                t1 = time.perf_counter()
                g = backward()
                tf += t1 - t0
                tb += time.perf_counter() - t1
                if rep == 0 and i == 0:
                    first[j] = (out, g)
            best[j][0] = min(best[j][0], tf / len(items))
            best[j][1] = min(best[j][1], tb / len(items))
    return best, first


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--roots", required=True)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, help="write the rows and the comparisons here as JSON")
    a = ap.parse_args()
    from worker.gaussians import backends as B
    from worker.scene import Scene

    roots = [Path(r) for r in a.roots.split(",")]
    mods = [load(r) for r in roots]
    for m in mods:
        m.set_num_threads(a.threads)
    torch.set_num_threads(1)
    scene = Scene.load(a.run / "scene" if (a.run / "scene").exists() else a.run / "sfm" / "scene")
    st = torch.load(a.run / "model" / "ckpt.pt", map_location="cpu", weights_only=False)
    p = {k: v.detach() for k, v in st["params"].items()}
    deg = int(st.get("sh_degree", 3))
    inputs, cams = [], []
    params = (p["means"], p["quats"], p["scales"], p["opacities"], p["sh0"], p["shN"], deg)
    for c in scene.train[:: max(1, len(scene.train) // 8)][:8]:
        cam = B.CamT.from_camera(c)
        args = (cam.viewmat.contiguous(), cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, B.NEAR, B.BLUR)
        proj = mods[0].project_forward(*params, *args)
        inputs.append((*proj, cam.width, cam.height))
        cams.append(args)
    n = int(p["means"].shape[0])
    gen = torch.Generator().manual_seed(0)
    proj_grads = [torch.randn(n, 2, generator=gen), torch.randn(n, 3, generator=gen), torch.randn(n, 3, generator=gen),
                  torch.randn(n, generator=gen)]
    bg = torch.ones(3)
    grads = [torch.randn(h, w, 3, generator=torch.Generator().manual_seed(i)) * 0.01
             for i, (*_, w, h) in enumerate(inputs)]
    def raster(mod, item, i):
        m2, cn, col, op, dep, ext, w, h = item
        out = mod.rasterize_forward(m2, cn, col, op, dep, ext, bg, w, h)
        img, ft, last, off, ids = out[:5]
        if len(out) > 6:  # since 38caebb the forward hands the backward its span masks and records
            masks, records = out[6], out[7]
            return img, lambda: mod.rasterize_backward(records, bg, off, ids, masks, ft, last, grads[i], w, h)
        return img, lambda: mod.rasterize_backward(m2, cn, col, op, ext, bg, off, ids, ft, last, grads[i], w, h)

    def project(mod, args, i):
        out = mod.project_forward(*params, *args)
        return out, lambda: mod.project_backward(*params, *args, out[2], out[3], out[5], *proj_grads)

    best, first = interleave(mods, inputs, raster, a.reps)
    proj_best, proj_first = interleave(mods, cams, project, a.reps)
    loss_ms = [{} for _ in mods]
    for s in (200, 400):
        x, y = torch.rand(s, s, 3), torch.rand(s, s, 3)
        for _ in range(a.reps * 2):
            for j, mod in enumerate(mods):
                t0 = time.perf_counter()
                mod.l1_ssim_loss(x, y, 0.2)
                loss_ms[j][s] = min(loss_ms[j].get(s, 1e9), (time.perf_counter() - t0) * 1e3)
    # gaussian-tile pairs a view, and the forward's split into binning and rasterizing (min over repetitions)
    split = []
    for mod in mods:
        pairs, bin_s, ras_s = 0, [], []
        for item in inputs:
            m2, cn, col, op, dep, ext, w, h = item
            ts = []
            for _ in range(a.reps):
                out = mod.rasterize_forward(m2, cn, col, op, dep, ext, bg, w, h)
                ts.append(out[5].tolist())
            pairs += int(out[4].numel())
            bin_s.append(min(t[0] for t in ts))
            ras_s.append(min(t[1] for t in ts))
        split.append({"pairs": pairs // len(inputs), "bin_ms": round(1e3 * sum(bin_s) / len(inputs), 2),
                      "raster_only_fwd_ms": round(1e3 * sum(ras_s) / len(inputs), 2)})
    rows = []
    for j, r in enumerate(roots):
        rows.append({"root": str(r), "gaussians": int(p["means"].shape[0]), "size": list(inputs[0][-2:]),
                     "threads": a.threads, "project_fwd_ms": round(proj_best[j][0] * 1e3, 2),
                     "project_bwd_ms": round(proj_best[j][1] * 1e3, 2), "raster_fwd_ms": round(best[j][0] * 1e3, 2),
                     "raster_bwd_ms": round(best[j][1] * 1e3, 2), **split[j],
                     **{f"loss_ssim_{s}px_ms": round(v, 2) for s, v in loss_ms[j].items()}})
        print(json.dumps(rows[-1]))
    for j in range(1, len(mods)):
        (ia, ga), (ib, gb) = first[0], first[j]
        k = min(len(ga), len(gb))  # the outputs both revisions return (the absgrad statistic was dropped)
        diff = [float((x - y).abs().max() / (x.abs().max() + 1e-12)) for x, y in zip(ga[:k], gb[:k], strict=True)]
        (pa, pga), (pb, pgb) = proj_first[0], proj_first[j]
        rel = [float((x - y).abs().max() / (x.abs().max() + 1e-12)) for x, y in zip(pa + pga, pb + pgb, strict=True)]
        vis = int(((pa[5][:, 0] > 0) != (pb[5][:, 0] > 0)).sum())
        rows.append({"vs": str(roots[j]), "image_max_abs_diff": float((ia - ib).abs().max()),
                     "grad_max_rel_diff": max(diff), "project_max_rel_diff": max(rel), "project_visible_differ": vis})
        print(json.dumps(rows[-1]))
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
