"""Capture ingestion: whatever the user brings (a folder of images, a zip, a video, or a dataset with known
poses) becomes a checked set of decoded working copies, or known poses, plus honest pre-flight warnings.

    probe_image(path)                       one uploaded file: accepted or rejected with a reason (fast)
    ingest(input, work_dir, config, ctx)    the whole input -> IngestResult
"""

from __future__ import annotations

import hashlib
import re
import shutil

# Load the system libz before pycolmap: pycolmap's extension carries its own zlib symbols, and a libz.so.1
# first loaded as *its* dependency binds deflateInit2_ to them, so every later PNG write (cv2, Pillow)
# aborts in deflateEnd ("free(): invalid pointer"). Python's zlib module loads libz.so.1 cleanly first.
import zlib  # noqa: F401  (see above)
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worker.context import StageContext
from worker.errors import PipelineError, Warning_
from worker.ingest import imageio
from worker.scene import Scene

VIDEO_EXTS = {".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mts", ".3gp"}


@dataclass
class IngestConfig:
    max_size: int = 1600  # long side of the working copy (px); larger images are downscaled
    max_files: int = 2000  # images per input (zip members, folder files, video frames)
    max_pixels: int = 100_000_000  # per image, checked from the header before decoding (decompression bombs)
    min_side: int = 64  # smallest accepted image side (px)
    max_total_bytes: int = 8 * 1024**3  # uncompressed bytes of a zip / a folder
    max_zip_ratio: float = 200.0  # uncompressed/compressed of one zip member (zip bombs)
    video_frames: int = 80  # target number of frames sampled from a video
    video_max_seconds: float = 3600.0
    min_images: int = 8  # fewer usable images -> TOO_FEW_IMAGES
    preflight: bool = True
    poses: Path | None = None  # a known-pose file/folder given separately (reconstruct --poses)
    eval_split: str = "test"  # for known poses: keep the dataset's test split


@dataclass
class ProbeResult:
    ok: bool
    reason: str | None = None
    code: str | None = None  # "UPLOAD_INVALID" | "UPLOAD_TOO_LARGE"
    width: int = 0
    height: int = 0
    format: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "reason": self.reason, "code": self.code, "width": self.width,
                "height": self.height, "format": self.format, "info": self.info}


@dataclass
class IngestedImage:
    name: str  # unique, the source's file name (nested folders flattened with "__")
    path: Path  # decoded working copy under work_dir (for known poses: the dataset's file)
    width: int
    height: int
    sha256: str  # of the source file's bytes
    camera_key: str  # images with one key share intrinsics (device + resolution + focal)
    focal_prior_px: float | None = None
    mask_path: Path | None = None  # from alpha: 255 = keep, 0 = ignore
    source: str = ""  # path of the original (relative to the input)
    stats: dict[str, Any] = field(default_factory=dict)


@dataclass
class IngestResult:
    kind: str  # "images" | "zip" | "video" | "transforms" | "colmap"
    images: list[IngestedImage]
    rejected: list[dict[str, Any]] = field(default_factory=list)  # {name, code, reason}
    warnings: list[Warning_] = field(default_factory=list)
    known_poses: Scene | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "images": len(self.images), "rejected": self.rejected,
                "warnings": [w.to_dict() for w in self.warnings], "known_poses": self.known_poses is not None,
                "info": self.info}


# ------------------------------------------------------------------------------------------------ probe

