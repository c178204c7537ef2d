"""Ingest on real data: every input kind (folder, HEIC, zip with an escaping path, video, transforms.json,
COLMAP model), per-file probing, pre-flight warnings, and the failure codes (TOO_FEW_IMAGES, POSES_INVALID,
CAMERA_MODEL_UNSUPPORTED, UPLOAD_INVALID/UPLOAD_TOO_LARGE)."""

from __future__ import annotations

import json
import os
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from worker.context import StageContext
from worker.datasets import datasets_dir
from worker.errors import PipelineError
from worker.ingest import IngestConfig, ingest, probe_image

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
D = datasets_dir()
TEMPLE = D / "middlebury_templeSparseRing"
LUND = D / "opensfm_lund" / "images"
FOX = D / "ngp_fox" / "images"


def ctx_for(tmp: Path, events: list | None = None) -> StageContext:
    return StageContext(out_dir=tmp, threads=2,
                        on_event=(lambda k, d: events.append((k, d))) if events is not None else None)


def temple_images(n: int = 16) -> list[Path]:
    return sorted(TEMPLE.glob("templeSR*.png"))[:n]


# ------------------------------------------------------------------------------------------------ probe


def test_probe_accepts_real_images_by_content():
    r = probe_image(temple_images(1)[0])
    assert r.ok and r.format == "png" and (r.width, r.height) == (640, 480)
    jpg = sorted((D / "sceaux_castle" / "images").iterdir())[0]
    r = probe_image(jpg)
    assert r.ok and r.format == "jpeg" and r.info.get("focal_35mm") or r.info.get("focal_mm")


def test_probe_sniffs_content_not_extension(tmp_path):
    fake = tmp_path / "photo.jpg"
    fake.write_bytes((TEMPLE / "README.txt").read_bytes())
    r = probe_image(fake)
    assert not r.ok and r.code == "UPLOAD_INVALID" and "not an image" in r.reason
    # a PNG named .jpg is accepted as PNG
    png_named_jpg = tmp_path / "x.jpg"
    png_named_jpg.write_bytes(temple_images(1)[0].read_bytes())
    assert probe_image(png_named_jpg).format == "png"


def test_probe_rejects_truncated_image(tmp_path):
    src = sorted(LUND.iterdir())[0].read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(src[: len(src) // 3])
    r = probe_image(cut)
    assert not r.ok and r.code == "UPLOAD_INVALID"


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def test_probe_rejects_decompression_bomb_from_header(tmp_path):
    # a 60000×60000 PNG header (3.6 GP) followed by a tiny stream: must be refused before decoding
    bomb = tmp_path / "bomb.png"
    ihdr = struct.pack(">IIBBBBB", 60000, 60000, 8, 2, 0, 0, 0)
    bomb.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
                     + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 1000)) + _png_chunk(b"IEND", b""))
    r = probe_image(bomb)
    assert not r.ok and r.code == "UPLOAD_TOO_LARGE" and (r.width, r.height) == (60000, 60000)
    # the limit is a setting
    r = probe_image(temple_images(1)[0], IngestConfig(max_pixels=100_000))
    assert not r.ok and r.code == "UPLOAD_TOO_LARGE"


def test_probe_rejects_too_small(tmp_path):
    from PIL import Image

    p = tmp_path / "tiny.png"
    Image.new("RGB", (32, 24), (128, 0, 0)).save(p)
    r = probe_image(p)
    assert not r.ok and r.code == "UPLOAD_INVALID" and "too small" in r.reason


# ------------------------------------------------------------------------------------------------ kinds


