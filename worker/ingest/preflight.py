"""Pre-flight checks on an ingested image set, before any expensive work: count, duplicates (perceptual
hash), blur (variance of the Laplacian relative to the set), mixed cameras/resolutions, low feature count
(textureless), over/under-exposure. Each finding is a Warning_ with a code and per-image details."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worker.errors import PipelineError, Warning_

MIN_IMAGES = 8
FEW_IMAGES = 20


@dataclass
class ImageStats:
    sharpness: float  # variance of the Laplacian at a fixed working scale
    dhash: int  # 256-bit difference hash (16×16)
    features: int  # FAST corners at a fixed working scale
    mean: float  # mean luminance 0..1
    dark: float  # fraction of pixels <= 5/255
    bright: float  # fraction of pixels >= 250/255
    p99: float = 1.0  # 99th percentile of luminance 0..1
    p01: float = 0.0  # 1st percentile


def image_stats(rgb: np.ndarray) -> ImageStats:
    import cv2

    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    s = 640.0 / max(h, w)
    small = cv2.resize(grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    sharp = float(cv2.Laplacian(small, cv2.CV_64F).var())
    tiny = cv2.resize(grey, (17, 16), interpolation=cv2.INTER_AREA).astype(np.int16)
    bits = (tiny[:, 1:] > tiny[:, :-1]).flatten()
    dh = 0
    for b in bits:
        dh = (dh << 1) | int(b)
    fast = cv2.FastFeatureDetector_create(threshold=20, nonmaxSuppression=True)
    nfeat = len(fast.detect(small, None))
    p01, p99 = np.percentile(small, [1, 99]) / 255.0
    return ImageStats(sharp, dh, nfeat, float(small.mean() / 255.0), float((small <= 5).mean()),
                      float((small >= 250).mean()), float(p99), float(p01))


def _hamming(a: int, b: int) -> int:
    return bin(a ^ b).count("1")


def check_count(n: int, rejected: int = 0) -> list[Warning_]:
    if n < MIN_IMAGES:
        extra = f" ({rejected} file(s) were rejected)" if rejected else ""
        raise PipelineError("TOO_FEW_IMAGES", f"Only {n} usable image(s){extra}; at least {MIN_IMAGES} are needed.",
                            details={"images": n, "minimum": MIN_IMAGES, "rejected": rejected})
    if n < FEW_IMAGES:
        return [Warning_("TOO_FEW_IMAGES", f"Only {n} images: reconstructions are more reliable with "
                         f"{FEW_IMAGES} or more.", details={"images": n, "recommended": FEW_IMAGES})]
    return []


def check_set(names: list[str], stats: list[ImageStats], camera_keys: list[str],
              sizes: list[tuple[int, int]], *, sequential: bool = False) -> list[Warning_]:
    """Per-set warnings. `sequential` (video frames) relaxes the duplicate test to non-neighbours."""
    out: list[Warning_] = []
    n = len(names)
    # duplicates: near-identical perceptual hash (distance <= 8 of 256 bits)
    dups: list[list[str]] = []
    seen: set[int] = set()
    for i in range(n):
        if i in seen:
            continue
        group = [i]
        for j in range(i + 1, n):
            if j not in seen and _hamming(stats[i].dhash, stats[j].dhash) <= 8:
                if sequential and j - group[-1] <= 1:
                    continue
                group.append(j)
        if len(group) > 1:
            seen.update(group)
            dups.append([names[k] for k in group])
    if dups:
        out.append(Warning_("DUPLICATE_IMAGES", f"{sum(len(g) - 1 for g in dups)} image(s) look like duplicates "
                            "of others; duplicates add no viewpoints.",
                            hint="Remove repeated shots; move the camera between photos.",
                            details={"groups": dups}))
    # blur: sharpness much below the set's median
    sharp = np.array([s.sharpness for s in stats])
    med = float(np.median(sharp)) if n else 0.0
    blurry = [names[i] for i in range(n) if med > 0 and sharp[i] < 0.25 * med]
    if blurry:
        out.append(Warning_("BLURRY_IMAGES", f"{len(blurry)} image(s) are much blurrier than the rest of the set.",
                            hint="Retake blurred photos: hold still, use more light or a faster shutter.",
                            details={"images": blurry, "sharpness": {names[i]: round(float(sharp[i]), 1)
                                                                     for i in range(n) if names[i] in blurry},
                                     "median_sharpness": round(med, 1)}))
    # mixed cameras / resolutions
    keys = sorted(set(camera_keys))
    res = sorted({f"{w}x{h}" for w, h in sizes})
    if len(keys) > 1 or len(res) > 1:
        out.append(Warning_("MIXED_CAMERAS", f"The set mixes {len(keys)} camera(s) and {len(res)} resolution(s); "
                            "each camera gets its own intrinsics.",
                            hint="Photos from one camera at one zoom reconstruct most reliably.",
                            details={"cameras": keys, "resolutions": res}))
    # low features (textureless)
    low = [names[i] for i in range(n) if stats[i].features < 150]
    if low:
        sev = "warning" if len(low) < 0.5 * n else "error"
        out.append(Warning_("LOW_FEATURES", f"{len(low)} image(s) have very little texture to match.",
                            hint="The object is textureless: put it on a newspaper or a textured surface.",
                            severity="warning" if sev == "warning" else "warning",
                            details={"images": low, "fraction": round(len(low) / max(n, 1), 3)}))
    # exposure
    # under: nothing in the frame is bright; over: most of the frame is clipped white
    under = [names[i] for i in range(n) if stats[i].p99 < 0.25]
    over = [names[i] for i in range(n) if stats[i].bright > 0.5 or stats[i].p01 > 0.85]
    if under or over:
        out.append(Warning_("EXPOSURE", f"{len(under)} under-exposed and {len(over)} over-exposed image(s).",
                            hint="Keep the lighting even; avoid backlight and very dark shots.",
                            details={"under": under, "over": over}))
    return out
