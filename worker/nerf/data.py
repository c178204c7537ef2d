"""What training reads: every training pixel as one flat ray table, and the held-out views of the curve."""

from __future__ import annotations

import numpy as np
import torch

from worker.evaluate import psnr
from worker.nerf.config import NerfConfig
from worker.scene import Camera, Scene, load_image


def training_cameras(scene: Scene, cfg: NerfConfig) -> list[Camera]:
    """The scene's training cameras, at most max_train_images of them (evenly spaced), at train_scale."""
    cams = scene.train
    n = cfg.data.max_train_images
    if n and len(cams) > n:
        step = len(cams) / n
        cams = [cams[int(i * step)] for i in range(n)]
    if cfg.data.train_scale != 1.0:
        cams = [c.scaled(cfg.data.train_scale) for c in cams]
    return cams


def load_mask(cam: Camera) -> np.ndarray | None:
    """The view's mask at the camera's size, True = a pixel to fit: the mask file (ingest writes one from an
    image's alpha or a masks/ folder, white = keep), else the image's own alpha; None when it has neither."""
    import cv2

    if cam.mask_path:
        m = cv2.imread(cam.mask_path, cv2.IMREAD_GRAYSCALE)
    else:
        img = cv2.imread(cam.image_path, cv2.IMREAD_UNCHANGED)
        m = img[..., 3] if img is not None and img.ndim == 3 and img.shape[2] == 4 else None
    if m is None:
        return None
    if (m.shape[1], m.shape[0]) != (cam.width, cam.height):
        m = cv2.resize(m, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
    return m > (127 if m.dtype == np.uint8 else 0.5 * float(np.iinfo(m.dtype).max))


class RayData:
    """All training pixels, flattened, plus per-image camera parameters for vectorised ray generation.
    With masks (use_masks: real captures, whose alpha or masks/ say what to fit), the masked-out pixels are
    never drawn: `pixels` lists the ones that are, and draws index it."""

    def __init__(self, cams: list[Camera], background: str | None, device: str, random_bg: bool = False,
                 use_masks: bool = False):
        imgs, transp, meta, offs, keep = [], [], [], [0], []
        self.masked_pixels = 0
        for c in cams:
            m = load_mask(c) if use_masks else None
            if m is not None:
                keep.append(torch.from_numpy(np.flatnonzero(m.reshape(-1))) + offs[-1])
                self.masked_pixels += int(m.size - m.sum())
            elif use_masks:
                keep.append(torch.arange(c.width * c.height) + offs[-1])
            img = load_image(c, background, (c.width, c.height))
            if random_bg:  # keep (on black, 1 - alpha) so any background can be composited per ray
                on_black = load_image(c, "black", (c.width, c.height))
                on_white = img if background == "white" else load_image(c, "white", (c.width, c.height))
                transp.append(torch.from_numpy((on_white - on_black)[..., :1].reshape(-1, 1)).half())
                img = on_black
            imgs.append(torch.from_numpy(img.reshape(-1, 3)).half())
            offs.append(offs[-1] + c.width * c.height)
            meta.append([c.fx, c.fy, c.cx, c.cy, c.width])
        self.rgb = torch.cat(imgs).to(device)
        self.transparency = torch.cat(transp).to(device) if random_bg else None
        self.offsets = torch.tensor(offs, dtype=torch.int64, device=device)
        self.meta = torch.tensor(meta, dtype=torch.float32, device=device)
        self.c2w = torch.tensor(np.stack([c.c2w_np for c in cams]), dtype=torch.float32, device=device)
        self.pixels = torch.cat(keep).to(device) if self.masked_pixels else None
        self.total = len(self.pixels) if self.pixels is not None else offs[-1]

    def rays(self, idx: torch.Tensor):
        """Origins, directions and colours of draws idx in [0, total) (pixel indices once masks map them)."""
        if self.pixels is not None:
            idx = self.pixels[idx]
        img = torch.searchsorted(self.offsets, idx, right=True) - 1
        local = idx - self.offsets[img]
        m = self.meta[img]
        w = m[:, 4].long()
        u = (local % w).float() + 0.5
        v = torch.div(local, w, rounding_mode="floor").float() + 0.5
        dc = torch.stack([(u - m[:, 2]) / m[:, 0], (v - m[:, 3]) / m[:, 1], torch.ones_like(u)], 1)
        c2w = self.c2w[img]
        d = torch.einsum("nij,nj->ni", c2w[:, :3, :3], dc)
        d = d / d.norm(dim=1, keepdim=True)
        return c2w[:, :3, 3].contiguous(), d.contiguous(), self.rgb[idx].float()

    def target(self, idx: torch.Tensor, rgb: torch.Tensor, bg: torch.Tensor) -> torch.Tensor:
        """Ground truth composited on per-ray backgrounds bg [R,3] (random_bg mode)."""
        if self.pixels is not None:
            idx = self.pixels[idx]
        return rgb + self.transparency[idx].float() * bg


class HeldOut:
    """The held-out views the curve and the early stop read, each through a fixed random subset of its pixels
    (eval_pixels; 0 = all): the same pixels every time, so evaluations compare like with like, and their PSNR
    estimates the full view's at a fraction of its rays (fox: 4 views at half resolution took ~30 s an
    evaluation on 2 cores, more than the training between two of them)."""

    def __init__(self, cams: list[Camera], background: str | None, pixels: int, seed: int):
        self.cams = cams
        self.pix: list[torch.Tensor | None] = []
        self.gt: list[torch.Tensor] = []
        g = torch.Generator().manual_seed(seed)
        for c in cams:
            gt = torch.from_numpy(load_image(c, background, (c.width, c.height))).reshape(-1, 3)
            n = c.width * c.height
            pix = torch.randperm(n, generator=g)[:pixels].sort().values if 0 < pixels < n else None
            self.pix.append(pix)
            self.gt.append(gt[pix] if pix is not None else gt)

    def __iter__(self):
        return iter(self.cams)

    def __len__(self) -> int:
        return len(self.cams)

    def psnr(self, model) -> float:
        """Mean PSNR of the model's renders of the fixed pixels (one seam for the curve, the early stop
        and the final point)."""
        vals = [psnr(torch.from_numpy(model.render_pixels(c, pix)), gt)
                for c, pix, gt in zip(self.cams, self.pix, self.gt, strict=True)]
        return float(np.mean(vals)) if vals else float("nan")


def eval_subset(scene: Scene, cfg: NerfConfig) -> HeldOut:
    """The curve's held-out views: eval_views of the validation (else test, else training) views, evenly
    spaced, at eval_scale, each through eval_pixels fixed pixels."""
    test = scene.val or scene.test or scene.train
    ev = cfg.eval
    n = max(1, min(ev.eval_views, len(test))) if test else 0
    pick = [test[round(i * (len(test) - 1) / max(1, n - 1))] for i in range(n)] if n > 1 else test[:n]
    cams = [c.scaled(ev.eval_scale) if ev.eval_scale != 1 else c for c in pick]
    return HeldOut(cams, scene.background, ev.eval_pixels, cfg.seed)