def test_folder_of_images_nested_with_rejects(tmp_path):
    src = tmp_path / "upload"
    (src / "a" / "b").mkdir(parents=True)
    for i, p in enumerate(temple_images(10)):
        dst = (src / "a" / "b" if i % 2 else src / "a") / p.name
        if i % 3:
            dst.symlink_to(p)
        else:
            dst.write_bytes(p.read_bytes())
    (src / "notes.txt").write_text("ignored")
    (src / ".DS_Store").write_bytes(b"\0\0\0\1Bud1")
    (src / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 50)
    (src / "fake.jpg").write_text("hello")
    res = ingest(src, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert res.kind == "images" and res.known_poses is None
    assert len(res.images) == 10
    assert all(im.path.is_file() and im.path.parent == tmp_path / "work" / "images" for im in res.images)
    assert {im.name for im in res.images} >= {"a__templeSR0001.png", "a__b__templeSR0002.png"}
    rej = {r["name"]: r for r in res.rejected}
    assert set(rej) == {"broken.png", "fake.jpg"} and all(r["code"] == "UPLOAD_INVALID" for r in rej.values())


def test_folder_ingest_working_copies_and_camera_key(tmp_path):
    res = ingest(TEMPLE, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert res.kind == "images" and len(res.images) == 16 and not res.rejected
    im = res.images[0]
    assert (im.width, im.height) == (640, 480) and len(im.sha256) == 64
    assert len({i.camera_key for i in res.images}) == 1  # one camera for the whole set
    codes = {w.code for w in res.warnings}
    assert "TOO_FEW_IMAGES" in codes  # 16 < 20: a warning, not an error
    assert all(w.severity == "warning" for w in res.warnings)


def test_downscale_and_exif_orientation_and_focal(tmp_path):
    from PIL import Image

    src = sorted((D / "sceaux_castle" / "images").iterdir())[0]
    up = tmp_path / "up"
    up.mkdir()
    with Image.open(src) as im:
        exif = im.getexif()
        exif[0x0112] = 6  # stored sideways: rotate 90° clockwise to display
        for k in range(8):
            im.save(up / f"s{k}.jpg", exif=exif.tobytes(), quality=90)
        w0, h0 = im.size
    res = ingest(up, tmp_path / "work", IngestConfig(max_size=800), ctx_for(tmp_path))
    im = res.images[0]
    assert max(im.width, im.height) == 800
    assert im.height > im.width  # orientation applied: landscape source became portrait
    assert w0 > h0
    assert im.focal_prior_px is not None and 0.5 * 800 < im.focal_prior_px < 3 * 800


def test_heic_from_pillow_heif(tmp_path):
    import pillow_heif
    from PIL import Image

    pillow_heif.register_heif_opener()
    up = tmp_path / "phone"
    up.mkdir()
    for k, p in enumerate(temple_images(8)):
        if k < 1:  # HEIC encoding is slow (x265): one phone-style file among PNGs
            with Image.open(p) as im:
                im.save(up / (p.stem + ".HEIC"), format="HEIF", quality=90)
        else:
            (up / p.name).write_bytes(p.read_bytes())
    r = probe_image(up / "templeSR0001.HEIC")
    assert r.ok and r.format == "heif" and (r.width, r.height) == (640, 480)
    res = ingest(up, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert res.kind == "images" and len(res.images) == 8
    assert res.images[0].path.suffix == ".png" and res.images[0].name == "templeSR0001.HEIC"


def test_rgba_alpha_becomes_mask(tmp_path):
    lego = sorted((D / "nerf_synthetic_lego" / "train").glob("*.png"))[:8]
    up = tmp_path / "rgba"
    up.mkdir()
    for p in lego:
        (up / p.name).write_bytes(p.read_bytes())
    res = ingest(up, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert all(im.mask_path is not None and im.mask_path.is_file() for im in res.images)
    import cv2

    m = cv2.imread(str(res.images[0].mask_path), cv2.IMREAD_GRAYSCALE)
    assert set(np.unique(m)) <= {0, 255} and 0.02 < (m > 0).mean() < 0.9


def test_zip_with_escaping_path_is_rejected_safely(tmp_path):
    z = tmp_path / "upload.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for p in temple_images(9):
            zf.write(p, f"shots/day1/{p.name}")
        zf.writestr("../evil.jpg", temple_images(1)[0].read_bytes())
        zf.writestr("/abs/evil2.jpg", temple_images(1)[0].read_bytes())
        zf.writestr("__MACOSX/._x.png", b"junk")
    work = tmp_path / "deep" / "work"
    res = ingest(z, work, IngestConfig(), ctx_for(tmp_path))
    assert res.kind == "zip" and len(res.images) == 9
    bad = {r["name"]: r for r in res.rejected}
    assert "../evil.jpg" in bad and bad["../evil.jpg"]["code"] == "UPLOAD_INVALID"
    assert "/abs/evil2.jpg" in bad
    # nothing escaped the extraction folder
    assert not (work / "evil.jpg").exists() and not (tmp_path / "deep" / "evil.jpg").exists()
    assert not list(tmp_path.rglob("evil*.jpg"))
    assert {im.name for im in res.images} == {f"shots__day1__{p.name}" for p in temple_images(9)}


def test_not_a_zip_or_video(tmp_path):
    f = tmp_path / "data.bin"
    f.write_bytes(os.urandom(4096))
    with pytest.raises(PipelineError) as e:
        ingest(f, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "UPLOAD_INVALID"


def test_a_missing_input_path_says_to_check_the_path(tmp_path):
    with pytest.raises(PipelineError) as e:
        ingest(tmp_path / "no-such-folder", tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "UPLOAD_INVALID" and "does not exist" in e.value.message
    assert "path" in e.value.hint.lower() and "Upload" not in e.value.hint
    assert e.value.details["path"].endswith("no-such-folder")


def write_fox_video(path: Path, n: int = 36, fps: int = 6, blur_every: int = 0) -> None:
    """A short H.264 mp4 from ngp_fox frames (each frame shown twice, so a sampler has choices)."""
    import av
    import cv2

    frames = sorted(FOX.glob("*.jpg"))[:n]
    with av.open(str(path), "w") as out:
        st = out.add_stream("libx264", rate=fps * 2)
        st.width, st.height = 270, 480
        st.pix_fmt = "yuv420p"
        for k, p in enumerate(frames):
            img = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
            img = cv2.resize(img, (270, 480), interpolation=cv2.INTER_AREA)
            for rep in range(2):
                show = cv2.GaussianBlur(img, (0, 0), 6) if (rep == 0 and blur_every) else img
                for pkt in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(show), format="rgb24")):
                    out.mux(pkt)
            del k
        for pkt in st.encode():
            out.mux(pkt)


def test_video_frames_sampled_by_sharpness(tmp_path):
    v = tmp_path / "capture.mp4"
    write_fox_video(v, n=24, blur_every=1)
    events: list = []
    res = ingest(v, tmp_path / "work", IngestConfig(video_frames=12), ctx_for(tmp_path, events))
    assert res.kind == "video"
    assert 8 <= len(res.images) <= 12
    assert res.info["frames_decoded"] == 48
    assert res.images[0].width == 270 and res.images[0].height == 480
    # the sharp copy of each frame was kept over the blurred one
    sharp = [im.stats["sharpness"] for im in res.images]
    import cv2

    ref = cv2.resize(cv2.imread(str(sorted(FOX.glob("*.jpg"))[0])), (270, 480), interpolation=cv2.INTER_AREA)
    blurred = cv2.GaussianBlur(ref, (0, 0), 6)
    g = cv2.cvtColor(blurred, cv2.COLOR_BGR2GRAY)
    s_blur = cv2.resize(g, None, fx=640 / 480, fy=640 / 480, interpolation=cv2.INTER_AREA)
    assert min(sharp) > 2 * cv2.Laplacian(s_blur, cv2.CV_64F).var()
    assert any(k == "progress" for k, _ in events)


def test_transforms_json_dataset_keeps_splits():
    res = ingest(D / "nerf_synthetic_lego", Path("/tmp") / f"pf_ing_lego_{os.getpid()}", IngestConfig(),
                 ctx_for(Path("/tmp")))
    assert res.kind == "transforms"
    s = res.known_poses
    assert s is not None and s.source == "transforms" and s.background == "white"
    assert len(s.train) == 100 and len(s.test) == 200
    c = s.cameras[0]
    assert c.width == 400 and abs(c.fx - 0.5 * 400 / np.tan(0.5 * 0.6911112070083618)) < 1.0
    assert len(res.images) == 300


def test_colmap_sparse_model_is_undistorted_to_pinhole(tmp_path):
    res = ingest(D / "beer_can_colmap", tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert res.kind == "colmap"
    s = res.known_poses
    assert s is not None and len(s.cameras) == 71 and s.source == "colmap"
    assert all(Path(c.image_path).is_file() for c in s.cameras)
    assert all(Path(c.image_path).is_relative_to(tmp_path / "work") for c in s.cameras)  # undistorted copies
    c = s.cameras[0]
    assert 1000 < c.fx < 1200 and c.fx == c.fy
    assert len(s.points) == 4414 and s.bounded
    # normalised: cameras around radius ~3 of the focus, and to_input maps back to the model's frame
    centres = np.stack([c.c2w_np[:3, 3] for c in s.cameras])
    assert 2.0 < np.linalg.norm(centres, axis=1).mean() < 4.0
    import pycolmap

    rec = pycolmap.Reconstruction(str(D / "beer_can_colmap" / "sparse" / "0"))
    im = rec.find_image_with_name(c.name)
    C_model = im.projection_center()
    C_back = (s.to_input @ np.append(c.c2w_np[:3, 3], 1.0))[:3]
    assert np.allclose(C_model, C_back, atol=1e-6 * max(1.0, np.abs(C_model).max()))


def _fox_transforms(tmp_path: Path, n: int = 8, **extra) -> Path:
    meta = json.loads((D / "ngp_fox" / "transforms.json").read_text())
    for f in meta["frames"]:
        f["file_path"] = str(D / "ngp_fox" / f["file_path"])
    meta["frames"] = meta["frames"][:n]
    meta.update(extra)
    (tmp_path / "fox").mkdir()
    (tmp_path / "fox" / "transforms.json").write_text(json.dumps(meta))
    return tmp_path / "fox"


def test_transforms_with_lens_distortion_are_undistorted_to_pinhole(tmp_path):
    """Instant-NGP's k1, k2, p1, p2 (fox's lens moves its edge pixels ~4 px) are undone at ingest: each pixel
    of the pinhole copy holds what the lens imaged along that pixel's ray."""
    import cv2

    folder = _fox_transforms(tmp_path)
    meta = json.loads((folder / "transforms.json").read_text())
    res = ingest(folder, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    s = res.known_poses
    assert res.kind == "transforms" and len(s.cameras) == 8
    k1, k2, p1, p2 = (meta[k] for k in ("k1", "k2", "p1", "p2"))
    for c in s.cameras[:2]:
        assert c.distortion is None and Path(c.image_path).is_relative_to(tmp_path / "work")
        assert (c.width, c.height) != (540, 960)  # the empty border is cropped
        und = cv2.imread(c.image_path).astype(np.float64)
        src = cv2.imread(str(D / "ngp_fox" / "images" / c.name)).astype(np.float64)
        rng = np.random.default_rng(0)
        u = rng.uniform(20, c.width - 20, 200)
        v = rng.uniform(20, c.height - 20, 200)
        x, y = (u - c.cx) / c.fx, (v - c.cy) / c.fy  # the pixel's ray, then OpenCV's lens model forwards
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        us, vs = xd * meta["fl_x"] + meta["cx"], yd * meta["fl_y"] + meta["cy"]

        def at(img, uu, vv):  # bilinear, pixel centres at +0.5
            out = cv2.remap(img.astype(np.float32), (uu - 0.5).astype(np.float32)[None],
                            (vv - 0.5).astype(np.float32)[None], cv2.INTER_LINEAR)
            return out[0].astype(np.float64)

        lensed = np.abs(at(und, u, v) - at(src, us, vs)).mean()
        pinhole = np.abs(at(und, u, v) - at(src, u - c.cx + meta["cx"], v - c.cy + meta["cy"])).mean()
        assert lensed < 4.0 and lensed < 0.5 * pinhole, (lensed, pinhole)


def test_transforms_with_a_fisheye_lens_are_refused(tmp_path):
    folder = _fox_transforms(tmp_path, is_fisheye=True)
    with pytest.raises(PipelineError) as e:
        ingest(folder, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "CAMERA_MODEL_UNSUPPORTED"


def test_pose_file_given_as_poses_option(tmp_path):
    meta = _lego_transforms(tmp_path, n=12)
    pf = tmp_path / "poses" / "my_cameras.json"
    pf.parent.mkdir()
    pf.write_text(json.dumps(meta))
    res = ingest(D / "nerf_synthetic_lego" / "train", tmp_path / "work", IngestConfig(poses=pf), ctx_for(tmp_path))
    assert res.kind == "transforms" and len(res.known_poses.cameras) == 12
    assert not (tmp_path / "poses" / "transforms.json").exists()  # no stray file left behind


# ----------------------------------------------------------------------------------------------- failures


def test_three_unrelated_photos_too_few_images(tmp_path):
    up = tmp_path / "three"
    up.mkdir()
    for p in (temple_images(1)[0], sorted(LUND.iterdir())[0], sorted(FOX.iterdir())[0]):
        (up / p.name).write_bytes(p.read_bytes())
    with pytest.raises(PipelineError) as e:
        ingest(up, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "TOO_FEW_IMAGES" and e.value.details["images"] == 3
    assert e.value.hint and "20+" in e.value.hint


def test_too_few_after_rejections(tmp_path):
    up = tmp_path / "mostly_bad"
    up.mkdir()
    for p in temple_images(6):
        (up / p.name).write_bytes(p.read_bytes())
    for k in range(4):
        (up / f"bad{k}.jpg").write_bytes(b"not really a jpeg")
    with pytest.raises(PipelineError) as e:
        ingest(up, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "TOO_FEW_IMAGES" and e.value.details["rejected"] == 4


def _lego_transforms(tmp: Path, n: int = 10) -> dict:
    meta = json.loads((D / "nerf_synthetic_lego" / "transforms_train.json").read_text())
    meta["frames"] = meta["frames"][:n]
    for f in meta["frames"]:
        f["file_path"] = str((D / "nerf_synthetic_lego" / f["file_path"]).resolve())
    return meta


def test_corrupted_pose_file_nan(tmp_path):
    meta = _lego_transforms(tmp_path)
    meta["frames"][3]["transform_matrix"][0][3] = float("nan")
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(PipelineError) as e:
        ingest(tmp_path, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "POSES_INVALID" and "r_3" in str(e.value.details)


def test_corrupted_pose_file_truncated_json(tmp_path):
    text = json.dumps(_lego_transforms(tmp_path))
    (tmp_path / "transforms.json").write_text(text[: len(text) // 2])
    with pytest.raises(PipelineError) as e:
        ingest(tmp_path, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "POSES_INVALID"


def test_pose_file_missing_image_and_duplicate_poses(tmp_path):
    meta = _lego_transforms(tmp_path)
    meta["frames"][2]["file_path"] = str(tmp_path / "nope.png")
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(PipelineError) as e:
        ingest(tmp_path, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "POSES_INVALID"
    meta = _lego_transforms(tmp_path)
    for f in meta["frames"]:
        f["transform_matrix"] = meta["frames"][0]["transform_matrix"]
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(PipelineError) as e:
        ingest(tmp_path, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "POSES_INVALID" and "distinct" in e.value.message


def test_fisheye_colmap_model_unsupported(tmp_path):
    import pycolmap

    rec = pycolmap.Reconstruction(str(D / "beer_can_colmap" / "sparse" / "0"))
    model = tmp_path / "ds" / "sparse" / "0"
    model.mkdir(parents=True)
    rec.write_text(str(model))
    cams = (model / "cameras.txt").read_text().replace("SIMPLE_RADIAL ", "SIMPLE_RADIAL_FISHEYE ")
    (model / "cameras.txt").write_text(cams)
    (tmp_path / "ds" / "images").symlink_to(D / "beer_can_colmap" / "images")
    with pytest.raises(PipelineError) as e:
        ingest(tmp_path / "ds", tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert e.value.code == "CAMERA_MODEL_UNSUPPORTED"


def test_preflight_duplicates_blur_exposure(tmp_path):
    import cv2

    up = tmp_path / "set"
    up.mkdir()
    lund = sorted(LUND.iterdir())[:10]
    for p in lund:
        (up / p.name).write_bytes(p.read_bytes())
    (up / "dup.jpg").write_bytes(lund[2].read_bytes())
    img = cv2.imread(str(lund[5]))
    cv2.imwrite(str(up / "blurry.jpg"), cv2.GaussianBlur(img, (0, 0), 8))
    cv2.imwrite(str(up / "dark.jpg"), (img * 0.08).astype(np.uint8))
    res = ingest(up, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    w = {x.code: x for x in res.warnings}
    assert "DUPLICATE_IMAGES" in w
    assert any({lund[2].name, "dup.jpg"} <= set(g) for g in w["DUPLICATE_IMAGES"].details["groups"])
    assert "BLURRY_IMAGES" in w and "blurry.jpg" in w["BLURRY_IMAGES"].details["images"]
    assert lund[0].name not in w["BLURRY_IMAGES"].details["images"]
    assert "EXPOSURE" in w and w["EXPOSURE"].details["under"] == ["dark.jpg"]
    assert "TOO_FEW_IMAGES" in w  # 13 < 20


def test_preflight_quiet_on_a_good_set(tmp_path):
    res = ingest(LUND, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert len(res.images) == 29 and not res.warnings


def test_preflight_textureless_and_mixed_cameras(tmp_path):
    up = tmp_path / "mixed"
    up.mkdir()
    for p in sorted((D / "middlebury_dinoSparseRing").glob("dino*.png"))[:8]:
        (up / p.name).write_bytes(p.read_bytes())
    for p in sorted(LUND.iterdir())[:4]:
        (up / p.name).write_bytes(p.read_bytes())
    res = ingest(up, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    w = {x.code: x for x in res.warnings}
    assert "MIXED_CAMERAS" in w and len(w["MIXED_CAMERAS"].details["resolutions"]) == 2
    assert "LOW_FEATURES" in w and all(n.startswith("dino") for n in w["LOW_FEATURES"].details["images"])


def test_dataset_with_image_and_mask_folders(tmp_path):
    """The IDR/NeuS layout (DTU): images from image/, masks paired from mask/ (000000.png <-> 000.png)."""
    up = tmp_path / "dtu"
    (up / "image").mkdir(parents=True)
    (up / "mask").mkdir()
    for k in range(8):
        (up / "image" / f"{k:06d}.png").symlink_to(D / "dtu_scan65" / "image" / f"{k:06d}.png")
        (up / "mask" / f"{k:03d}.png").symlink_to(D / "dtu_scan65" / "mask" / f"{k:03d}.png")
    res = ingest(up, tmp_path / "work", IngestConfig(max_size=400), ctx_for(tmp_path))
    assert len(res.images) == 8 and [im.name for im in res.images][:2] == ["000000.png", "000001.png"]
    import cv2

    for im in res.images:
        m = cv2.imread(str(im.mask_path), cv2.IMREAD_GRAYSCALE)
        assert m.shape == (im.height, im.width) and 0.05 < (m > 0).mean() < 0.8


def test_zipped_dataset_with_transforms(tmp_path):
    meta = json.loads((D / "nerf_synthetic_lego" / "transforms_train.json").read_text())
    meta["frames"] = meta["frames"][:10]
    z = tmp_path / "lego.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("lego/transforms.json", json.dumps(meta))
        for f in meta["frames"]:
            rel = f["file_path"].lstrip("./") + ".png"
            zf.write(D / "nerf_synthetic_lego" / rel, f"lego/{rel}")
    res = ingest(z, tmp_path / "work", IngestConfig(), ctx_for(tmp_path))
    assert res.kind == "transforms" and len(res.known_poses.cameras) == 10
    assert all(Path(c.image_path).is_relative_to(tmp_path / "work") for c in res.known_poses.cameras)


def test_pose_file_as_the_input(tmp_path):
    """`reconstruct --poses FILE` hands the pose file itself to ingest."""
    res = ingest(D / "nerf_synthetic_lego" / "transforms_train.json", tmp_path / "work", IngestConfig(),
                 ctx_for(tmp_path))
    assert res.kind == "transforms" and len(res.known_poses.cameras) >= 100
    res = ingest(D / "beer_can_colmap" / "sparse" / "0" / "cameras.bin", tmp_path / "work2", IngestConfig(),
                 ctx_for(tmp_path))
    assert res.kind == "colmap" and len(res.known_poses.cameras) == 71