def probe_image(path: Path, config: IngestConfig | None = None) -> ProbeResult:
    """Content-sniffed check that one file is a decodable image within the limits."""
    cfg = config or IngestConfig()
    path = Path(path)
    fmt = imageio.sniff_file(path)
    if fmt is None:
        return ProbeResult(False, "not an image (file content is not JPEG, PNG, TIFF, EXR, HEIC or WebP)",
                           "UPLOAD_INVALID")
    try:
        w, h = imageio.header_size(path, fmt)
    except Exception as e:  # noqa: BLE001 - any decoder failure is a rejection
        return ProbeResult(False, f"unreadable {fmt} header: {_short(e)}", "UPLOAD_INVALID", format=fmt)
    if w * h > cfg.max_pixels:
        return ProbeResult(False, f"{w}x{h} = {w * h / 1e6:.0f} MP exceeds the limit of {cfg.max_pixels / 1e6:.0f} MP",
                           "UPLOAD_TOO_LARGE", w, h, fmt)
    if min(w, h) < cfg.min_side:
        return ProbeResult(False, f"{w}x{h} is too small (min side {cfg.min_side} px)", "UPLOAD_INVALID", w, h, fmt)
    try:
        from PIL import Image

        # the header passed the pixel limit: Pillow's own bomb guard would only repeat it
        del Image
        dec = imageio.decode(path, fmt)
    except Exception as e:  # noqa: BLE001
        return ProbeResult(False, f"cannot decode {fmt}: {_short(e)}", "UPLOAD_INVALID", w, h, fmt)
    info = {k: v for k, v in dec.exif.items() if k != "raw_size"}
    info["channels"] = int(dec.pixels.shape[2])
    info["bit_depth"] = 16 if dec.pixels.dtype == np.uint16 else 8
    return ProbeResult(True, None, None, dec.width, dec.height, fmt, info)


def _short(e: BaseException) -> str:
    s = str(e) or type(e).__name__
    return s if len(s) < 200 else s[:200] + "…"


# ------------------------------------------------------------------------------------------------ ingest

def ingest(input_path: Path, work_dir: Path, config: IngestConfig, ctx: StageContext) -> IngestResult:
    input_path = Path(input_path)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    if not input_path.exists():
        raise PipelineError("UPLOAD_INVALID", f"Input {input_path} does not exist.",
                            hint="Check the path: give a folder of images, a zip of them, or a video file.",
                            details={"path": str(input_path)})
    ctx.progress(0.0, "inspecting input")

    if config.poses is not None:
        from worker.ingest.poses import ingest_known_poses

        return _finish(ingest_known_poses(Path(config.poses), input_path, work_dir, config, ctx), ctx)

    if input_path.is_file():
        with open(input_path, "rb") as f:
            head = f.read(64)
        if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
            from worker.ingest.archive import extract_zip

            extracted, rejected = extract_zip(input_path, work_dir / "upload", config)
            from worker.ingest.poses import detect_known_poses, ingest_known_poses

            inner = [p for p in extracted.iterdir() if not p.name.startswith(".") and p.name != "__MACOSX"]
            ds_root = inner[0] if len(inner) == 1 and inner[0].is_dir() else extracted
            if detect_known_poses(ds_root) is not None:  # a zipped dataset with known poses
                res = ingest_known_poses(ds_root, ds_root, work_dir, config, ctx)
                res.rejected = rejected + res.rejected
                return _finish(res, ctx)
            res = _ingest_dir(extracted, work_dir, config, ctx, kind="zip", pre_rejected=rejected)
            return _finish(res, ctx)
        if input_path.suffix.lower() in VIDEO_EXTS or _looks_like_video(head):
            from worker.ingest.video import ingest_video

            return _finish(ingest_video(input_path, work_dir, config, ctx), ctx)
        if imageio.sniff(head) is not None:
            raise PipelineError("TOO_FEW_IMAGES", "A single image cannot be reconstructed; at least "
                                f"{config.min_images} are needed.", details={"images": 1})
        from worker.ingest.poses import detect_known_poses, ingest_known_poses

        if detect_known_poses(input_path) is not None:  # a pose file given as the input (reconstruct --poses)
            return _finish(ingest_known_poses(input_path, input_path.parent, work_dir, config, ctx), ctx)
        raise PipelineError("UPLOAD_INVALID", f"{input_path.name} is not an image folder, a zip or a video.")

    from worker.ingest.poses import detect_known_poses, ingest_known_poses

    if detect_known_poses(input_path) is not None:
        return _finish(ingest_known_poses(input_path, input_path, work_dir, config, ctx), ctx)
    return _finish(_ingest_dir(input_path, work_dir, config, ctx, kind="images"), ctx)


def _finish(res: IngestResult, ctx: StageContext) -> IngestResult:
    for w in res.warnings:
        ctx.warn(w)
    ctx.progress(1.0, f"{len(res.images)} images ingested, {len(res.rejected)} rejected")
    return res


