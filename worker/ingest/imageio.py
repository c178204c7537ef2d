"""Content-sniffed decoding of one uploaded image: format by magic bytes, EXIF orientation and focal length,
8/16-bit, RGBA (alpha becomes a mask), HEIC via pillow-heif, EXR via OpenImageIO."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_HEIF_BRANDS = {b"heic", b"heix", b"hevc", b"hevx", b"heim", b"heis", b"mif1", b"msf1", b"avif", b"avis"}


def sniff(head: bytes) -> str | None:
    """The image format from the first bytes of a file, or None when it is not an image we take."""
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    if head.startswith(b"\x76\x2f\x31\x01"):
        return "exr"
    if len(head) >= 12 and head[4:8] == b"ftyp" and head[8:12] in _HEIF_BRANDS:
        return "heif"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    if head.startswith(b"BM"):
        return "bmp"
    return None


def sniff_file(path: Path) -> str | None:
    try:
        with open(path, "rb") as f:
            return sniff(f.read(32))
    except OSError:
        return None


_heif_registered = False
_LOCK = threading.Lock()


def _register_heif() -> None:
    global _heif_registered
    if not _heif_registered:
        import pillow_heif

        pillow_heif.register_heif_opener()
        _heif_registered = True


@dataclass
class Decoded:
    pixels: np.ndarray  # H×W×3 (or ×4 with alpha), uint8 or uint16, RGB order, orientation applied
    format: str
    exif: dict[str, Any] = field(default_factory=dict)

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])


def header_size(path: Path, fmt: str) -> tuple[int, int]:
    """(width, height) from the header only (no pixel decode), after EXIF orientation."""
    if fmt == "exr":
        import OpenImageIO as oiio

        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            raise ValueError(oiio.geterror() or "cannot open EXR")
        spec = inp.spec()
        inp.close()
        return int(spec.width), int(spec.height)
    from PIL import Image

    if fmt == "heif":
        _register_heif()
    with _LOCK:
        old = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None  # opening reads the header only; the caller applies its own limit
        try:
            im = Image.open(path)
        finally:
            Image.MAX_IMAGE_PIXELS = old
    with im:
        w, h = im.size
        try:
            orient = im.getexif().get(0x0112, 1)
        except Exception:
            orient = 1
    if orient in (5, 6, 7, 8):
        w, h = h, w
    return int(w), int(h)


def _exif_info(im: Any) -> dict[str, Any]:
    info: dict[str, Any] = {}
    try:
        exif = im.getexif()
    except Exception:
        return info
    if not exif:
        return info
    make, model = exif.get(0x010F), exif.get(0x0110)
    if make:
        info["make"] = str(make).strip("\x00 ").strip()
    if model:
        info["model"] = str(model).strip("\x00 ").strip()
    try:
        sub = exif.get_ifd(0x8769)
    except Exception:
        sub = {}
    f35 = sub.get(0xA405)
    fmm = sub.get(0x920A)
    try:
        if f35:
            info["focal_35mm"] = float(f35)
        if fmm:
            info["focal_mm"] = float(fmm)
        fpx, unit = sub.get(0xA20E), sub.get(0xA210)
        if fpx and unit:
            per_mm = {2: 25.4, 3: 10.0, 4: 1.0}.get(int(unit))
            if per_mm:
                info["focal_plane_px_per_mm"] = float(fpx) / per_mm
    except (TypeError, ValueError, ZeroDivisionError):
        pass
    info["orientation"] = int(exif.get(0x0112, 1) or 1)
    return info


def decode(path: Path, fmt: str | None = None) -> Decoded:
    """Decode the whole image. Raises ValueError/OSError when it cannot."""
    fmt = fmt or sniff_file(path)
    if fmt is None:
        raise ValueError("not an image (unknown file signature)")
    if fmt == "exr":
        return _decode_exr(path)
    from PIL import Image, ImageOps

    if fmt == "heif":
        _register_heif()
    with Image.open(path) as im:
        im.load()  # full decode: raises on truncated data
        exif = _exif_info(im)
        # raw sensor size before orientation, for the focal-plane resolution prior
        exif["raw_size"] = list(im.size)
        im = ImageOps.exif_transpose(im)
        mode = im.mode
        if mode in ("I;16", "I;16B", "I;16L", "I"):
            arr = np.asarray(im)
            if arr.dtype != np.uint16:
                arr = np.clip(arr, 0, 65535).astype(np.uint16)
            arr = np.repeat(arr[..., None], 3, axis=2)
        elif mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in im.info):
            arr = np.asarray(im.convert("RGBA"))
        elif mode == "RGB":
            arr = np.asarray(im)
        else:
            arr = np.asarray(im.convert("RGB"))
        if fmt in ("png", "tiff") and mode in ("RGB", "RGBA"):
            # Pillow reads 16-bit RGB(A) PNG/TIFF as 8-bit; use OpenCV for the full depth when present.
            arr16 = _cv_read_16(path)
            if arr16 is not None and arr16.shape[:2] == arr.shape[:2]:
                arr = arr16
    return Decoded(np.ascontiguousarray(arr), fmt, exif)


def _cv_read_16(path: Path) -> np.ndarray | None:
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    if im is None or im.dtype != np.uint16 or im.ndim != 3:
        return None
    return im[..., [2, 1, 0, 3]] if im.shape[2] == 4 else im[..., ::-1]


def _decode_exr(path: Path) -> Decoded:
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise ValueError(buf.geterror())
    px = buf.get_pixels(oiio.FLOAT)
    if px is None or px.size == 0:
        raise ValueError("EXR has no pixels")
    px = np.asarray(px, dtype=np.float32)
    if px.ndim == 2:
        px = px[..., None]
    if px.shape[2] == 1:
        px = np.repeat(px, 3, axis=2)
    rgb = np.nan_to_num(px[..., :3], nan=0.0, posinf=1.0, neginf=0.0)
    # linear HDR -> sRGB 8-bit
    rgb = np.clip(rgb, 0.0, 1.0)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(rgb, 1 / 2.4) - 0.055)
    out = (srgb * 255 + 0.5).astype(np.uint8)
    if px.shape[2] >= 4:
        a = (np.clip(px[..., 3:4], 0, 1) * 255 + 0.5).astype(np.uint8)
        out = np.concatenate([out, a], axis=2)
    return Decoded(out, "exr", {})


def focal_prior_px(exif: dict[str, Any], width: int, height: int) -> float | None:
    """Focal length in pixels of an image of width×height (the working copy) from EXIF, or None."""
    long_side = max(width, height)
    f35 = exif.get("focal_35mm")
    if f35 and f35 > 0:
        return float(f35) / 36.0 * long_side
    fmm, ppm, raw = exif.get("focal_mm"), exif.get("focal_plane_px_per_mm"), exif.get("raw_size")
    if fmm and ppm and raw:
        return float(fmm) * float(ppm) * long_side / max(raw)
    return None


def to_8bit_rgb(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(RGB uint8, alpha uint8 or None)."""
    arr = pixels
    if arr.dtype == np.uint16:
        arr = (arr.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    alpha = None
    if arr.shape[2] == 4:
        alpha = arr[..., 3]
        arr = arr[..., :3]
    return np.ascontiguousarray(arr), alpha
