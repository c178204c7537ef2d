"""Images at the resolutions training and evaluation use: the training views per level of the resolution
schedule, and the held-out subset the rules read."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from worker.evaluate import psnr
from worker.gaussians.config import GaussiansConfig
from worker.scene import Camera, load_image, load_mask


class Views:
    """Training images, cached per resolution level (float32 H×W×3 tensors), and their masks (H×W×1, or
    None for a view without one) where `with_masks` asks for them."""

    def __init__(self, cams: list[Camera], background: str | None, base_factor: float, with_masks: bool = False):
        self.cams = cams
        self.background = background
        self.base = base_factor
        self.with_masks = with_masks
        self.cache: dict[float, tuple[list[Camera], list[torch.Tensor]]] = {}
        self.mask_cache: dict[float, list[torch.Tensor | None]] = {}

    def preload(self, scales: list[float]) -> None:
        """Decode every image once and resize it (area averaging) to every level of the schedule."""
        import cv2

        full = [load_image(c, self.background) for c in self.cams]
        full_masks = [load_mask(c) for c in self.cams] if self.with_masks else []
        for scale in scales:
            f = self.base * scale
            if f in self.cache:
                continue
            cams = [c.scaled(f) if f != 1.0 else c for c in self.cams]
            imgs, masks = [], []
            for i, c in enumerate(cams):
                im = full[i]
                if (im.shape[1], im.shape[0]) != (c.width, c.height):
                    im = cv2.resize(im, (c.width, c.height), interpolation=cv2.INTER_AREA)
                imgs.append(torch.from_numpy(np.ascontiguousarray(im, dtype=np.float32)))
                if self.with_masks:
                    m = full_masks[i]
                    if m is not None and (m.shape[1], m.shape[0]) != (c.width, c.height):
                        m = cv2.resize(m, (c.width, c.height), interpolation=cv2.INTER_AREA)[..., None]
                    masks.append(None if m is None else torch.from_numpy(np.ascontiguousarray(m)))
            self.cache[f] = (cams, imgs)
            self.mask_cache[f] = masks

    def extend(self, cams: list[Camera]) -> None:
        """Appends views (their images decoded at every level already cached): indices of the others stay."""
        levels = sorted(self.cache)
        more = Views(cams, self.background, 1.0, self.with_masks)  # keyed by the same factors as this cache
        more.preload(levels)
        for f in levels:
            c0, i0 = self.cache[f]
            c1, i1 = more.cache[f]
            self.cache[f] = (c0 + c1, i0 + i1)
            self.mask_cache[f] = self.mask_cache.get(f, []) + more.mask_cache.get(f, [])
        self.cams = self.cams + cams

    def level(self, scale: float) -> tuple[list[Camera], list[torch.Tensor]]:
        f = self.base * scale
        if f not in self.cache:
            self.preload([scale])
        return self.cache[f]

    def masks(self, scale: float) -> list[torch.Tensor | None]:
        """The masks at a level (empty where masks were not asked for)."""
        self.level(scale)
        return self.mask_cache.get(self.base * scale, [])


class HeldOut:
    """The held-out subset the curve and the rules read (validation views, else test views), at full
    resolution or at a reduced scale (area-averaged down as the training views are)."""

    def __init__(self, held: list[Camera], k: int, base: float, background: str | None):
        self.cams = [held[i * len(held) // k].scaled(base) if base != 1 else held[i * len(held) // k]
                     for i in range(k)] if k else []
        self.background = background
        self.gt: list[torch.Tensor] | None = None
        self.levels = Views(self.cams, background, 1.0)

    def psnr(self, render: Callable[[Camera], np.ndarray], scale: float = 1.0) -> float:
        """Mean PSNR of `render` over the subset at `scale` of full resolution."""
        if self.gt is None:
            self.gt = [torch.from_numpy(load_image(c, self.background, (c.width, c.height))) for c in self.cams]
        cams, gts = self.cams, self.gt
        if scale != 1.0:
            if scale not in self.levels.cache:
                self.levels.preload([scale])
            cams, gts = self.levels.level(scale)
        return float(np.mean([psnr(torch.from_numpy(render(c)), gt) for c, gt in zip(cams, gts, strict=True)]))


def base_factor(cam: Camera, cfg: GaussiansConfig) -> float:
    """Scale of the training (and evaluation) resolution against the input: downscale, then a cap on the longest
    side (resolution if set, else max_side)."""
    r = cfg.res
    f = 1.0 / max(1.0, r.downscale)
    cap = r.resolution or r.max_side
    if cap and max(cam.width, cam.height) * f > cap:
        f = cap / max(cam.width, cam.height)
    return f