def _looks_like_video(head: bytes) -> bool:
    if len(head) >= 12 and head[4:8] == b"ftyp":
        return head[8:12] not in imageio._HEIF_BRANDS
    return head.startswith(b"\x1a\x45\xdf\xa3") or (head[:4] == b"RIFF" and head[8:12] == b"AVI ")


def list_files(root: Path, limit: int) -> list[Path]:
    """Files under root (nested), sorted, skipping hidden/system files. (Zip members are never links:
    archive extraction refuses them; a local folder may link to its images.)"""
    out: list[Path] = []
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if any(part.startswith(".") or part in ("__MACOSX", "Thumbs.db") for part in rel.parts):
            continue
        if not p.is_file():
            continue
        out.append(p)
        if len(out) > limit:
            break
    return out


def _ingest_dir(root: Path, work_dir: Path, config: IngestConfig, ctx: StageContext, kind: str,
                pre_rejected: list[dict[str, Any]] | None = None) -> IngestResult:
    rejected = list(pre_rejected or [])
    # dataset layout <root>/image(s)/ + <root>/mask(s)/ (IDR/NeuS, DTU): images from the one, masks from the other
    mask_for: dict[Path, Path] = {}
    img_sub = next((root / d for d in ("images", "image") if (root / d).is_dir()), None)
    mask_sub = next((root / d for d in ("masks", "mask") if (root / d).is_dir()), None)
    if img_sub is not None and mask_sub is not None:
        ims = list_files(img_sub, config.max_files)
        mks = [m for m in list_files(mask_sub, config.max_files) if imageio.sniff_file(m) is not None]
        by_stem = {m.stem: m for m in mks}
        if all(p.stem in by_stem for p in ims):
            mask_for = {p: by_stem[p.stem] for p in ims}
        elif len(ims) == len(mks):
            mask_for = dict(zip(sorted(ims), sorted(mks), strict=True))
        if mask_for:
            root = img_sub
    files = list_files(root, config.max_files)
    if len(files) > config.max_files:
        raise PipelineError("UPLOAD_TOO_LARGE", f"More than {config.max_files} files in the input.",
                            details={"max_files": config.max_files})
    candidates: list[Path] = []
    for p in files:
        if imageio.sniff_file(p) is not None:
            candidates.append(p)
        elif p.suffix.lower() in {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr", ".heic", ".heif", ".webp"}:
            rejected.append({"name": str(p.relative_to(root)), "code": "UPLOAD_INVALID",
                             "reason": "not an image (file content does not match its extension)"})
        # other files (txt, json, ...) are silently ignored: datasets carry readme/calibration files
    img_dir = work_dir / "images"
    if img_dir.exists():
        shutil.rmtree(img_dir)
    img_dir.mkdir(parents=True)
    images: list[IngestedImage] = []
    used: set[str] = set()
    for i, p in enumerate(candidates):
        ctx.check_cancel()
        rel = str(p.relative_to(root))
        probe = probe_image(p, config)
        if not probe.ok:
            rejected.append({"name": rel, "code": probe.code, "reason": probe.reason})
            continue
        try:
            img = make_working_copy(p, rel, img_dir, work_dir / "masks", config, used, mask_file=mask_for.get(p))
        except Exception as e:  # noqa: BLE001
            rejected.append({"name": rel, "code": "UPLOAD_INVALID", "reason": f"cannot decode: {_short(e)}"})
            continue
        images.append(img)
        ctx.progress(0.9 * (i + 1) / max(len(candidates), 1), f"decoded {rel}")
    warnings = run_preflight(images, config, len(rejected), sequential=False)
    return IngestResult(kind, images, rejected, warnings, None, {"input": str(root), "files": len(files)})


def unique_name(rel: str, used: set[str]) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", rel.replace("\\", "/").replace("/", "__"))
    stem = Path(name).stem
    base, k = stem, 1
    while stem.lower() in used:
        k += 1
        stem = f"{base}_{k}"
    used.add(stem.lower())
    return stem + Path(name).suffix


def make_working_copy(src: Path, rel: str, img_dir: Path, mask_dir: Path, config: IngestConfig,
                      used: set[str], pixels: np.ndarray | None = None, exif: dict | None = None,
                      sha: str | None = None, mask_file: Path | None = None) -> IngestedImage:
    """Decode `src` (or take `pixels`, RGB[A]), downscale to config.max_size, write PNG (+ mask from the
    alpha channel, or from `mask_file`: white = object)."""
    import cv2

    if pixels is None:
        dec = imageio.decode(src)
        pixels, exif = dec.pixels, dec.exif
        sha = hashlib.sha256(src.read_bytes()).hexdigest()
    exif = exif or {}
    rgb, alpha = imageio.to_8bit_rgb(pixels)
    h, w = rgb.shape[:2]
    s = min(1.0, config.max_size / max(h, w))
    if s < 1.0:
        nw, nh = max(1, round(w * s)), max(1, round(h * s))
        rgb = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA)
        if alpha is not None:
            alpha = cv2.resize(alpha, (nw, nh), interpolation=cv2.INTER_AREA)
        w, h = nw, nh
    name = unique_name(rel, used)
    stem = Path(name).stem
    out = img_dir / f"{stem}.png"
    mask_path = None
    if alpha is not None and (alpha < 250).any():
        # composite on black for feature extraction; the mask keeps only the object
        a = alpha.astype(np.float32)[..., None] / 255.0
        rgb = (rgb.astype(np.float32) * a + 0.5).astype(np.uint8)
        mask_dir.mkdir(parents=True, exist_ok=True)
        mask_path = mask_dir / f"{stem}.png.png"  # COLMAP's convention: <image name>.png
        cv2.imwrite(str(mask_path), np.where(alpha > 127, 255, 0).astype(np.uint8))
    if mask_file is not None and mask_path is None:
        m = cv2.imread(str(mask_file), cv2.IMREAD_GRAYSCALE)
        if m is not None:
            m = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA) if m.shape[:2] != (h, w) else m
            mask_dir.mkdir(parents=True, exist_ok=True)
            mask_path = mask_dir / f"{stem}.png.png"
            cv2.imwrite(str(mask_path), np.where(m > 127, 255, 0).astype(np.uint8))
    cv2.imwrite(str(out), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    focal = imageio.focal_prior_px(exif, w, h)
    device = " ".join(x for x in (exif.get("make"), exif.get("model")) if x) or "unknown"
    fkey = f"f{exif['focal_35mm']:.0f}" if exif.get("focal_35mm") else (
        f"f{exif['focal_mm']:.1f}mm" if exif.get("focal_mm") else "f?")
    from worker.ingest.preflight import image_stats

    st = image_stats(rgb)
    return IngestedImage(name=name, path=out, width=w, height=h, sha256=sha or "", camera_key=f"{device}|{w}x{h}|{fkey}",
                         focal_prior_px=focal, mask_path=mask_path, source=rel,
                         stats={"sharpness": st.sharpness, "dhash": st.dhash, "features": st.features,
                                "mean": st.mean, "dark": st.dark, "bright": st.bright, "p99": st.p99, "p01": st.p01})


def run_preflight(images: list[IngestedImage], config: IngestConfig, n_rejected: int, sequential: bool) -> list[Warning_]:
    from worker.ingest import preflight as pf

    if len(images) < config.min_images:
        raise PipelineError("TOO_FEW_IMAGES", f"Only {len(images)} usable image(s)"
                            + (f" ({n_rejected} file(s) rejected)" if n_rejected else "")
                            + f"; at least {config.min_images} are needed.",
                            details={"images": len(images), "minimum": config.min_images, "rejected": n_rejected})
    warnings = pf.check_count(len(images), n_rejected)
    if config.preflight:
        import dataclasses

        keys = {f.name for f in dataclasses.fields(pf.ImageStats)}
        stats = [pf.ImageStats(**{k: v for k, v in im.stats.items() if k in keys}) for im in images]
        warnings += pf.check_set([im.name for im in images], stats, [im.camera_key for im in images],
                                 [(im.width, im.height) for im in images], sequential=sequential)
    return warnings
