"""Per-gaussian SH bands, measured offline (session 15): what dropping the bands on some gaussians costs on the
test views, before any training adapts to it.

    python refine_ab.py OUT ngp_fox freeze && python refine_ab.py OUT ngp_fox sh3 '{"sh_prune_db": 0}'
    python sh_mask.py OUT/sh3 ngp_fox        # OUT/sh3/shmask.json

It resumes the finished run from its last checkpoint (no steps are left, so nothing trains), and in place of
the exports renders the test views with the bands kept only on the top fraction q of the gaussians, ranked by
several scores (w: each gaussian's summed blending weight over training views; |c|: its SH coefficients' norm).
Bytes are PLY-like: 56 B a gaussian, +36 for band 1, +144 for bands 2-3."""

import json
import os
import shutil
import sys
from pathlib import Path

ROOT = Path(os.environ.get("ROOT", Path(__file__).resolve().parents[4]))
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main() -> None:
    import numpy as np
    import torch

    from worker.context import StageContext, free_cores
    from worker.datasets import datasets_dir
    from worker.evaluate import psnr
    from worker.gaussians import trainer as T
    from worker.pipeline import ReconstructRequest, reconstruct
    from worker.scene import load_image

    src, ds = Path(sys.argv[1]), sys.argv[2]
    run = Path(str(src) + "-mask")
    shutil.rmtree(run, ignore_errors=True)
    (run / "model").mkdir(parents=True)
    shutil.copy(src / "model" / T.CKPT, run / "model" / T.CKPT)
    res: dict = {}

    def finish(self):
        test = [c.scaled(self.base) if self.base != 1 else c for c in self.scene.test]
        gts = [torch.from_numpy(load_image(c, self.scene.background, (c.width, c.height))) for c in test]
        full = self.params["shN"].detach().clone()
        n, k, _ = full.shape
        assert k == 15, "needs an SH 3 model"
        w = self.contributions(self.res_scale(self.frac()))
        e1, e23 = full[:, :3].pow(2).sum((1, 2)), full[:, 3:].pow(2).sum((1, 2))

        def score(mask1, mask23):
            m = torch.ones(n, k, 1)
            m[:, :3] = mask1.float()[:, None, None]
            m[:, 3:] = mask23.float()[:, None, None]
            self.params["shN"] = full * m
            p = float(np.mean([psnr(torch.from_numpy(self.render_np(c, 3)), g)
                               for c, g in zip(test, gts, strict=True)]))
            self.params["shN"] = full
            return round(p, 4), n * 56 + int(mask1.sum()) * 36 + int(mask23.sum()) * 144

        def top(s, q):
            m = torch.zeros(n, dtype=torch.bool)
            m[torch.argsort(s, descending=True)[: int(q * n)]] = True
            return m

        one, zero = torch.ones(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
        res.update(n=n, sh3=score(one, one), sh1=score(one, zero), sh0=score(zero, zero))
        for name, s in {"w*|c|": w * e23.sqrt(), "w*|c|^2": w * e23, "|c|": e23.sqrt(), "w": w}.items():
            for q in (0.05, 0.1, 0.2, 0.3, 0.5):
                res[f"A {name} q={q}"] = score(one, top(s, q))
        for q in (0.1, 0.2, 0.3, 0.5):
            m = top(w * (e1 + e23).sqrt(), q)
            res[f"B w*|c123| q={q}"] = score(m, m)
        (src / "shmask.json").write_text(json.dumps(res, indent=1))
        for key, v in res.items():
            print(key, v, flush=True)
        sys.exit(0)

    T.Trainer.finish = finish
    torch.set_num_threads(free_cores())
    ctx = StageContext(out_dir=run, threads=free_cores(), seed=0, resume=True, scene_cache=src.parent / "sfm-cache")
    split = "test" if "lego" in ds else "every-8th"
    opts = {"sh_prune_db": 0, "export_mesh": False}
    reconstruct(ReconstructRequest(datasets_dir() / ds, run, "gaussians", "auto", opts, split,
                                   sfm_cache=src.parent / "sfm-cache"), ctx)


if __name__ == "__main__":
    main()
